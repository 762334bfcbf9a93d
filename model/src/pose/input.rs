//! Checked solver input, stored as structure-of-arrays in normalised image coordinates so
//! the scoring loops vectorise.

use nalgebra::{Matrix2, Matrix3, SymmetricEigen, Vector3};

use super::WorldToCamera;
use crate::Error;
use crate::camera::Intrinsics;

/// The 2D-3D correspondences of one frame, borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct Correspondences<'a> {
    /// Pixel coordinates (u right, v down), in the same convention as the intrinsics.
    pub pixels: &'a [[f64; 2]],
    /// Scene coordinates (metres, world frame).
    pub points: &'a [[f64; 3]],
    /// Optional per-correspondence uncertainty (e.g. the network's sigma); lower means more
    /// trustworthy, only the order matters.
    pub uncertainties: Option<&'a [f64]>,
}

/// Correspondences in normalised coordinates `((u - cx) / fx, (v - cy) / fy)`, plus the focal
/// lengths that turn errors back into pixels.
#[derive(Debug, Clone)]
pub(crate) struct Points {
    pub xn: Vec<f64>,
    pub yn: Vec<f64>,
    pub wx: Vec<f64>,
    pub wy: Vec<f64>,
    pub wz: Vec<f64>,
    pub fx: f64,
    pub fy: f64,
}

/// Validated input of one solve.
#[derive(Debug)]
pub(crate) struct Prepared {
    pub points: Points,
    /// Indices by increasing uncertainty, when the sampling should follow it.
    pub order: Option<Vec<u32>>,
}

impl Prepared {
    pub fn new(
        input: &Correspondences<'_>,
        intrinsics: &Intrinsics,
        use_uncertainties: bool,
    ) -> Result<Prepared, Error> {
        let n = input.pixels.len();
        if input.points.len() != n {
            return Err(invalid(format!("{n} pixels but {} scene points", input.points.len())));
        }
        if let Some(u) = input.uncertainties.filter(|u| u.len() != n) {
            return Err(invalid(format!("{n} correspondences but {} uncertainties", u.len())));
        }
        if n < 4 {
            return Err(invalid(format!("{n} correspondences; P3P with a check point needs 4")));
        }
        if n > u32::MAX as usize {
            return Err(invalid(format!("{n} correspondences is more than the solver indexes")));
        }
        intrinsics.validate()?;
        if let Some(i) = input.pixels.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(invalid(format!("pixel {i} is not finite: {:?}", input.pixels[i])));
        }
        if let Some(i) = input.points.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(invalid(format!("scene point {i} is not finite: {:?}", input.points[i])));
        }
        if let Some(u) = input.uncertainties {
            if let Some(i) = u.iter().position(|s| !(s.is_finite() && *s >= 0.0)) {
                return Err(invalid(format!("uncertainty {i} is {}, not finite and >= 0", u[i])));
            }
        }
        check_scene_points(input.points)?;
        check_pixels(input.pixels)?;

        let Intrinsics { fx, fy, cx, cy } = *intrinsics;
        let points = Points {
            xn: input.pixels.iter().map(|p| (p[0] - cx) / fx).collect(),
            yn: input.pixels.iter().map(|p| (p[1] - cy) / fy).collect(),
            wx: input.points.iter().map(|p| p[0]).collect(),
            wy: input.points.iter().map(|p| p[1]).collect(),
            wz: input.points.iter().map(|p| p[2]).collect(),
            fx,
            fy,
        };
        let order = input.uncertainties.filter(|_| use_uncertainties).map(|sigma| {
            let mut order: Vec<u32> = (0..n as u32).collect();
            order.sort_by(|&a, &b| sigma[a as usize].total_cmp(&sigma[b as usize]));
            order
        });
        Ok(Prepared { points, order })
    }
}

fn invalid(message: String) -> Error {
    Error::InvalidInput(message)
}

/// Refuses scene points that coincide or lie on one line: no pose is determined by them.
/// (Coplanar points are fine for P3P.)
fn check_scene_points(points: &[[f64; 3]]) -> Result<(), Error> {
    let n = points.len() as f64;
    let mean = points.iter().fold(Vector3::zeros(), |s, p| s + Vector3::from(*p)) / n;
    let scatter = points.iter().fold(Matrix3::zeros(), |s, p| {
        let d = Vector3::from(*p) - mean;
        s + d * d.transpose()
    }) / n;
    let mut spread = SymmetricEigen::new(scatter).eigenvalues;
    spread.as_mut_slice().sort_by(|a, b| b.total_cmp(a));
    let scale = 1.0 + mean.norm();
    if spread[0].max(0.0).sqrt() <= 1e-9 * scale {
        return Err(invalid("degenerate input: all scene points coincide".into()));
    }
    if spread[1] <= 1e-12 * spread[0] {
        return Err(invalid("degenerate input: all scene points are collinear".into()));
    }
    Ok(())
}

/// Refuses pixels that coincide or lie on one image line: the rays then span at most a
/// plane through the camera centre, which leaves the pose free to move.
fn check_pixels(pixels: &[[f64; 2]]) -> Result<(), Error> {
    let n = pixels.len() as f64;
    let mean = pixels.iter().fold([0.0, 0.0], |s, p| [s[0] + p[0], s[1] + p[1]]).map(|v| v / n);
    let scatter = pixels.iter().fold(Matrix2::zeros(), |s, p| {
        let d = nalgebra::Vector2::new(p[0] - mean[0], p[1] - mean[1]);
        s + d * d.transpose()
    }) / n;
    let (trace, det) = (scatter.trace(), scatter.determinant());
    let largest = 0.5 * (trace + (trace * trace - 4.0 * det).max(0.0).sqrt());
    let smallest = if largest > 0.0 { det / largest } else { 0.0 };
    if largest.max(0.0).sqrt() <= 1e-9 * (1.0 + mean[0].abs() + mean[1].abs()) {
        return Err(invalid("degenerate input: all pixels coincide".into()));
    }
    if smallest <= 1e-12 * largest {
        return Err(invalid("degenerate input: all pixels are collinear".into()));
    }
    Ok(())
}

impl Points {
    pub fn len(&self) -> usize {
        self.xn.len()
    }

    /// A contiguous copy of the correspondences at `indices`.
    pub fn subset(&self, indices: impl Iterator<Item = usize> + Clone) -> Points {
        let pick = |v: &[f64]| indices.clone().map(|i| v[i]).collect();
        Points {
            xn: pick(&self.xn),
            yn: pick(&self.yn),
            wx: pick(&self.wx),
            wy: pick(&self.wy),
            wz: pick(&self.wz),
            fx: self.fx,
            fy: self.fy,
        }
    }

    /// Unit viewing ray of correspondence `i` in the camera frame.
    pub fn bearing(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.xn[i], self.yn[i], 1.0).normalize()
    }

    pub fn world(&self, i: usize) -> Vector3<f64> {
        Vector3::new(self.wx[i], self.wy[i], self.wz[i])
    }

    /// Squared reprojection error of correspondence `i` in pixels; infinite behind the camera.
    #[inline]
    pub fn squared_error(&self, i: usize, pose: &WorldToCamera) -> f64 {
        let r = &pose.rotation;
        let t = &pose.translation;
        let (x, y, z) = (self.wx[i], self.wy[i], self.wz[i]);
        let cz = r[(2, 0)] * x + r[(2, 1)] * y + r[(2, 2)] * z + t.z;
        if !(cz > 0.0) {
            return f64::INFINITY;
        }
        let cx = r[(0, 0)] * x + r[(0, 1)] * y + r[(0, 2)] * z + t.x;
        let cy = r[(1, 0)] * x + r[(1, 1)] * y + r[(1, 2)] * z + t.y;
        let eu = self.fx * (cx / cz - self.xn[i]);
        let ev = self.fy * (cy / cz - self.yn[i]);
        eu * eu + ev * ev
    }

    /// MSAC score: the sum of squared errors truncated at `tau2` (lower is better), and the
    /// number of inliers.
    pub fn msac(&self, pose: &WorldToCamera, tau2: f64) -> (f64, usize) {
        let m = Motion::new(pose);
        let (fx, fy) = (self.fx, self.fy);
        let mut cost = 0.0;
        let mut inliers = 0usize;
        let rows = self.xn.iter().zip(&self.yn).zip(self.wx.iter().zip(&self.wy).zip(&self.wz));
        for ((&xn, &yn), ((&x, &y), &z)) in rows {
            let (cx, cy, cz) = m.apply(x, y, z);
            let inv_z = 1.0 / cz;
            let eu = fx * (cx * inv_z - xn);
            let ev = fy * (cy * inv_z - yn);
            let e2 = eu * eu + ev * ev;
            // Points behind the camera count as outliers; NaN from z = 0 fails both tests.
            let inlier = cz > 0.0 && e2 < tau2;
            cost += if inlier { e2 } else { tau2 };
            inliers += inlier as usize;
        }
        (cost, inliers)
    }

    /// Number of inliers, without the divisions of `msac` (for quick pre-tests).
    pub fn count_inliers(&self, pose: &WorldToCamera, tau2: f64) -> usize {
        let m = Motion::new(pose);
        let (fx, fy) = (self.fx, self.fy);
        let rows = self.xn.iter().zip(&self.yn).zip(self.wx.iter().zip(&self.wy).zip(&self.wz));
        rows.filter(|&((&xn, &yn), ((&x, &y), &z))| {
            let (cx, cy, cz) = m.apply(x, y, z);
            let eu = fx * (cx - xn * cz);
            let ev = fy * (cy - yn * cz);
            cz > 0.0 && eu * eu + ev * ev < tau2 * cz * cz
        })
        .count()
    }

    /// Indices whose error is below `tau2`.
    pub fn inliers(&self, pose: &WorldToCamera, tau2: f64) -> Vec<usize> {
        (0..self.len()).filter(|&i| self.squared_error(i, pose) < tau2).collect()
    }
}

/// A pose unpacked into scalars for the hot loops.
pub(crate) struct Motion {
    r: [f64; 9],
    t: [f64; 3],
}

impl Motion {
    pub fn new(pose: &WorldToCamera) -> Motion {
        let r = &pose.rotation;
        Motion {
            r: [
                r[(0, 0)],
                r[(0, 1)],
                r[(0, 2)],
                r[(1, 0)],
                r[(1, 1)],
                r[(1, 2)],
                r[(2, 0)],
                r[(2, 1)],
                r[(2, 2)],
            ],
            t: [pose.translation.x, pose.translation.y, pose.translation.z],
        }
    }

    #[inline(always)]
    pub fn apply(&self, x: f64, y: f64, z: f64) -> (f64, f64, f64) {
        let r = &self.r;
        (
            r[0] * x + r[1] * y + r[2] * z + self.t[0],
            r[3] * x + r[4] * y + r[5] * z + self.t[1],
            r[6] * x + r[7] * y + r[8] * z + self.t[2],
        )
    }
}
