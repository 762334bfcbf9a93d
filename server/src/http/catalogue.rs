//! Read and housekeeping endpoints over the catalogue: scenes, versions, jobs, storage.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::Stream;
use ofvl_registry::{Job, Scene, SceneVersion, StorageReport};
use serde::{Deserialize, Serialize};

use super::{ApiError, AppState};
use crate::jobs::FineTuneRequest;

/// A scene as the API shows it: the catalogue row plus its serving version.
#[derive(Serialize)]
pub struct SceneView {
    #[serde(flatten)]
    pub scene: Scene,
    pub current: Option<SceneVersion>,
}

#[derive(Serialize)]
pub struct SceneDetail {
    #[serde(flatten)]
    pub scene: Scene,
    pub versions: Vec<SceneVersion>,
}

/// Finds a scene by id or, failing that, by name.
pub async fn resolve_scene(state: &AppState, id_or_name: &str) -> Result<Scene, ApiError> {
    let catalogue = state.registry.catalogue();
    match catalogue.scene(id_or_name).await {
        Err(ofvl_registry::Error::NotFound { .. }) => {
            Ok(catalogue.scene_by_name(id_or_name).await?)
        }
        other => Ok(other?),
    }
}

pub async fn list_scenes(
    State(state): State<Arc<AppState>>,
) -> Result<Json<Vec<SceneView>>, ApiError> {
    let catalogue = state.registry.catalogue();
    let mut views = Vec::new();
    for scene in catalogue.scenes().await? {
        let current = catalogue.scene_version(&scene.id, None).await.ok();
        views.push(SceneView { scene, current });
    }
    Ok(Json(views))
}

pub async fn get_scene(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<SceneDetail>, ApiError> {
    let scene = resolve_scene(&state, &id).await?;
    let versions = state.registry.catalogue().scene_versions(&scene.id).await?;
    Ok(Json(SceneDetail { scene, versions }))
}

pub async fn delete_scene(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    let scene = resolve_scene(&state, &id).await?;
    state.registry.catalogue().delete_scene(&scene.id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[derive(Deserialize)]
pub struct RollbackRequest {
    pub version: i64,
}

pub async fn rollback_scene(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    Json(request): Json<RollbackRequest>,
) -> Result<Json<Scene>, ApiError> {
    let scene = resolve_scene(&state, &id).await?;
    Ok(Json(state.registry.catalogue().rollback_scene(&scene.id, request.version).await?))
}

pub async fn storage(State(state): State<Arc<AppState>>) -> Result<Json<StorageReport>, ApiError> {
    Ok(Json(state.registry.catalogue().storage_report().await?))
}

#[derive(Deserialize)]
pub struct JobQuery {
    pub state: Option<String>,
    pub limit: Option<i64>,
}

pub async fn list_jobs(
    State(state): State<Arc<AppState>>,
    Query(query): Query<JobQuery>,
) -> Result<Json<Vec<Job>>, ApiError> {
    let job_state = query
        .state
        .as_deref()
        .map(str::parse)
        .transpose()
        .map_err(|e: ofvl_registry::Error| ApiError::BadRequest(e.to_string()))?;
    let limit = query.limit.unwrap_or(100).clamp(1, 1000);
    Ok(Json(state.registry.catalogue().jobs(job_state, limit).await?))
}

pub async fn get_job(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    Ok(Json(state.registry.catalogue().job(&id).await?))
}

/// Cancels a job. A running job stops at its next training step, registers nothing and
/// removes its uploaded dataset; a queued one (never run, or requeued after a dead worker)
/// has it removed here, since no worker will.
pub async fn cancel_job(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Json<Job>, ApiError> {
    let job = state.registry.catalogue().cancel_job(&id).await?;
    // Claiming sets the heartbeat and requeuing clears it: none means it was queued.
    if job.heartbeat_at.is_none() {
        let cleanup = serde_json::from_value::<FineTuneRequest>(job.payload.clone())
            .ok()
            .and_then(|request| request.cleanup);
        if let Some(folder) = cleanup {
            let _ = tokio::fs::remove_dir_all(folder).await;
        }
    }
    Ok(Json(job))
}

/// How often the event stream looks at the job row. Workers may run in other processes, so
/// the catalogue is the one place progress can be read from.
const EVENT_POLL: Duration = Duration::from_millis(500);

/// Server-sent events of a job: one `progress` event whenever its progress changes, then one
/// `done` event with the final row (state, result or error), then the stream ends.
pub async fn job_events(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let first = state.registry.catalogue().job(&id).await?;
    let stream = futures::stream::unfold(
        (state, Some(first), None::<serde_json::Value>),
        move |(state, job, last_progress)| async move {
            let mut job = job?;
            loop {
                if job.state.is_terminal() {
                    let event = Event::default().event("done").json_data(&job).ok()?;
                    return Some((Ok(event), (state, None, None)));
                }
                if job.progress.is_some() && job.progress != last_progress {
                    let progress = job.progress.clone();
                    let event = Event::default().event("progress").json_data(&job).ok()?;
                    return Some((Ok(event), (state, Some(job), progress)));
                }
                tokio::time::sleep(EVENT_POLL).await;
                job = state.registry.catalogue().job(&job.id).await.ok()?;
            }
        },
    );
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
