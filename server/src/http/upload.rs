//! Scenes uploaded as archives: a raw `application/x-tar` / `application/zip` body (name in
//! the query), or `multipart/form-data` with a `name` field and an `archive` part. The
//! archive is unpacked under limits into a fresh upload folder that the job then owns.

use std::io::Cursor;
use std::sync::Arc;

use axum::Json;
use axum::extract::Request;
use axum::http::StatusCode;

use super::scenes::{Accepted, CreateOptions, enqueue};
use super::{ApiError, AppState, body};
use crate::archive::{self, ArchiveError, ArchiveKind};

pub async fn create_from_upload(
    state: Arc<AppState>,
    mut options: CreateOptions,
    content_type: String,
    request: Request,
) -> Result<(StatusCode, Json<Accepted>), ApiError> {
    let body = if content_type.starts_with("multipart/form-data") {
        let mut archive = None;
        for (field, bytes) in body::form_parts(request, &state).await? {
            match field.as_str() {
                "name" => {
                    let name = String::from_utf8(bytes.to_vec()).map_err(|_| {
                        ApiError::BadRequest("the `name` field is not UTF-8".into())
                    })?;
                    options.name = Some(name);
                }
                "archive" => archive = Some(bytes),
                other => {
                    return Err(ApiError::BadRequest(format!("unexpected form field {other:?}")));
                }
            }
        }
        archive.ok_or_else(|| ApiError::BadRequest("the form has no `archive` part".into()))?
    } else if ArchiveKind::from_content_type(&content_type).is_some() {
        body::raw(request, &state).await?
    } else {
        return Err(ApiError::UnsupportedMediaType(format!(
            "{content_type} (send application/json, application/x-tar, application/zip or \
             multipart/form-data)"
        )));
    };
    if options.name.is_none() {
        return Err(ApiError::BadRequest("the scene needs a name (`name`)".into()));
    }
    let kind = ArchiveKind::detect(Some(&content_type), &body[..body.len().min(512)])
        .ok_or_else(|| ApiError::InvalidArchive("the upload is neither a tar nor a zip".into()))?;
    let dest = state.intake.uploads.join(ofvl_registry::new_id());
    let unpack_into = dest.clone();
    let unpacked = tokio::task::spawn_blocking(move || {
        archive::unpack(Cursor::new(body), kind, &unpack_into, &archive::Limits::default())
    })
    .await
    .map_err(|e| ApiError::Internal(format!("unpacking panicked: {e}")))?
    .map_err(archive_error)?;
    enqueue(&state, unpacked.root, Some(dest), options).await
}

fn archive_error(error: ArchiveError) -> ApiError {
    match error.status() {
        StatusCode::PAYLOAD_TOO_LARGE => ApiError::ArchiveTooLarge(error.to_string()),
        StatusCode::INTERNAL_SERVER_ERROR => ApiError::Internal(error.to_string()),
        _ => ApiError::InvalidArchive(error.to_string()),
    }
}
