//! Content-addressed blob store.
//!
//! Model weights (safetensors files) are stored under the SHA-256 of their bytes, so a blob's
//! name is its checksum: storing the same content twice takes the space once, and every load
//! is checked against the name, so a corrupt blob is refused instead of served.
//!
//! One [`BlobStore`] wraps any [`ObjectStore`]: a local folder (the embedded default, whose
//! puts write a temporary file and rename it, so a half-written blob is never visible), an
//! S3-compatible store (a PUT is atomic), or memory. Blobs live at
//! `<prefix>/sha256/<first two hex digits>/<hex>`; the fan-out keeps local folders small.

use std::fmt;
use std::str::FromStr;
use std::sync::Arc;

use bytes::Bytes;
use futures::TryStreamExt;
use object_store::aws::{AmazonS3Builder, AmazonS3ConfigKey};
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutMode, PutOptions};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};

/// The SHA-256 of a blob's content, as 64 lowercase hex digits.
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct BlobId(String);

impl BlobId {
    /// Hashes `data`.
    pub fn of(data: &[u8]) -> Self {
        Self(hex::encode(Sha256::digest(data)))
    }

    /// The hex digest.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl FromStr for BlobId {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let valid = s.len() == 64 && s.bytes().all(|b| matches!(b, b'0'..=b'9' | b'a'..=b'f'));
        if valid {
            Ok(Self(s.to_owned()))
        } else {
            Err(Error::Invalid(format!("not a lowercase hex SHA-256: {s:?}")))
        }
    }
}

impl TryFrom<String> for BlobId {
    type Error = Error;

    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<BlobId> for String {
    fn from(id: BlobId) -> Self {
        id.0
    }
}

impl fmt::Display for BlobId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// The outcome of [`BlobStore::put`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct StoredBlob {
    pub id: BlobId,
    pub bytes: u64,
    /// False when the content was already stored (nothing was written).
    pub created: bool,
}

/// One entry of [`BlobStore::list`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct BlobInfo {
    pub id: BlobId,
    pub bytes: u64,
    /// Last write, Unix epoch milliseconds.
    pub last_modified_ms: i64,
}

/// A content-addressed store of immutable blobs over any object store.
#[derive(Clone, Debug)]
pub struct BlobStore {
    store: Arc<dyn ObjectStore>,
    root: Path,
}

impl BlobStore {
    /// Wraps `store`, keeping blobs under `prefix`.
    pub fn new(store: Arc<dyn ObjectStore>, prefix: Path) -> Self {
        Self { store, root: prefix.join("sha256") }
    }

    /// Opens a store from a URL: a plain path or `file:///abs/path` (created if missing),
    /// `s3://bucket/prefix` (configured from the `AWS_*` environment variables), or
    /// `memory://`.
    pub fn open(url: &str) -> Result<Self> {
        Self::open_with_options(url, std::iter::empty::<(&str, &str)>())
    }

    /// Like [`BlobStore::open`], with S3 options that override the environment, keyed as
    /// object_store's `AmazonS3ConfigKey` (`endpoint`, `region`, `access_key_id`,
    /// `secret_access_key`, `allow_http`, ...). Options are refused for other schemes.
    pub fn open_with_options<I, K, V>(url: &str, options: I) -> Result<Self>
    where
        I: IntoIterator<Item = (K, V)>,
        K: AsRef<str>,
        V: Into<String>,
    {
        let mut options = options.into_iter().peekable();
        if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket);
            for (key, value) in options {
                let key: AmazonS3ConfigKey = key
                    .as_ref()
                    .parse()
                    .map_err(|_| Error::Invalid(format!("unknown S3 option {:?}", key.as_ref())))?;
                builder = builder.with_config(key, value);
            }
            let prefix = Path::parse(prefix.trim_end_matches('/'))
                .map_err(|e| Error::Invalid(format!("bad S3 prefix in {url:?}: {e}")))?;
            return Ok(Self::new(Arc::new(builder.build()?), prefix));
        }
        if options.peek().is_some() {
            return Err(Error::Invalid(format!("options are only understood for s3:// ({url:?})")));
        }
        if url == "memory://" {
            return Ok(Self::new(Arc::new(InMemory::new()), Path::default()));
        }
        if url.contains("://") && !url.starts_with("file://") {
            return Err(Error::Invalid(format!("unsupported blob store URL {url:?}")));
        }
        let dir = url.strip_prefix("file://").unwrap_or(url);
        std::fs::create_dir_all(dir)
            .map_err(|e| Error::Invalid(format!("cannot create blob folder {dir:?}: {e}")))?;
        Ok(Self::new(Arc::new(LocalFileSystem::new_with_prefix(dir)?), Path::default()))
    }

    /// Where the blob lives inside the object store (for operators and tests).
    pub fn location(&self, id: &BlobId) -> Path {
        self.root.clone().join(&id.as_str()[..2]).join(id.as_str())
    }

    /// Stores `data` under its hash. Atomic, and idempotent: content already present is not
    /// written again.
    pub async fn put(&self, data: impl Into<Bytes>) -> Result<StoredBlob> {
        let data: Bytes = data.into();
        self.put_hashed(hash(data.clone()).await, data).await
    }

    /// [`BlobStore::put`] for content whose hash the caller has computed.
    pub(crate) async fn put_hashed(&self, id: BlobId, data: Bytes) -> Result<StoredBlob> {
        let bytes = data.len() as u64;
        // Checking first saves uploading content that is there already (shared blobs are
        // registered again and again); `PutMode::Create` settles the race with a concurrent put.
        if self.exists(&id).await? {
            return Ok(StoredBlob { id, bytes, created: false });
        }
        let options = PutOptions { mode: PutMode::Create, ..PutOptions::default() };
        let created = match self.store.put_opts(&self.location(&id), data.into(), options).await {
            Ok(_) => true,
            Err(object_store::Error::AlreadyExists { .. }) => false,
            Err(e) => return Err(e.into()),
        };
        Ok(StoredBlob { id, bytes, created })
    }

    /// Loads a blob, refusing it with [`Error::CorruptBlob`] unless it hashes to `id`.
    pub async fn get(&self, id: &BlobId) -> Result<Bytes> {
        let data = match self.store.get(&self.location(id)).await {
            Ok(result) => result.bytes().await?,
            Err(object_store::Error::NotFound { .. }) => return Err(Error::not_found("blob", id)),
            Err(e) => return Err(e.into()),
        };
        let actual = hash(data.clone()).await;
        if actual != *id {
            return Err(Error::CorruptBlob { id: id.clone(), actual: actual.0 });
        }
        Ok(data)
    }

    /// Whether a blob with this id is stored (its content is not checked).
    pub async fn exists(&self, id: &BlobId) -> Result<bool> {
        match self.store.head(&self.location(id)).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(e.into()),
        }
    }

    /// Deletes a blob; deleting a missing blob is not an error. Use
    /// [`crate::Registry::collect_garbage`] rather than this for blobs the catalogue may use.
    pub async fn delete(&self, id: &BlobId) -> Result<()> {
        match self.store.delete(&self.location(id)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Every stored blob. Objects under the prefix that are not named like blobs are skipped.
    pub async fn list(&self) -> Result<Vec<BlobInfo>> {
        let objects: Vec<_> = self.store.list(Some(&self.root)).try_collect().await?;
        let mut blobs: Vec<BlobInfo> = objects
            .into_iter()
            .filter_map(|meta| {
                let id: BlobId = meta.location.filename()?.parse().ok()?;
                (meta.location == self.location(&id)).then(|| BlobInfo {
                    id,
                    bytes: meta.size,
                    last_modified_ms: meta.last_modified.timestamp_millis(),
                })
            })
            .collect();
        blobs.sort_by(|a, b| a.id.cmp(&b.id));
        Ok(blobs)
    }
}

/// Hashes on the blocking pool: a model blob is tens of megabytes, too long to hold a runtime
/// worker thread.
pub(crate) async fn hash(data: Bytes) -> BlobId {
    tokio::task::spawn_blocking(move || BlobId::of(&data))
        .await
        .unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic()))
}
