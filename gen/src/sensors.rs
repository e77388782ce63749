//! The benchmark's non-image outputs: simulated odometry, lidar scans (with their timestamps and
//! ground-truth poses) and the relocalization pairs.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::Instant;

use relockit_core::dataset::{Layout, LidarInfo, OdometryInfo, PairStats};
use relockit_core::pairs::{Pair, write_pairs};
use relockit_core::pointcloud::write_ply_cloud;
use relockit_core::pose_io::{StampedPose, write_tum};
use relockit_core::{atomic, ply::TriMesh};

use crate::config::LoadedScene;
use crate::lidar::{LidarConfig, LidarKind, simulate_scan};
use crate::odometry::simulate_odometry;
use crate::pairs::{build_pairs, stats};
use crate::plan::{Plan, SequencePlan};
use crate::raycast::Raycaster;
use crate::{Result, stable_hash};

/// The manifest entries of the lidars.
pub fn lidar_infos(scene: &LoadedScene) -> Vec<LidarInfo> {
    scene
        .config
        .lidars
        .iter()
        .map(|l| LidarInfo {
            name: l.name.clone(),
            kind: l.kind,
            rate_hz: l.rate_hz,
            max_range_m: l.max_range_m,
            range_noise_m: l.range_noise_m,
            beams: if l.kind == LidarKind::Pushbroom {
                l.beams
            } else {
                l.rings
            },
            vehicle_from_lidar: l.vehicle_from_lidar(),
        })
        .collect()
}

pub fn odometry_info(scene: &LoadedScene) -> OdometryInfo {
    OdometryInfo {
        file: "sequences/<seq>/odometry.txt".into(),
        translation_noise: scene.config.odometry.translation_noise,
        rotation_noise_deg_per_m: scene.config.odometry.rotation_noise_deg_per_m,
        scale_bias: scene.config.odometry.scale_bias,
        scale_walk_per_sqrt_m: scene.config.odometry.scale_walk_per_sqrt_m,
    }
}

/// Scan times of `lidar` over a sequence: `k / rate` up to the last frame.
pub fn scan_times(seq: &SequencePlan, lidar: &LidarConfig, fps: f64) -> Vec<f64> {
    let n = (seq.duration(fps) * lidar.rate_hz + 1e-9).floor() as usize + 1;
    (0..n).map(|k| k as f64 / lidar.rate_hz).collect()
}

/// The pairs of every split, and their statistics for the manifest.
pub fn pairs_and_stats(
    scene: &LoadedScene,
    plan: &Plan,
) -> (BTreeMap<String, Vec<Pair>>, BTreeMap<String, PairStats>) {
    let cfg = &scene.config.pairs;
    let pairs = build_pairs(plan, cfg, scene.config.reference_weather());
    let stats = pairs
        .iter()
        .map(|(split, p)| {
            let withheld = cfg.withhold_test && split == "test";
            (
                split.clone(),
                stats(p, &format!("pairs/{split}.csv"), withheld),
            )
        })
        .collect();
    (pairs, stats)
}

/// Odometry, lidar timestamps and ground-truth scan poses, and the pairs files.
pub fn write_sensor_files(
    layout: &Layout,
    scene: &LoadedScene,
    plan: &Plan,
    pairs: &BTreeMap<String, Vec<Pair>>,
) -> Result<()> {
    let cfg = &scene.config;
    for seq in &plan.sequences {
        let name = &seq.info.name;
        let seed = stable_hash(&[&cfg.seed.to_le_bytes(), name.as_bytes(), b"odometry"]);
        let odom = simulate_odometry(&seq.poses, &cfg.odometry, seed);
        let stamped: Vec<StampedPose> = odom
            .iter()
            .enumerate()
            .map(|(k, p)| StampedPose {
                timestamp: k as f64 / cfg.fps,
                pose: *p,
            })
            .collect();
        write_tum(&layout.odometry(name), &stamped)?;
        for lidar in &cfg.lidars {
            let times = scan_times(seq, lidar, cfg.fps);
            let mut ts = String::from("# index timestamp_s\n");
            for (k, t) in times.iter().enumerate() {
                let _ = writeln!(ts, "{k} {t:.6}");
            }
            atomic::write_bytes(&layout.lidar_timestamps(name, &lidar.name), ts.as_bytes())?;
            let gt: Vec<StampedPose> = times
                .iter()
                .map(|&t| StampedPose {
                    timestamp: t,
                    pose: seq.pose_at(&cfg.motion, t),
                })
                .collect();
            write_tum(&layout.lidar_gt_poses(name, &lidar.name), &gt)?;
        }
    }
    for (split, p) in pairs {
        if cfg.pairs.withhold_test && split == "test" {
            write_pairs(&layout.pairs(split), p, false)?;
            write_pairs(&layout.withheld_truth(split), p, true)?;
        } else {
            write_pairs(&layout.pairs(split), p, true)?;
        }
    }
    Ok(())
}

/// What the lidar simulation did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LidarStats {
    pub scans: usize,
    pub rays: usize,
    pub seconds: f64,
}

impl LidarStats {
    pub fn rays_per_second(&self) -> f64 {
        if self.seconds > 0.0 {
            self.rays as f64 / self.seconds
        } else {
            0.0
        }
    }
}

/// One scan to simulate.
struct ScanJob<'a> {
    seq: &'a SequencePlan,
    lidar: &'a LidarConfig,
    index: usize,
    time: f64,
}

/// Simulates the scans of the shard's frames (`(sequence, frame)` items own the scans taken in
/// `[frame, frame + 1) / fps`) that are not on disk yet. The BVH is built once.
pub fn simulate_lidars(
    layout: &Layout,
    scene: &LoadedScene,
    plan: &Plan,
    items: &[(usize, usize)],
    reflectivity: &dyn Fn(&str) -> f32,
    progress: bool,
) -> Result<LidarStats> {
    let cfg = &scene.config;
    let mut jobs = Vec::new();
    let owned: std::collections::BTreeSet<(usize, usize)> = items.iter().copied().collect();
    for (si, seq) in plan.sequences.iter().enumerate() {
        for lidar in &cfg.lidars {
            for (k, &t) in scan_times(seq, lidar, cfg.fps).iter().enumerate() {
                let frame =
                    ((t * cfg.fps + 1e-9).floor() as usize).min(seq.poses.len().saturating_sub(1));
                // A scan counts as done only when it reads (a truncated PLY is simulated again).
                let scan = layout.lidar_scan(&seq.info.name, &lidar.name, k);
                if !owned.contains(&(si, frame)) {
                    continue;
                }
                let problem = match relockit_core::pointcloud::read_ply_cloud(&scan) {
                    Ok(_) => None,
                    Err(_) if !scan.exists() => Some(None),
                    Err(e) => Some(Some(e)),
                };
                if let Some(damaged) = problem {
                    if let Some(e) = damaged {
                        eprintln!("damaged scan, simulating it again: {e}");
                    }
                    jobs.push(ScanJob {
                        seq,
                        lidar,
                        index: k,
                        time: t,
                    });
                }
            }
        }
    }
    let mut stats = LidarStats::default();
    if jobs.is_empty() {
        return Ok(stats);
    }
    let groups: Vec<(&TriMesh, f32)> = plan
        .town
        .groups
        .iter()
        .map(|(n, g)| (&g.mesh, reflectivity(n)))
        .collect();
    let caster = Raycaster::with_reflectivity(groups)?;
    let beams: BTreeMap<&str, _> = cfg
        .lidars
        .iter()
        .map(|l| (l.name.as_str(), l.beam_directions()))
        .collect();
    let start = Instant::now();
    let bar = relockit_core::progress::Progress::new(jobs.len(), 0, progress, "lidar:", "scans");
    for job in &jobs {
        let world_from_lidar =
            job.seq.pose_at(&cfg.motion, job.time) * job.lidar.vehicle_from_lidar();
        let seed = stable_hash(&[
            &cfg.seed.to_le_bytes(),
            job.seq.info.name.as_bytes(),
            job.lidar.name.as_bytes(),
            &job.index.to_le_bytes(),
        ]);
        let b = &beams[job.lidar.name.as_str()];
        let cloud = simulate_scan(&caster, job.lidar, b, &world_from_lidar, seed);
        write_ply_cloud(
            &layout.lidar_scan(&job.seq.info.name, &job.lidar.name, job.index),
            &cloud,
        )?;
        stats.scans += 1;
        stats.rays += b.len();
        bar.inc();
    }
    bar.finish();
    stats.seconds = start.elapsed().as_secs_f64();
    Ok(stats)
}
