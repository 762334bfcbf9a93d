//! The ray caster: one primary ray per pixel, rows in parallel.
//!
//! Per frame, every solid's bounding box is projected to a screen rectangle with its nearest
//! possible depth, and the list is sorted near to far. Per row only the solids whose rectangle
//! covers the row are tested, and a pixel stops as soon as the next solid cannot be nearer than
//! its current hit. With rays scaled to unit camera z, the ray parameter of a hit is its depth.
//!
//! Pixel index (x, y) is the continuous image point (x, y), as in DSAC*'s ground truth: the
//! ray of pixel x passes through (x - cx) / fx.

use nalgebra::{Isometry3, Matrix3};
use rayon::prelude::*;

use super::geometry::{Ray, Vec3};
use super::lighting::Lighting;
use super::room::Room;
use crate::camera::Intrinsics;

/// Nearest depth (metres) at which a solid is projected; anything nearer is treated as
/// covering the whole screen.
const NEAR: f32 = 0.02;

/// A pinhole camera with its image size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub width: usize,
    pub height: usize,
}

/// Exact colour and depth of one view.
#[derive(Debug, Clone)]
pub struct Rendering {
    pub width: usize,
    pub height: usize,
    /// Interleaved 8-bit RGB, row-major.
    pub rgb: Vec<u8>,
    /// Depth along the optical axis in metres, row-major.
    pub depth: Vec<f32>,
}

/// A solid's screen rectangle (pixels, inclusive) and the nearest depth it can have.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    solid: usize,
    nearest: f32,
    u: [f32; 2],
    v: [f32; 2],
}

/// What a pixel's ray hit first.
#[derive(Debug, Clone, Copy)]
enum Hit {
    Shell(u8),
    Solid(usize, u8),
}

pub fn render(
    room: &Room,
    lighting: &Lighting,
    camera: &Camera,
    pose: &Isometry3<f64>,
) -> Rendering {
    let (width, height) = (camera.width, camera.height);
    let rotation: Matrix3<f32> = pose.rotation.to_rotation_matrix().matrix().cast();
    let origin: Vec3 = pose.translation.vector.cast();
    let candidates = cull(room, camera, pose);
    let k = camera.intrinsics;
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    let right: Vec3 = rotation.column(0).into();

    let mut rgb = vec![0u8; width * height * 3];
    let mut depth = vec![0f32; width * height];
    rgb.par_chunks_mut(width * 3).zip(depth.par_chunks_mut(width)).enumerate().for_each(
        |(y, (rgb_row, depth_row))| {
            let row_y = y as f32;
            let row: Vec<Candidate> =
                candidates.iter().filter(|c| c.v[0] <= row_y && row_y <= c.v[1]).copied().collect();
            let row_dir: Vec3 = rotation.column(1) * ((row_y - cy) / fy) + rotation.column(2);
            for x in 0..width {
                let column_x = x as f32;
                let ray = Ray::new(origin, row_dir + right * ((column_x - cx) / fx));
                let (mut nearest, face) = room.shell.exit(&ray);
                let mut hit = Hit::Shell(face);
                for candidate in &row {
                    if candidate.nearest >= nearest {
                        break;
                    }
                    if column_x < candidate.u[0] || column_x > candidate.u[1] {
                        continue;
                    }
                    if let Some((t, face)) = room.solids[candidate.solid].shape.intersect(&ray)
                        && t < nearest
                    {
                        nearest = t;
                        hit = Hit::Solid(candidate.solid, face);
                    }
                }
                let point = ray.origin + ray.dir * nearest;
                let (surface, material) = match hit {
                    Hit::Shell(face) => {
                        (room.shell.surface(point, face), room.shell_materials[face as usize])
                    }
                    Hit::Solid(index, face) => {
                        let solid = &room.solids[index];
                        (solid.shape.surface(point, face), solid.material)
                    }
                };
                let albedo = room.materials[material as usize].albedo(surface.s, surface.t);
                let radiance = lighting.shade(point, surface.normal, albedo);
                for channel in 0..3 {
                    // A gamma of 2 (a square root) is close to sRGB and much cheaper than powf.
                    rgb_row[3 * x + channel] =
                        (radiance[channel].clamp(0.0, 1.0).sqrt() * 255.0 + 0.5) as u8;
                }
                depth_row[x] = nearest;
            }
        },
    );
    Rendering { width, height, rgb, depth }
}

/// The mean colour of several renderings of one frame, for motion blur.
pub fn average_colour(renderings: &[Rendering]) -> Vec<u8> {
    let count = renderings.len() as u32;
    (0..renderings[0].rgb.len())
        .into_par_iter()
        .map(|i| {
            let sum: u32 = renderings.iter().map(|r| r.rgb[i] as u32).sum();
            ((sum + count / 2) / count) as u8
        })
        .collect()
}

/// Screen rectangles of the solids in view, near to far.
fn cull(room: &Room, camera: &Camera, pose: &Isometry3<f64>) -> Vec<Candidate> {
    let world_to_camera = pose.inverse().cast::<f32>();
    let k = camera.intrinsics;
    let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
    let screen = ([-1.0, camera.width as f32], [-1.0, camera.height as f32]);
    let mut candidates: Vec<Candidate> = room
        .solids
        .iter()
        .enumerate()
        .filter_map(|(solid, s)| {
            let corners = s
                .shape
                .bounding_corners()
                .map(|corner| world_to_camera.transform_point(&corner.into()));
            let nearest = corners.iter().map(|p| p.z).fold(f32::INFINITY, f32::min);
            let farthest = corners.iter().map(|p| p.z).fold(f32::NEG_INFINITY, f32::max);
            if farthest < NEAR {
                return None;
            }
            if nearest < NEAR {
                return Some(Candidate { solid, nearest: 0.0, u: screen.0, v: screen.1 });
            }
            let (mut u, mut v) =
                ([f32::INFINITY, f32::NEG_INFINITY], [f32::INFINITY, f32::NEG_INFINITY]);
            for p in &corners {
                let (pu, pv) = (fx * p.x / p.z + cx, fy * p.y / p.z + cy);
                u = [u[0].min(pu - 1.0), u[1].max(pu + 1.0)];
                v = [v[0].min(pv - 1.0), v[1].max(pv + 1.0)];
            }
            let visible = u[1] >= screen.0[0]
                && u[0] <= screen.0[1]
                && v[1] >= screen.1[0]
                && v[0] <= screen.1[1];
            visible.then_some(Candidate { solid, nearest, u, v })
        })
        .collect();
    candidates.sort_by(|a, b| a.nearest.total_cmp(&b.nearest));
    candidates
}
