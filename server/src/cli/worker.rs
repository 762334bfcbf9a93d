//! `ofvl worker`: a job worker without the HTTP service, for other machines at scale
//! (PostgreSQL catalogue and S3 blobs shared with the API replicas).

use ofvl_server::jobs::{ComputeBudget, Worker, WorkerSettings};

use super::backends::{BackendArgs, init_logging};
use super::serve::hostname;

#[derive(clap::Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    backends: BackendArgs,
    /// Worker id recorded on the jobs it runs; default: HOSTNAME-PID.
    #[arg(long, env = "OFVL_WORKER_ID")]
    id: Option<String>,
    /// Threads of a fine-tune job; default: every core.
    #[arg(long, env = "OFVL_JOB_THREADS")]
    threads: Option<usize>,
    /// Scheduler niceness of fine-tune threads (0-19).
    #[arg(long, env = "OFVL_JOB_NICE", default_value_t = 0)]
    nice: i32,
}

pub fn run(args: &WorkerArgs) -> anyhow::Result<()> {
    init_logging();
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let registry = args.backends.open().await?;
        let id =
            args.id.clone().unwrap_or_else(|| format!("{}-{}", hostname(), std::process::id()));
        let (stop, stopped) = tokio::sync::watch::channel(false);
        let mut compute = ComputeBudget { nice: args.nice, ..ComputeBudget::default() };
        compute.threads = args.threads.unwrap_or(compute.threads).max(1);
        let worker = Worker::new(registry, id, WorkerSettings { compute, ..Default::default() });
        let run = tokio::spawn(async move { worker.run(stopped).await });
        let _ = tokio::signal::ctrl_c().await;
        let _ = stop.send(true);
        let _ = run.await;
        anyhow::Ok(())
    })
}
