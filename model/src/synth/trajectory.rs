//! Camera paths like a hand-held sensor: a smooth spline through random waypoints in the free
//! floor space at 1-2 m height, looking towards far parts of the room with smoothly changing
//! yaw and pitch, a slow roll and a little tremor. Frames are spaced evenly by arc length.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

use super::noise::SmoothNoise;
use super::room::Room;

/// Lowest and highest camera height (metres).
const HEIGHT_RANGE: (f64, f64) = (1.0, 2.0);
/// Arc-length samples per spline segment, for even frame spacing.
const SAMPLES_PER_SEGMENT: usize = 32;

/// A continuous camera path; [`Trajectory::pose`] gives the camera-to-world pose at a fraction
/// of its length.
#[derive(Debug, Clone)]
pub struct Trajectory {
    positions: Vec<Vector3<f64>>,
    /// (yaw, pitch, 0) at each waypoint, yaw unwrapped so the spline turns the short way.
    angles: Vec<Vector3<f64>>,
    /// Cumulative path length at each arc-length sample.
    lengths: Vec<f64>,
    roll: SmoothNoise,
    tremor_yaw: SmoothNoise,
    tremor_pitch: SmoothNoise,
}

impl Trajectory {
    /// A path through `waypoints` random points of the room's free space.
    pub fn hand_held(room: &Room, waypoints: usize, rng: &mut impl Rng) -> Trajectory {
        let waypoints = waypoints.max(2);
        let mut margin = 0.6;
        let mut best = None;
        for attempt in 0..12 {
            if attempt % 4 == 3 {
                margin *= 0.7;
            }
            let positions = random_waypoints(room, waypoints, margin, rng);
            let trajectory = Trajectory::through(room, positions, rng);
            let worst = trajectory.worst_clearance(room);
            if worst >= 0.3 * margin as f64 {
                return trajectory;
            }
            if best.as_ref().is_none_or(|(clearance, _)| worst > *clearance) {
                best = Some((worst, trajectory));
            }
        }
        best.expect("at least one attempt").1
    }

    fn through(room: &Room, positions: Vec<Vector3<f64>>, rng: &mut impl Rng) -> Trajectory {
        let mut angles: Vec<Vector3<f64>> = Vec::with_capacity(positions.len());
        for position in &positions {
            let (mut yaw, pitch) = look_towards_far_point(room, position, rng);
            if let Some(previous) = angles.last() {
                yaw = previous.x + wrap_angle(yaw - previous.x);
            }
            angles.push(Vector3::new(yaw, pitch, 0.0));
        }
        let mut trajectory = Trajectory {
            positions,
            angles,
            lengths: Vec::new(),
            roll: SmoothNoise::new(rng, 6.0),
            tremor_yaw: SmoothNoise::new(rng, 0.8),
            tremor_pitch: SmoothNoise::new(rng, 0.7),
        };
        let samples = (trajectory.positions.len() - 1) * SAMPLES_PER_SEGMENT;
        let mut length = 0.0;
        let mut previous = trajectory.position_at(0.0);
        trajectory.lengths.push(0.0);
        for k in 1..=samples {
            let point = trajectory.position_at(k as f64 / SAMPLES_PER_SEGMENT as f64);
            length += (point - previous).norm();
            trajectory.lengths.push(length);
            previous = point;
        }
        trajectory
    }

    pub fn length(&self) -> f64 {
        *self.lengths.last().unwrap_or(&0.0)
    }

    /// The camera-to-world pose (x right, y down, z forward) at `fraction` of the path.
    pub fn pose(&self, fraction: f64) -> Isometry3<f64> {
        let distance = fraction.clamp(0.0, 1.0) * self.length();
        let parameter = self.parameter_at(distance);
        let position = self.position_at(parameter);
        let angles = catmull_rom(&self.angles, parameter);
        let yaw = angles.x + 0.04 * self.tremor_yaw.at(distance);
        let pitch = angles.y + 0.03 * self.tremor_pitch.at(distance);
        let roll = 0.15 * self.roll.at(distance);

        let forward = Vector3::new(pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin());
        let right = forward.cross(&Vector3::z()).normalize();
        let down = forward.cross(&right);
        let (right, down) =
            (right * roll.cos() + down * roll.sin(), down * roll.cos() - right * roll.sin());
        let rotation =
            Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
        Isometry3::from_parts(
            Translation3::from(position),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }

    fn position_at(&self, parameter: f64) -> Vector3<f64> {
        catmull_rom(&self.positions, parameter)
    }

    /// The spline parameter at a path distance, by the arc-length table.
    fn parameter_at(&self, distance: f64) -> f64 {
        let k = self
            .lengths
            .partition_point(|&length| length < distance)
            .clamp(1, self.lengths.len() - 1);
        let (l0, l1) = (self.lengths[k - 1], self.lengths[k]);
        let within = if l1 > l0 { (distance - l0) / (l1 - l0) } else { 0.0 };
        (k as f64 - 1.0 + within) / SAMPLES_PER_SEGMENT as f64
    }

    /// The smallest floor clearance and ceiling/floor distance along the path.
    fn worst_clearance(&self, room: &Room) -> f64 {
        let segments = self.positions.len() - 1;
        (0..=segments * SAMPLES_PER_SEGMENT)
            .map(|k| {
                let p = self.position_at(k as f64 / SAMPLES_PER_SEGMENT as f64);
                let vertical = (p.z - 0.5).min(room.shell.size.z as f64 - 0.3 - p.z);
                (room.clearance(p.x as f32, p.y as f32) as f64).min(vertical)
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Waypoints with at least `margin` floor clearance, each reachable from the last in a
/// straight line that keeps most of that clearance.
fn random_waypoints(
    room: &Room,
    count: usize,
    margin: f32,
    rng: &mut impl Rng,
) -> Vec<Vector3<f64>> {
    let size = room.shell.size;
    let mut points: Vec<Vector3<f64>> = Vec::with_capacity(count);
    let mut tries = 0;
    while points.len() < count {
        tries += 1;
        let (x, y) = (rng.random_range(0.0..size.x), rng.random_range(0.0..size.y));
        let z = rng.random_range(HEIGHT_RANGE.0..HEIGHT_RANGE.1);
        let candidate = Vector3::new(x as f64, y as f64, z);
        // After many failures take the best we can get rather than loop forever.
        let strict = tries < 2000;
        if strict && room.clearance(x, y) < margin {
            continue;
        }
        if let Some(last) = points.last() {
            let distance = (candidate - last).xy().norm();
            let straight_is_free = (0..=20).all(|k| {
                let p = last + (candidate - last) * (k as f64 / 20.0);
                room.clearance(p.x as f32, p.y as f32) >= 0.8 * margin
            });
            if strict && (distance < 1.0 || !straight_is_free) {
                continue;
            }
        }
        points.push(candidate);
        tries = 0;
    }
    points
}

/// Yaw and pitch towards the farthest of a few random points of the room, so the camera sees
/// a good part of it rather than the nearest wall.
fn look_towards_far_point(room: &Room, from: &Vector3<f64>, rng: &mut impl Rng) -> (f64, f64) {
    let size = room.shell.size;
    let target = (0..3)
        .map(|_| {
            Vector3::new(
                rng.random_range(0.2..size.x - 0.2) as f64,
                rng.random_range(0.2..size.y - 0.2) as f64,
                rng.random_range(0.3..1.8),
            )
        })
        .max_by(|a, b| (a - from).norm().total_cmp(&(b - from).norm()))
        .expect("three candidates");
    let to = target - from;
    (to.y.atan2(to.x), to.z.atan2(to.xy().norm()))
}

fn wrap_angle(angle: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    angle - tau * (angle / tau).round()
}

/// Uniform Catmull-Rom interpolation through `points` at `parameter` in [0, len - 1].
fn catmull_rom(points: &[Vector3<f64>], parameter: f64) -> Vector3<f64> {
    let last = points.len() - 1;
    let segment = (parameter.floor() as usize).min(last - 1);
    let t = parameter - segment as f64;
    let p0 = points[segment.saturating_sub(1)];
    let p1 = points[segment];
    let p2 = points[segment + 1];
    let p3 = points[(segment + 2).min(last)];
    let (t2, t3) = (t * t, t * t * t);
    0.5 * (2.0 * p1
        + (p2 - p0) * t
        + (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) * t2
        + (3.0 * p1 - p0 - 3.0 * p2 + p3) * t3)
}
