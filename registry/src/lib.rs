//! Storage for OFVL-MS models: a content-addressed blob store and a SQL catalogue.
//!
//! The network's shared parameters live in one *shared blob* per base model; each scene adds
//! a small *scene blob*. Blobs are opaque bytes (safetensors files) to this crate:
//! - [`BlobStore`] keeps them under their SHA-256, on a local folder, an S3-compatible store
//!   or in memory, written atomically and verified on every load.
//! - [`Catalogue`] records base models, scenes and their versions with evaluations, jobs, and
//!   a storage ledger, in SQLite (the embedded default) or PostgreSQL (at scale), with the same
//!   SQL on both.
//! - [`Registry`] puts the two together in the order that keeps them consistent, and collects
//!   the blobs that nothing references.
//!
//! ```no_run
//! # async fn demo() -> ofvl_registry::Result<()> {
//! use ofvl_registry::Registry;
//! let registry = Registry::open("sqlite://data/catalogue.db", "data/blobs").await?;
//! let report = registry.catalogue().storage_report().await?;
//! println!("{} bytes stored, {} as separate models", report.stored_bytes, report.separate_bytes);
//! # Ok(())
//! # }
//! ```

pub mod blob;
pub mod catalogue;
mod error;
mod registry;

pub use blob::{BlobId, BlobInfo, BlobStore, StoredBlob};
pub use catalogue::new_id;
pub use catalogue::{
    Backend, BaseModel, BaseModelStorage, BlobPin, Catalogue, Checkpoint, Evaluation, Job,
    JobState, LedgerEntry, LedgerEvent, NewBaseModel, NewJob, NewScene, NewSceneVersion, Scene,
    SceneStatus, SceneStorage, SceneVersion, StaleJobs, StorageReport,
};
pub use error::{Error, Result};
pub use registry::{FaultHook, GcReport, RegisterStep, Registry};
