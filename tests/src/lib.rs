//! Harness for the end-to-end tests: tiny synthetic scenes, a tiny base model trained on
//! one of them, and the real service on an ephemeral port over a fresh catalogue (a SQLite
//! file, or a fresh schema on the PostgreSQL server at `OFVL_TEST_POSTGRES_URL`).

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use candle_core::Device;
use ofvl_model::localize::{LocalizeOptions, SceneModel, evaluate};
use ofvl_model::model_dir::{Manifest, ModelDir, SceneEntry};
use ofvl_model::net::data::{FrameSource, mean_coordinate};
use ofvl_model::net::{
    InferenceNet, JointTrainer, MultiSceneNet, NetConfig, SampleSource, TrainConfig,
};
use ofvl_model::new_scene::test_frames;
use ofvl_model::synth::{SynthConfig, write_dataset};
use ofvl_registry::Registry;
use ofvl_server::http::{self, AccessPolicy, AppState, Limits, Metrics, SceneIntake};
use ofvl_server::import::import_model_dir;
use ofvl_server::jobs::{Worker, WorkerSettings};
use ofvl_server::models::ModelCache;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sqlx::Connection;
use tempfile::TempDir;

/// The bearer token the test service demands for state-changing requests.
pub const TOKEN: &str = "test-token";

/// Which catalogue the service runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Catalogue {
    Sqlite,
    Postgres,
}

/// Renders `count` tiny scenes (96x64, two training sequences and one test sequence of
/// `frames` frames) under `dir`.
pub fn tiny_scenes(dir: &Path, count: usize, frames: usize) -> Vec<PathBuf> {
    let config = SynthConfig {
        width: 96,
        height: 64,
        frames_per_sequence: frames,
        ..SynthConfig::default()
    };
    write_dataset(dir, count, 7, &config, &|| {}).expect("tiny scenes render")
}

/// Trains the tiny preset on `scene` for a few steps and writes a model folder with its
/// evaluation, as `ofvl train-base` and `ofvl eval` would.
pub fn tiny_base_model(scene: &Path, out: &Path) {
    let device = Device::Cpu;
    let config = NetConfig::tiny();
    let size = (config.input_width, config.input_height);
    let frames = ofvl_model::dataset::Dataset::open(scene, ofvl_model::dataset::Split::Train)
        .expect("scene opens")
        .frames;
    let mut source = FrameSource::new(frames, size, None, &device).unwrap();
    let net = MultiSceneNet::new(config, &["base-room"], 0, &device).unwrap();
    let centre = mean_coordinate(&mut source, 4, &mut ChaCha8Rng::seed_from_u64(0)).unwrap();
    net.set_centre(0, centre).unwrap();
    let mut trainer =
        JointTrainer::new(net, TrainConfig { steps: 20, warmup: 2, ..TrainConfig::default() });
    for _ in 0..20 {
        trainer.step(&mut [&mut source as &mut dyn SampleSource]).unwrap();
    }
    let dir = ModelDir::new(out);
    let manifest = Manifest {
        scenes: vec![SceneEntry { name: "base-room".into(), dataset: scene.to_path_buf() }],
        command: vec!["tests".into()],
        steps: 20,
    };
    dir.save(&trainer.net, &manifest).unwrap();
    let inference = InferenceNet::new(&trainer.net, 0, candle_core::DType::F32).unwrap();
    let frames = test_frames(scene, Some(4)).unwrap();
    let evaluation = evaluate(
        &SceneModel { net: &inference, map: None },
        &frames,
        &LocalizeOptions::default(),
        &[],
        |_, _| ControlFlow::Continue(()),
    )
    .unwrap();
    dir.write_evaluation("base-room", &evaluation).unwrap();
}

/// A running service and what it owns.
pub struct Service {
    pub url: String,
    pub client: reqwest::Client,
    pub registry: Registry,
    /// The folder `POST /v1/scenes {"path"}` may read from.
    pub scene_root: PathBuf,
    stop: tokio::sync::watch::Sender<bool>,
    _data: TempDir,
}

impl Service {
    /// Starts the service with one in-process worker over a fresh catalogue, with the model
    /// folder `model` imported as its base model.
    pub async fn start(catalogue: Catalogue, model: &Path, scene_root: &Path) -> Service {
        Service::start_with(catalogue, model, scene_root, Some(Service::worker_settings())).await
    }

    /// A test worker's pace: quick polls, heartbeats and checkpoints.
    pub fn worker_settings() -> WorkerSettings {
        WorkerSettings {
            poll: Duration::from_millis(100),
            heartbeat: Duration::from_millis(200),
            checkpoint_every: Duration::from_millis(300),
            ..WorkerSettings::default()
        }
    }

    /// Like [`Service::start`], with an in-process worker of these settings, or none.
    pub async fn start_with(
        catalogue: Catalogue,
        model: &Path,
        scene_root: &Path,
        worker: Option<WorkerSettings>,
    ) -> Service {
        let data = tempfile::tempdir().unwrap();
        let database_url = match catalogue {
            Catalogue::Sqlite => format!("sqlite://{}", data.path().join("catalogue.db").display()),
            Catalogue::Postgres => fresh_postgres_schema().await,
        };
        let registry = Registry::open(&database_url, data.path().join("blobs").to_str().unwrap())
            .await
            .expect("registry opens");
        import_model_dir(&registry, model, "base").await.expect("model imports");
        let state = Arc::new(AppState {
            access: AccessPolicy { token: Some(TOKEN.into()), guard_reads: false },
            limits: Limits { max_body_bytes: 64 << 20, ..Limits::default() },
            metrics: Metrics::default(),
            models: ModelCache::new(registry.clone(), 64 << 20),
            intake: SceneIntake {
                roots: vec![scene_root.to_path_buf()],
                uploads: data.path().join("uploads"),
                max_steps: 30,
                max_minutes: Some(2.0),
                eval_frames: Some(4),
            },
            localize_permits: Arc::new(tokio::sync::Semaphore::new(2)),
            registry: registry.clone(),
        });
        let (stop, stopped) = tokio::sync::watch::channel(false);
        if let Some(settings) = worker {
            let worker = Worker::new(registry.clone(), "test-worker", settings);
            tokio::spawn(async move { worker.run(stopped).await });
        }
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let router = http::router(state);
        tokio::spawn(async move { axum::serve(listener, router).await.expect("server runs") });
        Service {
            url,
            client: reqwest::Client::new(),
            registry,
            scene_root: scene_root.to_path_buf(),
            stop,
            _data: data,
        }
    }

    /// The service's data folder (catalogue, blobs, uploads).
    pub fn data_dir(&self) -> &Path {
        self._data.path()
    }

    pub fn at(&self, path: &str) -> String {
        format!("{}{path}", self.url)
    }

    /// `GET path`, answered with JSON.
    pub async fn get_json(&self, path: &str) -> serde_json::Value {
        let response = self.client.get(self.at(path)).send().await.unwrap();
        response.json().await.unwrap_or_else(|e| panic!("GET {path}: not JSON ({e})"))
    }

    /// `POST path` with a JSON body and the bearer token, answered with JSON.
    pub async fn post_json(&self, path: &str, body: &serde_json::Value) -> serde_json::Value {
        let response =
            self.client.post(self.at(path)).bearer_auth(TOKEN).json(body).send().await.unwrap();
        response.json().await.unwrap_or_else(|e| panic!("POST {path}: not JSON ({e})"))
    }

    /// Polls a job until it ends (or 5 minutes pass) and returns its final JSON.
    pub async fn wait_for_job(&self, job_id: &str) -> serde_json::Value {
        for _ in 0..3000 {
            let job = self.get_json(&format!("/v1/jobs/{job_id}")).await;
            if matches!(job["state"].as_str(), Some("succeeded" | "failed" | "cancelled")) {
                return job;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        panic!("job {job_id} did not finish in 5 minutes");
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.stop.send(true);
    }
}

/// A URL to a fresh schema on the test PostgreSQL server.
async fn fresh_postgres_schema() -> String {
    let base = std::env::var("OFVL_TEST_POSTGRES_URL")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
    let schema = format!("e2e_{}", ofvl_registry::new_id().replace('-', ""));
    sqlx::any::install_default_drivers();
    let mut conn = sqlx::AnyConnection::connect(&base).await.unwrap_or_else(|e| {
        panic!(
            "PostgreSQL is not reachable at {base} ({e}); start it or set OFVL_TEST_POSTGRES_URL"
        )
    });
    sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE SCHEMA {schema}")))
        .execute(&mut conn)
        .await
        .unwrap();
    let sep = if base.contains('?') { '&' } else { '?' };
    format!("{base}{sep}options=-c%20search_path%3D{schema}")
}
