//! `POST /v1/scenes/{id}/localize` and its batch form: images in, camera poses out.
//!
//! Single frame: the raw body is a JPEG or PNG (`Content-Type: image/jpeg | image/png`) with
//! optional query `fx, fy, cx, cy`, or `multipart/form-data` with an `image` part and an
//! optional `intrinsics` part (JSON `{"fx", "fy", "cx", "cy"}`). Without intrinsics the
//! 7-Scenes camera scaled to the image width is assumed (f = 525 * width / 640, principal
//! point at the centre). Batch: multipart with several `image` parts and an optional
//! `intrinsics` part holding one object for all or an array with one per image.
//!
//! Either form takes an optional query `budget_ms`: the milliseconds per image after which
//! the search against the scene's map starts nothing new (the answer is then `out_of_time`
//! unless a pose was found and checked). The server's `--localize-budget-ms` is the default
//! and the most a request may ask for.

use std::io::Cursor;
use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, Request, State};
use bytes::Bytes;
use image::{ImageFormat, ImageReader, RgbImage};
use ofvl_model::camera::Intrinsics;
use ofvl_model::localize::{LocalizeOptions, PoseReport, Timings, localize};
use serde::{Deserialize, Serialize};

use super::catalogue::resolve_scene;
use super::{ApiError, AppState, body, content_type};
use crate::models::LoadedScene;

/// Largest image side accepted; larger images are refused before decoding.
const MAX_IMAGE_SIDE: u32 = 8192;

#[derive(Debug, Default, Deserialize)]
pub struct LocalizeQuery {
    fx: Option<f64>,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    budget_ms: Option<u64>,
}

impl LocalizeQuery {
    /// The query string, or a JSON 400 naming what is wrong with it.
    fn parse(query: Result<Query<LocalizeQuery>, QueryRejection>) -> Result<Self, ApiError> {
        query.map(|Query(query)| query).map_err(|e| ApiError::BadRequest(e.body_text()))
    }

    /// The search's time budget: the request's, at most the server's.
    fn budget_ms(&self, state: &AppState) -> Result<u64, ApiError> {
        let most = state.limits.localize_budget_ms;
        match self.budget_ms {
            Some(0) => Err(ApiError::BadRequest("budget_ms must be at least 1".into())),
            Some(asked) => Ok(asked.min(most)),
            None => Ok(most),
        }
    }
}

#[derive(Serialize)]
pub struct TimingsMs {
    decode: f64,
    queue: f64,
    network: f64,
    solver: f64,
    alignment: f64,
    total: f64,
}

#[derive(Serialize)]
pub struct LocalizeResponse {
    scene_id: String,
    scene: String,
    version: i64,
    #[serde(flatten)]
    pose: PoseReport,
    intrinsics: Intrinsics,
    timings_ms: TimingsMs,
}

#[derive(Serialize)]
pub struct BatchResponse {
    results: Vec<LocalizeResponse>,
}

/// One decoded query.
struct Query1 {
    image: RgbImage,
    intrinsics: Intrinsics,
    decode_ms: f64,
}

pub async fn localize_one(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    query: Result<Query<LocalizeQuery>, QueryRejection>,
    request: Request,
) -> Result<Json<LocalizeResponse>, ApiError> {
    let query = LocalizeQuery::parse(query)?;
    let budget_ms = query.budget_ms(&state)?;
    let scene = resolve_scene(&state, &id).await?;
    let content_type = content_type(&request);
    let query1 = if content_type.starts_with("multipart/form-data") {
        let mut parts = read_multipart(request, &state).await?;
        if parts.images.len() != 1 {
            return Err(ApiError::BadRequest(format!(
                "expected one `image` part, got {} (use /localize/batch for several)",
                parts.images.len()
            )));
        }
        let intrinsics = parts.intrinsics_for(0)?;
        decode(parts.images.remove(0), None, intrinsics)?
    } else {
        let format = image_format(&content_type)?;
        decode(body::raw(request, &state).await?, Some(format), query.intrinsics()?)?
    };
    let loaded = state.models.scene(&scene).await?;
    Ok(Json(run(&state, loaded, query1, budget_ms).await?))
}

pub async fn localize_batch(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    query: Result<Query<LocalizeQuery>, QueryRejection>,
    request: Request,
) -> Result<Json<BatchResponse>, ApiError> {
    let query = LocalizeQuery::parse(query)?;
    let budget_ms = query.budget_ms(&state)?;
    let scene = resolve_scene(&state, &id).await?;
    if !content_type(&request).starts_with("multipart/form-data") {
        return Err(ApiError::UnsupportedMediaType(content_type(&request)));
    }
    let parts = read_multipart(request, &state).await?;
    if parts.images.is_empty() {
        return Err(ApiError::BadRequest("no `image` part in the form".into()));
    }
    let loaded = state.models.scene(&scene).await?;
    let mut results = Vec::with_capacity(parts.images.len());
    for (index, bytes) in parts.images.iter().enumerate() {
        let query = decode(bytes.clone(), None, parts.intrinsics_for(index)?)
            .map_err(|e| ApiError::BadRequest(format!("image {index}: {e}")))?;
        results.push(run(&state, loaded.clone(), query, budget_ms).await?);
    }
    Ok(Json(BatchResponse { results }))
}

/// Runs the network and the solver on the blocking pool, bounded by the localize permits so
/// queries cannot pile up more compute than the machine has; the search against the map
/// stops after `budget_ms`.
async fn run(
    state: &AppState,
    loaded: Arc<LoadedScene>,
    query: Query1,
    budget_ms: u64,
) -> Result<LocalizeResponse, ApiError> {
    let queued = Instant::now();
    let permit = state
        .localize_permits
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::Unavailable("shutting down".into()))?;
    let queue_ms = queued.elapsed().as_secs_f64() * 1e3;
    let options = LocalizeOptions { time_budget_ms: Some(budget_ms), ..LocalizeOptions::default() };
    let net = loaded.clone();
    let (image, intrinsics) = (query.image, query.intrinsics);
    let localization = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        localize(net.model(), &image, &intrinsics, &options)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("localization panicked: {e}")))?
    .map_err(|e| match e {
        ofvl_model::Error::InvalidInput(message) => ApiError::Unprocessable(message),
        other => ApiError::Internal(other.to_string()),
    })?;
    let Timings { network, solver, alignment, total } = localization.timings_ms;
    Ok(LocalizeResponse {
        scene_id: loaded.scene_id.clone(),
        scene: loaded.name.clone(),
        version: loaded.version,
        pose: PoseReport::from(&localization),
        intrinsics,
        timings_ms: TimingsMs {
            decode: query.decode_ms,
            queue: queue_ms,
            network,
            solver,
            alignment,
            total: query.decode_ms + queue_ms + total,
        },
    })
}

impl LocalizeQuery {
    /// `None` when no value is given; fy defaults to fx, the principal point to the centre.
    fn intrinsics(&self) -> Result<Option<PartialIntrinsics>, ApiError> {
        if self.fx.is_none() && self.fy.is_none() && self.cx.is_none() && self.cy.is_none() {
            return Ok(None);
        }
        let fx = self.fx.ok_or_else(|| {
            ApiError::InvalidIntrinsics("fx is required when any intrinsic is given".into())
        })?;
        Ok(Some(PartialIntrinsics { fx, fy: self.fy, cx: self.cx, cy: self.cy }))
    }
}

/// Intrinsics as a client may give them: the focal length at least.
#[derive(Debug, Clone, Copy, Deserialize)]
struct PartialIntrinsics {
    fx: f64,
    fy: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
}

fn image_format(content_type: &str) -> Result<ImageFormat, ApiError> {
    match content_type.split(';').next().unwrap_or("").trim() {
        "image/jpeg" | "image/jpg" => Ok(ImageFormat::Jpeg),
        "image/png" => Ok(ImageFormat::Png),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "{other} (send image/jpeg, image/png or multipart/form-data)"
        ))),
    }
}

/// Decodes an image (format from the content type, or sniffed for multipart parts) under
/// size limits, and completes the intrinsics for it.
fn decode(
    bytes: Bytes,
    format: Option<ImageFormat>,
    intrinsics: Option<PartialIntrinsics>,
) -> Result<Query1, ApiError> {
    let start = Instant::now();
    let mut reader = ImageReader::new(Cursor::new(bytes.as_ref()));
    match format {
        Some(format) => reader.set_format(format),
        None => {
            reader = reader
                .with_guessed_format()
                .map_err(|e| ApiError::InvalidImage(format!("unreadable image: {e}")))?;
            match reader.format() {
                Some(ImageFormat::Jpeg | ImageFormat::Png) => {}
                _ => {
                    return Err(ApiError::InvalidImage("the image is neither JPEG nor PNG".into()));
                }
            }
        }
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(512 << 20);
    reader.limits(limits);
    let image = reader
        .decode()
        .map_err(|e| ApiError::InvalidImage(format!("cannot decode the image: {e}")))?
        .into_rgb8();
    let (width, height) = image.dimensions();
    if width < 16 || height < 16 {
        return Err(ApiError::InvalidImage(format!("image of {width}x{height} is too small")));
    }
    let intrinsics = match intrinsics {
        Some(p) => Intrinsics::complete(width, height, Some(p.fx), p.fy, (p.cx, p.cy)),
        None => Intrinsics::complete(width, height, None, None, (None, None)),
    };
    intrinsics.validate().map_err(|e| ApiError::InvalidIntrinsics(e.to_string()))?;
    Ok(Query1 { image, intrinsics, decode_ms: start.elapsed().as_secs_f64() * 1e3 })
}

/// The parts of a localize form.
struct FormParts {
    images: Vec<Bytes>,
    intrinsics: Option<serde_json::Value>,
}

impl FormParts {
    /// The intrinsics for image `index`: the one object, or the array's entry.
    fn intrinsics_for(&self, index: usize) -> Result<Option<PartialIntrinsics>, ApiError> {
        let value = match &self.intrinsics {
            None => return Ok(None),
            Some(serde_json::Value::Array(items)) => {
                items.get(index).cloned().ok_or_else(|| {
                    ApiError::InvalidIntrinsics(format!(
                        "{} intrinsics for {} images",
                        items.len(),
                        self.images.len()
                    ))
                })?
            }
            Some(one) => one.clone(),
        };
        serde_json::from_value(value)
            .map(Some)
            .map_err(|e| ApiError::InvalidIntrinsics(format!("intrinsics: {e}")))
    }
}

async fn read_multipart(request: Request, state: &Arc<AppState>) -> Result<FormParts, ApiError> {
    let mut parts = FormParts { images: Vec::new(), intrinsics: None };
    for (name, bytes) in body::form_parts(request, state).await? {
        match name.as_str() {
            "image" => parts.images.push(bytes),
            "intrinsics" => {
                parts.intrinsics = Some(serde_json::from_slice(&bytes).map_err(|e| {
                    ApiError::InvalidIntrinsics(format!("intrinsics part is not JSON: {e}"))
                })?)
            }
            other => return Err(ApiError::BadRequest(format!("unexpected form part {other:?}"))),
        }
    }
    Ok(parts)
}
