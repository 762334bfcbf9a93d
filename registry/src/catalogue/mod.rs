//! The SQL catalogue: every query the registry runs lives under this module.
//!
//! One [`Catalogue`] runs the same SQL on SQLite (a file in WAL mode: the embedded default,
//! no set-up) and PostgreSQL (many replicas and workers), through sqlx's runtime-selected
//! `Any` driver. That driver knows only integers, floats, text and blobs, so timestamps are
//! Unix epoch milliseconds (`i64`), ids are UUID v7 text (they sort by creation time) and JSON
//! is stored as text. The two backends differ only where they must: the schema (one migration
//! folder each, chosen at run time), how a write transaction starts, and the job claim.
//!
//! Concurrency rules that the submodules follow:
//! - On SQLite every write transaction is `BEGIN IMMEDIATE`, taking the database's single
//!   write lock up front, so writers queue (busy timeout) instead of failing on upgrade.
//! - On PostgreSQL (READ COMMITTED) a transaction that reads-then-writes first locks the row
//!   it depends on with an `UPDATE` (blob, scene, the storage totals row); statements after the
//!   lock see everything committed before it. Locks are taken in one order: scene, blobs (by
//!   id), storage totals; so transactions never deadlock one another.

mod blobs;
mod jobs;
mod models;
mod scenes;
mod storage;

use std::str::FromStr;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::{Any, AnyPool, SqlSafeStr, Transaction};

pub use blobs::BlobPin;
pub use jobs::{Checkpoint, Job, JobState, NewJob, StaleJobs};
pub use models::{BaseModel, NewBaseModel};
pub(crate) use scenes::Target;
pub use scenes::{Evaluation, NewScene, NewSceneVersion, Scene, SceneStatus, SceneVersion};
pub use storage::{BaseModelStorage, LedgerEntry, LedgerEvent, SceneStorage, StorageReport};

use crate::error::{Error, Result};

/// Which SQL server the catalogue talks to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Sqlite,
    Postgres,
}

impl Backend {
    /// Picks the backend from a connection URL's scheme.
    pub fn from_url(url: &str) -> Result<Self> {
        if url.starts_with("sqlite:") {
            Ok(Self::Sqlite)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Ok(Self::Postgres)
        } else {
            Err(Error::Invalid(format!("unsupported catalogue URL {url:?}")))
        }
    }

    fn migrator(self) -> Migrator {
        let migrations: [(&str, &'static str); 2] = match self {
            Self::Sqlite => [
                ("catalogue", include_str!("../../../migrations/sqlite/0001_catalogue.sql")),
                (
                    "job checkpoints",
                    include_str!("../../../migrations/sqlite/0002_job_checkpoints.sql"),
                ),
            ],
            Self::Postgres => [
                ("catalogue", include_str!("../../../migrations/postgres/0001_catalogue.sql")),
                (
                    "job checkpoints",
                    include_str!("../../../migrations/postgres/0002_job_checkpoints.sql"),
                ),
            ],
        };
        // Embedded, so a deployed binary carries its schema and needs no migrations folder.
        Migrator::with_migrations(
            migrations
                .into_iter()
                .zip(1..)
                .map(|((description, sql), version)| {
                    Migration::new(
                        version,
                        description.into(),
                        MigrationType::Simple,
                        sql.into_sql_str(),
                        false,
                    )
                })
                .collect(),
        )
    }
}

/// A handle on the catalogue database; cheap to clone (it is a connection pool).
#[derive(Clone, Debug)]
pub struct Catalogue {
    pool: AnyPool,
    backend: Backend,
}

impl Catalogue {
    /// Connects and applies any pending migrations. `url` is `sqlite:///abs/path.db` or
    /// `sqlite://relative.db` (the file is created if missing) or `postgres://...`.
    pub async fn connect(url: &str) -> Result<Self> {
        Self::connect_with(url, 10).await
    }

    /// Like [`Catalogue::connect`] with a bound on the pool's connections.
    pub async fn connect_with(url: &str, max_connections: u32) -> Result<Self> {
        sqlx::any::install_default_drivers();
        let backend = Backend::from_url(url)?;
        let url = match backend {
            Backend::Sqlite if !url.contains("mode=") => {
                format!("{url}{}mode=rwc", if url.contains('?') { '&' } else { '?' })
            }
            _ => url.to_owned(),
        };
        let pool = AnyPoolOptions::new()
            .max_connections(max_connections)
            .after_connect(move |conn, _meta| {
                Box::pin(async move {
                    if backend == Backend::Sqlite {
                        // WAL lets readers run beside the writer. NORMAL drops the fsync per
                        // commit: in WAL a power cut may lose the last commits, never corrupt.
                        sqlx::raw_sql(
                            "PRAGMA journal_mode = WAL; PRAGMA synchronous = NORMAL; \
                             PRAGMA foreign_keys = ON;",
                        )
                        .execute(&mut *conn)
                        .await?;
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await?;
        backend.migrator().run(&pool).await?;
        Ok(Self { pool, backend })
    }

    /// The backend in use.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The underlying pool, for health checks and ad-hoc reads.
    pub fn pool(&self) -> &AnyPool {
        &self.pool
    }

    /// Closes every connection; the catalogue is unusable afterwards.
    pub async fn close(&self) {
        self.pool.close().await;
    }

    /// Begins a transaction that will write (see the module docs for why SQLite's differs).
    async fn begin_write(&self) -> Result<Transaction<'static, Any>> {
        Ok(match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => self.pool.begin().await?,
        })
    }
}

/// Now, in Unix epoch milliseconds.
pub(crate) fn now_ms() -> i64 {
    let since_epoch = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    i64::try_from(since_epoch.as_millis()).unwrap_or(i64::MAX)
}

/// A duration in milliseconds, saturating.
pub(crate) fn ms(duration: Duration) -> i64 {
    i64::try_from(duration.as_millis()).unwrap_or(i64::MAX)
}

/// A fresh id (UUID v7: sortable by creation time).
pub fn new_id() -> String {
    uuid::Uuid::now_v7().to_string()
}

/// Reads a column, naming it in the error.
fn col<'r, T>(row: &'r AnyRow, name: &str) -> Result<T>
where
    T: sqlx::Decode<'r, Any> + sqlx::Type<Any>,
{
    use sqlx::Row;
    Ok(row.try_get(name)?)
}

/// Reads a JSON text column.
fn json_col(row: &AnyRow, name: &str) -> Result<serde_json::Value> {
    Ok(serde_json::from_str(&col::<String>(row, name)?)?)
}

/// Reads a nullable JSON text column.
fn opt_json_col(row: &AnyRow, name: &str) -> Result<Option<serde_json::Value>> {
    col::<Option<String>>(row, name)?
        .map(|s| serde_json::from_str(&s))
        .transpose()
        .map_err(Into::into)
}

/// Reads a text column holding one of an enum's names.
fn enum_col<T: FromStr<Err = Error>>(row: &AnyRow, name: &str) -> Result<T> {
    col::<String>(row, name)?.parse()
}
