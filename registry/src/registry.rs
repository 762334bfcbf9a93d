//! The registry facade: the blob store and the catalogue used together, as the server and the
//! job workers use them. It stores a blob before the catalogue references it, loads blobs
//! verified, and collects the garbage that deletions and aborted registrations leave.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use bytes::Bytes;
use serde::Serialize;
use serde_json::Value;

use crate::blob::{self, BlobId, BlobStore};
use crate::catalogue::{
    BaseModel, BlobPin, Catalogue, Evaluation, NewBaseModel, NewScene, NewSceneVersion,
    SceneVersion, Target, ms, now_ms,
};
use crate::error::{Error, Result};

/// How often a registration is retried when garbage collection took its blob mid-way.
const COLLECTED_RETRIES: usize = 3;

/// The steps of a registration, in order; a [`FaultHook`] is called after each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum RegisterStep {
    /// The blob is pinned in the catalogue (protected from garbage collection).
    BlobPinned,
    /// The blob is in the blob store.
    BlobStored,
    /// Inside the transaction: the scene version row is written.
    VersionInserted,
    /// Inside the transaction: the evaluation is written.
    EvaluationRecorded,
    /// Inside the transaction: the ledger row is written; next comes the commit.
    LedgerWritten,
}

impl RegisterStep {
    /// Every step, in order.
    pub const ALL: [Self; 5] = [
        Self::BlobPinned,
        Self::BlobStored,
        Self::VersionInserted,
        Self::EvaluationRecorded,
        Self::LedgerWritten,
    ];
}

/// Called after each step of a scene registration; returning an error aborts the registration
/// right there, as a crash would. For crash-safety tests and chaos drills.
pub type FaultHook = Arc<dyn Fn(RegisterStep) -> Result<()> + Send + Sync>;

/// What [`Registry::collect_garbage`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct GcReport {
    /// Blobs looked at (unreferenced catalogue rows and store objects past the grace period).
    pub examined: usize,
    /// Blobs deleted.
    pub deleted: Vec<BlobId>,
    pub freed_bytes: u64,
}

/// Blob store and catalogue together; cheap to clone.
#[derive(Clone)]
pub struct Registry {
    catalogue: Catalogue,
    blobs: BlobStore,
    pin_lease: Duration,
    fault_hook: Option<FaultHook>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registry")
            .field("catalogue", &self.catalogue)
            .field("blobs", &self.blobs)
            .field("pin_lease", &self.pin_lease)
            .field("fault_hook", &self.fault_hook.is_some())
            .finish()
    }
}

impl Registry {
    /// How long a stored blob is protected from garbage collection before the catalogue
    /// references it, unless [`Registry::with_pin_lease`] says otherwise. Far longer than a
    /// registration takes.
    pub const DEFAULT_PIN_LEASE: Duration = Duration::from_secs(3600);

    /// Combines a catalogue and a blob store.
    pub fn new(catalogue: Catalogue, blobs: BlobStore) -> Self {
        Self { catalogue, blobs, pin_lease: Self::DEFAULT_PIN_LEASE, fault_hook: None }
    }

    /// Connects to the catalogue at `catalogue_url` and opens the blob store at `blob_url`
    /// (see [`Catalogue::connect`] and [`BlobStore::open`]).
    pub async fn open(catalogue_url: &str, blob_url: &str) -> Result<Self> {
        Ok(Self::new(Catalogue::connect(catalogue_url).await?, BlobStore::open(blob_url)?))
    }

    /// Sets how long a stored blob stays pinned before it must be referenced.
    pub fn with_pin_lease(mut self, lease: Duration) -> Self {
        self.pin_lease = lease;
        self
    }

    /// Installs a hook called between the steps of every registration (see [`FaultHook`]).
    pub fn with_fault_hook(mut self, hook: FaultHook) -> Self {
        self.fault_hook = Some(hook);
        self
    }

    pub fn catalogue(&self) -> &Catalogue {
        &self.catalogue
    }

    pub fn blobs(&self) -> &BlobStore {
        &self.blobs
    }

    /// Pins a blob in the catalogue, then stores it; the pin is what a registration takes.
    /// It keeps the garbage collector away until the blob is referenced or the pin lease runs
    /// out.
    pub async fn store_blob(&self, data: Bytes) -> Result<BlobPin> {
        let id = blob::hash(data.clone()).await;
        let until = now_ms().saturating_add(ms(self.pin_lease));
        let pin = self.catalogue.pin_blob(&id, data.len() as u64, until).await?;
        self.step(RegisterStep::BlobPinned)?;
        self.blobs.put_hashed(id, data).await?;
        self.step(RegisterStep::BlobStored)?;
        Ok(pin)
    }

    /// Stores a base model's shared blob and registers it.
    pub async fn register_base_model(
        &self,
        name: &str,
        config: Value,
        scores: Value,
        shared_params: i64,
        blob: Bytes,
    ) -> Result<BaseModel> {
        let mut retries = 0;
        loop {
            let new = NewBaseModel {
                name: name.to_owned(),
                blob: self.store_blob(blob.clone()).await?,
                config: config.clone(),
                scores: scores.clone(),
                shared_params,
            };
            match self.catalogue.register_base_model(&new).await {
                Err(Error::BlobCollected(_)) if retries < COLLECTED_RETRIES => retries += 1,
                other => return other,
            }
        }
    }

    /// Stores a new scene's blob and registers the scene with it as version 1 and its
    /// evaluation; the scene is visible only once all of it is committed.
    pub async fn register_scene(
        &self,
        scene: &NewScene,
        blob: Bytes,
        params: i64,
        evaluation: &Evaluation,
    ) -> Result<SceneVersion> {
        self.register(Target::New(scene), blob, params, evaluation).await
    }

    /// Stores a re-trained scene blob and registers it as the scene's new current version.
    pub async fn register_scene_version(
        &self,
        scene_id: &str,
        blob: Bytes,
        params: i64,
        evaluation: &Evaluation,
    ) -> Result<SceneVersion> {
        self.register(Target::Existing(scene_id), blob, params, evaluation).await
    }

    async fn register(
        &self,
        target: Target<'_>,
        blob: Bytes,
        params: i64,
        evaluation: &Evaluation,
    ) -> Result<SceneVersion> {
        let hook = |step| self.step(step);
        let mut retries = 0;
        loop {
            let pin = self.store_blob(blob.clone()).await?;
            let new = NewSceneVersion { blob: pin, params, evaluation: evaluation.clone() };
            match self.catalogue.register(target, &new, &hook).await {
                Err(Error::BlobCollected(_)) if retries < COLLECTED_RETRIES => retries += 1,
                other => return other,
            }
        }
    }

    /// A base model and its shared blob, verified.
    pub async fn base_model_blob(&self, id: &str) -> Result<(BaseModel, Bytes)> {
        let model = self.catalogue.base_model(id).await?;
        let data = self.blobs.get(&model.blob_id).await?;
        Ok((model, data))
    }

    /// A scene version (the current one for `None`) and its blob, verified.
    pub async fn scene_blob(
        &self,
        scene_id: &str,
        version: Option<i64>,
    ) -> Result<(SceneVersion, Bytes)> {
        let version = self.catalogue.scene_version(scene_id, version).await?;
        let data = self.blobs.get(&version.blob_id).await?;
        Ok((version, data))
    }

    /// Deletes blobs that nothing references.
    ///
    /// The protocol, safe against registrations running at the same time in any process:
    /// 1. A registration pins the blob (a `blobs` row with `pinned_until` = now + pin lease
    ///    and a fresh `incarnation`), puts it, and then, in the transaction that adds the
    ///    reference, locks the blob's row and checks that it is still the `live` row it pinned.
    /// 2. The collector takes as candidates the unreferenced rows whose pin has expired, and
    ///    the store's objects older than `grace` (this also catches objects written by
    ///    something other than a registry). For each it locks the row (creating it for an
    ///    object with none) and marks it `deleting`, only if no base model or scene version
    ///    references the blob and no pin protects it; it then deletes the object, then the
    ///    row.
    /// 3. The row lock orders step 1's transaction and step 2's claim: either the reference
    ///    commits first (the claim then sees it and keeps the blob), or the registration finds
    ///    the row `deleting` or gone and fails with [`Error::BlobCollected`]; pins on a
    ///    `deleting` row are refused the same way. The registry then stores the blob again
    ///    and retries. So a referenced blob is never deleted; the pin lease only keeps the
    ///    collector from wasting a registration's upload.
    /// 4. A collector that dies between steps leaves `deleting` rows; a later run finishes
    ///    them once they are ten minutes old (a live collector deletes one object far faster;
    ///    two collectors deleting the same object at once could otherwise undo a put made
    ///    after the first one finished).
    pub async fn collect_garbage(&self, grace: Duration) -> Result<GcReport> {
        let now = now_ms();
        let old_enough = now.saturating_sub(ms(grace));
        let mut candidates: BTreeMap<BlobId, u64> = self
            .blobs
            .list()
            .await?
            .into_iter()
            .filter(|blob| blob.last_modified_ms <= old_enough)
            .map(|blob| (blob.id, blob.bytes))
            .collect();
        candidates.extend(self.catalogue.collectable_blobs(now).await?);
        let mut report = GcReport { examined: candidates.len(), ..GcReport::default() };
        for (id, bytes) in candidates {
            if self.catalogue.claim_blob_for_deletion(&id, bytes).await? {
                self.blobs.delete(&id).await?;
                self.catalogue.forget_blob(&id).await?;
                report.freed_bytes += bytes;
                report.deleted.push(id);
            }
        }
        Ok(report)
    }

    fn step(&self, step: RegisterStep) -> Result<()> {
        self.fault_hook.as_ref().map_or(Ok(()), |hook| hook(step))
    }
}
