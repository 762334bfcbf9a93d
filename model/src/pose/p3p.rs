//! Minimal absolute pose from three bearing/point pairs: Lambda Twist (Persson & Nordberg,
//! ECCV 2018), written for numerical care rather than for the last nanosecond.
//!
//! The unknown depths `L = (l1, l2, l3)` satisfy three quadrics `|li yi - lj yj|^2 = |xi - xj|^2`.
//! Two homogeneous combinations `D1`, `D2` of them vanish at `L`; a real root `g` of
//! `det(D1 + g D2) = 0` makes the pencil singular and indefinite, so it factors into two planes
//! through the origin. Each plane cuts one more quadric in at most two lines, which gives at
//! most four solutions. Roots and depths are polished with Newton steps.

use nalgebra::{Matrix3, Vector2, Vector3};

use super::WorldToCamera;

/// Largest entry of `R^T R - I` accepted for a solution. Well-conditioned draws come out near
/// 1e-14; a draw whose depths stay off the distance equations is off by 1e-6 or far more.
const MAX_NON_RIGIDITY: f64 = 1e-9;

/// Up to four solutions of one P3P problem, without allocating.
#[derive(Debug, Clone, Copy, Default)]
pub struct P3pSolutions {
    poses: [WorldToCamera; 4],
    len: usize,
}

impl P3pSolutions {
    pub fn as_slice(&self) -> &[WorldToCamera] {
        &self.poses[..self.len]
    }

    fn push(&mut self, pose: WorldToCamera) {
        if self.len < self.poses.len() {
            self.poses[self.len] = pose;
            self.len += 1;
        }
    }
}

/// Solves P3P for unit bearing vectors `bearings` (camera frame) looking at world points
/// `points`. Returns every real, positive-depth solution (none for degenerate input).
pub fn lambda_twist(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> P3pSolutions {
    solve(bearings, points)
}

/// [`lambda_twist`], inlined into RANSAC's vectorised hypothesis loop.
#[inline(always)]
pub(crate) fn solve(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> P3pSolutions {
    let mut solutions = P3pSolutions::default();
    let [y1, y2, y3] = bearings;
    let [x1, x2, x3] = points;
    let d12 = x1 - x2;
    let d13 = x1 - x3;
    let d12xd13 = d12.cross(&d13);
    // The world triangle basis; singular when the three points are collinear or coincide.
    let Some(world_basis_inv) = Matrix3::from_columns(&[d12, d13, d12xd13])
        .try_inverse()
        .filter(|m| m.iter().all(|v| v.is_finite()))
    else {
        return solutions;
    };
    let a12 = d12.norm_squared();
    let a13 = d13.norm_squared();
    let a23 = (x2 - x3).norm_squared();
    let b12 = -2.0 * y1.dot(y2);
    let b13 = -2.0 * y1.dot(y3);
    let b23 = -2.0 * y2.dot(y3);

    // Quadric matrices of |li yi - lj yj|^2 in L.
    let m12 = Matrix3::new(1.0, b12 / 2.0, 0.0, b12 / 2.0, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, b13 / 2.0, 0.0, 0.0, 0.0, b13 / 2.0, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, b23 / 2.0, 0.0, b23 / 2.0, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;

    let Some(d0) = singular_pencil_member(&d1, &d2) else {
        return solutions;
    };
    let Some((e1, v1, e2, v2)) = nonzero_eigenpairs(&d0) else {
        return solutions;
    };
    let s = (-e2 / e1).max(0.0).sqrt();
    // L^T D0 L = e1 (v1.L)^2 + e2 (v2.L)^2 = 0 splits into the planes (v1 -+ s v2).L = 0.
    let cut = m12 * a13 - m13 * a12;
    let sum_of_quadrics = m12 + m13 + m23;
    let sum_of_distances = a12 + a13 + a23;
    for normal in [v1 - v2 * s, v1 + v2 * s] {
        let Some((p, q)) = plane_basis(&normal) else { continue };
        let (cut_p, cut_q) = (cut * p, cut * q);
        for direction in plane_lines(p.dot(&cut_p), p.dot(&cut_q), q.dot(&cut_q)) {
            let dir = p * direction.x + q * direction.y;
            // The sum of the three quadrics is positive definite for distinct bearings, so it
            // fixes the scale without a division by a vanishing form.
            let form = dir.dot(&(sum_of_quadrics * dir));
            if form.is_nan() || form <= 0.0 {
                continue;
            }
            let mut depths = dir * (sum_of_distances / form).sqrt();
            if depths.sum() < 0.0 {
                depths = -depths;
            }
            refine_depths(&mut depths, [a12, a13, a23], [b12, b13, b23]);
            if depths.iter().any(|l| l.is_nan() || *l <= 0.0) {
                continue;
            }
            let c1 = y1 * depths.x;
            let e12 = c1 - y2 * depths.y;
            let e13 = c1 - y3 * depths.z;
            let camera_basis = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]);
            let rotation = camera_basis * world_basis_inv;
            let translation = c1 - rotation * x1;
            // Depths that Newton could not bring onto the distance equations (near-degenerate
            // draws) give a basis change that is no rotation: not a solution.
            let rigidity = (rotation.transpose() * rotation - Matrix3::identity()).abs().max();
            if rigidity <= MAX_NON_RIGIDITY
                && rotation.iter().chain(translation.iter()).all(|v| v.is_finite())
            {
                solutions.push(WorldToCamera { rotation, translation });
            }
        }
    }
    solutions
}

/// A member of the pencil `D1 + g D2` (up to scale) with zero determinant. The determinant is
/// a cubic in `g`; when its leading coefficient is the smaller end the reversed cubic in
/// `1/g` is solved instead, so the root stays finite.
#[inline(always)]
fn singular_pencil_member(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    // det(A + gB) = det A + g tr(adj(A) B) + g^2 tr(adj(B) A) + g^3 det B for 3x3 matrices.
    let c0 = d1.determinant();
    // tr(adj(A) B) for symmetric A, B is the element-wise product's sum.
    let c1 = adjugate(d1).component_mul(d2).sum();
    let c2 = adjugate(d2).component_mul(d1).sum();
    let c3 = d2.determinant();
    let member = if c3.abs() >= c0.abs() {
        if c3 == 0.0 {
            return None;
        }
        let g = cubic_real_root(c2 / c3, c1 / c3, c0 / c3);
        d1 + d2 * g
    } else {
        let h = cubic_real_root(c1 / c0, c2 / c0, c3 / c0);
        d1 * h + d2
    };
    member.iter().all(|v| v.is_finite()).then_some(member)
}

/// Adjugate (transposed cofactor matrix) of a 3x3 matrix.
#[inline(always)]
fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c = |r0: usize, r1: usize, c0: usize, c1: usize| {
        m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)]
    };
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

/// One real root of `x^3 + b x^2 + c x + d`, started where Newton's method converges
/// monotonically (outside the stationary points) and polished to machine precision.
#[inline(always)]
fn cubic_real_root(b: f64, c: f64, d: f64) -> f64 {
    let f = |x: f64| ((x + b) * x + c) * x + d;
    let df = |x: f64| (3.0 * x + 2.0 * b) * x + c;
    let spread = b * b - 3.0 * c;
    let mut x = if spread > 0.0 {
        let s = spread.sqrt();
        let left = (-b - s) / 3.0; // local maximum
        let at_left = f(left);
        if at_left > 0.0 {
            left - (at_left / s).sqrt()
        } else {
            let right = (-b + s) / 3.0; // local minimum, below the maximum
            right + (-f(right) / s).max(0.0).sqrt()
        }
    } else {
        // Monotonic: start at the inflection point, nudged off a flat spot.
        let inflection = -b / 3.0;
        if df(inflection).abs() < 1e-4 { inflection + 1.0 } else { inflection }
    };
    for _ in 0..20 {
        let slope = df(x);
        if slope == 0.0 {
            break;
        }
        let step = f(x) / slope;
        x -= step;
        if step.abs() <= 1e-13 * x.abs().max(1.0) {
            break;
        }
    }
    x
}

/// The two nonzero eigenpairs of a symmetric 3x3 matrix known to be singular, larger
/// magnitude first.
#[inline(always)]
fn nonzero_eigenpairs(m: &Matrix3<f64>) -> Option<(f64, Vector3<f64>, f64, Vector3<f64>)> {
    // Characteristic polynomial with the zero root removed: e^2 - tr e + (sum of 2x2 minors).
    let trace = m.trace();
    let minors = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)] + m[(0, 0)] * m[(2, 2)]
        - m[(0, 2)] * m[(2, 0)]
        + m[(1, 1)] * m[(2, 2)]
        - m[(1, 2)] * m[(2, 1)];
    let (r1, r2) = quadratic_roots(-trace, minors)?;
    let (e1, e2) = if r1.abs() >= r2.abs() { (r1, r2) } else { (r2, r1) };
    if e1 == 0.0 {
        return None;
    }
    let v1 = null_vector(&(m - Matrix3::identity() * e1))?;
    let v2 = null_vector(&(m - Matrix3::identity() * e2))?;
    Some((e1, v1, e2, v2))
}

/// Unit vector spanning the null space of a rank-2 3x3 matrix: the largest cross product of
/// two of its rows.
#[inline(always)]
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let row = |r: usize| Vector3::new(m[(r, 0)], m[(r, 1)], m[(r, 2)]);
    let (r0, r1, r2) = (row(0), row(1), row(2));
    let (a, b, c) = (r0.cross(&r1), r0.cross(&r2), r1.cross(&r2));
    let (na, nb, nc) = (a.norm_squared(), b.norm_squared(), c.norm_squared());
    let (v, norm2) = if na >= nb && na >= nc {
        (a, na)
    } else if nb >= nc {
        (b, nb)
    } else {
        (c, nc)
    };
    (norm2 > 0.0 && norm2.is_finite()).then(|| v / norm2.sqrt())
}

/// Real roots of `x^2 + b x + c`, computed without cancellation; a negative discriminant
/// within rounding is treated as a double root.
#[inline(always)]
fn quadratic_roots(b: f64, c: f64) -> Option<(f64, f64)> {
    let discriminant = b * b - 4.0 * c;
    if discriminant < -1e-12 * (b * b).max(c.abs()) || !discriminant.is_finite() {
        return None;
    }
    let q = -0.5 * (b + b.signum() * discriminant.max(0.0).sqrt());
    if q == 0.0 {
        return Some((0.0, 0.0));
    }
    Some((q, c / q))
}

/// Two unit vectors completing `normal` to an orthonormal basis.
#[inline(always)]
fn plane_basis(normal: &Vector3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let n = normal.try_normalize(0.0)?;
    let axis = if n.x.abs() < 0.6 { Vector3::x() } else { Vector3::y() };
    let p = n.cross(&axis).normalize();
    Some((p, n.cross(&p)))
}

/// The (at most two) lines through the origin where `h11 a^2 + 2 h12 a b + h22 b^2 = 0`,
/// as direction vectors `(a, b)`.
#[inline(always)]
fn plane_lines(h11: f64, h12: f64, h22: f64) -> impl Iterator<Item = Vector2<f64>> {
    let discriminant = h12 * h12 - h11 * h22;
    let roots = if discriminant < 0.0 || (h11 == 0.0 && h22 == 0.0) {
        None
    } else {
        let root = discriminant.sqrt();
        // Divide by the larger end coefficient; the quadratic in the ratio is well scaled.
        Some(if h11.abs() >= h22.abs() {
            let q = -(h12 + h12.signum() * root);
            [Vector2::new(q / h11, 1.0), Vector2::new(h22 / q, 1.0)]
        } else {
            let q = -(h12 + h12.signum() * root);
            [Vector2::new(1.0, q / h22), Vector2::new(1.0, h11 / q)]
        })
    };
    roots.into_iter().flatten().filter(|v| v.iter().all(|c| c.is_finite()))
}

/// Newton steps on the three distance equations, which remove the rounding error that the
/// eigen-decomposition leaves in the depths.
#[inline(always)]
fn refine_depths(depths: &mut Vector3<f64>, a: [f64; 3], b: [f64; 3]) {
    for _ in 0..4 {
        let [l1, l2, l3] = [depths.x, depths.y, depths.z];
        let r = [
            l1 * l1 + l2 * l2 + b[0] * l1 * l2 - a[0],
            l1 * l1 + l3 * l3 + b[1] * l1 * l3 - a[1],
            l2 * l2 + l3 * l3 + b[2] * l2 * l3 - a[2],
        ];
        if r[0].abs() + r[1].abs() + r[2].abs() < 1e-13 * (a[0] + a[1] + a[2]) {
            return;
        }
        // The Jacobian [[j11 j12 0] [j21 0 j23] [0 j32 j33]], solved by Cramer's rule.
        let (j11, j12) = (2.0 * l1 + b[0] * l2, 2.0 * l2 + b[0] * l1);
        let (j21, j23) = (2.0 * l1 + b[1] * l3, 2.0 * l3 + b[1] * l1);
        let (j32, j33) = (2.0 * l2 + b[2] * l3, 2.0 * l3 + b[2] * l2);
        let det = -j11 * j23 * j32 - j12 * j21 * j33;
        if det.is_nan() || det.abs() <= 1e-300 {
            return;
        }
        let step = Vector3::new(
            (-r[0] * j23 * j32 - j12 * (r[1] * j33 - j23 * r[2])) / det,
            (j11 * (r[1] * j33 - j23 * r[2]) - r[0] * j21 * j33) / det,
            (j11 * (-j32 * r[1]) - j12 * (j21 * r[2]) + r[0] * j21 * j32) / det,
        );
        if !step.iter().all(|v| v.is_finite()) {
            return;
        }
        *depths -= step;
    }
}
