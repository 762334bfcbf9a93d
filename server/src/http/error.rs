//! The one error type of the HTTP layer. Every handler returns `Result<_, ApiError>`; each
//! variant maps to one status and one stable machine-readable `code`, so clients can branch on
//! `error.code` without parsing messages. The body is always
//! `{"error": {"code": "...", "message": "..."}}`.

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("{0}")]
    BadRequest(String),
    #[error("missing or invalid bearer token")]
    Unauthorized,
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    Conflict(String),
    #[error("request body larger than {limit} bytes")]
    PayloadTooLarge { limit: usize },
    #[error("unsupported content type {0:?}")]
    UnsupportedMediaType(String),
    #[error("{0}")]
    Unprocessable(String),
    #[error("{0}")]
    InvalidImage(String),
    #[error("{0}")]
    InvalidIntrinsics(String),
    #[error("{0}")]
    InvalidArchive(String),
    #[error("{0}")]
    ArchiveTooLarge(String),
    #[error("the request took longer than {0:?}")]
    Timeout(std::time::Duration),
    #[error("not ready: {0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    fn status_and_code(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::BadRequest(_) => (StatusCode::BAD_REQUEST, "bad_request"),
            ApiError::Unauthorized => (StatusCode::UNAUTHORIZED, "unauthorized"),
            ApiError::NotFound(_) => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::Conflict(_) => (StatusCode::CONFLICT, "conflict"),
            ApiError::PayloadTooLarge { .. } => {
                (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large")
            }
            ApiError::UnsupportedMediaType(_) => {
                (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
            }
            ApiError::InvalidImage(_) => (StatusCode::BAD_REQUEST, "invalid_image"),
            ApiError::InvalidIntrinsics(_) => (StatusCode::BAD_REQUEST, "invalid_intrinsics"),
            ApiError::InvalidArchive(_) => (StatusCode::BAD_REQUEST, "invalid_archive"),
            ApiError::ArchiveTooLarge(_) => (StatusCode::PAYLOAD_TOO_LARGE, "archive_too_large"),
            ApiError::Unprocessable(_) => (StatusCode::UNPROCESSABLE_ENTITY, "unprocessable"),
            ApiError::Timeout(_) => (StatusCode::GATEWAY_TIMEOUT, "timeout"),
            ApiError::Unavailable(_) => (StatusCode::SERVICE_UNAVAILABLE, "unavailable"),
            ApiError::Internal(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }
}

impl ApiError {
    /// Maps axum's rejection of a request body (too large, malformed, cut short) to ours.
    pub fn from_body_rejection(status: StatusCode, text: String, limit: usize) -> Self {
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::PayloadTooLarge { limit }
        } else {
            ApiError::BadRequest(format!("reading the request body: {text}"))
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, code) = self.status_and_code();
        if status.is_server_error() {
            tracing::error!(%code, error = %self, "request failed");
        }
        let body = json!({ "error": { "code": code, "message": self.to_string() } });
        (status, Json(body)).into_response()
    }
}

impl From<ofvl_registry::Error> for ApiError {
    fn from(err: ofvl_registry::Error) -> Self {
        use ofvl_registry::Error as E;
        match err {
            E::NotFound { .. } => ApiError::NotFound(err.to_string()),
            E::Conflict(_) => ApiError::Conflict(err.to_string()),
            E::Invalid(_) => ApiError::BadRequest(err.to_string()),
            _ => ApiError::Internal(err.to_string()),
        }
    }
}
