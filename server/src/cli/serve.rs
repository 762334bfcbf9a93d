//! `ofvl serve`: the HTTP service.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use ofvl_server::http::{self, AccessPolicy, AppState, Limits, Metrics};
use ofvl_server::models::ModelCache;

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "OFVL_ADDR", default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Folder of the embedded default: SQLite catalogue and blob folder live here.
    #[arg(long, env = "OFVL_DATA", default_value = "data")]
    data: PathBuf,
    /// Catalogue database; default: `sqlite://DATA/catalogue.db`. `postgres://...` at scale.
    #[arg(long, env = "OFVL_DATABASE_URL")]
    database_url: Option<String>,
    /// Blob store; default: the folder `DATA/blobs`. `s3://bucket/prefix` at scale (the
    /// `AWS_*` variables configure it).
    #[arg(long, env = "OFVL_BLOB_URL")]
    blob_url: Option<String>,
    /// Bearer token that state-changing requests must carry; unset leaves the service open.
    #[arg(long, env = "OFVL_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Memory for cached scene networks, in MiB of scene blobs.
    #[arg(long, env = "OFVL_CACHE_MB", default_value_t = 256)]
    cache_mb: usize,
    /// Require the token for read requests too.
    #[arg(long, env = "OFVL_GUARD_READS")]
    guard_reads: bool,
}

pub fn run(args: &ServeArgs) -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    if args.token.is_none() {
        tracing::warn!("no --token set: state-changing endpoints are open to anyone");
    }
    std::fs::create_dir_all(&args.data)
        .with_context(|| format!("creating data folder {}", args.data.display()))?;
    let database_url = args
        .database_url
        .clone()
        .unwrap_or_else(|| format!("sqlite://{}", args.data.join("catalogue.db").display()));
    let blob_url =
        args.blob_url.clone().unwrap_or_else(|| args.data.join("blobs").display().to_string());
    let runtime = tokio::runtime::Runtime::new()?;
    let registry = runtime
        .block_on(ofvl_registry::Registry::open(&database_url, &blob_url))
        .with_context(|| format!("opening catalogue {database_url} and blobs {blob_url}"))?;
    let state = Arc::new(AppState {
        access: AccessPolicy { token: args.token.clone(), guard_reads: args.guard_reads },
        limits: Limits::default(),
        metrics: Metrics::default(),
        models: ModelCache::new(registry.clone(), args.cache_mb << 20),
        localize_permits: tokio::sync::Semaphore::new(
            std::thread::available_parallelism().map_or(2, |n| n.get()),
        ),
        registry,
    });
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(args.addr)
            .await
            .with_context(|| format!("binding {}", args.addr))?;
        tracing::info!(addr = %listener.local_addr()?, "serving");
        axum::serve(listener, http::router(state))
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await?;
        anyhow::Ok(())
    })
}
