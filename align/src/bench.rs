//! `relockit bench align`: times every registration stage on a fixed pair of clouds with a known
//! transform, and writes the clouds as PLY so other tools (`bench/open3d_align.py`) run on exactly
//! the same input.

use std::path::Path;
use std::time::Instant;

use crate::windows::{write_cloud, write_matrix};
use nalgebra::{Isometry3, Point3, Vector3};
use relockit_core::pose::{rotation_error_deg, translation_error};
use serde::Serialize;

use crate::fpfh::compute_fpfh;
use crate::grid::{Grid, voxel_downsample};
use crate::icp::{IcpConfig, icp};
use crate::normals::estimate_normals;
use crate::ransac::{GlobalConfig, global_register};
use crate::synthetic::street_cloud;
use crate::{AlignError, Result};

/// Seconds per stage (median over the trials) and the errors of the result of the first trial;
/// `successes` counts trials ending within 0.1 m and 1 degree of the truth.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub source_points: usize,
    pub target_points: usize,
    pub downsample_s: f64,
    pub normals_s: f64,
    pub fpfh_s: f64,
    /// Global registration as a whole (features, matching, RANSAC).
    pub global_s: f64,
    pub icp_s: f64,
    pub total_s: f64,
    pub global_translation_error_m: f64,
    pub global_rotation_error_deg: f64,
    pub translation_error_m: f64,
    pub rotation_error_deg: f64,
    pub icp_fitness: f64,
    pub trials: usize,
    pub successes: usize,
}

/// The known transforms of the trials: yaw and offset vary, including near-flips.
const TRIALS: [([f64; 3], f64); 5] = [
    ([3.0, -1.5, 0.1], 25.0),
    ([-4.0, 2.0, 0.0], 100.0),
    ([1.0, 3.0, -0.2], 170.0),
    ([6.0, -2.5, 0.1], -60.0),
    ([-2.0, -4.0, 0.3], -140.0),
];

/// Trial `k`'s pair: a 90 m synthetic street and an independently sampled, partly overlapping scan
/// of it under a known transform (`target_from_source`).
pub fn fixed_pair(k: usize) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>, Isometry3<f64>) {
    let target = street_cloud(90.0, 0.1, 7, 1);
    let (t, yaw) = TRIALS[k % TRIALS.len()];
    let truth = Isometry3::new(Vector3::from(t), Vector3::new(0.0, 0.0, yaw.to_radians()));
    let source = street_cloud(90.0, 0.1, 7, 2 + k as u64)
        .into_iter()
        .filter(|p| p.x > -30.0)
        .map(|p| (truth.inverse() * Point3::from(p)).coords)
        .collect();
    (source, target, truth)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn write_trial(
    out: &Path,
    k: usize,
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    truth: &Isometry3<f64>,
) -> Result<()> {
    if k == 0 {
        write_cloud(&out.join("target.ply"), target)?;
    }
    write_cloud(&out.join(format!("source_{k}.ply")), source)?;
    write_matrix(&out.join(format!("truth_{k}.txt")), truth)
}

/// Runs `trials` trials (different known transforms of the same street); writes `target.ply`,
/// `source_K.ply` and `truth_K.txt` to `out` for other tools.
pub fn bench_align(out: &Path, trials: usize) -> Result<BenchReport> {
    let gcfg = GlobalConfig::default();
    let icfg = IcpConfig::default();
    let mut t = [const { Vec::new() }; 6];
    let mut first = None;
    let mut successes = 0;
    let trials = trials.clamp(1, TRIALS.len());
    let mut counts = (0, 0);
    for k in 0..trials {
        let (source, target, truth) = fixed_pair(k);
        write_trial(out, k, &source, &target, &truth)?;
        counts = (source.len(), target.len());
        let s0 = Instant::now();
        let down = voxel_downsample(&target, gcfg.voxel_m);
        let _fine = voxel_downsample(&target, 0.15);
        t[0].push(s0.elapsed().as_secs_f64());
        let s0 = Instant::now();
        let g = Grid::new(&down, gcfg.normal_radius_m);
        let normals =
            estimate_normals(&g, gcfg.normal_radius_m, 30, &Vector3::new(0.0, 0.0, 100.0));
        t[1].push(s0.elapsed().as_secs_f64());
        let s0 = Instant::now();
        let fg = Grid::new(&down, gcfg.feature_radius_m);
        let _f = compute_fpfh(&fg, &normals, gcfg.feature_radius_m);
        t[2].push(s0.elapsed().as_secs_f64());
        let s0 = Instant::now();
        let global = global_register(&source, &target, &gcfg);
        t[3].push(s0.elapsed().as_secs_f64());
        let s0 = Instant::now();
        let start = global
            .as_ref()
            .map_or(Isometry3::identity(), |g| g.target_from_source);
        let res = icp(&source, &target, &start, &icfg);
        t[4].push(s0.elapsed().as_secs_f64());
        t[5].push(t[3][k] + t[4][k]);
        let (te, re) = (
            translation_error(&res.target_from_source, &truth),
            rotation_error_deg(&res.target_from_source, &truth),
        );
        if te < 0.1 && re < 1.0 {
            successes += 1;
        }
        if first.is_none() {
            first = Some((start, res, truth));
        }
    }
    let (global, res, truth) =
        first.ok_or_else(|| AlignError::Input("bench: nothing ran".into()))?;
    Ok(BenchReport {
        source_points: counts.0,
        target_points: counts.1,
        downsample_s: median(t[0].clone()),
        normals_s: median(t[1].clone()),
        fpfh_s: median(t[2].clone()),
        global_s: median(t[3].clone()),
        icp_s: median(t[4].clone()),
        total_s: median(t[5].clone()),
        global_translation_error_m: translation_error(&global, &truth),
        global_rotation_error_deg: rotation_error_deg(&global, &truth),
        translation_error_m: translation_error(&res.target_from_source, &truth),
        rotation_error_deg: rotation_error_deg(&res.target_from_source, &truth),
        icp_fitness: res.fitness,
        trials,
        successes,
    })
}
