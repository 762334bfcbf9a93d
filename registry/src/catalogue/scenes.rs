//! Scenes and their versions.
//!
//! A scene is visible only once it has a version, and a version only with its evaluation:
//! the scene row, the version, the evaluation and the ledger row are written in one
//! transaction over a blob that is already stored, so a crash at any point leaves either the
//! whole registration or none of it. Re-training adds a version and makes it current; a
//! rollback points `current_version` back at a kept version.

use std::str::FromStr;

use serde::{Deserialize, Serialize};
use serde_json::Value;
use sqlx::any::AnyRow;
use sqlx::{Any, Transaction};

use super::blobs::{BlobPin, is_referenced, lock_blob_row, lock_live_blob};
use super::storage::{self, LedgerEvent, LedgerRecord};
use super::{Catalogue, col, enum_col, json_col, new_id, now_ms};
use crate::blob::BlobId;
use crate::error::{Error, Result};
use crate::registry::RegisterStep;

/// Whether a scene serves as it is or is being re-trained (its current version still serves).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneStatus {
    Ready,
    Retraining,
}

impl SceneStatus {
    fn as_str(self) -> &'static str {
        match self {
            Self::Ready => "ready",
            Self::Retraining => "retraining",
        }
    }
}

impl FromStr for SceneStatus {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "ready" => Ok(Self::Ready),
            "retraining" => Ok(Self::Retraining),
            _ => Err(Error::Invalid(format!("unknown scene status {s:?}"))),
        }
    }
}

/// A registered scene.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Scene {
    pub id: String,
    pub name: String,
    pub base_model_id: String,
    /// The version that serves.
    pub current_version: i64,
    /// The highest version ever registered (numbers are never reused).
    pub latest_version: i64,
    pub status: SceneStatus,
    pub created_at: i64,
    pub updated_at: i64,
}

/// Accuracy of a scene version on held-out frames.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub median_translation_m: f64,
    pub median_rotation_deg: f64,
    /// Share of frames within 5 cm and 5 degrees, in 0..=1.
    pub within_5cm_5deg: f64,
    pub frames: i64,
    /// Anything else worth keeping (timings, per-frame errors), as JSON.
    pub extra: Value,
}

/// A kept version of a scene, with its evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneVersion {
    pub scene_id: String,
    pub version: i64,
    pub blob_id: BlobId,
    /// Parameters in the scene blob (what the scene adds to the shared blob).
    pub params: i64,
    pub bytes: i64,
    pub created_at: i64,
    pub evaluation: Evaluation,
}

/// A scene to create.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NewScene {
    /// The id to give the scene; `None` draws a fresh one. The service reserves an id when
    /// it accepts an upload, so it can answer with it before the scene exists.
    #[serde(default)]
    pub id: Option<String>,
    pub name: String,
    pub base_model_id: String,
}

/// A version to register: a pinned, stored blob and its evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NewSceneVersion {
    pub blob: BlobPin,
    pub params: i64,
    pub evaluation: Evaluation,
}

/// Which scene a registration is for.
#[derive(Clone, Copy)]
pub(crate) enum Target<'a> {
    New(&'a NewScene),
    Existing(&'a str),
}

/// Called between the steps of a registration; an error aborts it there.
pub(crate) type StepHook<'a> = &'a (dyn Fn(RegisterStep) -> Result<()> + Send + Sync);

/// The columns [`Scene::from_row`] reads.
macro_rules! scene_columns {
    () => {
        "id, name, base_model_id, current_version, latest_version, status, created_at, updated_at"
    };
}

/// A version joined with its evaluation, as [`SceneVersion::from_row`] reads it.
macro_rules! version_select {
    () => {
        "SELECT v.scene_id, v.version, v.blob_id, v.params, v.bytes, v.created_at, \
             e.median_translation_m, e.median_rotation_deg, e.within_5cm_5deg, e.frames, e.extra \
         FROM scene_versions v \
         JOIN evaluations e ON e.scene_id = v.scene_id AND e.version = v.version"
    };
}

impl Scene {
    fn from_row(row: &AnyRow) -> Result<Self> {
        Ok(Self {
            id: col(row, "id")?,
            name: col(row, "name")?,
            base_model_id: col(row, "base_model_id")?,
            current_version: col(row, "current_version")?,
            latest_version: col(row, "latest_version")?,
            status: enum_col(row, "status")?,
            created_at: col(row, "created_at")?,
            updated_at: col(row, "updated_at")?,
        })
    }
}

impl SceneVersion {
    fn from_row(row: &AnyRow) -> Result<Self> {
        Ok(Self {
            scene_id: col(row, "scene_id")?,
            version: col(row, "version")?,
            blob_id: col::<String>(row, "blob_id")?.parse()?,
            params: col(row, "params")?,
            bytes: col(row, "bytes")?,
            created_at: col(row, "created_at")?,
            evaluation: Evaluation {
                median_translation_m: col(row, "median_translation_m")?,
                median_rotation_deg: col(row, "median_rotation_deg")?,
                within_5cm_5deg: col(row, "within_5cm_5deg")?,
                frames: col(row, "frames")?,
                extra: json_col(row, "extra")?,
            },
        })
    }
}

impl Catalogue {
    /// Creates a scene with its first version and evaluation, in one transaction. The blob
    /// must be pinned and stored (see [`Catalogue::pin_blob`]). A taken name is a
    /// [`Error::Conflict`].
    pub async fn register_scene(
        &self,
        scene: &NewScene,
        version: &NewSceneVersion,
    ) -> Result<SceneVersion> {
        self.register(Target::New(scene), version, &|_| Ok(())).await
    }

    /// Adds a version to a scene (a re-training) and makes it current, with its evaluation,
    /// in one transaction. The blob must be pinned and stored.
    pub async fn register_scene_version(
        &self,
        scene_id: &str,
        version: &NewSceneVersion,
    ) -> Result<SceneVersion> {
        self.register(Target::Existing(scene_id), version, &|_| Ok(())).await
    }

    /// The registration transaction; `hook` runs after each step so tests can crash it there.
    pub(crate) async fn register(
        &self,
        target: Target<'_>,
        new: &NewSceneVersion,
        hook: StepHook<'_>,
    ) -> Result<SceneVersion> {
        let now = now_ms();
        let mut tx = self.begin_write().await?;
        let (scene_id, scene_name, base_model_id, version) = match target {
            Target::New(scene) => {
                let id = scene.id.clone().unwrap_or_else(new_id);
                sqlx::query(
                    "INSERT INTO scenes (id, name, base_model_id, current_version, \
                         latest_version, status, created_at, updated_at) \
                     SELECT $1, $2, id, 1, 1, 'ready', $4, $4 FROM base_models WHERE id = $3",
                )
                .bind(&id)
                .bind(&scene.name)
                .bind(&scene.base_model_id)
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(|e| {
                    Error::conflict_on_unique(e, || format!("scene {:?} exists", scene.name))
                })
                .and_then(|done| match done.rows_affected() {
                    0 => Err(Error::not_found("base model", &scene.base_model_id)),
                    _ => Ok(()),
                })?;
                (id, scene.name.clone(), scene.base_model_id.clone(), 1)
            }
            Target::Existing(scene_id) => {
                // Taking the next number with an UPDATE locks the scene row, so concurrent
                // re-trainings get distinct versions.
                let row = sqlx::query(
                    "UPDATE scenes SET latest_version = latest_version + 1, \
                         current_version = latest_version + 1, status = 'ready', updated_at = $2 \
                     WHERE id = $1 RETURNING name, base_model_id, latest_version",
                )
                .bind(scene_id)
                .bind(now)
                .fetch_optional(&mut *tx)
                .await?
                .ok_or_else(|| Error::not_found("scene", scene_id))?;
                let version = col(&row, "latest_version")?;
                (scene_id.to_owned(), col(&row, "name")?, col(&row, "base_model_id")?, version)
            }
        };
        let blob = lock_live_blob(&mut tx, &new.blob).await?;
        sqlx::query(
            "INSERT INTO scene_versions (scene_id, version, blob_id, params, bytes, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(&scene_id)
        .bind(version)
        .bind(new.blob.id.as_str())
        .bind(new.params)
        .bind(blob.bytes)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        hook(RegisterStep::VersionInserted)?;
        let eval = &new.evaluation;
        sqlx::query(
            "INSERT INTO evaluations (scene_id, version, median_translation_m, \
                 median_rotation_deg, within_5cm_5deg, frames, extra, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(&scene_id)
        .bind(version)
        .bind(eval.median_translation_m)
        .bind(eval.median_rotation_deg)
        .bind(eval.within_5cm_5deg)
        .bind(eval.frames)
        .bind(eval.extra.to_string())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        hook(RegisterStep::EvaluationRecorded)?;
        let base_bytes = base_model_bytes(&mut tx, &base_model_id).await?;
        let record = LedgerRecord {
            event: LedgerEvent::SceneVersionAdded,
            base_model_id: Some(&base_model_id),
            scene_id: Some(&scene_id),
            scene_name: Some(&scene_name),
            version: Some(version),
            blob_id: &new.blob.id,
            bytes: blob.bytes,
            stored_delta: if blob.referenced { 0 } else { blob.bytes },
            separate_delta: base_bytes + blob.bytes,
        };
        storage::append(&mut tx, record).await?;
        hook(RegisterStep::LedgerWritten)?;
        tx.commit().await?;
        Ok(SceneVersion {
            scene_id,
            version,
            blob_id: new.blob.id.clone(),
            params: new.params,
            bytes: blob.bytes,
            created_at: now,
            evaluation: new.evaluation.clone(),
        })
    }

    /// One scene by id.
    pub async fn scene(&self, id: &str) -> Result<Scene> {
        let row = sqlx::query(concat!("SELECT ", scene_columns!(), " FROM scenes WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| Error::not_found("scene", id))?;
        Scene::from_row(&row)
    }

    /// One scene by its unique name.
    pub async fn scene_by_name(&self, name: &str) -> Result<Scene> {
        let row = sqlx::query(concat!("SELECT ", scene_columns!(), " FROM scenes WHERE name = $1"))
            .bind(name)
            .fetch_optional(&self.pool)
            .await?
            .ok_or_else(|| Error::not_found("scene", name))?;
        Scene::from_row(&row)
    }

    /// All scenes, oldest first.
    pub async fn scenes(&self) -> Result<Vec<Scene>> {
        let rows = sqlx::query(concat!(
            "SELECT ",
            scene_columns!(),
            " FROM scenes ORDER BY created_at, id"
        ))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(Scene::from_row).collect()
    }

    /// A version of a scene; `None` means the current one.
    pub async fn scene_version(
        &self,
        scene_id: &str,
        version: Option<i64>,
    ) -> Result<SceneVersion> {
        let row = sqlx::query(concat!(
            version_select!(),
            " WHERE v.scene_id = $1 AND v.version = \
              COALESCE($2, (SELECT current_version FROM scenes WHERE id = $1))"
        ))
        .bind(scene_id)
        .bind(version)
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| match version {
            Some(v) => Error::not_found("scene version", format!("{scene_id}@{v}")),
            None => Error::not_found("scene", scene_id),
        })?;
        SceneVersion::from_row(&row)
    }

    /// Every kept version of a scene, oldest first.
    pub async fn scene_versions(&self, scene_id: &str) -> Result<Vec<SceneVersion>> {
        let rows =
            sqlx::query(concat!(version_select!(), " WHERE v.scene_id = $1 ORDER BY v.version"))
                .bind(scene_id)
                .fetch_all(&self.pool)
                .await?;
        rows.iter().map(SceneVersion::from_row).collect()
    }

    /// Makes a kept version current again.
    pub async fn rollback_scene(&self, scene_id: &str, version: i64) -> Result<Scene> {
        let row = sqlx::query(concat!(
            "UPDATE scenes SET current_version = $2, updated_at = $3 WHERE id = $1 \
             AND EXISTS (SELECT 1 FROM scene_versions WHERE scene_id = $1 AND version = $2) \
             RETURNING ",
            scene_columns!()
        ))
        .bind(scene_id)
        .bind(version)
        .bind(now_ms())
        .fetch_optional(&self.pool)
        .await?
        .ok_or_else(|| Error::not_found("scene version", format!("{scene_id}@{version}")))?;
        Scene::from_row(&row)
    }

    /// Marks a scene as being re-trained or ready again; registering a version also makes it
    /// ready.
    pub async fn set_scene_status(&self, scene_id: &str, status: SceneStatus) -> Result<()> {
        let updated = sqlx::query("UPDATE scenes SET status = $2, updated_at = $3 WHERE id = $1")
            .bind(scene_id)
            .bind(status.as_str())
            .bind(now_ms())
            .execute(&self.pool)
            .await?
            .rows_affected();
        if updated == 0 {
            return Err(Error::not_found("scene", scene_id));
        }
        Ok(())
    }

    /// Removes a kept version that is not current; its blob becomes garbage unless something
    /// else uses it.
    pub async fn delete_scene_version(&self, scene_id: &str, version: i64) -> Result<()> {
        let mut tx = self.begin_write().await?;
        let scene = lock_scene(&mut tx, scene_id).await?;
        if scene.current_version == version {
            return Err(Error::Conflict(format!(
                "version {version} is current for scene {scene_id}; roll back first"
            )));
        }
        remove_versions(&mut tx, &scene, Some(version)).await?;
        tx.commit().await?;
        Ok(())
    }

    /// Deletes a scene with all its versions and evaluations; their blobs become garbage
    /// unless something else uses them.
    pub async fn delete_scene(&self, scene_id: &str) -> Result<()> {
        let mut tx = self.begin_write().await?;
        let scene = lock_scene(&mut tx, scene_id).await?;
        remove_versions(&mut tx, &scene, None).await?;
        sqlx::query("DELETE FROM scenes WHERE id = $1").bind(scene_id).execute(&mut *tx).await?;
        tx.commit().await?;
        Ok(())
    }
}

/// Locks and reads a scene row.
async fn lock_scene(tx: &mut Transaction<'static, Any>, scene_id: &str) -> Result<Scene> {
    let row = sqlx::query(concat!(
        "UPDATE scenes SET updated_at = $2 WHERE id = $1 RETURNING ",
        scene_columns!()
    ))
    .bind(scene_id)
    .bind(now_ms())
    .fetch_optional(&mut **tx)
    .await?
    .ok_or_else(|| Error::not_found("scene", scene_id))?;
    Scene::from_row(&row)
}

/// Deletes one version (or all) of a locked scene, writing a ledger row for each.
async fn remove_versions(
    tx: &mut Transaction<'static, Any>,
    scene: &Scene,
    only: Option<i64>,
) -> Result<()> {
    let versions = sqlx::query(
        "SELECT version, blob_id, bytes FROM scene_versions \
         WHERE scene_id = $1 AND ($2 IS NULL OR version = $2) ORDER BY blob_id, version",
    )
    .bind(&scene.id)
    .bind(only)
    .fetch_all(&mut **tx)
    .await?;
    if versions.is_empty() {
        return Err(Error::not_found(
            "scene version",
            format!("{}@{}", scene.id, only.map_or("*".into(), |v| v.to_string())),
        ));
    }
    let base_bytes = base_model_bytes(tx, &scene.base_model_id).await?;
    // Blob locks before the totals row, in blob-id order (see the module docs of catalogue).
    let mut removed = Vec::with_capacity(versions.len());
    for row in &versions {
        let blob_id: BlobId = col::<String>(row, "blob_id")?.parse()?;
        lock_blob_row(tx, &blob_id).await?;
        removed.push((col::<i64>(row, "version")?, blob_id, col::<i64>(row, "bytes")?));
    }
    for (version, blob_id, bytes) in &removed {
        sqlx::query("DELETE FROM scene_versions WHERE scene_id = $1 AND version = $2")
            .bind(&scene.id)
            .bind(*version)
            .execute(&mut **tx)
            .await?;
        let still_used = is_referenced(tx, blob_id).await?;
        let record = LedgerRecord {
            event: LedgerEvent::SceneVersionRemoved,
            base_model_id: Some(&scene.base_model_id),
            scene_id: Some(&scene.id),
            scene_name: Some(&scene.name),
            version: Some(*version),
            blob_id,
            bytes: *bytes,
            stored_delta: if still_used { 0 } else { -bytes },
            separate_delta: -(base_bytes + bytes),
        };
        storage::append(tx, record).await?;
    }
    Ok(())
}

async fn base_model_bytes(tx: &mut Transaction<'static, Any>, id: &str) -> Result<i64> {
    let row = sqlx::query("SELECT bytes FROM base_models WHERE id = $1")
        .bind(id)
        .fetch_optional(&mut **tx)
        .await?
        .ok_or_else(|| Error::not_found("base model", id))?;
    col(&row, "bytes")
}
