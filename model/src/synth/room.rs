//! Seeded room generation: a shell of several metres, furniture against the walls (cabinets,
//! shelves with boxes on them) and standing free (tables, crates, bins, pillars), and posters
//! on the walls. Each seed gives a different room.

use rand::Rng;

use super::geometry::{Cylinder, OrientedBox, Shape, Shell, Solid, Vec3};
use super::texture::{Material, Pattern, Role};

/// A generated room: geometry, materials, and the free floor space the camera may move in.
#[derive(Debug, Clone)]
pub struct Room {
    pub shell: Shell,
    /// Materials of the shell faces, in [`Shell::exit`] face order.
    pub shell_materials: [u16; 6],
    pub solids: Vec<Solid>,
    pub materials: Vec<Material>,
}

/// A floor rectangle already taken, for placing furniture without overlap.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    min: [f32; 2],
    max: [f32; 2],
}

impl Footprint {
    fn overlaps(&self, other: &Footprint, gap: f32) -> bool {
        (0..2).all(|k| self.min[k] < other.max[k] + gap && other.min[k] < self.max[k] + gap)
    }
}

/// Builds a room piece by piece, keeping furniture footprints apart.
struct Builder<'r, R: Rng> {
    rng: &'r mut R,
    size: Vec3,
    solids: Vec<Solid>,
    materials: Vec<Material>,
    taken: Vec<Footprint>,
}

impl Room {
    pub fn generate(rng: &mut impl Rng) -> Room {
        let size = Vec3::new(
            rng.random_range(4.0..8.0),
            rng.random_range(3.0..7.0),
            rng.random_range(2.5..3.2),
        );
        let mut builder =
            Builder { rng, size, solids: Vec::new(), materials: Vec::new(), taken: Vec::new() };
        let walls: [u16; 4] = std::array::from_fn(|wall| {
            // The first wall is always textured so no room is entirely texture-poor.
            let material = loop {
                let material = Material::random(builder.rng, Role::Wall);
                if wall > 0 || !matches!(material.pattern, Pattern::Plain) {
                    break material;
                }
            };
            builder.add_material(material)
        });
        let floor = builder.new_material(Role::Floor);
        let ceiling = builder.new_material(Role::Ceiling);

        for _ in 0..builder.rng.random_range(3..=6) {
            builder.place_against_wall();
        }
        for _ in 0..builder.rng.random_range(2..=4) {
            builder.place_free_standing();
        }
        for _ in 0..builder.rng.random_range(3..=6) {
            builder.hang_poster();
        }
        Room {
            shell: Shell { size },
            shell_materials: [walls[0], walls[1], walls[2], walls[3], floor, ceiling],
            solids: builder.solids,
            materials: builder.materials,
        }
    }

    /// Distance in the floor plane from (x, y) to the nearest wall or piece of furniture.
    pub fn clearance(&self, x: f32, y: f32) -> f32 {
        let size = self.shell.size;
        let walls = x.min(size.x - x).min(y).min(size.y - y);
        self.solids.iter().map(|solid| solid.shape.footprint_distance(x, y)).fold(walls, f32::min)
    }
}

impl<R: Rng> Builder<'_, R> {
    fn add_material(&mut self, material: Material) -> u16 {
        self.materials.push(material);
        (self.materials.len() - 1) as u16
    }

    fn new_material(&mut self, role: Role) -> u16 {
        let material = Material::random(self.rng, role);
        self.add_material(material)
    }

    /// Reserves a footprint unless it overlaps one already taken.
    fn reserve(&mut self, footprint: Footprint) -> bool {
        let inside = footprint.min[0] >= 0.0
            && footprint.min[1] >= 0.0
            && footprint.max[0] <= self.size.x
            && footprint.max[1] <= self.size.y;
        if !inside || self.taken.iter().any(|other| other.overlaps(&footprint, 0.1)) {
            return false;
        }
        self.taken.push(footprint);
        true
    }

    fn add(&mut self, shape: Shape, material: u16) {
        self.solids.push(Solid { shape, material });
    }

    /// An axis-aligned box from its lower and upper corners.
    fn add_block(&mut self, min: Vec3, max: Vec3, material: u16) {
        let shape = OrientedBox::new((min + max) / 2.0, (max - min) / 2.0, 0.0);
        self.add(Shape::Box(shape), material);
    }

    /// A cabinet or a shelf with its back to a random wall.
    fn place_against_wall(&mut self) {
        let frame = WallFrame::random(self.rng, self.size);
        let width = self.rng.random_range(0.6..1.8f32).min(frame.length - 0.2);
        let depth = self.rng.random_range(0.3..0.6);
        let height = self.rng.random_range(0.5..2.2f32).min(self.size.z - 0.3);
        let start = self.rng.random_range(0.05..(frame.length - width - 0.05).max(0.06));
        let (min, max) = (frame.point(start, 0.0, 0.0), frame.point(start + width, depth, height));
        let (min, max) = (min.inf(&max), min.sup(&max));
        if !self.reserve(Footprint { min: [min.x, min.y], max: [max.x, max.y] }) {
            return;
        }
        let material = self.new_material(Role::Furniture);
        if self.rng.random_bool(0.5) {
            self.add_block(min, max, material);
            return;
        }
        // A shelf: two sides, a back, boards, and boxes standing on the boards.
        let thickness = 0.02;
        let block = |a0: f32, n0: f32, z0: f32, a1: f32, n1: f32, z1: f32| {
            let (p, q) = (frame.point(start + a0, n0, z0), frame.point(start + a1, n1, z1));
            (p.inf(&q), p.sup(&q))
        };
        let parts = [
            block(0.0, 0.0, 0.0, thickness, depth, height),
            block(width - thickness, 0.0, 0.0, width, depth, height),
            block(0.0, 0.0, 0.0, width, thickness, height),
        ];
        for (min, max) in parts {
            self.add_block(min, max, material);
        }
        let boards = self.rng.random_range(2..=5);
        for level in 0..boards {
            let z = level as f32 * height / boards as f32;
            let (min, max) = block(0.0, 0.0, z, width, depth, z + thickness);
            self.add_block(min, max, material);
            let mut along = thickness;
            while along < width - 0.15 && z + 0.2 < height {
                let item = self.rng.random_range(0.05..0.3f32).min(width - thickness - along);
                let tall = self.rng.random_range(0.1..(height / boards as f32 - 0.03).max(0.11));
                if self.rng.random_bool(0.7) {
                    let role =
                        if self.rng.random_bool(0.5) { Role::Poster } else { Role::Furniture };
                    let item_material = self.new_material(role);
                    let inset = self.rng.random_range(0.0..0.1);
                    let (min, max) = block(
                        along,
                        thickness,
                        z + thickness,
                        along + item,
                        depth - inset,
                        z + thickness + tall,
                    );
                    self.add_block(min, max, item_material);
                }
                along += item + self.rng.random_range(0.0..0.1);
            }
        }
    }

    /// A table (with perhaps something on it), a crate, a bin or a pillar.
    fn place_free_standing(&mut self) {
        let size = self.size;
        let (x, y) =
            (self.rng.random_range(0.4..size.x - 0.4), self.rng.random_range(0.4..size.y - 0.4));
        let yaw = if self.rng.random_bool(0.5) {
            0.0
        } else {
            self.rng.random_range(0.0..std::f32::consts::PI)
        };
        let material = self.new_material(Role::Furniture);
        match self.rng.random_range(0..4) {
            0 | 1 => {
                let (hx, hy) =
                    (self.rng.random_range(0.4..0.8f32), self.rng.random_range(0.3..0.5f32));
                let reach = hx.hypot(hy);
                if !self
                    .reserve(Footprint { min: [x - reach, y - reach], max: [x + reach, y + reach] })
                {
                    return;
                }
                let height = self.rng.random_range(0.7..0.78);
                let top = OrientedBox::new(
                    Vec3::new(x, y, height - 0.015),
                    Vec3::new(hx, hy, 0.015),
                    yaw,
                );
                self.add(Shape::Box(top), material);
                let (cos, sin) = (yaw.cos(), yaw.sin());
                for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
                    let (lx, ly) = (sx * (hx - 0.06), sy * (hy - 0.06));
                    let leg_centre = Vec3::new(
                        x + cos * lx - sin * ly,
                        y + sin * lx + cos * ly,
                        (height - 0.03) / 2.0,
                    );
                    let leg = OrientedBox::new(
                        leg_centre,
                        Vec3::new(0.025, 0.025, (height - 0.03) / 2.0),
                        yaw,
                    );
                    self.add(Shape::Box(leg), material);
                }
                if self.rng.random_bool(0.6) {
                    let thing = self.new_material(Role::Furniture);
                    let radius = self.rng.random_range(0.04..0.15);
                    let tall = self.rng.random_range(0.08..0.4);
                    let cylinder = Cylinder { x, y, radius, bottom: height, top: height + tall };
                    self.add(Shape::Cylinder(cylinder), thing);
                }
            }
            2 => {
                let half = Vec3::new(
                    self.rng.random_range(0.15..0.4),
                    self.rng.random_range(0.15..0.4),
                    self.rng.random_range(0.15..0.45),
                );
                let reach = half.x.hypot(half.y);
                if !self
                    .reserve(Footprint { min: [x - reach, y - reach], max: [x + reach, y + reach] })
                {
                    return;
                }
                let crate_box = OrientedBox::new(Vec3::new(x, y, half.z), half, yaw);
                self.add(Shape::Box(crate_box), material);
            }
            _ => {
                let radius = self.rng.random_range(0.1..0.35);
                if !self.reserve(Footprint {
                    min: [x - radius, y - radius],
                    max: [x + radius, y + radius],
                }) {
                    return;
                }
                let top = if self.rng.random_bool(0.2) {
                    size.z
                } else {
                    self.rng.random_range(0.3..1.2)
                };
                self.add(Shape::Cylinder(Cylinder { x, y, radius, bottom: 0.0, top }), material);
            }
        }
    }

    /// A thin textured panel just in front of a wall.
    fn hang_poster(&mut self) {
        let frame = WallFrame::random(self.rng, self.size);
        let width = self.rng.random_range(0.3..1.2f32).min(frame.length - 0.2);
        let height = self.rng.random_range(0.3..1.0);
        let start = self.rng.random_range(0.05..(frame.length - width - 0.05).max(0.06));
        let bottom = self.rng.random_range(0.6..(self.size.z - height - 0.2).max(0.61));
        let (p, q) =
            (frame.point(start, 0.002, bottom), frame.point(start + width, 0.012, bottom + height));
        let material = self.new_material(Role::Poster);
        self.add_block(p.inf(&q), p.sup(&q), material);
    }
}

/// Coordinates along a wall: `along` metres from one end, `out` metres into the room.
#[derive(Debug, Clone, Copy)]
struct WallFrame {
    origin: Vec3,
    along: Vec3,
    out: Vec3,
    length: f32,
}

impl WallFrame {
    fn random(rng: &mut impl Rng, size: Vec3) -> WallFrame {
        let x = Vec3::x();
        let y = Vec3::y();
        match rng.random_range(0..4) {
            0 => WallFrame { origin: Vec3::zeros(), along: y, out: x, length: size.y },
            1 => {
                WallFrame { origin: Vec3::new(size.x, 0.0, 0.0), along: y, out: -x, length: size.y }
            }
            2 => WallFrame { origin: Vec3::zeros(), along: x, out: y, length: size.x },
            _ => {
                WallFrame { origin: Vec3::new(0.0, size.y, 0.0), along: x, out: -y, length: size.x }
            }
        }
    }

    fn point(&self, along: f32, out: f32, z: f32) -> Vec3 {
        self.origin + self.along * along + self.out * out + Vec3::z() * z
    }
}
