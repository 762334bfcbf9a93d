//! What a solve returns: the pose (only when it can be trusted) and the evidence for it.

use std::fmt;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};

use super::WorldToCamera;

/// The result of one solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseEstimate {
    pub verdict: Verdict,
    /// Camera-to-world pose; present only when the verdict is `Localized`, so a frame the
    /// solver cannot trust never carries a pose.
    pub pose: Option<CameraPose>,
    /// The refined best hypothesis whatever the verdict, for checks that come after the
    /// solver's own (the photometric map's); never reported as a pose.
    #[serde(skip)]
    pub candidate: Option<WorldToCamera>,
    /// Correspondences given.
    pub correspondences: usize,
    /// Inliers of the final pose (or of the best hypothesis when not localized).
    pub inliers: usize,
    pub inlier_ratio: f64,
    /// Image spread of the inliers (pixels, one sigma along the narrowest direction).
    pub inlier_spread_px: f64,
    /// Reprojection error of the inliers, when there are any.
    pub reprojection_error_px: Option<ErrorStats>,
    /// One-sigma uncertainty of the refined pose, when it could be computed.
    pub pose_std: Option<PoseStd>,
    /// Hypotheses drawn by RANSAC.
    pub iterations: usize,
    /// Levenberg-Marquardt iterations of the final refinement, over all rounds.
    pub refinement_iterations: usize,
    pub time_ms: Timing,
}

impl PoseEstimate {
    pub fn is_localized(&self) -> bool {
        self.verdict == Verdict::Localized
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "status", rename_all = "snake_case")]
pub enum Verdict {
    Localized,
    NotLocalized { reason: NotLocalizedReason },
}

/// Why a frame was not localized.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NotLocalizedReason {
    /// No sample produced a pose consistent with its own fourth point.
    NoHypothesis,
    TooFewInliers {
        inliers: usize,
        required: usize,
    },
    LowInlierRatio {
        ratio: f64,
        required: f64,
    },
    /// The inliers are bunched in a small patch or along a line of the image.
    ClusteredInliers {
        spread_px: f64,
        required: f64,
    },
    /// The inliers do not pin the pose down (e.g. all in a small image patch); no `pose_std`
    /// means the normal equations were singular.
    IllConditioned {
        pose_std: Option<PoseStd>,
    },
    /// The network itself doubts the scene coordinates the pose rests on: the median
    /// predicted uncertainty of the inliers is above the limit (a self-consistent but wrong
    /// coordinate map, e.g. from a repeated texture, can give many inliers).
    UncertainCoordinates {
        median_sigma_m: f64,
        limit_m: f64,
    },
    /// Too few of the scene map's points are in view to check a pose (at the solver's pose,
    /// or at an aligned pose far from every pose the network supports, which needs more).
    MapNotVisible {
        required: usize,
    },
    /// At the aligned pose, the map's detail does not agree with the image.
    ImageMismatch {
        correlation: f64,
        required: f64,
    },
    /// The image agrees with the map at two distinct poses (a room that repeats its
    /// structure): the view alone cannot tell which is right.
    AmbiguousView {
        correlation: f64,
        rival_correlation: f64,
        /// How far apart the two camera centres are (metres).
        rival_distance_m: f64,
    },
    /// The time budget for the query ran out before a pose was found and checked: a pose
    /// that still needed the look for a rival copy of the view is not reported.
    OutOfTime {
        budget_ms: u64,
    },
}

impl fmt::Display for NotLocalizedReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NotLocalizedReason::NoHypothesis => write!(f, "no consistent hypothesis"),
            NotLocalizedReason::TooFewInliers { inliers, required } => {
                write!(f, "{inliers} inliers, {required} required")
            }
            NotLocalizedReason::LowInlierRatio { ratio, required } => {
                write!(f, "inlier ratio {ratio:.3}, {required:.3} required")
            }
            NotLocalizedReason::ClusteredInliers { spread_px, required } => {
                write!(f, "inliers spread {spread_px:.1} px, {required:.1} px required")
            }
            NotLocalizedReason::IllConditioned { pose_std: Some(std) } => write!(
                f,
                "ill-conditioned: rotation std {:.3} deg, position std {:.3} m",
                std.rotation_deg, std.position_m
            ),
            NotLocalizedReason::IllConditioned { pose_std: None } => {
                write!(f, "ill-conditioned: singular normal equations")
            }
            NotLocalizedReason::UncertainCoordinates { median_sigma_m, limit_m } => write!(
                f,
                "inlier coordinates uncertain: median sigma {median_sigma_m:.3} m, {limit_m:.3} m allowed"
            ),
            NotLocalizedReason::MapNotVisible { required } => {
                write!(f, "fewer than {required} map points in view")
            }
            NotLocalizedReason::ImageMismatch { correlation, required } => write!(
                f,
                "image does not match the map: correlation {correlation:.2}, {required:.2} required"
            ),
            NotLocalizedReason::AmbiguousView {
                correlation,
                rival_correlation,
                rival_distance_m,
            } => {
                write!(
                    f,
                    "ambiguous view: it matches the map at two poses {rival_distance_m:.2} m apart \
                     (correlation {correlation:.2} and {rival_correlation:.2})"
                )
            }
            NotLocalizedReason::OutOfTime { budget_ms } => {
                write!(f, "no pose checked within the time budget of {budget_ms} ms")
            }
        }
    }
}

/// A camera-to-world pose in three spellings: `world = rotation * camera + translation`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    /// Row-major rotation matrix.
    pub rotation: [[f64; 3]; 3],
    /// The same rotation as a unit quaternion (w, x, y, z).
    pub quaternion_wxyz: [f64; 4],
    /// Camera centre in world coordinates (metres).
    pub translation: [f64; 3],
}

impl CameraPose {
    pub fn from_isometry(pose: &Isometry3<f64>) -> CameraPose {
        let m = pose.rotation.to_rotation_matrix().into_inner();
        let q = pose.rotation;
        let t = pose.translation.vector;
        CameraPose {
            rotation: [0, 1, 2].map(|r| [m[(r, 0)], m[(r, 1)], m[(r, 2)]]),
            quaternion_wxyz: [q.w, q.i, q.j, q.k],
            translation: [t.x, t.y, t.z],
        }
    }

    pub fn isometry(&self) -> Isometry3<f64> {
        let [w, i, j, k] = self.quaternion_wxyz;
        let rotation = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, i, j, k));
        let [x, y, z] = self.translation;
        Isometry3::from_parts(Translation3::new(x, y, z), rotation)
    }

    /// Camera-to-world pose of a world-to-camera motion; the rotation is re-orthonormalised.
    pub fn from_world_to_camera(motion: &WorldToCamera) -> CameraPose {
        let rotation = Rotation3::from_matrix(&motion.rotation);
        let world_to_camera = Isometry3::from_parts(
            Translation3::from(motion.translation),
            UnitQuaternion::from_rotation_matrix(&rotation),
        );
        CameraPose::from_isometry(&world_to_camera.inverse())
    }

    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.rotation[r][c])
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ErrorStats {
    pub median: f64,
    pub mean: f64,
}

/// One-sigma pose uncertainty from the Gauss-Newton covariance at the solution (worst axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseStd {
    pub rotation_deg: f64,
    pub position_m: f64,
}

/// Solver time for this frame, excluding file parsing.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub ransac: f64,
    pub refinement: f64,
    pub total: f64,
}
