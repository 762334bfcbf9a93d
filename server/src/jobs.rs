//! Fine-tune jobs: a worker loop claims them from the catalogue, learns the new scene
//! against its frozen base model, evaluates it, and registers it.
//!
//! A job's life: `POST /v1/scenes` enqueues it (state `queued`) -> a worker claims it
//! (`running`, heart-beating every few seconds) -> training and evaluation run on a blocking
//! thread, progress flows into the job row -> the scene blob and its evaluation are registered
//! in one transaction and the job `succeeded`; or it `failed` with the error. A cancelled job
//! (`DELETE /v1/jobs/{id}`) stops at the next step and registers nothing. A worker that dies
//! stops heart-beating; any worker's reaper requeues the job (or fails it after its attempts).
//!
//! Every minute of training the worker saves a checkpoint (the scene's tensors as a blob, and
//! how far training was) on the job row; the attempt that claims a requeued job resumes from
//! it with what is left of the budget. The job's reference keeps the checkpoint from the
//! garbage collector, which each worker runs now and then: once the job is over (done,
//! failed or cancelled) its checkpoint is garbage and goes with the next collection.

use std::ops::ControlFlow;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::Bytes;
use candle_core::{DType, Device};
use ofvl_model::localize::{LocalizeOptions, SceneModel, evaluate};
use ofvl_model::net::finetune::{BufferConfig, FinetuneEvent, ResumePoint};
use ofvl_model::net::{InferenceNet, MultiSceneNet, SceneInit, export};
use ofvl_model::new_scene::{LearnedScene, NewSceneOptions, learn_scene, test_frames};
use ofvl_registry::{BaseModel, Job, NewScene, Registry};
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
    /// The CPU a job may take.
    pub compute: ComputeBudget,
    /// How often a running job saves a checkpoint that a later attempt resumes from.
    pub checkpoint_every: Duration,
    /// How often the worker collects garbage blobs (those older than an hour that nothing
    /// references); `None`: never.
    pub collect_garbage_every: Option<Duration>,
}

impl Default for WorkerSettings {
    fn default() -> Self {
        WorkerSettings {
            poll: Duration::from_secs(1),
            heartbeat: Duration::from_secs(2),
            stale_after: Duration::from_secs(60),
            compute: ComputeBudget::default(),
            checkpoint_every: Duration::from_secs(60),
            collect_garbage_every: Some(Duration::from_secs(3600)),
        }
    }
}

/// The CPU a fine-tune job may take: its own thread pool of `threads` threads, run at
/// scheduler niceness `nice` (Linux, 0..=19; higher yields more). Beside the HTTP service a
/// job gets part of the cores at a low priority, so localization keeps its latency while
/// training soaks up what is left; a dedicated worker machine gives a job everything.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ComputeBudget {
    pub threads: usize,
    pub nice: i32,
}

impl Default for ComputeBudget {
    /// Every core at normal priority (a dedicated worker).
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        ComputeBudget { threads: cores, nice: 0 }
    }
}

impl ComputeBudget {
    /// Runs `work` on a pool of this budget's threads and priority. The pool's threads
    /// exist for this call only, so their priority never leaks into the service's threads.
    fn run<T: Send>(&self, work: impl FnOnce() -> T + Send) -> Result<T, String> {
        let nice = self.nice;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(self.threads.max(1))
            .thread_name(|i| format!("ofvl-job-{i}"))
            .start_handler(move |_| lower_thread_priority(nice))
            .build()
            .map_err(|e| format!("starting the job's threads: {e}"))?;
        Ok(pool.install(work))
    }
}

/// Sets the calling thread's niceness (Linux keeps it per thread). Best effort: a refused
/// change (a container without the right) leaves the thread at normal priority.
fn lower_thread_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    if nice > 0 {
        // SAFETY: plain system calls on the calling thread's own id; no memory is shared.
        let result = unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::setpriority(libc::PRIO_PROCESS, tid, nice)
        };
        if result != 0 {
            tracing::warn!(nice, "could not lower a job thread's priority");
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
    Done {
        blob: Vec<u8>,
        params: i64,
        evaluation: ofvl_registry::Evaluation,
        summary: Value,
        /// The step of the checkpoint this attempt resumed from.
        resumed_from_step: Option<usize>,
    },
    Cancelled,
}

impl Worker {
    pub fn new(registry: Registry, id: impl Into<String>, settings: WorkerSettings) -> Self {
        Worker { registry, id: id.into(), settings }
    }

    /// Claims and runs jobs until `shutdown` turns true.
    pub async fn run(&self, shutdown: tokio::sync::watch::Receiver<bool>) {
        tracing::info!(worker = %self.id, "worker started");
        let mut collected = Instant::now();
        while !*shutdown.borrow() {
            if self.settings.collect_garbage_every.is_some_and(|every| collected.elapsed() >= every)
            {
                collected = Instant::now();
                match self.registry.collect_garbage(Duration::from_secs(3600)).await {
                    Ok(report) => tracing::info!(
                        deleted = report.deleted.len(),
                        freed_bytes = report.freed_bytes,
                        "collected garbage blobs"
                    ),
                    Err(e) => tracing::warn!(error = %e, "collecting garbage failed"),
                }
            }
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
        self.attempt(&job, &request).await;
        // The job's own data goes once the job is over; a job that is merely no longer ours
        // (requeued after a missed heartbeat) keeps it for the worker that retries it.
        if let Some(folder) = &request.cleanup
            && catalogue.job(&job.id).await.is_ok_and(|j| j.state.is_terminal())
        {
            let _ = tokio::fs::remove_dir_all(folder).await;
        }
    }

    /// One attempt: train, then register the scene and complete the job, or fail it.
    async fn attempt(&self, job: &Job, request: &FineTuneRequest) {
        let catalogue = self.registry.catalogue();
        let outcome = match self.fine_tune(job, request).await {
            Ok(outcome) => outcome,
            Err(message) => {
                tracing::warn!(job = %job.id, error = %message, "fine-tune job failed");
                let _ = catalogue.fail_job(&job.id, &self.id, &message).await;
                return;
            }
        };
        let Outcome::Done { blob, params, evaluation, summary, resumed_from_step } = outcome else {
            tracing::info!(job = %job.id, "fine-tune job stopped: cancelled, or no longer ours");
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
                    "resumed_from_step": resumed_from_step,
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
        // An earlier attempt's checkpoint replaces the initial tensors and shortens the budget.
        let (init, resume) = match self.checkpoint(job).await {
            Some((bytes, at)) => {
                tracing::info!(job = %job.id, steps = at.steps, "resuming from a checkpoint");
                (Some((CHECKPOINT_SCENE.to_owned(), bytes)), Some(at))
            }
            None => (self.init_scene(request, &base).await?, None),
        };

        let link = Arc::new(JobLink::default());
        let blocking = {
            let (link, request) = (link.clone(), request.clone());
            let compute = self.settings.compute;
            let checkpoint_every = self.settings.checkpoint_every;
            tokio::task::spawn_blocking(move || {
                compute.run(|| {
                    let run = Run { request: &request, resume, checkpoint_every, link: &link };
                    run.train_and_evaluate(&shared, init)
                })?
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
                        link.cancel.store(true, Ordering::Relaxed);
                    }
                    let current = lock(&link.progress).clone();
                    if let Some(current) = current.filter(|c| last_sent.as_ref() != Some(c)) {
                        let _ = catalogue.update_progress(&job.id, &self.id, &current).await;
                        last_sent = Some(current);
                    }
                    let checkpoint = lock(&link.checkpoint).take();
                    if let Some((blob, at)) = checkpoint {
                        self.save_checkpoint(job, blob, &at).await;
                    }
                }
            }
        }
    }

    /// The existing scene (name and blob) a new scene starts from: the one the request
    /// names, else the base model's first; `None` when the base has no scene.
    async fn init_scene(
        &self,
        request: &FineTuneRequest,
        base: &BaseModel,
    ) -> Result<Option<(String, Bytes)>, String> {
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
        let Some(scene) = init_scene else { return Ok(None) };
        let (_, bytes) = self
            .registry
            .scene_blob(&scene.id, None)
            .await
            .map_err(|e| format!("scene {}: {e}", scene.name))?;
        Ok(Some((scene.name.clone(), bytes)))
    }

    /// The job's checkpoint from an earlier attempt, if it has a usable one.
    async fn checkpoint(&self, job: &Job) -> Option<(Bytes, ResumePoint)> {
        let checkpoint = job.checkpoint.as_ref()?;
        let at: ResumePoint = match serde_json::from_value(checkpoint.meta.clone()) {
            Ok(at) => at,
            Err(e) => {
                tracing::warn!(job = %job.id, error = %e, "ignoring an unreadable checkpoint");
                return None;
            }
        };
        match self.registry.blobs().get(&checkpoint.blob_id).await {
            Ok(bytes) => Some((bytes, at)),
            Err(e) => {
                tracing::warn!(job = %job.id, error = %e, "ignoring a checkpoint that won't load");
                None
            }
        }
    }

    /// Stores a checkpoint and records it on the job; a failure only costs the checkpoint.
    async fn save_checkpoint(&self, job: &Job, blob: Vec<u8>, at: &ResumePoint) {
        let meta = serde_json::to_value(at).expect("a resume point serializes");
        let saved = match self.registry.store_blob(Bytes::from(blob)).await {
            Ok(pin) => {
                self.registry.catalogue().save_checkpoint(&job.id, &self.id, &pin, &meta).await
            }
            Err(e) => Err(e),
        };
        if let Err(e) = saved {
            tracing::warn!(job = %job.id, error = %e, "saving a checkpoint failed");
        }
    }
}

/// The name a checkpoint's tensors load under, as the scene a resumed job starts from; no
/// scene can have it (names are letters, digits, '-', '_' and '.').
const CHECKPOINT_SCENE: &str = "<checkpoint>";

/// What a job's training thread and its async task share.
#[derive(Default)]
struct JobLink {
    /// Set by the task to stop training (cancelled, or the job is no longer ours).
    cancel: AtomicBool,
    /// The latest progress report, for the job row.
    progress: Mutex<Option<Value>>,
    /// A checkpoint waiting to be stored: the scene blob and how far training was.
    checkpoint: Mutex<Option<(Vec<u8>, ResumePoint)>>,
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    mutex.lock().unwrap_or_else(|e| e.into_inner())
}

/// One attempt at a fine-tune job, on the training thread.
struct Run<'a> {
    request: &'a FineTuneRequest,
    /// Where an earlier attempt's checkpoint left off (totals over all attempts).
    resume: Option<ResumePoint>,
    checkpoint_every: Duration,
    link: &'a JobLink,
}

impl Run<'_> {
    /// The blocking part: fine-tune, export the scene blob, evaluate on the test split.
    fn train_and_evaluate(
        &self,
        shared: &[u8],
        init: Option<(String, Bytes)>,
    ) -> Result<Outcome, String> {
        let request = self.request;
        let origin = std::path::Path::new("<registry>");
        let scenes: Vec<(&str, &[u8], &std::path::Path)> =
            init.iter().map(|(name, bytes)| (name.as_str(), bytes.as_ref(), origin)).collect();
        let mut net =
            export::load((shared, origin), &scenes, &Device::Cpu).map_err(|e| e.to_string())?;
        let init =
            if scenes.is_empty() { SceneInit::Fresh { seed: 0 } } else { SceneInit::FromScene(0) };
        let options = self.options();
        let started = Instant::now();
        let (steps_before, seconds_before) =
            self.resume.map_or((0, 0.0), |at| (at.steps, at.elapsed_s));
        let mut heldout_error = None;
        let learned =
            learn_scene(&mut net, &request.name, init, &request.dataset, &options, |event| {
                let elapsed = seconds_before + started.elapsed().as_secs_f64();
                let p = match event {
                    FinetuneEvent::Caching { done, views } => {
                        *lock(&self.link.progress) = Some(json!({
                            "phase": "caching",
                            "views": done,
                            "max_views": views,
                            "elapsed_s": elapsed,
                        }));
                        return self.flow();
                    }
                    FinetuneEvent::Checkpoint { net, scene, at } => {
                        match export::scene_blob(net, scene, DType::F32, None) {
                            Ok(blob) => *lock(&self.link.checkpoint) = Some((blob, self.total(at))),
                            Err(e) => tracing::warn!(error = %e, "exporting a checkpoint failed"),
                        }
                        return self.flow();
                    }
                    FinetuneEvent::Mapping { frames } => {
                        *lock(&self.link.progress) = Some(json!({
                            "phase": "mapping",
                            "training_frames": frames,
                            "elapsed_s": elapsed,
                        }));
                        return self.flow();
                    }
                    FinetuneEvent::Calibrating { done, frames } => {
                        if let Some(progress) = lock(&self.link.progress).as_mut() {
                            progress["calibrated"] = json!(done);
                            progress["calibration_frames"] = json!(frames);
                            progress["elapsed_s"] = json!(elapsed);
                        }
                        return self.flow();
                    }
                    FinetuneEvent::Step(p) => p,
                };
                heldout_error = p.heldout_error.or(heldout_error);
                let step = steps_before + p.step;
                let eta = elapsed / step as f64 * request.max_steps.saturating_sub(step) as f64;
                let eta = request.max_minutes.map_or(eta, |m| eta.min(m * 60.0 - elapsed).max(0.0));
                *lock(&self.link.progress) = Some(json!({
                    "phase": "training",
                    "step": step,
                    "max_steps": request.max_steps,
                    "loss": p.loss,
                    "cell_error_m": p.mean_error,
                    "heldout_error_m": heldout_error,
                    "elapsed_s": elapsed,
                    "eta_s": eta,
                }));
                self.flow()
            })
            .map_err(|e| e.to_string())?;
        if self.link.cancel.load(Ordering::Relaxed) {
            return Ok(Outcome::Cancelled);
        }
        self.evaluate(&net, learned)
    }

    fn flow(&self) -> ControlFlow<()> {
        if self.link.cancel.load(Ordering::Relaxed) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    }

    /// The request's budgets, less what earlier attempts used; a resumed attempt goes on
    /// with the rest of the feature-buffer phase, or on frames if that phase was over.
    fn options(&self) -> NewSceneOptions {
        let defaults = NewSceneOptions::default();
        let request = self.request;
        let Some(done) = self.resume else {
            return NewSceneOptions {
                max_steps: request.max_steps,
                max_time: request.max_minutes.map(|m| Duration::from_secs_f64(m * 60.0)),
                checkpoint_every: Some(self.checkpoint_every),
                ..defaults
            };
        };
        let left = (1.0 - done.budget_used).max(1e-6);
        let buffer = defaults.buffer.filter(|_| done.on_buffer).map(|b| BufferConfig {
            share: ((b.share - done.budget_used) / left).clamp(0.0, 1.0),
            ..b
        });
        NewSceneOptions {
            max_steps: request.max_steps.saturating_sub(done.steps).max(1),
            max_time: request
                .max_minutes
                .map(|m| Duration::from_secs_f64((m * 60.0 - done.elapsed_s).max(1.0))),
            buffer,
            checkpoint_every: Some(self.checkpoint_every),
            ..defaults
        }
    }

    /// A point of this attempt as totals over every attempt.
    fn total(&self, at: ResumePoint) -> ResumePoint {
        match self.resume {
            None => at,
            Some(done) => ResumePoint {
                steps: done.steps + at.steps,
                elapsed_s: done.elapsed_s + at.elapsed_s,
                budget_used: done.budget_used + at.budget_used * (1.0 - done.budget_used),
                on_buffer: at.on_buffer,
            },
        }
    }

    /// Exports the trained scene and evaluates it on the test split.
    fn evaluate(&self, net: &MultiSceneNet, learned: LearnedScene) -> Result<Outcome, String> {
        let request = self.request;
        let origin = std::path::Path::new("<registry>");
        let LearnedScene { report, map, .. } = learned;
        let blob = export::scene_blob(net, report.scene, DType::F32, map.as_ref())
            .map_err(|e| e.to_string())?;
        let params = export::parameter_count(&blob, origin).map_err(|e| e.to_string())? as i64;
        let frames =
            test_frames(&request.dataset, request.eval_frames).map_err(|e| e.to_string())?;
        let inference =
            InferenceNet::new(net, report.scene, DType::F32).map_err(|e| e.to_string())?;
        let total = frames.len();
        let steps = self.resume.map_or(0, |at| at.steps) + report.steps;
        let scene = SceneModel { net: &inference, map: map.as_ref() };
        let evaluation = evaluate(&scene, &frames, &LocalizeOptions::default(), &[], |i, _| {
            *lock(&self.link.progress) = Some(json!({
                "phase": "evaluating",
                "step": steps,
                "max_steps": request.max_steps,
                "heldout_error_m": report.best_heldout_error,
                "evaluated": i + 1,
                "frames": total,
            }));
            self.flow()
        })
        .map_err(|e| e.to_string())?;
        if self.link.cancel.load(Ordering::Relaxed) {
            return Ok(Outcome::Cancelled);
        }
        let summary = serde_json::to_value(&evaluation.summary).expect("summary serializes");
        Ok(Outcome::Done {
            blob,
            params,
            evaluation: registry_evaluation(&evaluation),
            summary,
            resumed_from_step: self.resume.map(|at| at.steps),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request() -> FineTuneRequest {
        FineTuneRequest {
            scene_id: "id".into(),
            name: "room".into(),
            base_model_id: "base".into(),
            dataset: PathBuf::from("/nowhere"),
            cleanup: None,
            init: None,
            max_steps: 1000,
            max_minutes: Some(10.0),
            eval_frames: None,
        }
    }

    fn options(resume: Option<ResumePoint>) -> NewSceneOptions {
        let (request, link) = (request(), JobLink::default());
        let run = Run { request: &request, resume, checkpoint_every: Duration::ZERO, link: &link };
        run.options()
    }

    #[test]
    fn a_resumed_attempt_gets_what_is_left_of_the_budget() {
        let fresh = options(None);
        assert_eq!((fresh.max_steps, fresh.max_time), (1000, Some(Duration::from_secs(600))));
        assert_eq!(fresh.buffer, NewSceneOptions::default().buffer);

        let at = ResumePoint { steps: 400, elapsed_s: 150.0, budget_used: 0.4, on_buffer: true };
        let resumed = options(Some(at));
        assert_eq!((resumed.max_steps, resumed.max_time), (600, Some(Duration::from_secs(450))));
        // Still on the buffer: the whole rest (default share 1) stays on it.
        assert_eq!(resumed.buffer.map(|b| b.share), Some(1.0));
        let on_frames = options(Some(ResumePoint { on_buffer: false, ..at }));
        assert_eq!(on_frames.buffer, None);
    }

    #[test]
    fn resume_points_add_up_over_attempts() {
        let (request, link) = (request(), JobLink::default());
        let first = ResumePoint { steps: 400, elapsed_s: 150.0, budget_used: 0.4, on_buffer: true };
        let run = Run {
            request: &request,
            resume: Some(first),
            checkpoint_every: Duration::ZERO,
            link: &link,
        };
        let later = run.total(ResumePoint {
            steps: 300,
            elapsed_s: 90.0,
            budget_used: 0.5,
            on_buffer: false,
        });
        assert_eq!((later.steps, later.elapsed_s, later.on_buffer), (700, 240.0, false));
        assert!((later.budget_used - 0.7).abs() < 1e-12, "{}", later.budget_used);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn job_threads_run_at_the_budget_s_priority() {
        fn own_nice() -> i32 {
            // SAFETY: reads the calling thread's own priority.
            unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                libc::getpriority(libc::PRIO_PROCESS, tid)
            }
        }
        let before = own_nice();
        // 19, the lowest priority, is one any thread may take.
        let budget = ComputeBudget { threads: 2, nice: 19 };
        let (threads, nice) = budget.run(|| (rayon::current_num_threads(), own_nice())).unwrap();
        assert_eq!((threads, nice), (2, 19));
        assert_eq!(own_nice(), before, "the caller's thread keeps its priority");
    }
}
