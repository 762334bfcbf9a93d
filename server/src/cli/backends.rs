//! Where the catalogue and the blobs live: the options `serve` and `worker` share.

use std::path::PathBuf;

use anyhow::Context;
use ofvl_registry::Registry;

#[derive(clap::Args)]
pub struct BackendArgs {
    /// Folder of the embedded default: the SQLite catalogue, the blob folder and uploads.
    #[arg(long, env = "OFVL_DATA", default_value = "data")]
    pub data: PathBuf,
    /// Catalogue database; default: `sqlite://DATA/catalogue.db`. `postgres://...` at scale.
    #[arg(long, env = "OFVL_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Blob store; default: the folder `DATA/blobs`. `s3://bucket/prefix` at scale (the
    /// `AWS_*` variables configure it).
    #[arg(long, env = "OFVL_BLOB_URL")]
    pub blob_url: Option<String>,
}

impl BackendArgs {
    pub async fn open(&self) -> anyhow::Result<Registry> {
        std::fs::create_dir_all(&self.data)
            .with_context(|| format!("creating data folder {}", self.data.display()))?;
        let database_url = self
            .database_url
            .clone()
            .unwrap_or_else(|| format!("sqlite://{}", self.data.join("catalogue.db").display()));
        let blob_url =
            self.blob_url.clone().unwrap_or_else(|| self.data.join("blobs").display().to_string());
        Registry::open(&database_url, &blob_url)
            .await
            .with_context(|| format!("opening catalogue {database_url} and blobs {blob_url}"))
    }
}

pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
}
