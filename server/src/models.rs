//! The model cache: networks ready to localize, built from registry blobs on first use.
//!
//! Shared blobs are kept once per base model (as bytes; parsing one is cheap beside its
//! load). Scene networks are cached by (scene id, version) in an LRU bounded by the bytes of
//! their blobs and of their maps' views (built on a scene's first relocalization, counted
//! from the start), so a new version (re-training, rollback) is picked up by the next request
//! without a restart, and an old one ages out.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

use bytes::Bytes;
use candle_core::{DType, Device};
use ofvl_model::localize::SceneModel;
use ofvl_model::net::{InferenceNet, export};
use ofvl_model::scene_map::SceneMap;
use ofvl_registry::{Registry, Scene};

use crate::http::ApiError;

/// A scene's network and map at one version.
pub struct LoadedScene {
    pub scene_id: String,
    pub name: String,
    pub version: i64,
    pub net: InferenceNet,
    pub map: Option<SceneMap>,
    bytes: usize,
}

impl LoadedScene {
    pub fn model(&self) -> SceneModel<'_> {
        SceneModel { net: &self.net, map: self.map.as_ref() }
    }
}

struct Lru {
    /// Most recently used last.
    entries: Vec<Arc<LoadedScene>>,
    bytes: usize,
}

pub struct ModelCache {
    registry: Registry,
    capacity_bytes: usize,
    shared: Mutex<HashMap<String, Bytes>>,
    scenes: Mutex<Lru>,
}

impl ModelCache {
    pub fn new(registry: Registry, capacity_bytes: usize) -> Self {
        ModelCache {
            registry,
            capacity_bytes,
            shared: Mutex::new(HashMap::new()),
            scenes: Mutex::new(Lru { entries: Vec::new(), bytes: 0 }),
        }
    }

    /// Scene networks cached now and their bytes (blobs and the maps' views).
    pub fn usage(&self) -> (usize, usize) {
        let lru = self.scenes.lock().unwrap_or_else(|e| e.into_inner());
        (lru.entries.len(), lru.bytes)
    }

    /// The network of `scene` at its current version, loading it if needed.
    pub async fn scene(&self, scene: &Scene) -> Result<Arc<LoadedScene>, ApiError> {
        if let Some(hit) = self.lookup(&scene.id, scene.current_version) {
            return Ok(hit);
        }
        let (version, scene_bytes) =
            self.registry.scene_blob(&scene.id, Some(scene.current_version)).await?;
        let shared = self.shared_blob(&scene.base_model_id).await?;
        let name = scene.name.clone();
        let (net, map) = tokio::task::spawn_blocking(move || {
            let origin = Path::new("<registry>");
            let net = export::load(
                (&shared, Path::new("<shared blob>")),
                &[(&name, &scene_bytes, origin)],
                &Device::Cpu,
            )?;
            let map = SceneMap::from_blob(&scene_bytes, origin)?;
            Ok::<_, ofvl_model::Error>((InferenceNet::new(&net, 0, DType::F32)?, map))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("model loading panicked: {e}")))?
        .map_err(|e| ApiError::Internal(format!("scene {}: {e}", scene.name)))?;
        let loaded = Arc::new(LoadedScene {
            scene_id: scene.id.clone(),
            name: scene.name.clone(),
            version: version.version,
            // The map's views are built on the first relocalization: counted from the start.
            bytes: version.bytes as usize + map.as_ref().map_or(0, SceneMap::views_bytes),
            net,
            map,
        });
        self.insert(loaded.clone());
        Ok(loaded)
    }

    async fn shared_blob(&self, base_model_id: &str) -> Result<Bytes, ApiError> {
        if let Some(bytes) =
            self.shared.lock().unwrap_or_else(|e| e.into_inner()).get(base_model_id)
        {
            return Ok(bytes.clone());
        }
        let (_, bytes) = self.registry.base_model_blob(base_model_id).await?;
        self.shared
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(base_model_id.to_owned(), bytes.clone());
        Ok(bytes)
    }

    fn lookup(&self, scene_id: &str, version: i64) -> Option<Arc<LoadedScene>> {
        let mut lru = self.scenes.lock().unwrap_or_else(|e| e.into_inner());
        let index =
            lru.entries.iter().position(|e| e.scene_id == scene_id && e.version == version)?;
        let entry = lru.entries.remove(index);
        lru.entries.push(entry.clone());
        Some(entry)
    }

    fn insert(&self, loaded: Arc<LoadedScene>) {
        let mut lru = self.scenes.lock().unwrap_or_else(|e| e.into_inner());
        // Another version of the same scene is stale once a newer one is asked for.
        lru.entries.retain(|e| e.scene_id != loaded.scene_id);
        lru.entries.push(loaded);
        lru.bytes = lru.entries.iter().map(|e| e.bytes).sum();
        while lru.bytes > self.capacity_bytes && lru.entries.len() > 1 {
            let evicted = lru.entries.remove(0);
            lru.bytes -= evicted.bytes;
        }
    }

    /// Drops a scene's cached networks (after it is deleted).
    pub fn forget(&self, scene_id: &str) {
        let mut lru = self.scenes.lock().unwrap_or_else(|e| e.into_inner());
        lru.entries.retain(|e| e.scene_id != scene_id);
        lru.bytes = lru.entries.iter().map(|e| e.bytes).sum();
    }
}
