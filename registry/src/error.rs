//! The crate's single error type.
//!
//! Callers (the HTTP server, the CLI) match on the variant to pick a status code: `NotFound`
//! is a 404, `Conflict` a 409, `CorruptBlob` a 500 that must never be papered over, and
//! `Database`/`Blob` are infrastructure failures worth retrying.

use crate::blob::BlobId;

/// Everything that can go wrong in the registry.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The named row or blob does not exist.
    #[error("{what} not found: {id}")]
    NotFound { what: &'static str, id: String },

    /// The request is valid but clashes with the current state: a taken name, a job owned by
    /// another worker, a blob that garbage collection is deleting. Retrying may succeed.
    #[error("conflict: {0}")]
    Conflict(String),

    /// The blob was garbage-collected while a registration was using it (its pin had
    /// expired). Storing the blob again and retrying succeeds; [`crate::Registry`] does so.
    #[error("blob {0} was garbage-collected during the registration")]
    BlobCollected(BlobId),

    /// A stored blob's content does not hash to its id; it is refused, never served.
    #[error("blob {id} is corrupt: its content hashes to {actual}")]
    CorruptBlob { id: BlobId, actual: String },

    /// The argument is malformed (a bad id, URL or JSON).
    #[error("invalid input: {0}")]
    Invalid(String),

    /// The SQL catalogue failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),

    /// Applying the catalogue migrations failed.
    #[error("migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),

    /// The object store failed.
    #[error("blob store: {0}")]
    Blob(#[from] object_store::Error),

    /// A JSON column could not be (de)serialized.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),

    /// A step of a registration was aborted by an injected fault (see
    /// [`crate::Registry::set_fault_hook`]).
    #[error("injected fault at {0:?}")]
    Injected(crate::RegisterStep),
}

impl Error {
    pub(crate) fn not_found(what: &'static str, id: impl ToString) -> Self {
        Self::NotFound { what, id: id.to_string() }
    }

    /// Maps a unique-constraint violation to [`Error::Conflict`], leaving other errors as they are.
    pub(crate) fn conflict_on_unique(err: sqlx::Error, message: impl FnOnce() -> String) -> Self {
        match &err {
            sqlx::Error::Database(db) if db.is_unique_violation() => Self::Conflict(message()),
            _ => Self::Database(err),
        }
    }
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;
