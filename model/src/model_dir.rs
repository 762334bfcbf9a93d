//! A trained model on disk: one folder with the shared blob, one blob per scene, a manifest
//! and, while training runs, a checkpoint. The command line writes and reads it; the service
//! imports it into its registry.
//!
//! ```text
//! DIR/model.json             manifest: scenes, their datasets, how the model was made
//! DIR/shared.safetensors     the shared blob (architecture, scores, shared weights)
//! DIR/scenes/NAME.safetensors one scene blob per scene
//! DIR/checkpoint.safetensors  joint training state, for resuming
//! DIR/evaluations/NAME.json   test-split evaluation of each scene
//! ```

use std::path::{Path, PathBuf};

use candle_core::Device;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::localize::Evaluation;
use crate::net::{MultiSceneNet, export};
use crate::scene_map::SceneMap;

pub const MANIFEST_FILE: &str = "model.json";

/// What the manifest records about one scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneEntry {
    pub name: String,
    /// The dataset folder it was trained on, as given on the command line.
    pub dataset: PathBuf,
}

/// `model.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Manifest {
    pub scenes: Vec<SceneEntry>,
    /// The command line that produced the model, for reproducibility.
    pub command: Vec<String>,
    /// Joint training steps done.
    pub steps: usize,
}

/// A model folder.
#[derive(Debug, Clone)]
pub struct ModelDir {
    pub root: PathBuf,
}

impl ModelDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        ModelDir { root: root.into() }
    }

    pub fn shared_path(&self) -> PathBuf {
        self.root.join("shared.safetensors")
    }

    pub fn scene_path(&self, name: &str) -> PathBuf {
        self.root.join("scenes").join(format!("{name}.safetensors"))
    }

    pub fn checkpoint_path(&self) -> PathBuf {
        self.root.join("checkpoint.safetensors")
    }

    /// The test-split evaluation of a scene, written by `ofvl eval`.
    pub fn evaluation_path(&self, name: &str) -> PathBuf {
        self.root.join("evaluations").join(format!("{name}.json"))
    }

    pub fn write_evaluation(&self, name: &str, evaluation: &Evaluation) -> Result<(), Error> {
        let text = serde_json::to_string_pretty(evaluation).expect("evaluation serializes");
        export::write_atomic(&self.evaluation_path(name), text.as_bytes())
    }

    /// The scene's evaluation, if one was written.
    pub fn read_evaluation(&self, name: &str) -> Result<Option<Evaluation>, Error> {
        let path = self.evaluation_path(name);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text)
                .map(Some)
                .map_err(|e| Error::bad_file(&path, e.to_string())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
    }

    pub fn manifest_path(&self) -> PathBuf {
        self.root.join(MANIFEST_FILE)
    }

    pub fn read_manifest(&self) -> Result<Manifest, Error> {
        let path = self.manifest_path();
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::bad_file(&path, e.to_string()))
    }

    pub fn write_manifest(&self, manifest: &Manifest) -> Result<(), Error> {
        let text = serde_json::to_string_pretty(manifest).expect("manifest serializes");
        export::write_atomic(&self.manifest_path(), text.as_bytes())
    }

    /// Loads the shared blob and the blobs of every scene in the manifest.
    pub fn load(&self, device: &Device) -> Result<(MultiSceneNet, Manifest), Error> {
        self.load_scenes(device, self.read_manifest()?, |_| true)
    }

    /// Loads the model without one of its scenes, to learn that scene again: its blob is
    /// then rewritten by [`ModelDir::save_scene`] and the others stay as they are.
    pub fn load_without(
        &self,
        device: &Device,
        left_out: &str,
    ) -> Result<(MultiSceneNet, Manifest), Error> {
        let manifest = self.read_manifest()?;
        if !manifest.scenes.iter().any(|s| s.name == left_out) {
            return Err(Error::bad_file(
                self.manifest_path(),
                format!("the model has no scene {left_out:?} to learn again"),
            ));
        }
        self.load_scenes(device, manifest, |name| name != left_out)
    }

    fn load_scenes(
        &self,
        device: &Device,
        manifest: Manifest,
        keep: impl Fn(&str) -> bool,
    ) -> Result<(MultiSceneNet, Manifest), Error> {
        let scenes: Vec<(&str, PathBuf)> = manifest
            .scenes
            .iter()
            .filter(|s| keep(&s.name))
            .map(|s| (s.name.as_str(), self.scene_path(&s.name)))
            .collect();
        let net = export::load_files(&self.shared_path(), &scenes, device)?;
        Ok((net, manifest))
    }

    /// The photometric map stored in a scene's blob, if it has one.
    pub fn scene_map(&self, name: &str) -> Result<Option<SceneMap>, Error> {
        let path = self.scene_path(name);
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        SceneMap::from_blob(&bytes, &path)
    }

    /// Writes the shared blob and every scene's blob of `net`, then the manifest last, so a
    /// reader never sees a manifest naming blobs that are not there yet.
    pub fn save(&self, net: &MultiSceneNet, manifest: &Manifest) -> Result<(), Error> {
        export::write_atomic(&self.shared_path(), &export::shared_blob(net)?)?;
        for (index, name) in net.scenes().iter().enumerate() {
            let blob = export::scene_blob(net, index, candle_core::DType::F32, None)?;
            export::write_atomic(&self.scene_path(name), &blob)?;
        }
        self.write_manifest(manifest)
    }

    /// Writes one scene's blob (with its map, if any) and records it in the manifest (in its
    /// place there, if the manifest names it already); other files stay untouched.
    pub fn save_scene(
        &self,
        net: &MultiSceneNet,
        scene: usize,
        map: Option<&SceneMap>,
        dataset: &Path,
    ) -> Result<(), Error> {
        let name = &net.scenes()[scene];
        let blob = export::scene_blob(net, scene, candle_core::DType::F32, map)?;
        export::write_atomic(&self.scene_path(name), &blob)?;
        let mut manifest = self.read_manifest()?;
        let entry = SceneEntry { name: name.clone(), dataset: dataset.to_path_buf() };
        match manifest.scenes.iter_mut().find(|s| &s.name == name) {
            Some(existing) => *existing = entry,
            None => manifest.scenes.push(entry),
        }
        self.write_manifest(&manifest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::{NetConfig, SceneInit};

    /// Learning a scene again rewrites its blob alone and keeps its place in the manifest.
    #[test]
    fn a_scene_is_replaced_in_place() {
        let folder = tempfile::tempdir().unwrap();
        let dir = ModelDir::new(folder.path());
        let names = ["a", "b", "c"];
        let net = MultiSceneNet::new(NetConfig::tiny(), &names, 0, &Device::Cpu).unwrap();
        let entry = |name: &str| SceneEntry { name: name.into(), dataset: name.into() };
        let manifest = Manifest { scenes: names.map(entry).to_vec(), ..Manifest::default() };
        dir.save(&net, &manifest).unwrap();
        let read = |name: &str| std::fs::read(dir.scene_path(name)).unwrap();
        let before = names.map(read);

        let (mut without, _) = dir.load_without(&Device::Cpu, "b").unwrap();
        assert_eq!(without.scenes(), ["a", "c"]);
        let b = without.add_scene("b", SceneInit::Fresh { seed: 7 }).unwrap();
        dir.save_scene(&without, b, None, Path::new("recaptured")).unwrap();

        let manifest = dir.read_manifest().unwrap();
        let order: Vec<_> = manifest.scenes.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(order, names);
        assert_eq!(manifest.scenes[1].dataset, Path::new("recaptured"));
        assert_eq!(read("a"), before[0]);
        assert_eq!(read("c"), before[2]);
        assert_ne!(read("b"), before[1]);
        assert!(dir.load_without(&Device::Cpu, "d").is_err());
    }
}
