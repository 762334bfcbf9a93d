//! The job queue: fine-tune, evaluate and similar long work, claimed by any number of workers.
//!
//! A worker claims the oldest queued job (on PostgreSQL with `FOR UPDATE SKIP LOCKED`, so
//! workers never wait on one another's row; on SQLite the single-statement claim runs under
//! the database's write lock), then heart-beats while it works. Every call a worker makes
//! names itself, and is refused with [`Error::Conflict`] once the job is no longer its own
//! (cancelled, or handed to another worker after a missed heartbeat), so a slow worker can
//! never overwrite the newer owner's state. [`Catalogue::reap_stale_jobs`] re-queues jobs whose
//! worker stopped heart-beating, or fails them once they have used up their attempts.

use std::str::FromStr;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::any::AnyRow;

use super::blobs::{BlobPin, lock_live_blob};
use super::{Backend, Catalogue, col, enum_col, json_col, ms, new_id, now_ms, opt_json_col};
use crate::blob::BlobId;
use crate::error::{Error, Result};

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    /// The name stored in the database (and used in the API).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Queued => "queued",
            Self::Running => "running",
            Self::Succeeded => "succeeded",
            Self::Failed => "failed",
            Self::Cancelled => "cancelled",
        }
    }

    /// Whether the job is over.
    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Succeeded | Self::Failed | Self::Cancelled)
    }
}

impl FromStr for JobState {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        [Self::Queued, Self::Running, Self::Succeeded, Self::Failed, Self::Cancelled]
            .into_iter()
            .find(|state| state.as_str() == s)
            .ok_or_else(|| Error::Invalid(format!("unknown job state {s:?}")))
    }
}

/// A job to enqueue.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NewJob {
    /// What to do, e.g. `"fine_tune"`; workers may claim only the kinds they handle.
    pub kind: String,
    /// The job's input, opaque to the registry.
    pub payload: Value,
    /// How many claims the job gets before a missed heartbeat fails it for good.
    pub max_attempts: i64,
}

/// A job and its progress.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Job {
    pub id: String,
    pub kind: String,
    pub payload: Value,
    pub state: JobState,
    /// The worker's last progress report (opaque JSON).
    pub progress: Option<Value>,
    /// What a succeeded job produced (opaque JSON).
    pub result: Option<Value>,
    /// Why the job failed, or why its last attempt was abandoned.
    pub error: Option<String>,
    /// Claims so far.
    pub attempts: i64,
    pub max_attempts: i64,
    /// The worker holding the job while it runs.
    pub worker_id: Option<String>,
    pub heartbeat_at: Option<i64>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    pub updated_at: i64,
    /// The latest checkpoint a worker saved; a later attempt resumes from it.
    pub checkpoint: Option<Checkpoint>,
}

/// A job's saved state: a blob (kept from garbage collection while the job is queued or
/// running) and what the worker wants to know about it (opaque JSON).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Checkpoint {
    pub blob_id: BlobId,
    pub meta: Value,
}

/// What [`Catalogue::reap_stale_jobs`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StaleJobs {
    /// Job ids queued again for another attempt.
    pub requeued: Vec<String>,
    /// Job ids failed because they had no attempts left.
    pub failed: Vec<String>,
}

/// The columns [`Job::from_row`] reads.
macro_rules! job_columns {
    () => {
        "id, kind, payload, state, progress, result, error, attempts, max_attempts, worker_id, \
         heartbeat_at, created_at, started_at, finished_at, updated_at, checkpoint_blob, \
         checkpoint"
    };
}

/// Claims the oldest queued job; `$3` optionally restricts the kind.
macro_rules! claim_sql {
    ($lock:literal) => {
        concat!(
            "UPDATE jobs SET state = 'running', worker_id = $1, attempts = attempts + 1, \
                 heartbeat_at = $2, started_at = $2, updated_at = $2 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' AND ($3 IS NULL OR kind = $3) \
                         ORDER BY created_at, id LIMIT 1",
            $lock,
            ") RETURNING ",
            job_columns!()
        )
    };
}

impl Job {
    fn from_row(row: &AnyRow) -> Result<Self> {
        Ok(Self {
            id: col(row, "id")?,
            kind: col(row, "kind")?,
            payload: json_col(row, "payload")?,
            state: enum_col(row, "state")?,
            progress: opt_json_col(row, "progress")?,
            result: opt_json_col(row, "result")?,
            error: col(row, "error")?,
            attempts: col(row, "attempts")?,
            max_attempts: col(row, "max_attempts")?,
            worker_id: col(row, "worker_id")?,
            heartbeat_at: col(row, "heartbeat_at")?,
            created_at: col(row, "created_at")?,
            started_at: col(row, "started_at")?,
            finished_at: col(row, "finished_at")?,
            updated_at: col(row, "updated_at")?,
            checkpoint: match col::<Option<String>>(row, "checkpoint_blob")? {
                Some(blob) => Some(Checkpoint {
                    blob_id: blob.parse()?,
                    meta: opt_json_col(row, "checkpoint")?.unwrap_or(Value::Null),
                }),
                None => None,
            },
        })
    }
}

impl Catalogue {
    /// Queues a job.
    pub async fn enqueue_job(&self, new: &NewJob) -> Result<Job> {
        if new.max_attempts < 1 {
            return Err(Error::Invalid("max_attempts must be at least 1".into()));
        }
        let row = sqlx::query(concat!(
            "INSERT INTO jobs (id, kind, payload, state, attempts, max_attempts, created_at, \
                 updated_at) VALUES ($1, $2, $3, 'queued', 0, $4, $5, $5) RETURNING ",
            job_columns!()
        ))
        .bind(new_id())
        .bind(&new.kind)
        .bind(new.payload.to_string())
        .bind(new.max_attempts)
        .bind(now_ms())
        .fetch_one(&self.pool)
        .await?;
        Job::from_row(&row)
    }

    /// One job by id.
    pub async fn job(&self, id: &str) -> Result<Job> {
        let row = sqlx::query(concat!("SELECT ", job_columns!(), " FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| Error::not_found("job", id))?;
        Job::from_row(&row)
    }

    /// Jobs, newest first, optionally only those in one state.
    pub async fn jobs(&self, state: Option<JobState>, limit: i64) -> Result<Vec<Job>> {
        let rows = sqlx::query(concat!(
            "SELECT ",
            job_columns!(),
            " FROM jobs WHERE ($1 IS NULL OR state = $1) ORDER BY created_at DESC, id DESC LIMIT $2"
        ))
        .bind(state.map(JobState::as_str))
        .bind(limit)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Job::from_row).collect()
    }

    /// Claims the oldest queued job (of `kind`, if given) for `worker`, or `None` if there is
    /// nothing to do. Each claim counts an attempt.
    pub async fn claim_job(&self, worker: &str, kind: Option<&str>) -> Result<Option<Job>> {
        let sql = match self.backend {
            Backend::Sqlite => claim_sql!(""),
            Backend::Postgres => claim_sql!(" FOR UPDATE SKIP LOCKED"),
        };
        let row = sqlx::query(sql)
            .bind(worker)
            .bind(now_ms())
            .bind(kind)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(Job::from_row).transpose()
    }

    /// Tells the queue `worker` is still on the job.
    pub async fn heartbeat(&self, id: &str, worker: &str) -> Result<()> {
        let done = sqlx::query(
            "UPDATE jobs SET heartbeat_at = $3, updated_at = $3 \
             WHERE id = $1 AND worker_id = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        self.owned(id, worker, done.rows_affected()).await
    }

    /// Records progress (which also counts as a heartbeat).
    pub async fn update_progress(&self, id: &str, worker: &str, progress: &Value) -> Result<()> {
        let done = sqlx::query(
            "UPDATE jobs SET progress = $3, heartbeat_at = $4, updated_at = $4 \
             WHERE id = $1 AND worker_id = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(progress.to_string())
        .bind(now_ms())
        .execute(&self.pool)
        .await?;
        self.owned(id, worker, done.rows_affected()).await
    }

    /// Records the worker's checkpoint of its running job: a blob stored with
    /// [`crate::Registry::store_blob`] (`pin`) and its description. The job's reference then
    /// protects the blob until the job is over; the previous checkpoint becomes garbage.
    pub async fn save_checkpoint(
        &self,
        id: &str,
        worker: &str,
        pin: &BlobPin,
        meta: &Value,
    ) -> Result<()> {
        let mut tx = self.begin_write().await?;
        lock_live_blob(&mut tx, pin).await?;
        let done = sqlx::query(
            "UPDATE jobs SET checkpoint_blob = $3, checkpoint = $4, heartbeat_at = $5, \
                 updated_at = $5 \
             WHERE id = $1 AND worker_id = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(pin.id.as_str())
        .bind(meta.to_string())
        .bind(now_ms())
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            return Err(self.not_owned(id, worker).await);
        }
        tx.commit().await?;
        Ok(())
    }

    /// Marks the worker's job succeeded with its result.
    pub async fn complete_job(&self, id: &str, worker: &str, result: &Value) -> Result<Job> {
        let row = sqlx::query(concat!(
            "UPDATE jobs SET state = 'succeeded', result = $3, error = NULL, worker_id = NULL, \
                 finished_at = $4, updated_at = $4 \
             WHERE id = $1 AND worker_id = $2 AND state = 'running' RETURNING ",
            job_columns!()
        ))
        .bind(id)
        .bind(worker)
        .bind(result.to_string())
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?;
        self.finished(id, worker, row).await
    }

    /// Marks the worker's job failed for good (use a missed heartbeat for retryable deaths).
    pub async fn fail_job(&self, id: &str, worker: &str, error: &str) -> Result<Job> {
        let row = sqlx::query(concat!(
            "UPDATE jobs SET state = 'failed', error = $3, worker_id = NULL, \
                 finished_at = $4, updated_at = $4 \
             WHERE id = $1 AND worker_id = $2 AND state = 'running' RETURNING ",
            job_columns!()
        ))
        .bind(id)
        .bind(worker)
        .bind(error)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?;
        self.finished(id, worker, row).await
    }

    /// Cancels a queued or running job; a running job's worker learns of it on its next
    /// heartbeat. Cancelling a finished job is a [`Error::Conflict`].
    pub async fn cancel_job(&self, id: &str) -> Result<Job> {
        let row = sqlx::query(concat!(
            "UPDATE jobs SET state = 'cancelled', worker_id = NULL, finished_at = $2, \
                 updated_at = $2 \
             WHERE id = $1 AND state IN ('queued', 'running') RETURNING ",
            job_columns!()
        ))
        .bind(id)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?;
        match row {
            Some(row) => Job::from_row(&row),
            None => {
                let job = self.job(id).await?;
                Err(Error::Conflict(format!("job {id} is already {}", job.state.as_str())))
            }
        }
    }

    /// Re-queues running jobs whose last heartbeat is older than `timeout`, or fails those
    /// that have used up their attempts.
    pub async fn reap_stale_jobs(&self, timeout: Duration) -> Result<StaleJobs> {
        let now = now_ms();
        let cutoff = now.saturating_sub(ms(timeout));
        let message = format!("no heartbeat for {} ms", ms(timeout));
        let mut tx = self.begin_write().await?;
        let failed = sqlx::query(
            "UPDATE jobs SET state = 'failed', error = $3, worker_id = NULL, finished_at = $1, \
                 updated_at = $1 \
             WHERE state = 'running' AND heartbeat_at < $2 AND attempts >= max_attempts \
             RETURNING id",
        )
        .bind(now)
        .bind(cutoff)
        .bind(&message)
        .fetch_all(&mut *tx)
        .await?;
        let requeued = sqlx::query(
            "UPDATE jobs SET state = 'queued', error = $3, worker_id = NULL, heartbeat_at = NULL, \
                 updated_at = $1 \
             WHERE state = 'running' AND heartbeat_at < $2 AND attempts < max_attempts \
             RETURNING id",
        )
        .bind(now)
        .bind(cutoff)
        .bind(&message)
        .fetch_all(&mut *tx)
        .await?;
        tx.commit().await?;
        let ids = |rows: Vec<AnyRow>| -> Result<Vec<String>> {
            rows.iter().map(|row| col(row, "id")).collect()
        };
        Ok(StaleJobs { requeued: ids(requeued)?, failed: ids(failed)? })
    }

    /// Confirms a worker's update hit its job; otherwise says why not.
    async fn owned(&self, id: &str, worker: &str, updated: u64) -> Result<()> {
        match updated {
            1 => Ok(()),
            _ => Err(self.not_owned(id, worker).await),
        }
    }

    /// Returns the finished job, or says why the worker could not finish it.
    async fn finished(&self, id: &str, worker: &str, row: Option<AnyRow>) -> Result<Job> {
        match row {
            Some(row) => Job::from_row(&row),
            None => Err(self.not_owned(id, worker).await),
        }
    }

    /// Why a worker's update matched no row: no such job, or not (any more) its own.
    async fn not_owned(&self, id: &str, worker: &str) -> Error {
        match self.job(id).await {
            Ok(job) => Error::Conflict(format!(
                "job {id} is {} and not held by worker {worker}",
                job.state.as_str()
            )),
            Err(e) => e,
        }
    }
}
