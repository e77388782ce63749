//! Vehicle trajectories: a route along the streets with rounded corners, driven in the right lane
//! with a per-sequence speed and lateral offset, small lane wander, and roll/pitch jitter (real
//! drives are never perfectly level, and lidar odometry stalls on motion that is).

use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use relockit_core::pose::{Pose, from_translation_ypr};

use crate::config::{MotionConfig, RouteConfig};
use crate::town::Town;
use crate::{GenError, Result};

/// A piece of the route's centre line.
#[derive(Clone, Debug)]
enum Piece {
    Line {
        a: Vector2<f64>,
        dir: Vector2<f64>,
        len: f64,
    },
    /// Arc around `center` with radius `r`, from angle `start` turning by `sweep` (signed).
    Arc {
        center: Vector2<f64>,
        r: f64,
        start: f64,
        sweep: f64,
    },
}

impl Piece {
    fn len(&self) -> f64 {
        match self {
            Piece::Line { len, .. } => *len,
            Piece::Arc { r, sweep, .. } => r * sweep.abs(),
        }
    }

    /// Position and heading (radians) at distance `s` into the piece.
    fn eval(&self, s: f64) -> (Vector2<f64>, f64) {
        match self {
            Piece::Line { a, dir, .. } => (a + dir * s, dir.y.atan2(dir.x)),
            Piece::Arc {
                center,
                r,
                start,
                sweep,
            } => {
                let ang = start + sweep.signum() * s / r;
                let p = center + Vector2::new(ang.cos(), ang.sin()) * *r;
                (p, ang + sweep.signum() * std::f64::consts::FRAC_PI_2)
            }
        }
    }
}

/// The centre line of a route: straight streets joined by circular arcs.
#[derive(Clone, Debug)]
pub struct RoutePath {
    pieces: Vec<Piece>,
    start: f64,
    length: f64,
}

impl RoutePath {
    /// Builds the path through the route's intersections; corners are rounded with `radius`.
    pub fn new(route: &RouteConfig, town: &Town, radius: f64) -> Result<RoutePath> {
        let pts: Vec<Vector2<f64>> = route
            .waypoints
            .iter()
            .map(|w| Vector2::from(town.intersection(*w)))
            .collect();
        let mut pieces = Vec::new();
        let mut cursor = pts[0];
        for k in 1..pts.len() {
            let dir_in = (pts[k] - pts[k - 1]).normalize();
            let end = if k + 1 < pts.len() {
                let dir_out = (pts[k + 1] - pts[k]).normalize();
                let cross = dir_in.perp(&dir_out);
                if dir_in.dot(&dir_out) < -0.5 {
                    return Err(GenError::Other(format!(
                        "route {:?} turns back on itself at waypoint {:?}",
                        route.name, route.waypoints[k]
                    )));
                }
                if cross.abs() < 1e-9 {
                    None
                } else {
                    Some((dir_out, cross.signum()))
                }
            } else {
                None
            };
            match end {
                None => {
                    let len = (pts[k] - cursor).norm();
                    pieces.push(Piece::Line {
                        a: cursor,
                        dir: dir_in,
                        len,
                    });
                    cursor = pts[k];
                }
                Some((dir_out, turn)) => {
                    let t_in = pts[k] - dir_in * radius;
                    let len = (t_in - cursor).norm();
                    if (t_in - cursor).dot(&dir_in) < 0.0 {
                        return Err(GenError::Other(format!(
                            "route {:?}: the street before waypoint {:?} is shorter than the turn radius",
                            route.name, route.waypoints[k]
                        )));
                    }
                    pieces.push(Piece::Line {
                        a: cursor,
                        dir: dir_in,
                        len,
                    });
                    // Left turn (turn > 0): the centre is to the left of the incoming direction.
                    let left = Vector2::new(-dir_in.y, dir_in.x);
                    let center = t_in + left * turn * radius;
                    let start = (t_in - center).y.atan2((t_in - center).x);
                    pieces.push(Piece::Arc {
                        center,
                        r: radius,
                        start,
                        sweep: turn * std::f64::consts::FRAC_PI_2,
                    });
                    cursor = pts[k] + dir_out * radius;
                }
            }
        }
        let total: f64 = pieces.iter().map(Piece::len).sum();
        let length = if route.length_m > 0.0 {
            route.length_m
        } else {
            total - route.start_m
        };
        if route.start_m + length > total + 1e-9 || length <= 0.0 {
            return Err(GenError::Other(format!(
                "route {:?}: start_m + length_m = {:.1} m exceeds the waypoint path ({total:.1} m)",
                route.name,
                route.start_m + length
            )));
        }
        Ok(RoutePath {
            pieces,
            start: route.start_m,
            length,
        })
    }

    /// Route length in metres.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// Centre-line position and heading at route distance `s` (0..=length).
    pub fn eval(&self, s: f64) -> (Vector2<f64>, f64) {
        let mut s = (s + self.start).max(0.0);
        for p in &self.pieces {
            if s <= p.len() {
                return p.eval(s);
            }
            s -= p.len();
        }
        let last = &self.pieces[self.pieces.len() - 1];
        last.eval(last.len())
    }
}

/// How one sequence drives a route.
#[derive(Clone, Debug)]
pub struct Drive {
    pub speed: f64,
    /// The constant lateral offset (`motion.lateral_period_m = 0`).
    pub lateral: f64,
    /// The phase of the lateral sweep (`motion.lateral_period_m > 0`).
    pub lateral_phase: f64,
    wander_phase: f64,
    jitter: [(f64, f64, f64); 4],
}

impl Drive {
    /// Draws a drive from `motion`'s ranges with `seed`.
    pub fn sample(motion: &MotionConfig, seed: u64) -> Drive {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut range = |r: [f64; 2]| {
            if r[1] > r[0] {
                rng.random_range(r[0]..=r[1])
            } else {
                r[0]
            }
        };
        let speed = range(motion.speed_mps);
        let lateral = range(motion.lateral_offset_m);
        let lateral_phase =
            ChaCha8Rng::seed_from_u64(seed ^ 0x1a7e).random_range(0.0..std::f64::consts::TAU);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x51de);
        let wander_phase = rng.random_range(0.0..std::f64::consts::TAU);
        let jitter = [(); 4].map(|_| {
            (
                rng.random_range(0.25..1.6),
                rng.random_range(0.0..std::f64::consts::TAU),
                rng.random_range(0.6..1.0),
            )
        });
        Drive {
            speed,
            lateral,
            lateral_phase,
            wander_phase,
            jitter,
        }
    }
}

impl Drive {
    /// The offset from the lane centre at arc length `s` (sweep and wander) and its derivative
    /// along the route.
    pub fn offset_at(&self, motion: &MotionConfig, s: f64) -> (f64, f64) {
        let (mut o, mut d) = (self.lateral, 0.0);
        if motion.lateral_period_m > 0.0 {
            let [lo, hi] = motion.lateral_offset_m;
            let k = std::f64::consts::TAU / motion.lateral_period_m;
            let (mid, half) = (0.5 * (lo + hi), 0.5 * (hi - lo));
            o = mid + half * (k * s + self.lateral_phase).sin();
            d = half * k * (k * s + self.lateral_phase).cos();
        }
        let a = s / 23.0 + self.wander_phase;
        (
            o + motion.wander_m * a.sin(),
            d + motion.wander_m / 23.0 * a.cos(),
        )
    }
}

/// Number of frames of a drive along `path` at `fps` (capped by `motion.max_frames`).
pub fn drive_frames(path: &RoutePath, drive: &Drive, motion: &MotionConfig, fps: f64) -> usize {
    let n = (path.length() / (drive.speed / fps)).floor() as usize + 1;
    if motion.max_frames > 0 {
        n.min(motion.max_frames)
    } else {
        n
    }
}

/// `world_from_vehicle` at time `t` (seconds from the start) of a drive along `path`.
///
/// The vehicle keeps to the right lane (`lane_offset` right of the centre line) plus the drive's
/// lateral offset and a slow wander; roll and pitch are sums of two sinusoids each. Continuous in
/// `t`, so sensors faster than the cameras (lidar) get exact poses too.
pub fn drive_pose_at(
    path: &RoutePath,
    drive: &Drive,
    motion: &MotionConfig,
    lane_offset: f64,
    t: f64,
) -> Pose {
    let amp = motion.roll_pitch_jitter_deg.to_radians();
    let wave = |a: (f64, f64, f64), b: (f64, f64, f64)| {
        let tau = std::f64::consts::TAU;
        amp * (0.6 * a.2 * (tau * a.0 * t + a.1).sin() + 0.4 * b.2 * (tau * b.0 * t + b.1).sin())
    };
    let s = (t * drive.speed).clamp(0.0, path.length());
    let (c, heading) = path.eval(s);
    let (offset, slope) = drive.offset_at(motion, s);
    let offset = lane_offset + offset;
    let right = Vector2::new(heading.sin(), -heading.cos());
    let p = c + right * offset;
    // The vehicle faces where it goes: a drift to the right turns it right.
    let heading = heading - slope.atan();
    let roll = wave(drive.jitter[0], drive.jitter[1]);
    let pitch = wave(drive.jitter[2], drive.jitter[3]);
    let z = 0.01 * (t * 3.1 + drive.wander_phase).sin();
    from_translation_ypr(Vector3::new(p.x, p.y, z), heading, pitch, roll)
}

/// `world_from_vehicle` for every frame of a drive along `path` at `fps`.
pub fn drive_poses(
    path: &RoutePath,
    drive: &Drive,
    motion: &MotionConfig,
    lane_offset: f64,
    fps: f64,
) -> Vec<Pose> {
    (0..drive_frames(path, drive, motion, fps))
        .map(|k| drive_pose_at(path, drive, motion, lane_offset, k as f64 / fps))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MotionConfig, TownConfig};
    use crate::town::build_town;

    fn town() -> Town {
        build_town(&TownConfig::default(), 1, &[], &[])
    }

    fn route(waypoints: Vec<[u32; 2]>) -> RouteConfig {
        RouteConfig {
            name: "r".into(),
            split: "train".into(),
            waypoints,
            start_m: 0.0,
            length_m: 0.0,
        }
    }

    #[test]
    fn path_length_accounts_for_the_rounded_corner() {
        let t = town();
        let (bx, by) = (t.block_size[0], t.block_size[1]);
        let r = 9.0;
        let path = RoutePath::new(&route(vec![[0, 0], [1, 0], [1, 1]]), &t, r).expect("path");
        // Two straights shortened by r each, plus a quarter circle.
        let expect = bx + by - 2.0 * r + std::f64::consts::FRAC_PI_2 * r;
        assert!(
            (path.length() - expect).abs() < 1e-9,
            "{} vs {expect}",
            path.length()
        );
        let (end, heading) = path.eval(path.length());
        assert!((end - Vector2::new(bx, by)).norm() < 1e-9);
        assert!(
            (heading - std::f64::consts::FRAC_PI_2).abs() < 1e-9,
            "left turn ends heading +y"
        );
    }

    /// Two drives of one route sweep the lateral range with different phases, so their distance
    /// varies along the route (weather pairs span near and far starts).
    #[test]
    fn drives_sweep_the_lateral_range() {
        let motion = MotionConfig::default();
        let (a, b) = (Drive::sample(&motion, 1), Drive::sample(&motion, 2));
        let gaps: Vec<f64> = (0..400)
            .map(|i| {
                let s = i as f64 * 0.25;
                (a.offset_at(&motion, s).0 - b.offset_at(&motion, s).0).abs()
            })
            .collect();
        let (lo, hi) = gaps
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), g| (l.min(*g), h.max(*g)));
        assert!(lo < 0.1 && hi > 0.5, "gaps {lo}..{hi}");
        // The derivative is the offset's slope.
        let (o0, d0) = a.offset_at(&motion, 10.0);
        let (o1, _) = a.offset_at(&motion, 10.001);
        assert!(((o1 - o0) / 0.001 - d0).abs() < 1e-3);
        // Period 0: a constant offset per drive (plus wander).
        let fixed = MotionConfig {
            lateral_period_m: 0.0,
            wander_m: 0.0,
            ..motion
        };
        assert_eq!(a.offset_at(&fixed, 3.0).0, a.lateral);
        assert_eq!(a.offset_at(&fixed, 30.0).0, a.lateral);
    }

    #[test]
    fn drive_keeps_speed_lane_and_small_jitter() {
        let t = town();
        let motion = MotionConfig::default();
        let path =
            RoutePath::new(&route(vec![[0, 0], [2, 0]]), &t, motion.turn_radius_m).expect("path");
        let drive = Drive::sample(&motion, 42);
        let fps = 10.0;
        let poses = drive_poses(&path, &drive, &motion, motion.lane_offset_m, fps);
        assert!(poses.len() > 50);
        let max_jitter = motion.roll_pitch_jitter_deg.to_radians() * 1.0001;
        let (mut saw_roll, mut saw_pitch) = (false, false);
        for w in poses.windows(2) {
            let step = (w[1].translation.vector - w[0].translation.vector).norm();
            assert!(
                (step - drive.speed / fps).abs() < 0.01,
                "step {step} at speed {}",
                drive.speed
            );
        }
        for p in &poses {
            // Driving along +x on the street y = 0: the right lane is at negative y.
            let y = p.translation.vector.y;
            let lateral = -(y) - motion.lane_offset_m;
            let [lo, hi] = motion.lateral_offset_m;
            assert!(
                lateral >= lo - motion.wander_m - 1e-9 && lateral <= hi + motion.wander_m + 1e-9,
                "lateral {lateral}"
            );
            let (roll, pitch, yaw) = p.rotation.euler_angles();
            let max_slope = 0.5 * (hi - lo) * std::f64::consts::TAU / motion.lateral_period_m
                + motion.wander_m / 23.0;
            assert!(yaw.abs() <= max_slope.atan() + 1e-9, "yaw {yaw}");
            assert!(roll.abs() <= max_jitter && pitch.abs() <= max_jitter);
            saw_roll |= roll.abs() > 0.1 * max_jitter;
            saw_pitch |= pitch.abs() > 0.1 * max_jitter;
        }
        assert!(
            saw_roll && saw_pitch,
            "the drive must not be perfectly level"
        );
    }

    #[test]
    fn u_turns_and_short_streets_are_rejected() {
        let t = town();
        let e = RoutePath::new(&route(vec![[0, 0], [1, 0], [0, 0]]), &t, 9.0)
            .expect_err("u-turn")
            .to_string();
        assert!(e.contains("turns back"), "{e}");
        let mut r = route(vec![[0, 0], [1, 0]]);
        r.length_m = 1000.0;
        assert!(
            RoutePath::new(&r, &t, 9.0)
                .expect_err("too long")
                .to_string()
                .contains("exceeds")
        );
    }
}
