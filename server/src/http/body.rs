//! Reading request bodies, raw or `multipart/form-data`, with one mapping of axum's body
//! rejections (size limit, broken form) onto [`ApiError`].

use std::sync::Arc;

use axum::extract::multipart::MultipartError;
use axum::extract::{FromRequest, Multipart, Request};
use bytes::Bytes;

use super::{ApiError, AppState};

/// The whole body as bytes, within the service's body limit.
pub async fn raw(request: Request, state: &Arc<AppState>) -> Result<Bytes, ApiError> {
    let limit = state.limits.max_body_bytes;
    Bytes::from_request(request, state)
        .await
        .map_err(|e| ApiError::from_body_rejection(e.status(), e.body_text(), limit))
}

/// Every part of a `multipart/form-data` body as (field name, bytes), in order, within the
/// service's body limit.
pub async fn form_parts(
    request: Request,
    state: &Arc<AppState>,
) -> Result<Vec<(String, Bytes)>, ApiError> {
    let limit = state.limits.max_body_bytes;
    let form_error =
        |e: MultipartError| ApiError::from_body_rejection(e.status(), e.body_text(), limit);
    let mut form = Multipart::from_request(request, state)
        .await
        .map_err(|e| ApiError::from_body_rejection(e.status(), e.body_text(), limit))?;
    let mut parts = Vec::new();
    while let Some(field) = form.next_field().await.map_err(form_error)? {
        let name = field.name().unwrap_or("").to_owned();
        parts.push((name, field.bytes().await.map_err(form_error)?));
    }
    Ok(parts)
}
