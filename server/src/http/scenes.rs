//! `POST /v1/scenes`: accept a new scene and queue its fine-tune job.
//!
//! The scene comes as JSON `{"name", "path"}` naming a server-side folder under one of the
//! configured scene roots, or as an uploaded archive (see `upload.rs`). Either way the
//! dataset is checked before anything is queued, so a bad upload is a 4xx now, not a failed
//! job later. The answer is 202 with the reserved scene id and the job id.

use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;

use axum::Json;
use axum::extract::{FromRequest, Query, Request, State};
use axum::http::StatusCode;
use ofvl_model::dataset::{Dataset, Split};
use ofvl_registry::NewJob;
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState, content_type};
use crate::jobs::{FINE_TUNE, FineTuneRequest};

/// Options a client may set on a new scene.
#[derive(Debug, Default, Deserialize)]
pub struct CreateOptions {
    pub name: Option<String>,
    /// Base model id or name; default: the newest base model.
    pub base_model: Option<String>,
    /// Existing scene to start from; default: the base model's first scene.
    pub init: Option<String>,
    pub max_steps: Option<usize>,
    pub max_minutes: Option<f64>,
    pub eval_frames: Option<usize>,
}

#[derive(Debug, Deserialize)]
pub struct CreateFromPath {
    pub path: PathBuf,
    #[serde(flatten)]
    pub options: CreateOptions,
}

#[derive(Serialize)]
pub struct Accepted {
    pub scene_id: String,
    pub job_id: String,
}

/// Job defaults and where datasets may come from.
#[derive(Debug, Clone)]
pub struct SceneIntake {
    /// Server-side folders that `{"path": ...}` may name (or lie under).
    pub roots: Vec<PathBuf>,
    /// Where uploaded archives are unpacked; each job removes its own folder.
    pub uploads: PathBuf,
    pub max_steps: usize,
    pub max_minutes: Option<f64>,
    pub eval_frames: Option<usize>,
}

pub async fn create_scene(
    State(state): State<Arc<AppState>>,
    Query(query): Query<CreateOptions>,
    request: Request,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let content_type = content_type(&request);
    if content_type.starts_with("application/json") {
        let Json(body) = Json::<CreateFromPath>::from_request(request, &state)
            .await
            .map_err(|e| ApiError::BadRequest(e.body_text()))?;
        let path = allowed_path(&state.intake.roots, &body.path)?;
        let options = merge(query, body.options);
        return enqueue(&state, path, None, options).await;
    }
    super::upload::create_from_upload(state, query, content_type, request).await
}

/// Query options win over body options where both are given.
fn merge(query: CreateOptions, body: CreateOptions) -> CreateOptions {
    CreateOptions {
        name: query.name.or(body.name),
        base_model: query.base_model.or(body.base_model),
        init: query.init.or(body.init),
        max_steps: query.max_steps.or(body.max_steps),
        max_minutes: query.max_minutes.or(body.max_minutes),
        eval_frames: query.eval_frames.or(body.eval_frames),
    }
}

/// The canonical folder, if it lies under one of the roots.
fn allowed_path(roots: &[PathBuf], path: &FsPath) -> Result<PathBuf, ApiError> {
    let refused = || {
        ApiError::BadRequest(format!(
            "{} is not a folder under the configured scene roots",
            path.display()
        ))
    };
    let canonical = path.canonicalize().map_err(|_| refused())?;
    roots
        .iter()
        .filter_map(|root| root.canonicalize().ok())
        .any(|root| canonical.starts_with(&root))
        .then_some(canonical)
        .ok_or_else(refused)
}

/// Checks the dataset and the name, then queues the fine-tune job.
/// `cleanup` is a folder the job takes over and removes when it ends (an unpacked upload);
/// it is removed at once if the scene is refused.
pub async fn enqueue(
    state: &AppState,
    dataset: PathBuf,
    cleanup: Option<PathBuf>,
    options: CreateOptions,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let result = check_and_enqueue(state, &dataset, cleanup.clone(), options).await;
    if let (Err(_), Some(folder)) = (&result, &cleanup) {
        let _ = tokio::fs::remove_dir_all(folder).await;
    }
    result
}

async fn check_and_enqueue(
    state: &AppState,
    dataset: &FsPath,
    cleanup: Option<PathBuf>,
    options: CreateOptions,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let name = options
        .name
        .ok_or_else(|| ApiError::BadRequest("the scene needs a name (`name`)".into()))?;
    validate_name(&name)?;
    let catalogue = state.registry.catalogue();
    if catalogue.scene_by_name(&name).await.is_ok() {
        return Err(ApiError::Conflict(format!("a scene named {name:?} exists")));
    }
    let base = match options.base_model.as_deref() {
        Some(id_or_name) => catalogue
            .base_models()
            .await?
            .into_iter()
            .find(|b| b.id == id_or_name || b.name == id_or_name)
            .ok_or_else(|| ApiError::NotFound(format!("no base model {id_or_name:?}")))?,
        None => catalogue
            .base_models()
            .await?
            .into_iter()
            .max_by_key(|b| b.created_at)
            .ok_or_else(|| ApiError::Conflict("no base model is registered yet".into()))?,
    };
    let folder = dataset.to_path_buf();
    let frames = tokio::task::spawn_blocking(move || {
        Dataset::open(&folder, Split::Train).map(|d| d.frames.len())
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))?
    .map_err(|e| ApiError::Unprocessable(format!("not a readable scene: {e}")))?;
    if frames < 2 {
        return Err(ApiError::Unprocessable(format!("the scene has {frames} training frames")));
    }
    let intake = &state.intake;
    let request = FineTuneRequest {
        scene_id: ofvl_registry::new_id(),
        name,
        base_model_id: base.id,
        dataset: dataset.to_path_buf(),
        cleanup,
        init: options.init,
        max_steps: options.max_steps.unwrap_or(intake.max_steps),
        max_minutes: options.max_minutes.or(intake.max_minutes),
        eval_frames: options.eval_frames.or(intake.eval_frames),
    };
    let job = catalogue
        .enqueue_job(&NewJob {
            kind: FINE_TUNE.into(),
            payload: serde_json::to_value(&request).expect("request serializes"),
            max_attempts: 3,
        })
        .await?;
    Ok((StatusCode::ACCEPTED, Json(Accepted { scene_id: request.scene_id, job_id: job.id })))
}

/// Names appear in URLs and file names: keep them plain.
fn validate_name(name: &str) -> Result<(), ApiError> {
    let plain = |c: char| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.');
    if name.is_empty() || name.len() > 64 || !name.chars().all(plain) || name.starts_with('.') {
        return Err(ApiError::BadRequest(format!(
            "scene name {name:?} must be 1-64 characters of letters, digits, '-', '_' or '.'"
        )));
    }
    Ok(())
}
