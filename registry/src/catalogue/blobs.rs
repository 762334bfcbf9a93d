//! The catalogue's view of blobs: pins written before a put, and the garbage collector's
//! claims. The protocol that uses these is described on [`crate::Registry::collect_garbage`].

use sqlx::{Any, Transaction};

use serde::{Deserialize, Serialize};

use super::{Catalogue, col, new_id, now_ms};
use crate::blob::BlobId;
use crate::error::{Error, Result};

/// A collector is assumed to delete one object within this time: a `deleting` row older than
/// this was left by a collector that died, and another may finish its work.
const STALE_CLAIM_MS: i64 = 10 * 60 * 1000;

/// Proof that a blob was pinned before it was put: what a registration references.
///
/// The incarnation names the catalogue row the pin went into. Should the collector delete the
/// blob anyway (the pin expired) and someone pin it anew, the new row has another
/// incarnation, so the registration notices that its put may have been undone.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BlobPin {
    pub id: BlobId,
    pub incarnation: String,
}

impl Catalogue {
    /// Records that `id` (of `bytes` bytes) is about to be stored and referenced, protecting
    /// it from garbage collection until `until_ms`. Pin first, then put, then register with
    /// the pin. Fails with [`Error::BlobCollected`] while the collector is deleting that blob;
    /// once it is done, pinning succeeds again.
    pub async fn pin_blob(&self, id: &BlobId, bytes: u64, until_ms: i64) -> Result<BlobPin> {
        let row = sqlx::query(
            "INSERT INTO blobs (id, bytes, state, incarnation, pinned_until, created_at) \
             VALUES ($1, $2, 'live', $3, $4, $5) \
             ON CONFLICT (id) DO UPDATE SET pinned_until = \
                 CASE WHEN blobs.pinned_until > $4 THEN blobs.pinned_until ELSE $4 END \
             WHERE blobs.state = 'live' \
             RETURNING incarnation",
        )
        .bind(id.as_str())
        .bind(i64::try_from(bytes).map_err(|_| Error::Invalid("blob too large".into()))?)
        .bind(new_id())
        .bind(until_ms)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Error::BlobCollected(id.clone()))?;
        Ok(BlobPin { id: id.clone(), incarnation: col(&row, "incarnation")? })
    }

    /// Blob rows that nothing references and no pin protects, plus those a collector left
    /// half-deleted.
    pub(crate) async fn collectable_blobs(&self, now: i64) -> Result<Vec<(BlobId, u64)>> {
        let rows = sqlx::query(
            "SELECT id, bytes FROM blobs b \
             WHERE (state = 'deleting' AND claimed_at <= $2) OR (state = 'live' AND pinned_until <= $1 \
               AND NOT EXISTS (SELECT 1 FROM base_models m WHERE m.blob_id = b.id) \
               AND NOT EXISTS (SELECT 1 FROM scene_versions v WHERE v.blob_id = b.id) \
               AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.checkpoint_blob = b.id \
                               AND j.state IN ('queued', 'running'))) \
             ORDER BY id",
        )
        .bind(now)
        .bind(now - STALE_CLAIM_MS)
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|row| {
                let bytes = u64::try_from(col::<i64>(row, "bytes")?).unwrap_or_default();
                Ok((col::<String>(row, "id")?.parse()?, bytes))
            })
            .collect()
    }

    /// Marks `id` as being deleted if nothing references it and no pin protects it; true if
    /// the caller may now delete the object. A blob with no row yet (an object written by
    /// someone else) gets a row in the `deleting` state, which blocks pins.
    pub(crate) async fn claim_blob_for_deletion(&self, id: &BlobId, bytes: u64) -> Result<bool> {
        let now = now_ms();
        let mut tx = self.begin_write().await?;
        let inserted = sqlx::query(
            "INSERT INTO blobs (id, bytes, state, incarnation, pinned_until, claimed_at, \
                 created_at) VALUES ($1, $2, 'deleting', $3, 0, $4, $4) \
             ON CONFLICT (id) DO NOTHING",
        )
        .bind(id.as_str())
        .bind(i64::try_from(bytes).unwrap_or(i64::MAX))
        .bind(new_id())
        .bind(now)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if inserted == 0 {
            // Lock the row first, so the reference check below runs in a snapshot taken after
            // any registration that holds the row has committed.
            lock_blob_row(&mut tx, id).await?;
            let claimed = sqlx::query(
                "UPDATE blobs SET state = 'deleting', claimed_at = $2 WHERE id = $1 AND \
                   ((state = 'deleting' AND claimed_at <= $3) OR (state = 'live' \
                    AND pinned_until <= $2 \
                    AND NOT EXISTS (SELECT 1 FROM base_models m WHERE m.blob_id = $1) \
                    AND NOT EXISTS (SELECT 1 FROM scene_versions v WHERE v.blob_id = $1) \
                    AND NOT EXISTS (SELECT 1 FROM jobs j WHERE j.checkpoint_blob = $1 \
                                    AND j.state IN ('queued', 'running'))))",
            )
            .bind(id.as_str())
            .bind(now)
            .bind(now - STALE_CLAIM_MS)
            .execute(&mut *tx)
            .await?
            .rows_affected();
            if claimed == 0 {
                return Ok(false);
            }
        }
        tx.commit().await?;
        Ok(true)
    }

    /// Drops the row of a blob whose object the collector has deleted.
    pub(crate) async fn forget_blob(&self, id: &BlobId) -> Result<()> {
        sqlx::query("DELETE FROM blobs WHERE id = $1 AND state = 'deleting'")
            .bind(id.as_str())
            .execute(&self.pool)
            .await?;
        Ok(())
    }
}

/// Locks a blob's row for the rest of `tx` (a no-op update takes the row lock on PostgreSQL);
/// false if there is no such row.
pub(super) async fn lock_blob_row(tx: &mut Transaction<'static, Any>, id: &BlobId) -> Result<bool> {
    let locked = sqlx::query("UPDATE blobs SET state = state WHERE id = $1")
        .bind(id.as_str())
        .execute(&mut **tx)
        .await?
        .rows_affected();
    Ok(locked == 1)
}

/// Locks a pinned blob about to gain a reference and returns its size and whether something
/// already references it. Fails with [`Error::BlobCollected`] unless the pin's row is still
/// there and `live`, which is what makes a registration and the collector mutually exclusive.
/// The pin is dropped: from the commit on, the reference protects the blob, and once the
/// reference goes the blob is garbage at once.
pub(super) async fn lock_live_blob(
    tx: &mut Transaction<'static, Any>,
    pin: &BlobPin,
) -> Result<LockedBlob> {
    let row = sqlx::query(
        "UPDATE blobs SET pinned_until = 0 \
         WHERE id = $1 AND incarnation = $2 AND state = 'live' RETURNING bytes",
    )
    .bind(pin.id.as_str())
    .bind(&pin.incarnation)
    .fetch_optional(&mut **tx)
    .await?
    .ok_or_else(|| Error::BlobCollected(pin.id.clone()))?;
    let bytes = col(&row, "bytes")?;
    Ok(LockedBlob { bytes, referenced: is_referenced(tx, &pin.id).await? })
}

/// Whether any base model or scene version references the blob.
pub(super) async fn is_referenced(tx: &mut Transaction<'static, Any>, id: &BlobId) -> Result<bool> {
    let row = sqlx::query(
        "SELECT CASE WHEN EXISTS (SELECT 1 FROM base_models WHERE blob_id = $1) \
                       OR EXISTS (SELECT 1 FROM scene_versions WHERE blob_id = $1) \
                     THEN 1 ELSE 0 END AS referenced",
    )
    .bind(id.as_str())
    .fetch_one(&mut **tx)
    .await?;
    // The Any driver has no portable boolean for expressions (SQLite yields an integer).
    Ok(col::<i64>(&row, "referenced")? != 0)
}

/// A blob row locked by [`lock_live_blob`].
pub(super) struct LockedBlob {
    pub bytes: i64,
    /// Whether it was referenced before this transaction: if so it is stored already and adds
    /// nothing to the storage total.
    pub referenced: bool,
}
