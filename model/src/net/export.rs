//! Splitting a trained network into one shared blob and one blob per scene, and loading
//! them back with every tensor checked.
//!
//! Shared blob: the w of every scored layer some scene uses (s < lambda), the shared BN of
//! EXP1/EXP2, every score, and the architecture as the one metadata key ([`META_KEY`],
//! canonical JSON). Scene blob: the scene's w~ for layers with s >= lambda, BN parameters
//! with running statistics, SE, head and centre, and the scene's photometric map
//! (`map.*`, see [`crate::scene_map`]) when it has one; no metadata. Tensors are written in
//! safetensors' canonical order, so the same tensors give the same bytes.
//!
//! The split keeps no w for layers with s >= lambda (no trained scene uses it): a new
//! scene's w~ for such a layer starts from an existing scene's w~ ([`SceneInit::FromScene`])
//! or fresh. See `docs/network.md`.
//!
//! [`SceneInit::FromScene`]: crate::net::model::SceneInit::FromScene

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::net::config::NetConfig;
use crate::net::model::MultiSceneNet;
use crate::net::params::{Key, Param, ParamStore, Role};
use crate::scene_map::SceneMap;

/// The one metadata key of a shared blob.
pub const META_KEY: &str = "ofvl";
const FORMAT: &str = "ofvl-ms-shared-1";

#[derive(Serialize, Deserialize)]
struct SharedMeta {
    format: String,
    config: NetConfig,
}

/// Whether `key` belongs in an exported blob: a scored layer's w only if s < lambda, its w~
/// only if s >= lambda; everything else always.
fn exported(
    store: &ParamStore,
    owners: &HashMap<&str, &crate::net::params::Slot>,
    key: &Key,
    p: &Param,
) -> Result<bool, Error> {
    if matches!(p.role, Role::Score | Role::Stat) {
        return Ok(true);
    }
    let Some(slot) = owners.get(key.name.as_str()) else { return Ok(true) };
    Ok(match store.score(slot)? {
        Some(s) => (s >= store.threshold()) == key.scene.is_some(),
        None => true,
    })
}

fn owners(store: &ParamStore) -> HashMap<&str, &crate::net::params::Slot> {
    store.slots().iter().flat_map(|s| s.tensors.iter().map(move |t| (t.as_str(), s))).collect()
}

fn serialize(
    tensors: &BTreeMap<String, Tensor>,
    meta: Option<String>,
    origin: &Path,
) -> Result<Vec<u8>, Error> {
    let metadata = meta.map(|m| HashMap::from([(META_KEY.to_string(), m)]));
    safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), metadata)
        .map_err(|e| Error::bad_file(origin, e.to_string()))
}

/// The shared blob's bytes.
pub fn shared_blob(net: &MultiSceneNet) -> Result<Vec<u8>, Error> {
    let store = &net.store;
    let owners = owners(store);
    let mut tensors = BTreeMap::new();
    for (key, p) in store.iter().filter(|(k, _)| k.scene.is_none()) {
        if exported(store, &owners, key, p)? {
            tensors.insert(key.name.clone(), p.var.as_tensor().clone());
        }
    }
    let meta = SharedMeta { format: FORMAT.into(), config: net.config().clone() };
    let json = serde_json::to_string(&meta).map_err(|e| Error::InvalidInput(e.to_string()))?;
    serialize(&tensors, Some(json), Path::new("<shared blob>"))
}

/// A scene blob's bytes, its network tensors stored as `dtype` (F32, or F16 to halve the
/// size), with the scene's photometric map when it has one.
pub fn scene_blob(
    net: &MultiSceneNet,
    scene: usize,
    dtype: DType,
    map: Option<&SceneMap>,
) -> Result<Vec<u8>, Error> {
    if !matches!(dtype, DType::F32 | DType::F16) {
        return Err(Error::InvalidInput(format!("scene blobs are f32 or f16, not {dtype:?}")));
    }
    let store = &net.store;
    let owners = owners(store);
    let mut tensors = BTreeMap::new();
    for (key, p) in store.iter().filter(|(k, _)| k.scene == Some(scene)) {
        if exported(store, &owners, key, p)? {
            tensors.insert(key.name.clone(), p.var.as_tensor().to_dtype(dtype)?);
        }
    }
    if tensors.is_empty() {
        return Err(Error::InvalidInput(format!("the network has no scene {scene}")));
    }
    if let Some(map) = map {
        tensors.extend(map.tensors()?);
    }
    serialize(&tensors, None, Path::new("<scene blob>"))
}

/// The number of network parameters (tensor elements, the map's aside) a blob holds, read
/// from its header alone.
pub fn parameter_count(bytes: &[u8], origin: &Path) -> Result<usize, Error> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::bad_file(origin, format!("not a safetensors file: {e}")))?;
    Ok(header
        .tensors()
        .iter()
        .filter(|(name, _)| !name.starts_with(crate::scene_map::TENSOR_PREFIX))
        .map(|(_, info)| info.shape.iter().product::<usize>())
        .sum())
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    use std::io::Write;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    }
    let tmp = path.with_extension("tmp");
    let mut file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    file.write_all(bytes).and_then(|()| file.sync_all()).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

fn read_tensors(
    bytes: &[u8],
    origin: &Path,
    device: &Device,
) -> Result<(HashMap<String, Tensor>, Option<String>), Error> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::bad_file(origin, format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().as_ref().and_then(|m| m.get(META_KEY).cloned());
    let tensors = candle_core::safetensors::load_buffer(bytes, device)
        .map_err(|e| Error::bad_file(origin, format!("unreadable tensors: {e}")))?;
    Ok((tensors, meta))
}

/// Moves the expected tensors out of `found` into `store`, checking presence, shape and
/// dtype; fails on anything missing, misshapen or left over.
fn take_expected(
    found: &mut HashMap<String, Tensor>,
    expected: Vec<(Key, Param)>,
    scene: Option<usize>,
    dtypes: &[DType],
    store: &mut ParamStore,
    origin: &Path,
) -> Result<(), Error> {
    for (key, p) in expected {
        let t = found
            .remove(&key.name)
            .ok_or_else(|| Error::bad_file(origin, format!("missing tensor {}", key.name)))?;
        if t.dims() != p.var.dims() {
            return Err(Error::bad_file(
                origin,
                format!(
                    "tensor {} has shape {:?}, the architecture needs {:?}",
                    key.name,
                    t.dims(),
                    p.var.dims()
                ),
            ));
        }
        if !dtypes.contains(&t.dtype()) {
            return Err(Error::bad_file(
                origin,
                format!("tensor {} is {:?}, expected one of {dtypes:?}", key.name, t.dtype()),
            ));
        }
        let key = Key { scene, name: key.name };
        store.insert(key, t, p.role, p.decay)?;
    }
    let mut extra: Vec<&String> = found.keys().collect();
    extra.sort();
    if let Some(name) = extra.first() {
        return Err(Error::bad_file(
            origin,
            format!("unexpected tensor {name} ({} in all)", extra.len()),
        ));
    }
    Ok(())
}

/// Loads a shared blob and scene blobs (name, bytes, origin for messages) into a network.
pub fn load(
    shared: (&[u8], &Path),
    scenes: &[(&str, &[u8], &Path)],
    device: &Device,
) -> Result<MultiSceneNet, Error> {
    let (bytes, origin) = shared;
    let (mut found, meta) = read_tensors(bytes, origin, device)?;
    let meta = meta.ok_or_else(|| {
        Error::bad_file(origin, format!("no {META_KEY:?} metadata: not a shared blob"))
    })?;
    let meta: SharedMeta = serde_json::from_str(&meta)
        .map_err(|e| Error::bad_file(origin, format!("bad architecture metadata: {e}")))?;
    if meta.format != FORMAT {
        return Err(Error::bad_file(
            origin,
            format!("format {:?}, expected {FORMAT:?}", meta.format),
        ));
    }
    meta.config.validate().map_err(|e| Error::bad_file(origin, e.to_string()))?;
    let mut net = MultiSceneNet::new(meta.config, &["template"], 0, device)?;
    let template = &net.store;
    let mut store = template.empty_like();
    // Scores first: they decide which other tensors must be there.
    let scores: Vec<(Key, Param)> = template
        .iter()
        .filter(|(_, p)| p.role == Role::Score)
        .map(|(k, p)| (k.clone(), p.clone()))
        .collect();
    let mut score_tensors: HashMap<String, Tensor> = scores
        .iter()
        .filter_map(|(k, _)| found.remove(&k.name).map(|t| (k.name.clone(), t)))
        .collect();
    take_expected(&mut score_tensors, scores, None, &[DType::F32], &mut store, origin)?;
    let owners = owners(template);
    let mut shared_expected = Vec::new();
    let mut scene_expected = Vec::new();
    for (key, p) in template.iter() {
        if p.role != Role::Score && exported(&store, &owners, key, p)? {
            let list = if key.scene.is_some() { &mut scene_expected } else { &mut shared_expected };
            list.push((key.clone(), p.clone()));
        }
    }
    take_expected(&mut found, shared_expected, None, &[DType::F32], &mut store, origin)?;
    let mut names = Vec::new();
    for (index, (name, bytes, origin)) in scenes.iter().enumerate() {
        let (mut found, _) = read_tensors(bytes, origin, device)?;
        // The map is checked here and read by `SceneMap::from_blob` where it is used.
        SceneMap::take_from(&mut found, origin)?;
        take_expected(
            &mut found,
            scene_expected.clone(),
            Some(index),
            &[DType::F32, DType::F16],
            &mut store,
            origin,
        )?;
        names.push(name.to_string());
    }
    net.replace_store(store, names);
    Ok(net)
}

/// Loads blobs from files.
pub fn load_files(
    shared: &Path,
    scenes: &[(&str, PathBuf)],
    device: &Device,
) -> Result<MultiSceneNet, Error> {
    let read = |p: &Path| std::fs::read(p).map_err(|e| Error::io(p, e));
    let shared_bytes = read(shared)?;
    let scene_bytes = scenes.iter().map(|(_, p)| read(p)).collect::<Result<Vec<_>, _>>()?;
    let list: Vec<(&str, &[u8], &Path)> = scenes
        .iter()
        .zip(&scene_bytes)
        .map(|((n, p), b)| (*n, b.as_slice(), p.as_path()))
        .collect();
    load((&shared_bytes, shared), &list, device)
}
