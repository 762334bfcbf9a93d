//! Fine-tune jobs: a worker loop claims them from the catalogue, learns the new scene
//! against its frozen base model, evaluates it, and registers it.
//!
//! A job's life: `POST /v1/scenes` enqueues it (state `queued`) -> a worker claims it
//! (`running`, heart-beating every few seconds) -> training and evaluation run on a blocking
//! thread, progress flows into the job row -> the scene blob and its evaluation are registered
//! in one transaction and the job `succeeded`; or it `failed` with the error. A cancelled job
//! (`DELETE /v1/jobs/{id}`) stops at the next step and registers nothing. A worker that dies
//! stops heart-beating; any worker's reaper requeues the job (or fails it after its attempts).

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use candle_core::{DType, Device};
use ofvl_model::localize::{LocalizeOptions, evaluate};
use ofvl_model::net::{InferenceNet, SceneInit, export};
use ofvl_model::new_scene::{NewSceneOptions, learn_scene, test_frames};
use ofvl_registry::{Job, NewScene, Registry};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::import::registry_evaluation;

/// The job kind of learning a new scene.
pub const FINE_TUNE: &str = "fine_tune";

/// The payload of a fine-tune job.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FineTuneRequest {
    /// The id the scene will have (reserved when the job was accepted).
    pub scene_id: String,
    pub name: String,
    pub base_model_id: String,
    /// The dataset folder on the server.
    pub dataset: PathBuf,
    /// A folder the job owns and removes at the end (an unpacked upload).
    pub cleanup: Option<PathBuf>,
    /// An existing scene (name) to start from; default: the base model's first scene.
    pub init: Option<String>,
    pub max_steps: usize,
    pub max_minutes: Option<f64>,
    /// Test frames to evaluate (evenly spread); all when `None`.
    pub eval_frames: Option<usize>,
}

/// How a worker paces itself.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    pub poll: Duration,
    pub heartbeat: Duration,
    /// A running job whose heartbeat is older than this is requeued or failed.
    pub stale_after: Duration,
}

impl Default for WorkerSettings {
    fn default() -> Self {
        WorkerSettings {
            poll: Duration::from_secs(1),
            heartbeat: Duration::from_secs(2),
            stale_after: Duration::from_secs(60),
        }
    }
}

pub struct Worker {
    registry: Registry,
    id: String,
    settings: WorkerSettings,
}

/// What the blocking part of a job hands back.
enum Outcome {
    Done { blob: Vec<u8>, params: i64, evaluation: ofvl_registry::Evaluation, summary: Value },
    Cancelled,
}

impl Worker {
    pub fn new(registry: Registry, id: impl Into<String>, settings: WorkerSettings) -> Self {
        Worker { registry, id: id.into(), settings }
    }

    /// Claims and runs jobs until `shutdown` turns true.
    pub async fn run(&self, shutdown: tokio::sync::watch::Receiver<bool>) {
        tracing::info!(worker = %self.id, "worker started");
        while !*shutdown.borrow() {
            let catalogue = self.registry.catalogue();
            if let Err(e) = catalogue.reap_stale_jobs(self.settings.stale_after).await {
                tracing::warn!(error = %e, "reaping stale jobs failed");
            }
            match catalogue.claim_job(&self.id, Some(FINE_TUNE)).await {
                Ok(Some(job)) => self.run_job(job).await,
                Ok(None) => {
                    let mut shutdown = shutdown.clone();
                    let _ = tokio::time::timeout(self.settings.poll, shutdown.changed()).await;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "claiming a job failed");
                    tokio::time::sleep(self.settings.poll).await;
                }
            }
        }
    }

    async fn run_job(&self, job: Job) {
        let catalogue = self.registry.catalogue();
        tracing::info!(job = %job.id, "fine-tune job started");
        let request: FineTuneRequest = match serde_json::from_value(job.payload.clone()) {
            Ok(request) => request,
            Err(e) => {
                let _ = catalogue.fail_job(&job.id, &self.id, &format!("bad payload: {e}")).await;
                return;
            }
        };
        let result = self.fine_tune(&job, &request).await;
        if let Some(folder) = &request.cleanup {
            let _ = tokio::fs::remove_dir_all(folder).await;
        }
        let outcome = match result {
            Ok(outcome) => outcome,
            Err(message) => {
                tracing::warn!(job = %job.id, error = %message, "fine-tune job failed");
                let _ = catalogue.fail_job(&job.id, &self.id, &message).await;
                return;
            }
        };
        let Outcome::Done { blob, params, evaluation, summary } = outcome else {
            tracing::info!(job = %job.id, "fine-tune job cancelled");
            return;
        };
        let new = NewScene {
            id: Some(request.scene_id.clone()),
            name: request.name.clone(),
            base_model_id: request.base_model_id.clone(),
        };
        // A job cancelled while it was evaluating must not register its scene.
        if catalogue.job(&job.id).await.is_ok_and(|j| j.state.is_terminal()) {
            return;
        }
        match self.registry.register_scene(&new, Bytes::from(blob), params, &evaluation).await {
            Ok(version) => {
                let result = json!({
                    "scene_id": version.scene_id,
                    "version": version.version,
                    "bytes": version.bytes,
                    "params": version.params,
                    "evaluation": summary,
                });
                let _ = catalogue.complete_job(&job.id, &self.id, &result).await;
                tracing::info!(job = %job.id, scene = %request.name, "scene registered");
            }
            Err(e) => {
                let _ = catalogue.fail_job(&job.id, &self.id, &format!("registering: {e}")).await;
            }
        }
    }

    /// Loads the base, trains and evaluates on a blocking thread while this task heart-beats,
    /// forwards progress and watches for cancellation.
    async fn fine_tune(&self, job: &Job, request: &FineTuneRequest) -> Result<Outcome, String> {
        let (base, shared) = self
            .registry
            .base_model_blob(&request.base_model_id)
            .await
            .map_err(|e| format!("base model: {e}"))?;
        let scenes = self.registry.catalogue().scenes().await.map_err(|e| e.to_string())?;
        let mut base_scenes: Vec<_> =
            scenes.into_iter().filter(|s| s.base_model_id == base.id).collect();
        base_scenes.sort_by_key(|s| s.created_at);
        let init_scene = match &request.init {
            Some(name) => Some(
                base_scenes
                    .iter()
                    .find(|s| &s.name == name)
                    .ok_or_else(|| format!("no scene {name:?} on base model {}", base.name))?,
            ),
            None => base_scenes.first(),
        };
        let init = match init_scene {
            Some(scene) => {
                let (_, bytes) = self
                    .registry
                    .scene_blob(&scene.id, None)
                    .await
                    .map_err(|e| format!("scene {}: {e}", scene.name))?;
                Some((scene.name.clone(), bytes))
            }
            None => None,
        };

        let cancel = Arc::new(AtomicBool::new(false));
        let progress = Arc::new(Mutex::new(None::<Value>));
        let blocking = {
            let (cancel, progress, request) = (cancel.clone(), progress.clone(), request.clone());
            tokio::task::spawn_blocking(move || {
                train_and_evaluate(&shared, init, &request, &cancel, &progress)
            })
        };
        tokio::pin!(blocking);
        let catalogue = self.registry.catalogue();
        let mut last_sent = None;
        loop {
            tokio::select! {
                finished = &mut blocking => {
                    return finished.map_err(|e| format!("training panicked: {e}"))?;
                }
                _ = tokio::time::sleep(self.settings.heartbeat) => {
                    if catalogue.heartbeat(&job.id, &self.id).await.is_err() {
                        // The job is no longer ours: cancelled, or reaped as stale.
                        cancel.store(true, Ordering::Relaxed);
                    }
                    let current = progress.lock().unwrap_or_else(|e| e.into_inner()).clone();
                    if let Some(current) = current.filter(|c| last_sent.as_ref() != Some(c)) {
                        let _ = catalogue.update_progress(&job.id, &self.id, &current).await;
                        last_sent = Some(current);
                    }
                }
            }
        }
    }
}

/// The blocking part: fine-tune, export the scene blob, evaluate on the test split.
fn train_and_evaluate(
    shared: &[u8],
    init: Option<(String, Bytes)>,
    request: &FineTuneRequest,
    cancel: &AtomicBool,
    progress: &Mutex<Option<Value>>,
) -> Result<Outcome, String> {
    let origin = std::path::Path::new("<registry>");
    let scenes: Vec<(&str, &[u8], &std::path::Path)> =
        init.iter().map(|(name, bytes)| (name.as_str(), bytes.as_ref(), origin)).collect();
    let mut net =
        export::load((shared, origin), &scenes, &Device::Cpu).map_err(|e| e.to_string())?;
    let init =
        if scenes.is_empty() { SceneInit::Fresh { seed: 0 } } else { SceneInit::FromScene(0) };
    let options = NewSceneOptions {
        max_steps: request.max_steps,
        max_time: request.max_minutes.map(|m| Duration::from_secs_f64(m * 60.0)),
        ..NewSceneOptions::default()
    };
    let started = Instant::now();
    let mut heldout_error = None;
    let report = learn_scene(&mut net, &request.name, init, &request.dataset, &options, |p| {
        heldout_error = p.heldout_error.or(heldout_error);
        let elapsed = started.elapsed().as_secs_f64();
        let eta = elapsed / p.step as f64 * (p.max_steps - p.step) as f64;
        let eta = request.max_minutes.map_or(eta, |m| eta.min(m * 60.0 - elapsed).max(0.0));
        *progress.lock().unwrap_or_else(|e| e.into_inner()) = Some(json!({
            "phase": "training",
            "step": p.step,
            "max_steps": p.max_steps,
            "loss": p.loss,
            "cell_error_m": p.mean_error,
            "heldout_error_m": heldout_error,
            "elapsed_s": elapsed,
            "eta_s": eta,
        }));
        if cancel.load(Ordering::Relaxed) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .map_err(|e| e.to_string())?;
    if cancel.load(Ordering::Relaxed) {
        return Ok(Outcome::Cancelled);
    }
    let blob = export::scene_blob(&net, report.scene, DType::F32).map_err(|e| e.to_string())?;
    let params = export::parameter_count(&blob, origin).map_err(|e| e.to_string())? as i64;
    let frames = test_frames(&request.dataset, request.eval_frames).map_err(|e| e.to_string())?;
    let inference = InferenceNet::new(&net, report.scene, DType::F32).map_err(|e| e.to_string())?;
    let total = frames.len();
    let evaluation = evaluate(&inference, &frames, &LocalizeOptions::default(), &[], |i, _| {
        *progress.lock().unwrap_or_else(|e| e.into_inner()) = Some(json!({
            "phase": "evaluating",
            "step": report.steps,
            "max_steps": request.max_steps,
            "heldout_error_m": report.best_heldout_error,
            "evaluated": i + 1,
            "frames": total,
        }));
    })
    .map_err(|e| e.to_string())?;
    let summary = serde_json::to_value(&evaluation.summary).expect("summary serializes");
    Ok(Outcome::Done { blob, params, evaluation: registry_evaluation(&evaluation), summary })
}
