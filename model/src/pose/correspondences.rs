//! The correspondence file read by `ofvl solve-pose` (format in `docs/pose-solver.md`).
//!
//! A JSON file holds one set, an array of sets, or `{"options": {...}, "sets": [...]}` where
//! the file-wide options apply to every set without its own.

use std::path::Path;

use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};

use super::metrics::{PoseError, pose_error};
use super::{Correspondences, PoseEstimate, RansacOptions, solve_pose};
use crate::Error;
use crate::camera::{Intrinsics, rigid_from_matrix};

/// The correspondences of one frame as stored in the file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CorrespondenceSet {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub intrinsics: Intrinsics,
    /// `[u, v]` per correspondence, pixels.
    pub pixels: Vec<[f64; 2]>,
    /// `[x, y, z]` per correspondence, world frame, metres.
    pub points: Vec<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub uncertainties: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub options: Option<RansacOptions>,
    /// Camera-to-world 4x4 matrix (row-major); when given, the report carries the pose error.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<[[f64; 4]; 4]>,
}

impl CorrespondenceSet {
    pub fn correspondences(&self) -> Correspondences<'_> {
        Correspondences {
            pixels: &self.pixels,
            points: &self.points,
            uncertainties: self.uncertainties.as_deref(),
        }
    }
}

/// The outcome for one set: an estimate, or the reason its input was refused.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolveReport {
    /// Position of the set in the file.
    pub index: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(flatten)]
    pub estimate: Option<PoseEstimate>,
    /// Against the set's ground truth, for a localized frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose_error: Option<PoseError>,
}

/// Reads every set of a correspondence file; file-wide options are copied into sets that
/// have none.
pub fn read_file(path: &Path) -> Result<Vec<CorrespondenceSet>, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let bad = |message: String| Error::bad_file(path, message);
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
    let parse_set = |index: usize, value: serde_json::Value| {
        serde_json::from_value::<CorrespondenceSet>(value)
            .map_err(|e| bad(format!("set {index}: {e}")))
    };
    match value {
        serde_json::Value::Array(sets) => {
            sets.into_iter().enumerate().map(|(i, s)| parse_set(i, s)).collect()
        }
        serde_json::Value::Object(mut file) if file.contains_key("sets") => {
            let serde_json::Value::Array(sets) = file.remove("sets").unwrap_or_default() else {
                return Err(bad("\"sets\" must be an array".into()));
            };
            let defaults = match file.remove("options") {
                Some(options) => Some(
                    serde_json::from_value::<RansacOptions>(options)
                        .map_err(|e| bad(format!("file options: {e}")))?,
                ),
                None => None,
            };
            if let Some(key) = file.keys().next() {
                return Err(bad(format!("unknown top-level field {key:?}")));
            }
            sets.into_iter()
                .enumerate()
                .map(|(i, s)| {
                    let mut set = parse_set(i, s)?;
                    set.options = set.options.or_else(|| defaults.clone());
                    Ok(set)
                })
                .collect()
        }
        one @ serde_json::Value::Object(_) => Ok(vec![parse_set(0, one)?]),
        _ => Err(bad("expected a set, an array of sets or {\"sets\": [...]}".into())),
    }
}

/// Solves one set with its own options (or the defaults).
pub fn solve_set(index: usize, set: &CorrespondenceSet) -> SolveReport {
    let mut report = SolveReport {
        index,
        name: set.name.clone(),
        error: None,
        estimate: None,
        pose_error: None,
    };
    let truth = match set.ground_truth.map(|m| rigid_from_matrix(&Matrix4::from_fn(|r, c| m[r][c])))
    {
        Some(Err(e)) => {
            report.error = Some(format!("ground_truth: {e}"));
            return report;
        }
        Some(Ok(truth)) => Some(truth),
        None => None,
    };
    let options = set.options.clone().unwrap_or_default();
    match solve_pose(&set.correspondences(), &set.intrinsics, &options) {
        Ok(estimate) => {
            report.pose_error =
                estimate.pose.zip(truth).map(|(p, t)| pose_error(&p.isometry(), &t));
            report.estimate = Some(estimate);
        }
        Err(e) => report.error = Some(e.to_string()),
    }
    report
}

/// Reads a correspondence file and solves every set in order. Only an unreadable or
/// malformed file is an error; a set whose input is refused gets a report with `error`.
pub fn solve_file(path: &Path) -> Result<Vec<SolveReport>, Error> {
    Ok(read_file(path)?.iter().enumerate().map(|(i, set)| solve_set(i, set)).collect())
}
