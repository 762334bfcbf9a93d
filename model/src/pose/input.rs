//! Checked solver input, stored as structure-of-arrays in normalised image coordinates so
//! the scoring loops vectorise.

use nalgebra::{Matrix2, Matrix3, SymmetricEigen, Vector3};

use super::{WorldToCamera, vectorised};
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
            return Err(invalid(format!(
                "{n} correspondences; P3P needs 3 and a fourth to choose among its solutions"
            )));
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
        if let Some(u) = input.uncertainties
            && let Some(i) = u.iter().position(|s| !(s.is_finite() && *s >= 0.0))
        {
            return Err(invalid(format!("uncertainty {i} is {}, not finite and >= 0", u[i])));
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
        let order = input.uncertainties.filter(|_| use_uncertainties).map(order_by_uncertainty);
        Ok(Prepared { points, order })
    }
}

/// Indices by increasing uncertainty, ties in index order. A stable radix sort on the bits of
/// the value as f32 (which sort like the value for non-negative floats; `+ 0.0` turns -0 into
/// +0): the order only steers sampling, so f32 precision is plenty, and it is several times
/// faster than a comparison sort of a few thousand keys.
fn order_by_uncertainty(sigma: &[f64]) -> Vec<u32> {
    let keys: Vec<u32> = sigma.iter().map(|s| (*s as f32 + 0.0).to_bits()).collect();
    let mut order: Vec<u32> = (0..sigma.len() as u32).collect();
    let mut scratch = vec![0u32; order.len()];
    for shift in [0, 8, 16, 24] {
        let digit = |i: u32| ((keys[i as usize] >> shift) & 0xff) as usize;
        let mut starts = [0usize; 257];
        for &i in &order {
            starts[digit(i) + 1] += 1;
        }
        for d in 0..256 {
            starts[d + 1] += starts[d];
        }
        for &i in &order {
            let slot = &mut starts[digit(i)];
            scratch[*slot] = i;
            *slot += 1;
        }
        std::mem::swap(&mut order, &mut scratch);
    }
    order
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
    pub fn squared_error(&self, i: usize, pose: &WorldToCamera) -> f64 {
        let world = [self.wx[i], self.wy[i], self.wz[i]];
        let (e2, in_front) =
            Motion::new(pose).squared_error(self.fx, self.fy, [self.xn[i], self.yn[i]], world);
        if in_front { e2 } else { f64::INFINITY }
    }

    /// MSAC score: the sum of squared errors truncated at `tau2` (lower is better), and the
    /// number of inliers.
    pub fn msac(&self, pose: &WorldToCamera, tau2: f64) -> (f64, usize) {
        if vectorised::available() {
            // SAFETY: the CPU has the features `msac_avx2` is compiled for.
            return unsafe { self.msac_avx2(pose, tau2) };
        }
        self.msac_portable(pose, tau2)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
    fn msac_avx2(&self, pose: &WorldToCamera, tau2: f64) -> (f64, usize) {
        self.msac_portable(pose, tau2)
    }

    #[inline(always)]
    fn msac_portable(&self, pose: &WorldToCamera, tau2: f64) -> (f64, usize) {
        let mut cost = [0.0; LANES];
        let mut inliers = [0usize; LANES];
        self.for_each_block(pose, |l, e2, in_front| {
            let inlier = in_front && e2 < tau2;
            cost[l] += if inlier { e2 } else { tau2 };
            inliers[l] += inlier as usize;
        });
        (cost.iter().sum(), inliers.iter().sum())
    }

    /// Number of inliers (for quick pre-tests on small subsets).
    pub fn count_inliers(&self, pose: &WorldToCamera, tau2: f64) -> usize {
        let mut inliers = [0usize; LANES];
        self.for_each_block(pose, |l, e2, in_front| inliers[l] += (in_front && e2 < tau2) as usize);
        inliers.iter().sum()
    }

    /// Squared reprojection errors in pixels of all correspondences; infinite behind the
    /// camera.
    pub fn squared_errors(&self, pose: &WorldToCamera) -> Vec<f64> {
        let mut errors = Vec::with_capacity(self.len());
        self.for_each_block(pose, |_, e2, in_front| {
            errors.push(if in_front { e2 } else { f64::INFINITY })
        });
        errors
    }

    /// Indices whose squared error is below `tau2`.
    pub fn inliers(&self, pose: &WorldToCamera, tau2: f64) -> Vec<usize> {
        let errors = self.squared_errors(pose);
        (0..errors.len()).filter(|&i| errors[i] < tau2).collect()
    }

    /// Calls `f(lane, squared error, in front of the camera)` for every correspondence in
    /// order, in blocks of `LANES` with the lane index, so that reductions kept per lane
    /// vectorise (a single floating-point sum cannot be reordered by the compiler).
    #[inline(always)]
    fn for_each_block(&self, pose: &WorldToCamera, mut f: impl FnMut(usize, f64, bool)) {
        let m = Motion::new(pose);
        let (fx, fy) = (self.fx, self.fy);
        let (xn, _) = self.xn.as_chunks::<LANES>();
        let (yn, _) = self.yn.as_chunks::<LANES>();
        let (wx, _) = self.wx.as_chunks::<LANES>();
        let (wy, _) = self.wy.as_chunks::<LANES>();
        let (wz, _) = self.wz.as_chunks::<LANES>();
        let blocks = xn.iter().zip(yn).zip(wx.iter().zip(wy).zip(wz));
        for ((xs, ys), ((ax, ay), az)) in blocks {
            for l in 0..LANES {
                let (e2, in_front) = m.squared_error(fx, fy, [xs[l], ys[l]], [ax[l], ay[l], az[l]]);
                f(l, e2, in_front);
            }
        }
        let blocks = self.len() / LANES * LANES;
        for i in blocks..self.len() {
            let world = [self.wx[i], self.wy[i], self.wz[i]];
            let (e2, in_front) = m.squared_error(fx, fy, [self.xn[i], self.yn[i]], world);
            f(i - blocks, e2, in_front);
        }
    }
}

/// Correspondences processed side by side in the scoring loops.
pub(crate) const LANES: usize = 8;

/// A pose unpacked into scalars for the hot loops.
pub(crate) struct Motion {
    r: [f64; 9],
    t: [f64; 3],
}

impl Motion {
    pub fn new(pose: &WorldToCamera) -> Motion {
        Motion {
            r: pose.rotation_rows(),
            t: [pose.translation.x, pose.translation.y, pose.translation.z],
        }
    }

    /// Squared pixel error of a correspondence and whether the point is in front of the
    /// camera (z = 0 gives NaN, which fails any `<` test).
    #[inline(always)]
    pub fn squared_error(
        &self,
        fx: f64,
        fy: f64,
        normalised: [f64; 2],
        world: [f64; 3],
    ) -> (f64, bool) {
        let (cx, cy, cz) = self.apply(world[0], world[1], world[2]);
        let inv_z = 1.0 / cz;
        let eu = fx * (cx * inv_z - normalised[0]);
        let ev = fy * (cy * inv_z - normalised[1]);
        (eu * eu + ev * ev, cz > 0.0)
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
