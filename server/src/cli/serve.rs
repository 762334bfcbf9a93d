//! `ofvl serve`: the HTTP service, with in-process job workers.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use ofvl_server::http::{self, AccessPolicy, AppState, Limits, Metrics, SceneIntake};
use ofvl_server::import::import_model_dir;
use ofvl_server::jobs::{ComputeBudget, Worker, WorkerSettings};
use ofvl_server::models::ModelCache;

use super::backends::{BackendArgs, init_logging};

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "OFVL_ADDR", default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    #[command(flatten)]
    backends: BackendArgs,
    /// A model folder (from `ofvl train-base`) to register when the catalogue holds no base
    /// model yet.
    #[arg(long, env = "OFVL_IMPORT", default_value = "models/base")]
    import: PathBuf,
    /// Bearer token that state-changing requests must carry; unset leaves the service open.
    #[arg(long, env = "OFVL_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Require the token for read requests too.
    #[arg(long, env = "OFVL_GUARD_READS")]
    guard_reads: bool,
    /// Fine-tune workers in this process (0: leave jobs to `ofvl worker` processes).
    #[arg(long, env = "OFVL_WORKERS", default_value_t = 1)]
    workers: usize,
    /// Server folders that `POST /v1/scenes {"path": ...}` may read scenes from.
    #[arg(long = "scene-root", env = "OFVL_SCENE_ROOTS", value_delimiter = ',')]
    scene_roots: Vec<PathBuf>,
    /// Step budget of a fine-tune job, unless the request sets one.
    #[arg(long, env = "OFVL_JOB_STEPS", default_value_t = 20_000)]
    job_steps: usize,
    /// Wall-time budget of a fine-tune job in minutes, unless the request sets one.
    #[arg(long, env = "OFVL_JOB_MINUTES", default_value_t = 10.0)]
    job_minutes: f64,
    /// Test frames each new scene is evaluated on (evenly spread).
    #[arg(long, env = "OFVL_EVAL_FRAMES", default_value_t = 100)]
    eval_frames: usize,
    /// Largest request body in MiB (uploads of scenes).
    #[arg(long, env = "OFVL_MAX_BODY_MB", default_value_t = 2048)]
    max_body_mb: usize,
    /// Milliseconds per image after which a localization's search against the map starts
    /// nothing new (`out_of_time`); a request's `budget_ms` may ask for less. The default
    /// is above the slowest searched frame measured alone on 2 cores (18.8 s, base room a2
    /// with the views from across the room): it bounds a pathological search, not the
    /// usual one.
    #[arg(long, env = "OFVL_LOCALIZE_BUDGET_MS", default_value_t = 30_000,
          value_parser = clap::value_parser!(u64).range(1..))]
    localize_budget_ms: u64,
    /// Memory for cached scene networks, in MiB of scene blobs.
    #[arg(long, env = "OFVL_CACHE_MB", default_value_t = 256)]
    cache_mb: usize,
    /// Threads of an in-process fine-tune job; default: half the cores (at least one), so
    /// localization keeps the rest.
    #[arg(long, env = "OFVL_JOB_THREADS")]
    job_threads: Option<usize>,
    /// Scheduler niceness of fine-tune threads (0-19): localization comes first.
    #[arg(long, env = "OFVL_JOB_NICE", default_value_t = 10)]
    job_nice: i32,
}

pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    init_logging();
    if args.token.is_none() {
        tracing::warn!("no --token set: state-changing endpoints are open to anyone");
    }
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(serve(args))
}

async fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let registry = args.backends.open().await?;
    if registry.catalogue().base_models().await?.is_empty() && args.import.exists() {
        let base = import_model_dir(&registry, &args.import, "base")
            .await
            .with_context(|| format!("importing {}", args.import.display()))?;
        tracing::info!(base = %base.id, from = %args.import.display(), "imported base model");
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let state = Arc::new(AppState {
        access: AccessPolicy { token: args.token.clone(), guard_reads: args.guard_reads },
        limits: Limits {
            max_body_bytes: args.max_body_mb << 20,
            localize_budget_ms: args.localize_budget_ms,
            ..Limits::default()
        },
        metrics: Metrics::default(),
        models: ModelCache::new(registry.clone(), args.cache_mb << 20),
        intake: SceneIntake {
            roots: args.scene_roots.clone(),
            uploads: args.backends.data.join("uploads"),
            max_steps: args.job_steps,
            max_minutes: Some(args.job_minutes),
            eval_frames: Some(args.eval_frames),
        },
        localize_permits: Arc::new(tokio::sync::Semaphore::new(cores)),
        registry: registry.clone(),
    });
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let compute = ComputeBudget {
        threads: args.job_threads.unwrap_or(cores / 2).max(1),
        nice: args.job_nice,
    };
    let mut workers = Vec::new();
    for i in 0..args.workers {
        let worker = Worker::new(
            registry.clone(),
            format!("{}-serve-{i}", hostname()),
            WorkerSettings { compute, ..WorkerSettings::default() },
        );
        let stopped = stopped.clone();
        workers.push(tokio::spawn(async move { worker.run(stopped).await }));
    }
    let listener = tokio::net::TcpListener::bind(args.addr)
        .await
        .with_context(|| format!("binding {}", args.addr))?;
    tracing::info!(addr = %listener.local_addr()?, "serving");
    axum::serve(listener, http::router(state))
        .with_graceful_shutdown(async {
            let _ = tokio::signal::ctrl_c().await;
        })
        .await?;
    let _ = stop.send(true);
    for worker in workers {
        let _ = worker.await;
    }
    Ok(())
}

/// This machine's name, for worker ids (so a job row says where it runs).
pub fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".to_owned())
}
