//! Analytic ray-primitive intersection for the few shapes a room is made of: the room's own
//! shell (seen from inside), boxes turned about the vertical axis, and vertical cylinders.
//! A handful of primitives per room makes closed-form tests far cheaper than any mesh.
//!
//! The world is z-up with the floor at z = 0. Surface coordinates (s, t) are metres on the
//! surface, a fixed function of the world point, for the textures.

use nalgebra::Vector3;

pub type Vec3 = Vector3<f32>;

/// Hits closer than this are ignored, so a ray never hits the surface it starts on.
const EPSILON: f32 = 1e-4;

/// A ray whose direction is scaled so that its camera-space z component is 1: the ray
/// parameter of a hit is then the depth along the optical axis, which is what a depth camera
/// measures.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
    /// Componentwise `1 / dir`, computed once per ray for the axis-aligned boxes.
    pub inverse_dir: Vec3,
}

impl Ray {
    pub fn new(origin: Vec3, dir: Vec3) -> Ray {
        Ray { origin, dir, inverse_dir: Vec3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z) }
    }
}

/// What shading needs at a hit point.
#[derive(Debug, Clone, Copy)]
pub struct Surface {
    pub normal: Vec3,
    pub s: f32,
    pub t: f32,
}

/// The inside of an axis-aligned box from the origin to `size`: walls, floor and ceiling.
#[derive(Debug, Clone, Copy)]
pub struct Shell {
    pub size: Vec3,
}

impl Shell {
    /// Where a ray starting inside leaves the room, and through which face
    /// (0/1: x = 0 / x = size.x, 2/3: y, 4: floor, 5: ceiling).
    #[inline]
    pub fn exit(&self, ray: &Ray) -> (f32, u8) {
        let mut best = (f32::INFINITY, 0);
        for axis in 0..3 {
            let d = ray.dir[axis];
            if d == 0.0 {
                continue;
            }
            let (wall, face) =
                if d > 0.0 { (self.size[axis], 2 * axis + 1) } else { (0.0, 2 * axis) };
            let t = (wall - ray.origin[axis]) * ray.inverse_dir[axis];
            if t < best.0 {
                best = (t, face as u8);
            }
        }
        best
    }

    pub fn surface(&self, p: Vec3, face: u8) -> Surface {
        let axis = (face / 2) as usize;
        let mut normal = Vec3::zeros();
        normal[axis] = if face.is_multiple_of(2) { 1.0 } else { -1.0 };
        let (s, t) = match axis {
            0 => (p.y, p.z),
            1 => (p.x, p.z),
            _ => (p.x, p.y),
        };
        Surface { normal, s, t }
    }
}

/// A box turned by a yaw angle about the vertical axis through its centre.
#[derive(Debug, Clone, Copy)]
pub struct OrientedBox {
    pub centre: Vec3,
    pub half: Vec3,
    cos: f32,
    sin: f32,
    /// Most furniture stands square to the walls; such boxes skip the ray's rotation.
    axis_aligned: bool,
}

impl OrientedBox {
    pub fn new(centre: Vec3, half: Vec3, yaw: f32) -> Self {
        OrientedBox { centre, half, cos: yaw.cos(), sin: yaw.sin(), axis_aligned: yaw == 0.0 }
    }

    #[inline]
    fn local_of(&self, v: Vec3) -> Vec3 {
        Vec3::new(self.cos * v.x + self.sin * v.y, -self.sin * v.x + self.cos * v.y, v.z)
    }

    #[inline]
    fn world_of(&self, v: Vec3) -> Vec3 {
        Vec3::new(self.cos * v.x - self.sin * v.y, self.sin * v.x + self.cos * v.y, v.z)
    }

    /// The entry distance and face (2 * axis + 1 for the positive side) of a ray from outside;
    /// `None` if it misses or starts inside.
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<(f32, u8)> {
        let (origin, dir, inverse_dir) = if self.axis_aligned {
            (ray.origin - self.centre, ray.dir, ray.inverse_dir)
        } else {
            let dir = self.local_of(ray.dir);
            (
                self.local_of(ray.origin - self.centre),
                dir,
                Vec3::new(1.0 / dir.x, 1.0 / dir.y, 1.0 / dir.z),
            )
        };
        let (mut enter, mut exit, mut face) = (f32::NEG_INFINITY, f32::INFINITY, 0u8);
        for axis in 0..3 {
            let inverse = inverse_dir[axis];
            let t1 = (-self.half[axis] - origin[axis]) * inverse;
            let t2 = (self.half[axis] - origin[axis]) * inverse;
            let (near, far) = if t1 < t2 { (t1, t2) } else { (t2, t1) };
            if near > enter {
                enter = near;
                face = 2 * axis as u8 + u8::from(dir[axis] < 0.0);
            }
            exit = exit.min(far);
        }
        (enter <= exit && enter > EPSILON).then_some((enter, face))
    }

    pub fn surface(&self, p: Vec3, face: u8) -> Surface {
        let axis = (face / 2) as usize;
        let mut local_normal = Vec3::zeros();
        local_normal[axis] = if face % 2 == 1 { 1.0 } else { -1.0 };
        let local = self.local_of(p - self.centre) + self.centre;
        let (s, t) = match axis {
            0 => (local.y, local.z),
            1 => (local.x, local.z),
            _ => (local.x, local.y),
        };
        Surface { normal: self.world_of(local_normal), s, t }
    }

    pub fn corners(&self) -> [Vec3; 8] {
        std::array::from_fn(|i| {
            let sign = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
            let local =
                Vec3::new(sign(1) * self.half.x, sign(2) * self.half.y, sign(4) * self.half.z);
            self.centre + self.world_of(local)
        })
    }

    /// Distance in the floor plane from (x, y) to the box's footprint (0 inside).
    pub fn footprint_distance(&self, x: f32, y: f32) -> f32 {
        let local = self.local_of(Vec3::new(x - self.centre.x, y - self.centre.y, 0.0));
        let dx = (local.x.abs() - self.half.x).max(0.0);
        let dy = (local.y.abs() - self.half.y).max(0.0);
        dx.hypot(dy)
    }
}

/// An upright capped cylinder.
#[derive(Debug, Clone, Copy)]
pub struct Cylinder {
    pub x: f32,
    pub y: f32,
    pub radius: f32,
    pub bottom: f32,
    pub top: f32,
}

impl Cylinder {
    /// Faces: 0 side, 1 bottom cap, 2 top cap.
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<(f32, u8)> {
        let (ox, oy, oz) = (ray.origin.x - self.x, ray.origin.y - self.y, ray.origin.z);
        let (dx, dy, dz) = (ray.dir.x, ray.dir.y, ray.dir.z);
        let c = ox * ox + oy * oy - self.radius * self.radius;
        if c > 0.0 {
            // Outside the infinite cylinder: a ray that misses it misses the caps too, and one
            // that enters it at a height within the cylinder hits the side first.
            let a = dx * dx + dy * dy;
            let b = ox * dx + oy * dy;
            let discriminant = b * b - a * c;
            if a == 0.0 || discriminant < 0.0 {
                return None;
            }
            let t = (-b - discriminant.sqrt()) / a;
            if t <= EPSILON {
                return None;
            }
            let z = oz + t * dz;
            if z >= self.bottom && z <= self.top {
                return Some((t, 0));
            }
        }
        let (cap, face) = if oz > self.top {
            (self.top, 2)
        } else if oz < self.bottom {
            (self.bottom, 1)
        } else {
            return None;
        };
        let t = (cap - oz) / dz;
        if !(t > EPSILON && t.is_finite()) {
            return None;
        }
        let (x, y) = (ox + t * dx, oy + t * dy);
        (x * x + y * y <= self.radius * self.radius).then_some((t, face))
    }

    pub fn surface(&self, p: Vec3, face: u8) -> Surface {
        match face {
            0 => {
                let (rx, ry) = (p.x - self.x, p.y - self.y);
                let normal = Vec3::new(rx, ry, 0.0) / self.radius;
                Surface { normal, s: ry.atan2(rx) * self.radius, t: p.z }
            }
            1 => Surface { normal: Vec3::new(0.0, 0.0, -1.0), s: p.x, t: p.y },
            _ => Surface { normal: Vec3::new(0.0, 0.0, 1.0), s: p.x, t: p.y },
        }
    }

    pub fn corners(&self) -> [Vec3; 8] {
        std::array::from_fn(|i| {
            let sign = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
            let z = if i & 4 == 0 { self.bottom } else { self.top };
            Vec3::new(self.x + sign(1) * self.radius, self.y + sign(2) * self.radius, z)
        })
    }

    pub fn footprint_distance(&self, x: f32, y: f32) -> f32 {
        ((x - self.x).hypot(y - self.y) - self.radius).max(0.0)
    }
}

/// One piece of furniture (or a poster) with its material index.
#[derive(Debug, Clone, Copy)]
pub struct Solid {
    pub shape: Shape,
    pub material: u16,
}

#[derive(Debug, Clone, Copy)]
pub enum Shape {
    Box(OrientedBox),
    Cylinder(Cylinder),
}

impl Shape {
    #[inline]
    pub fn intersect(&self, ray: &Ray) -> Option<(f32, u8)> {
        match self {
            Shape::Box(b) => b.intersect(ray),
            Shape::Cylinder(c) => c.intersect(ray),
        }
    }

    pub fn surface(&self, p: Vec3, face: u8) -> Surface {
        match self {
            Shape::Box(b) => b.surface(p, face),
            Shape::Cylinder(c) => c.surface(p, face),
        }
    }

    /// Corners of a box that bounds the shape, for screen-space culling.
    pub fn bounding_corners(&self) -> [Vec3; 8] {
        match self {
            Shape::Box(b) => b.corners(),
            Shape::Cylinder(c) => c.corners(),
        }
    }

    pub fn footprint_distance(&self, x: f32, y: f32) -> f32 {
        match self {
            Shape::Box(b) => b.footprint_distance(x, y),
            Shape::Cylinder(c) => c.footprint_distance(x, y),
        }
    }
}
