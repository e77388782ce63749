//! Lidar odometry from 3D scans alone, in the style of KISS-ICP (Vizzo et al., "KISS-ICP: In Defense
//! of Point-to-Point ICP", RA-L 2023): a constant-velocity prediction, a voxel-hash local map with a
//! bounded number of points per voxel, a correspondence threshold that adapts to how wrong the
//! motion model has been, point-to-point ICP with a Geman-McClure kernel on `core::solver`, and
//! optional deskewing of each scan with the predicted motion.
//!
//! Poses are `odom_from_lidar` (the first scan defines the odometry frame).

use std::collections::HashMap;
use std::hash::BuildHasherDefault;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use relockit_core::solver::{Kernel, NormalEquations, apply_left, lm_step, point_jacobian};
use serde::{Deserialize, Serialize};

use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::{StampedPose, read_tum};

use crate::accumulate::read_timestamps;
use crate::grid::KeyHasher;
use crate::{AlignError, Result};

/// Settings (KISS-ICP's defaults for a 100 m lidar).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    /// Local-map voxel size, metres (KISS-ICP: max range / 100).
    pub voxel_m: f64,
    /// Points farther than this from the lidar are dropped; the map keeps this radius.
    pub max_range_m: f64,
    /// Points nearer than this are dropped (the vehicle itself).
    pub min_range_m: f64,
    /// At most this many points per map voxel.
    pub max_points_per_voxel: usize,
    /// Correspondence threshold before the motion model has been judged, metres.
    pub initial_threshold_m: f64,
    /// Steps that moved less than this do not update the adaptive threshold, metres.
    pub min_motion_m: f64,
    /// ICP iterations per scan at most, and the update norm that ends them.
    pub max_iterations: usize,
    pub convergence: f64,
    /// Deskew each scan with the predicted motion: point `i` is taken at fraction `s_i` of the
    /// sweep (from the per-point times, else its azimuth for a spinning lidar).
    pub deskew: bool,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        OdometryConfig {
            voxel_m: 1.0,
            max_range_m: 100.0,
            min_range_m: 2.0,
            max_points_per_voxel: 20,
            initial_threshold_m: 2.0,
            min_motion_m: 0.1,
            max_iterations: 500,
            convergence: 1e-4,
            deskew: false,
        }
    }
}

type Key = (i64, i64, i64);

fn key(p: &Vector3<f64>, size: f64) -> Key {
    (
        (p.x / size).floor() as i64,
        (p.y / size).floor() as i64,
        (p.z / size).floor() as i64,
    )
}

/// Voxel downsampling that keeps the first point of each voxel (as KISS-ICP), not the centroid:
/// centroids of a sampled plane sit on the voxel grid, and two scans snapped to grids of their own
/// frames lock ICP onto the grid (it stalls on a street of planar facades).
pub fn voxel_first(points: &[Vector3<f64>], size: f64) -> Vec<Vector3<f64>> {
    let mut seen: HashMap<Key, (), BuildHasherDefault<KeyHasher>> = HashMap::default();
    points
        .iter()
        .filter(|p| seen.insert(key(p, size), ()).is_none())
        .copied()
        .collect()
}

/// The local map: points in odometry coordinates hashed by voxel, at most N per voxel.
pub struct LocalMap {
    voxel: f64,
    max_per_voxel: usize,
    cells: HashMap<Key, Vec<Vector3<f64>>, BuildHasherDefault<KeyHasher>>,
}

impl LocalMap {
    pub fn new(voxel: f64, max_per_voxel: usize) -> LocalMap {
        LocalMap {
            voxel,
            max_per_voxel,
            cells: HashMap::default(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    pub fn len(&self) -> usize {
        self.cells.values().map(Vec::len).sum()
    }

    /// Adds points; a voxel takes at most `max_per_voxel`, each at least `voxel / sqrt(max)` from
    /// the ones it holds (so a voxel is not filled by one dense ring).
    pub fn add(&mut self, points: &[Vector3<f64>]) {
        let min_d2 = self.voxel * self.voxel / self.max_per_voxel.max(1) as f64;
        for p in points {
            let cell = self.cells.entry(key(p, self.voxel)).or_default();
            if cell.len() < self.max_per_voxel
                && cell.iter().all(|q| (q - p).norm_squared() >= min_d2)
            {
                cell.push(*p);
            }
        }
    }

    /// Drops the voxels farther than `range` from `origin`.
    pub fn remove_far(&mut self, origin: &Vector3<f64>, range: f64) {
        let r2 = range * range;
        self.cells.retain(|_, pts| {
            pts.first()
                .is_none_or(|p| (p - origin).norm_squared() <= r2)
        });
    }

    /// The nearest map point in the 27 voxels around `q` (as KISS-ICP), with its distance.
    pub fn nearest(&self, q: &Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
        let (cx, cy, cz) = key(q, self.voxel);
        let mut best: Option<(Vector3<f64>, f64)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(pts) = self.cells.get(&(cx + dx, cy + dy, cz + dz)) {
                        for p in pts {
                            let d2 = (p - q).norm_squared();
                            if best.is_none_or(|(_, b)| d2 < b) {
                                best = Some((*p, d2));
                            }
                        }
                    }
                }
            }
        }
        best.map(|(p, d2)| (p, d2.sqrt()))
    }
}

/// KISS-ICP's adaptive threshold: the RMS of the motion model's deviations, each measured as
/// the largest displacement it causes within the lidar's range.
pub struct AdaptiveThreshold {
    initial: f64,
    min_motion: f64,
    max_range: f64,
    sum_sq: f64,
    count: usize,
}

impl AdaptiveThreshold {
    pub fn new(cfg: &OdometryConfig) -> AdaptiveThreshold {
        AdaptiveThreshold {
            initial: cfg.initial_threshold_m,
            min_motion: cfg.min_motion_m,
            max_range: cfg.max_range_m,
            sum_sq: 0.0,
            count: 0,
        }
    }

    /// Records the correction `deviation` = prediction^-1 * estimate of a step that moved `motion`.
    pub fn update(&mut self, deviation: &Isometry3<f64>, motion: &Isometry3<f64>) {
        if motion.translation.vector.norm() < self.min_motion {
            return;
        }
        let theta = angle(&deviation.rotation);
        let e = 2.0 * self.max_range * (theta / 2.0).sin() + deviation.translation.vector.norm();
        self.sum_sq += e * e;
        self.count += 1;
    }

    /// The current sigma: correspondences within 3 sigma, kernel scale sigma / 3.
    pub fn sigma(&self) -> f64 {
        if self.count == 0 {
            self.initial
        } else {
            (self.sum_sq / self.count as f64).sqrt()
        }
    }
}

fn renormalized(mut t: Isometry3<f64>) -> Isometry3<f64> {
    t.rotation.renormalize();
    t
}

/// The rotation angle of `q`, robust where `|w|` rounds above 1 (`UnitQuaternion::angle` is `acos`).
fn angle(q: &UnitQuaternion<f64>) -> f64 {
    2.0 * q.imag().norm().atan2(q.scalar().abs())
}

/// `exp(s * log(delta))`: a fraction of a motion.
fn scale_motion(delta: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let w = delta.rotation.scaled_axis() * s;
    Isometry3::from_parts(
        Translation3::from(delta.translation.vector * s),
        UnitQuaternion::from_scaled_axis(w),
    )
}

/// The sweep fraction of each point of a spinning lidar from its azimuth (a counter-clockwise
/// sweep starting behind the lidar), used when a scan has no per-point times.
pub fn azimuth_fractions(points: &[Vector3<f64>]) -> Vec<f64> {
    points
        .iter()
        .map(|p| (p.y.atan2(p.x) + std::f64::consts::PI) / std::f64::consts::TAU)
        .collect()
}

/// Deskews a scan whose sweep spanned the motion `delta` (`lidar_at_start_from_lidar_at_end`, the
/// constant-velocity step): point `i`, seen at fraction `s_i` of the sweep from the pose
/// `delta^s_i`, is moved into the frame of the sweep's end.
pub fn deskew(
    points: &[Vector3<f64>],
    fractions: &[f64],
    delta: &Isometry3<f64>,
) -> Vec<Vector3<f64>> {
    let end_from_start = delta.inverse();
    points
        .iter()
        .zip(fractions)
        .map(|(p, s)| ((end_from_start * scale_motion(delta, *s)) * Point3::from(*p)).coords)
        .collect()
}

/// What registering one scan did.
#[derive(Clone, Debug, Serialize)]
pub struct StepInfo {
    pub iterations: usize,
    /// Source points with a correspondence in the last iteration.
    pub correspondences: usize,
    pub source_points: usize,
    pub sigma_m: f64,
}

/// The odometry: feed scans in order with [`LidarOdometry::register`].
pub struct LidarOdometry {
    pub cfg: OdometryConfig,
    map: LocalMap,
    threshold: AdaptiveThreshold,
    poses: Vec<Isometry3<f64>>,
}

impl LidarOdometry {
    pub fn new(cfg: OdometryConfig) -> LidarOdometry {
        LidarOdometry {
            map: LocalMap::new(cfg.voxel_m, cfg.max_points_per_voxel),
            threshold: AdaptiveThreshold::new(&cfg),
            poses: Vec::new(),
            cfg,
        }
    }

    /// `odom_from_lidar` of every scan so far.
    pub fn poses(&self) -> &[Isometry3<f64>] {
        &self.poses
    }

    /// The constant-velocity motion of the last step (identity at the start).
    fn last_motion(&self) -> Isometry3<f64> {
        match self.poses.len() {
            0 | 1 => Isometry3::identity(),
            n => self.poses[n - 2].inverse() * self.poses[n - 1],
        }
    }

    /// Registers the next scan (lidar coordinates; `fractions`: each point's sweep fraction in
    /// 0..1 for deskewing, else azimuths are used when `deskew` is on) and returns its pose.
    pub fn register(
        &mut self,
        scan: &[Vector3<f64>],
        fractions: Option<&[f64]>,
    ) -> (Isometry3<f64>, StepInfo) {
        let motion = self.last_motion();
        let last = self
            .poses
            .last()
            .copied()
            .unwrap_or_else(Isometry3::identity);
        let prediction = last * motion;
        let (rmin, rmax) = (self.cfg.min_range_m, self.cfg.max_range_m);
        let cropped: Vec<Vector3<f64>> = scan
            .iter()
            .filter(|p| p.iter().all(|v| v.is_finite()))
            .filter(|p| (rmin..=rmax).contains(&p.norm()))
            .copied()
            .collect();
        let points = if self.cfg.deskew && self.poses.len() >= 2 {
            let fr = match fractions {
                Some(f) if f.len() == scan.len() => scan
                    .iter()
                    .zip(f)
                    .filter(|(p, _)| p.iter().all(|v| v.is_finite()))
                    .filter(|(p, _)| (rmin..=rmax).contains(&p.norm()))
                    .map(|(_, s)| *s)
                    .collect(),
                _ => azimuth_fractions(&cropped),
            };
            deskew(&cropped, &fr, &motion)
        } else {
            cropped
        };
        let frame = voxel_first(&points, 0.5 * self.cfg.voxel_m);
        let source = voxel_first(&frame, 1.5 * self.cfg.voxel_m);
        let sigma = self.threshold.sigma();
        let mut info = StepInfo {
            iterations: 0,
            correspondences: 0,
            source_points: source.len(),
            sigma_m: sigma,
        };
        let pose = if self.map.is_empty() || source.is_empty() {
            prediction
        } else {
            // KISS-ICP's kernel: weight k / (k + r^2)^2 * k with k = sigma, i.e. Geman-McClure with a
            // scale of sqrt(sigma) metres.
            let (t, it, n) = self.icp(&source, &prediction, 3.0 * sigma, sigma.sqrt());
            info.iterations = it;
            info.correspondences = n;
            // Too few matches (an empty or occluded scan) or a degenerate solve: keep the
            // prediction, do not diverge.
            let finite = t.translation.vector.iter().all(|v| v.is_finite())
                && t.rotation.coords.iter().all(|v| v.is_finite());
            if n < 10 || !finite { prediction } else { t }
        };
        self.threshold
            .update(&(prediction.inverse() * pose), &(last.inverse() * pose));
        let world: Vec<Vector3<f64>> = frame
            .iter()
            .map(|p| (pose * Point3::from(*p)).coords)
            .collect();
        self.map.add(&world);
        self.map
            .remove_far(&pose.translation.vector, self.cfg.max_range_m);
        // Products of poses drift off the unit quaternion, and the constant-velocity prediction
        // (three products) compounds that error from scan to scan: renormalise.
        let pose = renormalized(pose);
        self.poses.push(pose);
        (pose, info)
    }

    /// Point-to-point ICP of `source` (lidar frame) against the map from `init`; returns the pose,
    /// the iterations and the correspondences of the last iteration.
    fn icp(
        &self,
        source: &[Vector3<f64>],
        init: &Isometry3<f64>,
        max_corr: f64,
        kernel_scale: f64,
    ) -> (Isometry3<f64>, usize, usize) {
        let mut t = *init;
        let kernel = Kernel::GemanMcClure(kernel_scale.max(1e-3));
        let mut n = 0;
        for it in 0..self.cfg.max_iterations {
            let eq = source
                .par_iter()
                .fold(NormalEquations::default, |mut eq, p| {
                    let q = (t * Point3::from(*p)).coords;
                    if let Some((m, d)) = self.map.nearest(&q)
                        && d <= max_corr
                    {
                        let r = q - m;
                        let w = kernel.weight(r.norm());
                        let j = point_jacobian(&q);
                        for row in 0..3 {
                            eq.add_weighted(&j.row(row).transpose(), r[row], w);
                        }
                        eq.count += 1;
                        eq.cost += kernel.cost(r.norm());
                    }
                    eq
                })
                .reduce(NormalEquations::default, |a, b| a.merge(&b));
            n = eq.count;
            if n < 6 {
                return (t, it + 1, n);
            }
            let Some(delta) = lm_step(&eq, 0.0).filter(|d| d.iter().all(|v| v.is_finite())) else {
                return (t, it + 1, n);
            };
            t = apply_left(&delta, &t);
            if delta.norm() < self.cfg.convergence {
                return (t, it + 1, n);
            }
        }
        (t, self.cfg.max_iterations, n)
    }
}

/// KITTI's drift: for segments of each length (metres of ground-truth travel) starting every
/// `step` poses, the translation error of the estimated relative motion over the segment divided by
/// its length (percent), and the rotation error (degrees per 100 m), averaged over all segments.
#[derive(Clone, Debug, Serialize)]
pub struct Drift {
    pub segments: usize,
    pub lengths_m: Vec<f64>,
    pub translation_percent: f64,
    pub rotation_deg_per_100m: f64,
    /// Length of the ground-truth trajectory, metres.
    pub trajectory_m: f64,
}

/// The drift of `estimate` against `truth` (same length and timing), over segments of the lengths
/// KITTI uses (100 .. 800 m) that fit in the trajectory; a drive shorter than 100 m uses segments of
/// half its length.
pub fn drift(estimate: &[Isometry3<f64>], truth: &[Isometry3<f64>], step: usize) -> Option<Drift> {
    let n = estimate.len().min(truth.len());
    if n < 2 {
        return None;
    }
    let mut dist = vec![0.0];
    for w in truth[..n].windows(2) {
        let d = dist[dist.len() - 1] + (w[1].translation.vector - w[0].translation.vector).norm();
        dist.push(d);
    }
    let total = dist[n - 1];
    let mut lengths: Vec<f64> = (1..=8)
        .map(|k| 100.0 * k as f64)
        .filter(|l| *l < total)
        .collect();
    if lengths.is_empty() {
        lengths.push(total / 2.0);
    }
    let (mut t_sum, mut r_sum, mut count) = (0.0, 0.0, 0usize);
    for i in (0..n).step_by(step.max(1)) {
        for &len in &lengths {
            let Some(j) = (i..n).find(|&j| dist[j] - dist[i] >= len) else {
                continue;
            };
            let gt = truth[i].inverse() * truth[j];
            let est = estimate[i].inverse() * estimate[j];
            let e = gt.inverse() * est;
            t_sum += e.translation.vector.norm() / len;
            r_sum += angle(&e.rotation).to_degrees() / len * 100.0;
            count += 1;
        }
    }
    (count > 0).then(|| Drift {
        segments: count,
        lengths_m: lengths,
        translation_percent: 100.0 * t_sum / count as f64,
        rotation_deg_per_100m: r_sum / count as f64,
        trajectory_m: total,
    })
}

/// A lidar-odometry run over one sequence.
#[derive(Clone, Debug, Serialize)]
pub struct OdometryRun {
    pub sequence: String,
    /// `odom_from_vehicle` at each scan's timestamp (the first scan's vehicle pose is the origin).
    #[serde(skip)]
    pub poses: Vec<StampedPose>,
    pub scans: usize,
    /// Mean points per scan before downsampling.
    pub points_per_scan: f64,
    /// Registration time per scan (reading the PLY excluded), milliseconds.
    pub ms_per_scan: f64,
    /// Against the ground truth (`poses_gt.txt` of a generated sequence), when there is one.
    pub drift: Option<Drift>,
}

/// Runs the odometry over the scans `scan_path(k)` taken at `times` by a lidar mounted at
/// `vehicle_from_lidar`.
fn run_scans(
    sequence: &str,
    times: &[f64],
    vehicle_from_lidar: &Isometry3<f64>,
    scan_path: &dyn Fn(usize) -> std::path::PathBuf,
    cfg: &OdometryConfig,
    progress: bool,
) -> Result<OdometryRun> {
    if times.is_empty() {
        return Err(AlignError::Input(format!("{sequence}: no lidar scans")));
    }
    let mut odo = LidarOdometry::new(cfg.clone());
    let bar =
        relockit_core::progress::Progress::new(times.len(), 0, progress, "registered", "scans");
    let (mut secs, mut points) = (0.0, 0usize);
    for k in 0..times.len() {
        let cloud = read_ply_cloud(&scan_path(k))?;
        points += cloud.len();
        let scan: Vec<Vector3<f64>> = cloud
            .points
            .iter()
            .map(|p| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
            .collect();
        let t0 = std::time::Instant::now();
        odo.register(&scan, None);
        secs += t0.elapsed().as_secs_f64();
        bar.inc();
    }
    bar.finish();
    let lidar_from_vehicle = vehicle_from_lidar.inverse();
    // odom = the first scan's vehicle frame: odom_from_vehicle_k = V L_0^-1 L_k V^-1 with V = vehicle_from_lidar.
    let poses = odo
        .poses()
        .iter()
        .zip(times)
        .map(|(p, t)| StampedPose {
            timestamp: *t,
            pose: vehicle_from_lidar * p * lidar_from_vehicle,
        })
        .collect();
    Ok(OdometryRun {
        sequence: sequence.to_string(),
        poses,
        scans: times.len(),
        points_per_scan: points as f64 / times.len() as f64,
        ms_per_scan: 1e3 * secs / times.len() as f64,
        drift: None,
    })
}

/// The lidar odometry of sequence `seq` of a benchmark from its 3D lidar `lidar`, with its drift
/// against the ground truth.
pub fn run_benchmark(
    ds: &Dataset,
    seq: &str,
    lidar: &str,
    cfg: &OdometryConfig,
    progress: bool,
) -> Result<OdometryRun> {
    let info = crate::accumulate::sequence_lidar(ds, seq, lidar)?;
    if info.kind != "spinning" {
        return Err(AlignError::Input(format!(
            "lidar {lidar:?} is a {} scanner: lidar odometry needs 3D scans (a spinning lidar)",
            info.kind
        )));
    }
    let times = read_timestamps(&ds.layout.lidar_timestamps(seq, lidar))?;
    let mut run = run_scans(
        seq,
        &times,
        &info.vehicle_from_lidar,
        &|k| ds.layout.lidar_scan(seq, lidar, k),
        cfg,
        progress,
    )?;
    let gt_path = ds.layout.lidar_gt_poses(seq, lidar);
    if gt_path.is_file() {
        let gt = read_tum(&gt_path)?;
        if gt.len() != run.poses.len() {
            return Err(AlignError::Input(format!(
                "{}: {} poses for {} scans",
                gt_path.display(),
                gt.len(),
                run.poses.len()
            )));
        }
        let est: Vec<Isometry3<f64>> = run.poses.iter().map(|p| p.pose).collect();
        let truth: Vec<Isometry3<f64>> = gt.iter().map(|p| p.pose).collect();
        run.drift = drift(&est, &truth, 10);
    }
    Ok(run)
}

/// The lidar odometry of a sequence in the generic format (`scans/`, `timestamps.txt`,
/// `vehicle_from_lidar.txt`; `odometry.txt` is not needed).
pub fn run_generic(
    dir: &std::path::Path,
    cfg: &OdometryConfig,
    progress: bool,
) -> Result<OdometryRun> {
    let vehicle_from_lidar =
        crate::accumulate::read_extrinsics(&dir.join("vehicle_from_lidar.txt"))?;
    let times = read_timestamps(&dir.join("timestamps.txt"))?;
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    run_scans(
        &name,
        &times,
        &vehicle_from_lidar,
        &|k| dir.join("scans").join(format!("{k:06}.ply")),
        cfg,
        progress,
    )
}

/// `odom_from_vehicle` of `run` at `times` (interpolated; clamped to the run's ends), as the
/// odometry that accumulation uses.
pub fn resample(run: &OdometryRun, times: &[f64]) -> Vec<StampedPose> {
    let p = &run.poses;
    times
        .iter()
        .map(|&t| {
            let i = p
                .partition_point(|s| s.timestamp <= t)
                .clamp(1, p.len().max(2) - 1)
                - 1;
            let pose = if p.len() < 2 {
                p.first().map_or_else(Isometry3::identity, |s| s.pose)
            } else {
                let span = (p[i + 1].timestamp - p[i].timestamp).max(1e-12);
                let s = ((t - p[i].timestamp) / span).clamp(0.0, 1.0);
                crate::accumulate::interpolate(&p[i].pose, &p[i + 1].pose, s)
            };
            StampedPose { timestamp: t, pose }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn deskew_undoes_a_constant_motion_during_the_sweep() {
        // Points of a static scene seen from a lidar moving 1 m forward and 2 degrees of yaw over
        // one sweep: each is observed at its own fraction of the motion.
        let delta = Isometry3::from_parts(
            Translation3::new(1.0, 0.0, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 2f64.to_radians())),
        );
        let world: Vec<Vector3<f64>> = (0..200)
            .map(|i| {
                let a = i as f64 / 200.0 * std::f64::consts::TAU - std::f64::consts::PI + 1e-3;
                Vector3::new(10.0 * a.cos(), 10.0 * a.sin(), (i % 7) as f64 * 0.3)
            })
            .collect();
        // Lidar pose at fraction s (start = identity): delta^s. Observation = pose(s)^-1 * world.
        let fractions: Vec<f64> = azimuth_fractions(&world);
        let seen: Vec<Vector3<f64>> = world
            .iter()
            .zip(&fractions)
            .map(|(p, s)| (scale_motion(&delta, *s).inverse() * Point3::from(*p)).coords)
            .collect();
        let fixed = deskew(&seen, &fractions, &delta);
        // In the end pose's frame the scene is delta^-1 * world.
        for (f, w) in fixed.iter().zip(&world) {
            let want = (delta.inverse() * Point3::from(*w)).coords;
            assert!((f - want).norm() < 1e-9, "{f:?} vs {want:?}");
        }
    }

    #[test]
    fn drift_of_a_scaled_trajectory_is_its_scale_error() {
        let truth: Vec<Isometry3<f64>> = (0..400)
            .map(|i| Isometry3::translation(i as f64, 0.0, 0.0))
            .collect();
        let est: Vec<Isometry3<f64>> = (0..400)
            .map(|i| Isometry3::translation(1.01 * i as f64, 0.0, 0.0))
            .collect();
        let d = drift(&est, &truth, 10).expect("drift");
        assert!((d.translation_percent - 1.0).abs() < 1e-9, "{d:?}");
        assert!(d.rotation_deg_per_100m.abs() < 1e-9);
        assert_eq!(d.lengths_m, vec![100.0, 200.0, 300.0]);
    }
}
