//! Storage accounting: the ledger of storage events and the report the dashboard draws.
//!
//! The point of the multi-scene network is that the shared blob is stored once while each
//! scene adds only its own small blob. The ledger records, after every event, the bytes really
//! stored (each distinct blob once) beside what one separate full model per scene version
//! (shared blob + scene blob) would take, so the growth curve per added scene can be drawn.

use std::str::FromStr;

use serde::Serialize;
use sqlx::any::AnyRow;
use sqlx::{Any, Transaction};

use super::{Backend, Catalogue, col, enum_col, now_ms};
use crate::blob::BlobId;
use crate::error::{Error, Result};

/// What a ledger row records.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LedgerEvent {
    SharedBlobAdded,
    SharedBlobRemoved,
    SceneVersionAdded,
    SceneVersionRemoved,
}

impl LedgerEvent {
    fn as_str(self) -> &'static str {
        match self {
            Self::SharedBlobAdded => "shared_blob_added",
            Self::SharedBlobRemoved => "shared_blob_removed",
            Self::SceneVersionAdded => "scene_version_added",
            Self::SceneVersionRemoved => "scene_version_removed",
        }
    }
}

impl FromStr for LedgerEvent {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        [
            Self::SharedBlobAdded,
            Self::SharedBlobRemoved,
            Self::SceneVersionAdded,
            Self::SceneVersionRemoved,
        ]
        .into_iter()
        .find(|e| e.as_str() == s)
        .ok_or_else(|| Error::Invalid(format!("unknown ledger event {s:?}")))
    }
}

/// One storage event and the totals after it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LedgerEntry {
    pub seq: i64,
    pub event: LedgerEvent,
    pub base_model_id: Option<String>,
    pub scene_id: Option<String>,
    pub scene_name: Option<String>,
    pub version: Option<i64>,
    pub blob_id: BlobId,
    /// Size of the blob the event is about.
    pub bytes: i64,
    /// Change of the stored total: 0 when the blob was stored already (or is still used).
    pub stored_delta: i64,
    /// Bytes stored after the event, each distinct blob counted once.
    pub stored_bytes: i64,
    /// Bytes that one full model (shared + scene blob) per scene version would take.
    pub separate_bytes: i64,
    pub created_at: i64,
}

/// A base model's share of the storage.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaseModelStorage {
    pub id: String,
    pub name: String,
    pub blob_id: BlobId,
    pub params: i64,
    pub bytes: i64,
    /// Scenes built on it.
    pub scenes: i64,
}

/// A scene's share of the storage.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneStorage {
    pub id: String,
    pub name: String,
    pub base_model_id: String,
    pub current_version: i64,
    /// Parameters and bytes of the current version's scene blob.
    pub params: i64,
    pub bytes: i64,
    /// Versions kept, and the bytes of all their blobs.
    pub versions: i64,
    pub versions_bytes: i64,
    /// What the current version would take as a separate model: shared + scene blob.
    pub separate_bytes: i64,
}

/// Storage now and its growth, scene by scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StorageReport {
    pub base_models: Vec<BaseModelStorage>,
    pub scenes: Vec<SceneStorage>,
    /// Bytes stored: every distinct blob that something references, once.
    pub stored_bytes: i64,
    /// Bytes if every scene version were a separate model (shared + scene blob each).
    pub separate_bytes: i64,
    /// Parameters stored: each base model's shared parameters once, plus each scene version's.
    pub stored_params: i64,
    /// Parameters if every scene version were a separate model.
    pub separate_params: i64,
    /// The ledger, oldest first: the totals after each event.
    pub growth: Vec<LedgerEntry>,
}

/// A ledger row about to be written (see [`append`]).
pub(super) struct LedgerRecord<'a> {
    pub event: LedgerEvent,
    pub base_model_id: Option<&'a str>,
    pub scene_id: Option<&'a str>,
    pub scene_name: Option<&'a str>,
    pub version: Option<i64>,
    pub blob_id: &'a BlobId,
    pub bytes: i64,
    pub stored_delta: i64,
    pub separate_delta: i64,
}

/// Adds the record's deltas to the running totals and writes the ledger row. Updating the one
/// totals row serializes concurrent writers, so no cumulative value is computed from a stale
/// total; it is the last lock a transaction takes.
pub(super) async fn append(
    tx: &mut Transaction<'static, Any>,
    rec: LedgerRecord<'_>,
) -> Result<()> {
    let totals = sqlx::query(
        "UPDATE storage_totals SET stored_bytes = stored_bytes + $1, \
             separate_bytes = separate_bytes + $2 \
         WHERE id = 1 RETURNING stored_bytes, separate_bytes",
    )
    .bind(rec.stored_delta)
    .bind(rec.separate_delta)
    .fetch_one(&mut **tx)
    .await?;
    sqlx::query(
        "INSERT INTO storage_ledger (event, base_model_id, scene_id, scene_name, version, \
             blob_id, bytes, stored_delta, stored_bytes, separate_bytes, created_at) \
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)",
    )
    .bind(rec.event.as_str())
    .bind(rec.base_model_id)
    .bind(rec.scene_id)
    .bind(rec.scene_name)
    .bind(rec.version)
    .bind(rec.blob_id.as_str())
    .bind(rec.bytes)
    .bind(rec.stored_delta)
    .bind(col::<i64>(&totals, "stored_bytes")?)
    .bind(col::<i64>(&totals, "separate_bytes")?)
    .bind(now_ms())
    .execute(&mut **tx)
    .await?;
    Ok(())
}

impl LedgerEntry {
    fn from_row(row: &AnyRow) -> Result<Self> {
        Ok(Self {
            seq: col(row, "seq")?,
            event: enum_col(row, "event")?,
            base_model_id: col(row, "base_model_id")?,
            scene_id: col(row, "scene_id")?,
            scene_name: col(row, "scene_name")?,
            version: col(row, "version")?,
            blob_id: col::<String>(row, "blob_id")?.parse()?,
            bytes: col(row, "bytes")?,
            stored_delta: col(row, "stored_delta")?,
            stored_bytes: col(row, "stored_bytes")?,
            separate_bytes: col(row, "separate_bytes")?,
            created_at: col(row, "created_at")?,
        })
    }
}

impl Catalogue {
    /// Storage per base model and scene, the totals, and the growth per event.
    pub async fn storage_report(&self) -> Result<StorageReport> {
        // One snapshot for all the queries, so the parts add up.
        let mut tx = match self.backend {
            Backend::Sqlite => self.pool.begin().await?,
            Backend::Postgres => {
                self.pool.begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY").await?
            }
        };
        let base_models = sqlx::query(
            "SELECT m.id, m.name, m.blob_id, m.shared_params, m.bytes, \
                 (SELECT COUNT(*) FROM scenes s WHERE s.base_model_id = m.id) AS scenes \
             FROM base_models m ORDER BY m.created_at, m.id",
        )
        .fetch_all(&mut *tx)
        .await?
        .iter()
        .map(|row| {
            Ok(BaseModelStorage {
                id: col(row, "id")?,
                name: col(row, "name")?,
                blob_id: col::<String>(row, "blob_id")?.parse()?,
                params: col(row, "shared_params")?,
                bytes: col(row, "bytes")?,
                scenes: col(row, "scenes")?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
        let scenes = sqlx::query(
            "SELECT s.id, s.name, s.base_model_id, s.current_version, v.params, v.bytes, \
                 m.bytes + v.bytes AS separate_bytes, \
                 (SELECT COUNT(*) FROM scene_versions x WHERE x.scene_id = s.id) AS versions, \
                 (SELECT CAST(COALESCE(SUM(x.bytes), 0) AS BIGINT) FROM scene_versions x \
                  WHERE x.scene_id = s.id) AS versions_bytes \
             FROM scenes s \
             JOIN base_models m ON m.id = s.base_model_id \
             JOIN scene_versions v ON v.scene_id = s.id AND v.version = s.current_version \
             ORDER BY s.created_at, s.id",
        )
        .fetch_all(&mut *tx)
        .await?
        .iter()
        .map(|row| {
            Ok(SceneStorage {
                id: col(row, "id")?,
                name: col(row, "name")?,
                base_model_id: col(row, "base_model_id")?,
                current_version: col(row, "current_version")?,
                params: col(row, "params")?,
                bytes: col(row, "bytes")?,
                versions: col(row, "versions")?,
                versions_bytes: col(row, "versions_bytes")?,
                separate_bytes: col(row, "separate_bytes")?,
            })
        })
        .collect::<Result<Vec<_>>>()?;
        let totals = sqlx::query(
            "SELECT \
               (SELECT CAST(COALESCE(SUM(b.bytes), 0) AS BIGINT) FROM blobs b \
                WHERE EXISTS (SELECT 1 FROM base_models m WHERE m.blob_id = b.id) \
                   OR EXISTS (SELECT 1 FROM scene_versions v WHERE v.blob_id = b.id)) \
                 AS stored_bytes, \
               (SELECT CAST(COALESCE(SUM(m.bytes + v.bytes), 0) AS BIGINT) \
                FROM scene_versions v JOIN scenes s ON s.id = v.scene_id \
                JOIN base_models m ON m.id = s.base_model_id) AS separate_bytes, \
               (SELECT CAST(COALESCE(SUM(shared_params), 0) AS BIGINT) FROM base_models) \
                 + (SELECT CAST(COALESCE(SUM(params), 0) AS BIGINT) FROM scene_versions) \
                 AS stored_params, \
               (SELECT CAST(COALESCE(SUM(m.shared_params + v.params), 0) AS BIGINT) \
                FROM scene_versions v JOIN scenes s ON s.id = v.scene_id \
                JOIN base_models m ON m.id = s.base_model_id) AS separate_params",
        )
        .fetch_one(&mut *tx)
        .await?;
        let growth = sqlx::query(
            "SELECT seq, event, base_model_id, scene_id, scene_name, version, blob_id, bytes, \
                 stored_delta, stored_bytes, separate_bytes, created_at \
             FROM storage_ledger ORDER BY seq",
        )
        .fetch_all(&mut *tx)
        .await?
        .iter()
        .map(LedgerEntry::from_row)
        .collect::<Result<Vec<_>>>()?;
        tx.commit().await?;
        Ok(StorageReport {
            base_models,
            scenes,
            stored_bytes: col(&totals, "stored_bytes")?,
            separate_bytes: col(&totals, "separate_bytes")?,
            stored_params: col(&totals, "stored_params")?,
            separate_params: col(&totals, "separate_params")?,
            growth,
        })
    }
}
