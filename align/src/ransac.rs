//! Global registration: FPFH feature matching with a mutual filter, then RANSAC over three-point
//! samples with an edge-length checker and a distance checker (as Open3D's
//! `registration_ransac_based_on_feature_matching`), seeded and deterministic.
//!
//! Street clouds are repetitive (facades) and nearly symmetric (a street looks alike from both
//! ends), so beside the best hypothesis the search keeps the best *distinct* one (more than
//! `distinct_m` or `distinct_deg` away); `uniqueness` = its inliers / the best's. Near 1 means the
//! solution is ambiguous (a 180-degree flip or a shift along the street) and should not be trusted.

use nalgebra::{Isometry3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use relockit_core::pose::{kabsch, rotation_error_deg, translation_error};
use serde::{Deserialize, Serialize};

use crate::fpfh::{Feature, compute_fpfh};
use crate::grid::{Grid, voxel_downsample};
use crate::normals::estimate_normals;

/// Settings of the global registration.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GlobalConfig {
    /// Voxel size of the global stage (DESIGN.md: ~1 m works on streets, 0.2 m does not).
    pub voxel_m: f64,
    pub normal_radius_m: f64,
    pub feature_radius_m: f64,
    /// Inlier distance of a correspondence under a hypothesis.
    pub inlier_m: f64,
    /// Edge-length checker: sampled edges must agree to this ratio.
    pub edge_ratio: f64,
    pub max_iterations: usize,
    pub seed: u64,
    pub distinct_m: f64,
    pub distinct_deg: f64,
}

impl Default for GlobalConfig {
    fn default() -> Self {
        GlobalConfig {
            voxel_m: 1.0,
            normal_radius_m: 2.0,
            feature_radius_m: 5.0,
            inlier_m: 1.5,
            edge_ratio: 0.9,
            max_iterations: 20000,
            seed: 1,
            distinct_m: 3.0,
            distinct_deg: 20.0,
        }
    }
}

/// The outcome of global registration.
#[derive(Clone, Debug)]
pub struct GlobalResult {
    pub target_from_source: Isometry3<f64>,
    pub inliers: usize,
    pub correspondences: usize,
    /// Inliers of the best distinct hypothesis / inliers of the best (0 = unique, 1 = ambiguous).
    pub uniqueness: f64,
}

fn features(points: &[Vector3<f64>], cfg: &GlobalConfig) -> (Vec<Vector3<f64>>, Vec<Feature>) {
    let down = voxel_downsample(points, cfg.voxel_m);
    let g = Grid::new(&down, cfg.normal_radius_m);
    let normals = estimate_normals(&g, cfg.normal_radius_m, 30, &Vector3::new(0.0, 0.0, 100.0));
    let fg = Grid::new(&down, cfg.feature_radius_m);
    let feats = compute_fpfh(&fg, &normals, cfg.feature_radius_m);
    let mut pts = Vec::new();
    let mut fs = Vec::new();
    for (p, f) in down.iter().zip(feats) {
        if let Some(f) = f {
            pts.push(*p);
            fs.push(f);
        }
    }
    (pts, fs)
}

fn nearest_feature(f: &Feature, set: &[Feature]) -> usize {
    let mut best = (0, f32::INFINITY);
    for (j, g) in set.iter().enumerate() {
        let d: f32 = f.iter().zip(g).map(|(a, b)| (a - b) * (a - b)).sum();
        if d < best.1 {
            best = (j, d);
        }
    }
    best.0
}

/// FPFH + mutual matching + RANSAC; `None` when there are too few features or matches.
pub fn global_register(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    cfg: &GlobalConfig,
) -> Option<GlobalResult> {
    let (sp, sf) = features(source, cfg);
    let (tp, tf) = features(target, cfg);
    if sf.len() < 3 || tf.len() < 3 {
        return None;
    }
    let s2t: Vec<usize> = sf.par_iter().map(|f| nearest_feature(f, &tf)).collect();
    let t2s: Vec<usize> = tf.par_iter().map(|f| nearest_feature(f, &sf)).collect();
    let corr: Vec<(Vector3<f64>, Vector3<f64>)> = s2t
        .iter()
        .enumerate()
        .filter(|&(i, &j)| t2s[j] == i)
        .map(|(i, &j)| (sp[i], tp[j]))
        .collect();
    if corr.len() < 3 {
        return None;
    }
    let count_inliers = |t: &Isometry3<f64>| {
        corr.iter()
            .filter(|(s, d)| ((t * nalgebra::Point3::from(*s)).coords - d).norm() < cfg.inlier_m)
            .count()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut hyps: Vec<(usize, Isometry3<f64>)> = Vec::new();
    for _ in 0..cfg.max_iterations {
        let idx = [0; 3].map(|_| rng.random_range(0..corr.len()));
        if idx[0] == idx[1] || idx[1] == idx[2] || idx[0] == idx[2] {
            continue;
        }
        let (s, d): (Vec<_>, Vec<_>) = idx.iter().map(|&i| corr[i]).unzip();
        let edges_ok = (0..3).all(|a| {
            let b = (a + 1) % 3;
            let (ls, ld) = ((s[a] - s[b]).norm(), (d[a] - d[b]).norm());
            ls.min(ld) >= cfg.edge_ratio * ls.max(ld) && ls > 0.5
        });
        if !edges_ok {
            continue;
        }
        let Some(t) = kabsch(&s, &d) else { continue };
        if s.iter()
            .zip(&d)
            .any(|(a, b)| ((t * nalgebra::Point3::from(*a)).coords - b).norm() > cfg.inlier_m)
        {
            continue;
        }
        hyps.push((count_inliers(&t), t));
    }
    hyps.sort_by_key(|h| std::cmp::Reverse(h.0));
    let (best_n, best_t) = *hyps.first()?;
    // Refine with all inliers of the best hypothesis.
    let (s_in, d_in): (Vec<_>, Vec<_>) = corr
        .iter()
        .filter(|(s, d)| ((best_t * nalgebra::Point3::from(*s)).coords - d).norm() < cfg.inlier_m)
        .copied()
        .unzip();
    let refined = kabsch(&s_in, &d_in).unwrap_or(best_t);
    let second = hyps
        .iter()
        .find(|(_, t)| {
            translation_error(t, &refined) > cfg.distinct_m
                || rotation_error_deg(t, &refined) > cfg.distinct_deg
        })
        .map_or(0, |h| h.0);
    Some(GlobalResult {
        target_from_source: refined,
        inliers: count_inliers(&refined).max(best_n),
        correspondences: corr.len(),
        uniqueness: second as f64 / best_n.max(1) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::icp::{IcpConfig, icp};
    use crate::synthetic::street_cloud;

    #[test]
    fn global_registration_recovers_an_arbitrary_start_on_a_street() {
        let target = street_cloud(70.0, 0.15, 5, 1);
        // An arbitrary pose: 150 degrees of yaw and metres of offset (RANSAC needs no initial guess).
        let truth = Isometry3::new(
            Vector3::new(6.0, -3.5, 0.2),
            Vector3::new(0.0, 0.0, 150f64.to_radians()),
        );
        // The source sees an overlapping but different stretch, sampled independently.
        let source: Vec<Vector3<f64>> = street_cloud(70.0, 0.15, 5, 2)
            .iter()
            .filter(|p| p.x > -25.0)
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords)
            .collect();
        let g = global_register(&source, &target, &GlobalConfig::default()).expect("registration");
        let refined = icp(
            &source,
            &target,
            &g.target_from_source,
            &IcpConfig::default(),
        );
        let (te, re) = (
            translation_error(&refined.target_from_source, &truth),
            rotation_error_deg(&refined.target_from_source, &truth),
        );
        assert!(
            te < 0.1 && re < 0.5,
            "global {:?} then ICP: error {te} m, {re} deg",
            g
        );
        assert!(g.uniqueness < 0.9, "{g:?}");
    }
}
