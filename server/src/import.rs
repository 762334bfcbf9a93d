//! Bringing trained models into the registry: a model folder written by `ofvl train-base`
//! (the shipped base model, or one trained elsewhere) becomes a base model and its scenes.

use std::path::Path;

use bytes::Bytes;
use candle_core::Device;
use ofvl_model::localize;
use ofvl_model::model_dir::ModelDir;
use ofvl_model::net::export;
use ofvl_registry::{BaseModel, NewScene, Registry};
use serde_json::json;

/// Why an import failed.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    #[error(transparent)]
    Model(#[from] ofvl_model::Error),
    #[error(transparent)]
    Registry(#[from] ofvl_registry::Error),
    #[error("scene {0:?} has no evaluation (run `ofvl eval` on it first)")]
    NotEvaluated(String),
}

/// The registry's record of an evaluation, with the per-frame errors the dashboard's
/// cumulative curves need.
pub fn registry_evaluation(evaluation: &localize::Evaluation) -> ofvl_registry::Evaluation {
    let summary = &evaluation.summary;
    let within = summary.within.first().map_or(0.0, |w| w.share);
    let errors = |f: fn(&ofvl_model::pose::metrics::PoseError) -> f64| -> Vec<Option<f64>> {
        evaluation.frames.iter().map(|r| r.error.as_ref().map(f)).collect()
    };
    ofvl_registry::Evaluation {
        median_translation_m: summary.median_translation_m,
        median_rotation_deg: summary.median_rotation_deg,
        within_5cm_5deg: within,
        frames: summary.frames as i64,
        extra: json!({
            "localized": summary.localized,
            "within": summary.within,
            "translation_errors_m": errors(|e| e.translation_m),
            "rotation_errors_deg": errors(|e| e.rotation_deg),
        }),
    }
}

/// Registers the model folder's shared blob as a base model named `name`, and each of its
/// scenes (with the evaluation `ofvl eval` wrote) on top of it.
pub async fn import_model_dir(
    registry: &Registry,
    dir: &Path,
    name: &str,
) -> Result<BaseModel, ImportError> {
    let model = ModelDir::new(dir);
    let (net, manifest) = {
        let model = model.clone();
        tokio::task::spawn_blocking(move || model.load(&Device::Cpu))
            .await
            .expect("model loading does not panic")?
    };
    let shared_path = model.shared_path();
    let shared = read(&shared_path).await?;
    let config = serde_json::to_value(net.config()).expect("config serializes");
    let scores = serde_json::to_value(net.scores()?).expect("scores serialize");
    let shared_params = export::parameter_count(&shared, &shared_path)? as i64;
    let base = registry.register_base_model(name, config, scores, shared_params, shared).await?;
    for scene in &manifest.scenes {
        let evaluation = model
            .read_evaluation(&scene.name)?
            .ok_or_else(|| ImportError::NotEvaluated(scene.name.clone()))?;
        let path = model.scene_path(&scene.name);
        let blob = read(&path).await?;
        let params = export::parameter_count(&blob, &path)? as i64;
        let new = NewScene { id: None, name: scene.name.clone(), base_model_id: base.id.clone() };
        registry.register_scene(&new, blob, params, &registry_evaluation(&evaluation)).await?;
    }
    Ok(base)
}

async fn read(path: &Path) -> Result<Bytes, ofvl_model::Error> {
    tokio::fs::read(path).await.map(Bytes::from).map_err(|e| ofvl_model::Error::io(path, e))
}
