//! Pinhole intrinsics and rigid camera poses, shared by the datasets, the renderer, the
//! network's ground truth and the pose solver.
//!
//! Conventions (those of 7-Scenes and OpenCV): camera x right, y down, z forward; a pose is
//! camera-to-world, so `world = pose * camera`; pixel (u, v) has its centre at (u + 0.5, v + 0.5)
//! only where a caller says so: the intrinsics map camera points to continuous pixel coordinates.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use serde::{Deserialize, Serialize};

use crate::Error;

/// Per-frame pinhole intrinsics in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// The 7-Scenes colour camera at 640x480.
    pub const SEVEN_SCENES: Intrinsics = Intrinsics { fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 };

    /// Intrinsics of a `width` x `height` image from what a caller gave: fx defaults to the
    /// 7-Scenes focal length scaled to the width, fy to fx, the principal point to the centre.
    pub fn complete(
        width: u32,
        height: u32,
        fx: Option<f64>,
        fy: Option<f64>,
        (cx, cy): (Option<f64>, Option<f64>),
    ) -> Intrinsics {
        let fx = fx.unwrap_or(Self::SEVEN_SCENES.fx * f64::from(width) / 640.0);
        Intrinsics {
            fx,
            fy: fy.unwrap_or(fx),
            cx: cx.unwrap_or(f64::from(width) / 2.0),
            cy: cy.unwrap_or(f64::from(height) / 2.0),
        }
    }

    /// Checks that the focal lengths are positive and every value is finite.
    pub fn validate(&self) -> Result<(), Error> {
        let values = [self.fx, self.fy, self.cx, self.cy];
        if values.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidInput(format!(
                "intrinsics hold a non-finite value: {self:?}"
            )));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(Error::InvalidInput(format!("focal length must be positive: {self:?}")));
        }
        Ok(())
    }

    /// The intrinsics after resizing the image by `sx` horizontally and `sy` vertically.
    pub fn scaled(&self, sx: f64, sy: f64) -> Intrinsics {
        Intrinsics { fx: self.fx * sx, fy: self.fy * sy, cx: self.cx * sx, cy: self.cy * sy }
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a point in camera coordinates to pixels; `None` behind the camera.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        (p.z > 0.0)
            .then(|| Point2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// The camera point at `depth` (metres along z) behind pixel coordinates (u, v).
    pub fn unproject(&self, u: f64, v: f64, depth: f64) -> Point3<f64> {
        Point3::new((u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth)
    }
}

/// Converts a 4x4 camera-to-world matrix into a rigid transform, refusing anything that is
/// not a rotation plus translation (tolerance 1e-3 on orthonormality, as text files carry
/// six or so digits).
pub fn rigid_from_matrix(m: &Matrix4<f64>) -> Result<Isometry3<f64>, Error> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err(Error::InvalidInput("pose holds a non-finite value".into()));
    }
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-6 {
        return Err(Error::InvalidInput(format!(
            "pose bottom row is {bottom:?}, not [0, 0, 0, 1]"
        )));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into();
    let orthogonality = (r.transpose() * r - Matrix3::identity()).abs().max();
    if orthogonality > 1e-3 || (r.determinant() - 1.0).abs() > 1e-3 {
        return Err(Error::InvalidInput(format!(
            "pose is not rigid (|R^T R - I| = {orthogonality:.2e}, det R = {:.4})",
            r.determinant()
        )));
    }
    let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    let translation = Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Isometry3::from_parts(translation, rotation))
}

/// Share of the cameras' x-axis scatter above which a direction counts as one the x axes
/// span (a level direction) when finding up.
const LEVEL_SPAN: f64 = 0.02;

/// The world's up direction as cameras (their camera-to-world rotations) show it. Hand-held
/// cameras pitch up and down but keep their image rows level, so up is the direction at
/// right angles to every camera's x axis: the mean of their up axes (-y) less its parts
/// along the directions the x axes span (eigenvectors of the x axes' scatter with a sizeable
/// share of it). +z where nothing is left.
pub fn upright(camera_to_world: &[Matrix3<f64>]) -> Vector3<f64> {
    let mean: Vector3<f64> = camera_to_world.iter().map(|r| -(r * Vector3::y())).sum();
    let scatter: Matrix3<f64> = camera_to_world
        .iter()
        .map(|r| {
            let right = r * Vector3::x();
            right * right.transpose()
        })
        .sum();
    let eigen = scatter.symmetric_eigen();
    let mut up = mean;
    for (k, &value) in eigen.eigenvalues.iter().enumerate() {
        if value > LEVEL_SPAN * camera_to_world.len() as f64 {
            let direction = eigen.eigenvectors.column(k);
            up -= direction * direction.dot(&up);
        }
    }
    up.try_normalize(1e-6).unwrap_or_else(Vector3::z)
}

/// Two level directions at right angles to each other and to `up` (a unit vector): a basis
/// of the horizontal plane.
pub fn level_axes(up: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let across = up
        .cross(&Vector3::x())
        .try_normalize(1e-6)
        .unwrap_or_else(|| up.cross(&Vector3::y()).normalize());
    (across, up.cross(&across))
}
