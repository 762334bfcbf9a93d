//! Base models: the jointly trained network's shared blob (all shared weights, the per-layer
//! sharing scores and the architecture config) that every scene builds on.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::any::AnyRow;

use super::blobs::{BlobPin, is_referenced, lock_blob_row, lock_live_blob};
use super::storage::{self, LedgerEvent, LedgerRecord};
use super::{Catalogue, col, json_col, new_id, now_ms};
use crate::blob::BlobId;
use crate::error::{Error, Result};

/// A base model to register over its pinned and stored shared blob.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NewBaseModel {
    /// Unique, human-chosen.
    pub name: String,
    pub blob: BlobPin,
    /// The architecture config the blob was trained with (opaque to the registry).
    pub config: Value,
    /// The learned per-layer sharing scores s (opaque to the registry).
    pub scores: Value,
    /// Parameters in the shared blob.
    pub shared_params: i64,
}

/// A registered base model.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BaseModel {
    pub id: String,
    pub name: String,
    pub blob_id: BlobId,
    pub config: Value,
    pub scores: Value,
    pub shared_params: i64,
    /// Size of the shared blob.
    pub bytes: i64,
    pub created_at: i64,
}

/// The columns [`BaseModel::from_row`] reads.
macro_rules! select {
    () => {
        "SELECT id, name, blob_id, config, scores, shared_params, bytes, created_at FROM base_models"
    };
}

impl BaseModel {
    fn from_row(row: &AnyRow) -> Result<Self> {
        Ok(Self {
            id: col(row, "id")?,
            name: col(row, "name")?,
            blob_id: col::<String>(row, "blob_id")?.parse()?,
            config: json_col(row, "config")?,
            scores: json_col(row, "scores")?,
            shared_params: col(row, "shared_params")?,
            bytes: col(row, "bytes")?,
            created_at: col(row, "created_at")?,
        })
    }
}

impl Catalogue {
    /// Registers a base model over a pinned blob (see [`Catalogue::pin_blob`]) and records
    /// the shared blob in the storage ledger, in one transaction.
    pub async fn register_base_model(&self, new: &NewBaseModel) -> Result<BaseModel> {
        let mut tx = self.begin_write().await?;
        let blob = lock_live_blob(&mut tx, &new.blob).await?;
        let model = BaseModel {
            id: new_id(),
            name: new.name.clone(),
            blob_id: new.blob.id.clone(),
            config: new.config.clone(),
            scores: new.scores.clone(),
            shared_params: new.shared_params,
            bytes: blob.bytes,
            created_at: now_ms(),
        };
        sqlx::query(
            "INSERT INTO base_models (id, name, blob_id, config, scores, shared_params, bytes, \
                 created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(&model.id)
        .bind(&model.name)
        .bind(model.blob_id.as_str())
        .bind(model.config.to_string())
        .bind(model.scores.to_string())
        .bind(model.shared_params)
        .bind(model.bytes)
        .bind(model.created_at)
        .execute(&mut *tx)
        .await
        .map_err(|e| {
            Error::conflict_on_unique(e, || format!("base model {:?} exists", new.name))
        })?;
        let record = LedgerRecord {
            event: LedgerEvent::SharedBlobAdded,
            base_model_id: Some(&model.id),
            scene_id: None,
            scene_name: None,
            version: None,
            blob_id: &model.blob_id,
            bytes: model.bytes,
            stored_delta: if blob.referenced { 0 } else { model.bytes },
            separate_delta: 0,
        };
        storage::append(&mut tx, record).await?;
        tx.commit().await?;
        Ok(model)
    }

    /// One base model by id.
    pub async fn base_model(&self, id: &str) -> Result<BaseModel> {
        let row = sqlx::query(concat!(select!(), " WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| Error::not_found("base model", id))?;
        BaseModel::from_row(&row)
    }

    /// All base models, oldest first.
    pub async fn base_models(&self) -> Result<Vec<BaseModel>> {
        let rows = sqlx::query(concat!(select!(), " ORDER BY created_at, id"))
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(BaseModel::from_row).collect()
    }

    /// Deletes a base model that no scene uses; its blob becomes garbage.
    pub async fn delete_base_model(&self, id: &str) -> Result<()> {
        let mut tx = self.begin_write().await?;
        let model = sqlx::query(concat!(select!(), " WHERE id = $1"))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?
            .ok_or_else(|| Error::not_found("base model", id))
            .and_then(|row| BaseModel::from_row(&row))?;
        lock_blob_row(&mut tx, &model.blob_id).await?;
        let deleted = sqlx::query(
            "DELETE FROM base_models WHERE id = $1 \
             AND NOT EXISTS (SELECT 1 FROM scenes WHERE base_model_id = $1)",
        )
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if deleted == 0 {
            return Err(Error::Conflict(format!("base model {id} still has scenes")));
        }
        let still_used = is_referenced(&mut tx, &model.blob_id).await?;
        let record = LedgerRecord {
            event: LedgerEvent::SharedBlobRemoved,
            base_model_id: Some(&model.id),
            scene_id: None,
            scene_name: None,
            version: None,
            blob_id: &model.blob_id,
            bytes: model.bytes,
            stored_delta: if still_used { 0 } else { -model.bytes },
            separate_delta: 0,
        };
        storage::append(&mut tx, record).await?;
        tx.commit().await?;
        Ok(())
    }
}
