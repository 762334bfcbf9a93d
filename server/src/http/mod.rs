//! The HTTP API: routes, shared state and the middleware every request passes through
//! (bearer-token guard, latency metrics, body limit, timeout).
//!
//! Handlers are thin: they parse the request, call into the registry or the model cache,
//! and shape the JSON. Errors are `ApiError`, which renders one JSON shape.

mod body;
mod catalogue;
mod dashboard;
mod error;
mod health;
mod localize;
mod metrics;
mod scenes;
mod upload;

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{Method, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};

pub use error::ApiError;
pub use metrics::Metrics;
pub use scenes::SceneIntake;

/// Who may do what without a token.
#[derive(Debug, Clone, Default)]
pub struct AccessPolicy {
    /// The bearer token state-changing requests must carry; `None` leaves the service open.
    pub token: Option<String>,
    /// Whether read requests need the token too.
    pub guard_reads: bool,
}

/// Limits that protect the service from oversized or slow requests.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_body_bytes: usize,
    pub request_timeout: Duration,
    /// The most time per image a localization's search against the map may take, and the
    /// budget of a request that names none.
    pub localize_budget_ms: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_body_bytes: 512 << 20,
            request_timeout: Duration::from_secs(120),
            localize_budget_ms: 30_000,
        }
    }
}

/// Everything a handler can reach.
pub struct AppState {
    pub access: AccessPolicy,
    pub limits: Limits,
    pub metrics: Metrics,
    pub registry: ofvl_registry::Registry,
    pub models: crate::models::ModelCache,
    pub intake: SceneIntake,
    /// Bounds the localizations computing at once to the cores there are. A permit is held
    /// by the computation itself, so a request that times out or whose client goes away
    /// frees it only once its localization has stopped.
    pub localize_permits: Arc<tokio::sync::Semaphore>,
}

pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/healthz", get(health::healthz))
        .route("/readyz", get(health::readyz))
        .route("/metrics", get(health::metrics))
        .route("/v1/scenes", get(catalogue::list_scenes).post(scenes::create_scene))
        .route("/v1/scenes/{id}", get(catalogue::get_scene).delete(catalogue::delete_scene))
        .route("/v1/scenes/{id}/rollback", post(catalogue::rollback_scene))
        .route("/v1/scenes/{id}/localize", post(localize::localize_one))
        .route("/v1/scenes/{id}/localize/batch", post(localize::localize_batch))
        .route("/v1/storage", get(catalogue::storage))
        .route("/v1/jobs", get(catalogue::list_jobs))
        .route("/v1/jobs/{id}", get(catalogue::get_job).delete(catalogue::cancel_job))
        .route("/v1/jobs/{id}/events", get(catalogue::job_events))
        .layer(DefaultBodyLimit::max(state.limits.max_body_bytes))
        .layer(middleware::from_fn_with_state(state.clone(), require_token))
        // After the token guard, so the page loads without a token (it holds no data).
        .merge(dashboard::routes())
        .fallback(|request: Request| async move {
            ApiError::NotFound(format!("no route {} {}", request.method(), request.uri().path()))
        })
        .layer(middleware::from_fn_with_state(state.clone(), record_latency))
        .layer(middleware::from_fn_with_state(state.clone(), guard_size_and_time))
        .with_state(state)
}

/// The request's content type, lower-cased ("" when absent), for handlers that accept several.
fn content_type(request: &Request) -> String {
    request
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Refuses requests that need the bearer token and lack it.
async fn require_token(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let Some(token) = state.access.token.as_deref() else {
        return Ok(next.run(request).await);
    };
    // Localizing is a computation, not a change: it counts as a read.
    let path = request.uri().path();
    let reads = matches!(*request.method(), Method::GET | Method::HEAD | Method::OPTIONS)
        || path.ends_with("/localize")
        || path.ends_with("/localize/batch");
    let probe = matches!(request.uri().path(), "/healthz" | "/readyz");
    if probe || (reads && !state.access.guard_reads) {
        return Ok(next.run(request).await);
    }
    let presented = request
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    match presented {
        Some(p) if constant_time_eq(p.as_bytes(), token.as_bytes()) => Ok(next.run(request).await),
        _ => Err(ApiError::Unauthorized),
    }
}

/// Refuses a body announced larger than the limit before reading any of it, and bounds the
/// time a request may take; both answers carry the JSON error shape.
async fn guard_size_and_time(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> Result<Response, ApiError> {
    let limit = state.limits.max_body_bytes;
    let announced = request
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if announced.is_some_and(|length| length > limit as u64) {
        return Err(ApiError::PayloadTooLarge { limit });
    }
    tokio::time::timeout(state.limits.request_timeout, next.run(request))
        .await
        .map_err(|_| ApiError::Timeout(state.limits.request_timeout))
}

/// Compares secrets without an early exit, so timing does not leak the token's prefix.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn record_latency(
    State(state): State<Arc<AppState>>,
    request: Request,
    next: Next,
) -> impl IntoResponse {
    let started = Instant::now();
    let method = request.method().to_string();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".to_owned());
    let response = next.run(request).await;
    state.metrics.observe_request(&method, &route, response.status().as_u16(), started.elapsed());
    response
}
