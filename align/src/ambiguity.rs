//! Degeneracy-aware acceptance: is an alignment's minimum the only one along its weakest
//! direction?
//!
//! On a street that repeats along itself (a one-sided street of similar facades, lamps and trees
//! at a fixed spacing) the cloud-to-cloud cost has several minima metres apart along the street,
//! with the right rotation and nearly the same fitness and RMSE; ICP converges to whichever is
//! nearest its start. Fitness and RMSE cannot tell the minima apart, the cost along the weak
//! direction can (as degeneracy-aware ICP looks at the Hessian's weakest directions: Zhang and
//! Singh, ICRA 2016; X-ICP, T-RO 2023). So before a solution is accepted:
//!
//! 1. the weakest horizontal direction `d` of the translation (the eigenvector of the smallest
//!    eigenvalue of the xy block of `J^T J` at the solution: along the street);
//! 2. the truncated cost `C(s) = mean_q min(|T q + s d - nn(T q + s d)|^2, tau^2) / tau^2` of the
//!    query points at offsets `s` in `[-range_m, range_m]` (0 = the solution);
//! 3. the other minima of `C` farther than `min_separation_m` (each the lowest within
//!    `min_separation_m` around it), the lowest `max_candidates` of them, are refined by the same
//!    ICP from there and scored again at their own optimum;
//! 4. the solution is accepted only when no such minimum comes within `max_cost_ratio` of its own
//!    cost: `(C(0) + f) / (C(other) + f) < max_cost_ratio`, `f` = [`COST_FLOOR`] (a lower
//!    minimum elsewhere gives a ratio above 1).

use nalgebra::{Isometry3, Matrix2, Point3, Translation3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::grid::{Grid, reach_beyond, thin, voxel_downsample};
use crate::icp::{IcpConfig, IcpResult, icp};
use rayon::prelude::*;

/// The uniqueness test of a solution along its weakest direction.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AmbiguityConfig {
    pub enabled: bool,
    /// Probe offsets along the weak direction up to this far, metres: more than the odometry's
    /// drift over a window plus the longest repeating structure (lamp and tree spacing, facades).
    pub range_m: f64,
    pub step_m: f64,
    /// The cost's truncation radius tau, metres.
    pub radius_m: f64,
    /// Minima closer than this to the solution are the solution's own basin.
    pub min_separation_m: f64,
    /// Refuse when another minimum's cost is within this ratio of the solution's.
    pub max_cost_ratio: f64,
    /// Query points the cost is evaluated on (a stride through the downsampled cloud).
    pub max_points: usize,
    /// Voxel of the clouds the cost is evaluated on, metres.
    pub voxel_m: f64,
    /// Other minima refined by ICP, the lowest first.
    pub max_candidates: usize,
}

impl Default for AmbiguityConfig {
    fn default() -> Self {
        AmbiguityConfig {
            enabled: true,
            range_m: 10.0,
            step_m: 0.2,
            radius_m: 0.3,
            min_separation_m: 1.0,
            max_cost_ratio: 0.8,
            max_points: 4000,
            voxel_m: 0.15,
            max_candidates: 3,
        }
    }
}

impl AmbiguityConfig {
    pub fn validate(&self) -> Result<(), String> {
        use relockit_core::config_file::check_range;
        check_range("ambiguity.range_m", self.range_m, 0.0, 200.0)?;
        check_range("ambiguity.step_m", self.step_m, 0.01, 10.0)?;
        check_range("ambiguity.radius_m", self.radius_m, 0.01, 10.0)?;
        check_range(
            "ambiguity.min_separation_m",
            self.min_separation_m,
            0.0,
            100.0,
        )?;
        check_range("ambiguity.max_cost_ratio", self.max_cost_ratio, 0.0, 10.0)?;
        check_range("ambiguity.max_points", self.max_points as f64, 10.0, 1e7)?;
        check_range("ambiguity.voxel_m", self.voxel_m, 0.0, 10.0)?;
        check_range(
            "ambiguity.max_candidates",
            self.max_candidates as f64,
            0.0,
            100.0,
        )
    }
}

/// What the probe found.
#[derive(Clone, Debug, PartialEq)]
pub struct Probe {
    /// The weak direction (unit, reference frame).
    pub direction: Vector3<f64>,
    /// The solution's cost `C(0)`.
    pub cost: f64,
    /// The most competitive other minimum: its offset from the solution along `direction`
    /// (metres, after its own ICP) and its cost.
    pub other: Option<(f64, f64)>,
}

/// Costs this small (a fraction of `tau^2`) are the clouds' own noise: the ratio compares
/// `C + COST_FLOOR`, so two near-perfect matches count as equally good instead of their ratio
/// being one rounding error over another.
pub const COST_FLOOR: f64 = 0.01;

impl Probe {
    /// `(C(0) + floor) / (C(other) + floor)` (0 without another minimum).
    pub fn ratio(&self) -> f64 {
        self.other
            .map_or(0.0, |(_, c)| (self.cost + COST_FLOOR) / (c + COST_FLOOR))
    }

    /// Why the solution is ambiguous under `cfg`, or `None` when it is unique.
    pub fn verdict(&self, cfg: &AmbiguityConfig) -> Option<String> {
        let (offset, _) = self.other?;
        let r = self.ratio();
        (r >= cfg.max_cost_ratio).then(|| {
            format!(
                "ambiguous along the street (second minimum {offset:+.2} m away, cost ratio {r:.2})"
            )
        })
    }
}

/// The weakest horizontal translation direction of `source` moved by `t` onto `target`: the
/// eigenvector of the smallest eigenvalue of `sum n_xy n_xy^T` over the matched points, `n` the
/// target's surface normal there (a plane fit of the target points within `2 radius`): the
/// translational information of point-to-plane ICP, whose weakest direction on a street is along
/// it.
fn weakest_direction(
    source: &[Vector3<f64>],
    target: &Grid,
    t: &Isometry3<f64>,
    radius: f64,
) -> Vector3<f64> {
    // Each point's term in parallel, summed in order (the same sum on any number of threads).
    let terms: Vec<Option<Matrix2<f64>>> = source
        .par_iter()
        .map(|p| {
            let q = (t * Point3::from(*p)).coords;
            let near = target.within(&q, 2.0 * radius);
            if near.len() < 5 {
                return None;
            }
            let pts: Vec<Vector3<f64>> = near.iter().map(|(i, _)| target.points()[*i]).collect();
            let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let cov = pts
                .iter()
                .map(|x| (x - mean) * (x - mean).transpose())
                .sum::<nalgebra::Matrix3<f64>>();
            let e = nalgebra::SymmetricEigen::new(cov);
            let k = e.eigenvalues.imin();
            let n = e.eigenvectors.column(k).into_owned();
            let nxy = Vector2::new(n.x, n.y);
            Some(nxy * nxy.transpose())
        })
        .collect();
    let mut info = Matrix2::zeros();
    for m in terms.into_iter().flatten() {
        info += m;
    }
    let e = nalgebra::SymmetricEigen::new(info);
    let k = e.eigenvalues.imin();
    let d = e.eigenvectors.column(k);
    let v = Vector3::new(d[0], d[1], 0.0);
    if v.norm() > 0.0 {
        v.normalize()
    } else {
        Vector3::x()
    }
}

/// The truncated cost of `source` moved by `t` against `target` (see the module docs).
fn cost(source: &[Vector3<f64>], target: &Grid, t: &Isometry3<f64>, radius: f64) -> f64 {
    if source.is_empty() {
        return 1.0;
    }
    let r2 = radius * radius;
    let sum: f64 = source
        .iter()
        .map(|p| {
            let q = (t * Point3::from(*p)).coords;
            target.nearest(&q, radius).map_or(r2, |(_, d)| d * d)
        })
        .sum();
    sum / (source.len() as f64 * r2)
}

/// `cost` at each of `offsets` (ascending) of `t_at(offset)`. Point by point along the
/// offsets, each nearest neighbour searched within the distance of the previous offset's
/// (it bounds the new one, the step apart: on a wall along the direction the partner stays
/// near), then summed per offset in the points' order, as `cost` sums: the same costs.
fn profile(
    source: &[Vector3<f64>],
    target: &Grid,
    offsets: &[f64],
    t_at: &(dyn Fn(f64) -> Isometry3<f64> + Sync),
    radius: f64,
) -> Vec<f64> {
    if source.is_empty() {
        return vec![1.0; offsets.len()];
    }
    let r2 = radius * radius;
    let poses: Vec<Isometry3<f64>> = offsets.iter().map(|&s| t_at(s)).collect();
    // Squared distances (truncated), one row of offsets per point.
    let rows: Vec<Vec<f64>> = source
        .par_iter()
        .map(|p| {
            let mut last: Option<usize> = None;
            poses
                .iter()
                .map(|t| {
                    let q = (t * Point3::from(*p)).coords;
                    let reach = last.map_or(radius, |j| {
                        reach_beyond((q - target.points()[j]).norm(), radius)
                    });
                    let found = target.nearest(&q, reach);
                    last = found.map(|(j, _)| j);
                    found.map_or(r2, |(_, d)| d * d)
                })
                .collect()
        })
        .collect();
    (0..offsets.len())
        .map(|k| rows.iter().map(|row| row[k]).sum::<f64>() / (source.len() as f64 * r2))
        .collect()
}

/// Probes the solution `t` (`target_from_source`) of `source` onto `target` along its weakest
/// direction; `icp_cfg` refines the other minima.
pub fn probe(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    t: &Isometry3<f64>,
    icp_cfg: &IcpConfig,
    cfg: &AmbiguityConfig,
) -> Probe {
    probe_with(
        source,
        target,
        t,
        &|start| icp(source, target, start, icp_cfg),
        cfg,
    )
}

/// `probe` with the other minima refined by `refine` (the ICP from a start, e.g. on clouds
/// already prepared for it).
pub fn probe_with(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    t: &Isometry3<f64>,
    refine: &(dyn Fn(&Isometry3<f64>) -> IcpResult + Sync),
    cfg: &AmbiguityConfig,
) -> Probe {
    let src = thin(voxel_downsample(source, cfg.voxel_m), cfg.max_points);
    let tgt = voxel_downsample(target, cfg.voxel_m);
    let grid = Grid::new(&tgt, cfg.radius_m);
    let direction = weakest_direction(&src, &grid, t, cfg.radius_m);
    let shifted = |s: f64| Translation3::from(direction * s) * t;
    let n = (cfg.range_m / cfg.step_m).floor() as i64;
    let offsets: Vec<f64> = (-n..=n).map(|k| k as f64 * cfg.step_m).collect();
    let costs = profile(&src, &grid, &offsets, &shifted, cfg.radius_m);
    let here = cost(&src, &grid, t, cfg.radius_m);
    // The other minima of the profile, the lowest first: offsets whose cost is the lowest within
    // `min_separation_m` on either side (a dip of its own, not a ripple on a slope: the probe
    // direction is only nearly along the street, so far offsets also pay a small lateral
    // offset, and the profile rises with distance; each candidate's own ICP removes that).
    let sep = (cfg.min_separation_m / cfg.step_m).ceil() as usize;
    let mut minima: Vec<(f64, f64)> = (0..costs.len())
        .filter(|&k| offsets[k].abs() >= cfg.min_separation_m && costs[k] < 1.0)
        .filter(|&k| {
            let lo = k.saturating_sub(sep);
            let hi = (k + sep).min(costs.len() - 1);
            (lo..=hi).all(|j| costs[k] <= costs[j])
        })
        .map(|k| (offsets[k], costs[k]))
        .collect();
    minima.sort_by(|a, b| a.1.total_cmp(&b.1));
    minima.truncate(cfg.max_candidates);
    // Each at its own optimum (the profile holds the other five degrees of freedom at the
    // solution's, which a second minimum need not share exactly), the candidates at once.
    let refined: Vec<Option<(f64, f64)>> = minima
        .par_iter()
        .map(|&(s, _)| {
            let r = refine(&shifted(s));
            let moved = r.target_from_source.translation.vector - t.translation.vector;
            let along = moved.dot(&direction);
            (along.abs() >= cfg.min_separation_m).then(|| {
                (
                    along,
                    cost(&src, &grid, &r.target_from_source, cfg.radius_m),
                )
            })
        })
        .collect();
    let mut other: Option<(f64, f64)> = None;
    for (along, c) in refined.into_iter().flatten() {
        if other.is_none_or(|(_, oc)| c < oc) {
            other = Some((along, c));
        }
    }
    Probe {
        direction,
        cost: here,
        other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A one-sided street of identical posts every 6 m (and a flat wall behind them): shifted
    /// by one spacing the clouds match as well as at the truth, so the probe finds a second
    /// minimum about 6 m away with a cost ratio near 1; with one post out of line the street no
    /// longer repeats and the solution is unique.
    #[test]
    fn a_periodic_street_is_ambiguous_and_a_broken_period_is_not() {
        let street = |odd: bool| -> Vec<Vector3<f64>> {
            let mut pts = Vec::new();
            for i in 0..400 {
                let x = i as f64 * 0.1 - 20.0;
                for k in 0..20 {
                    let z = k as f64 * 0.3;
                    // A flat wall at y = 6 (uninformative along x) ...
                    pts.push(Vector3::new(x, 6.0, z));
                }
                // ... and the ground.
                for k in 0..30 {
                    pts.push(Vector3::new(x, k as f64 * 0.2 - 3.0, 0.0));
                }
            }
            // Posts every 6 m in front of the wall, one moved by 2 m when `odd`.
            for p in 0..7 {
                let x0 = p as f64 * 6.0 - 18.0 + if odd && p == 3 { 2.0 } else { 0.0 };
                for k in 0..30 {
                    for a in 0..8 {
                        let ang = a as f64 * std::f64::consts::TAU / 8.0;
                        pts.push(Vector3::new(
                            x0 + 0.15 * ang.cos(),
                            4.0 + 0.15 * ang.sin(),
                            k as f64 * 0.15,
                        ));
                    }
                }
            }
            pts
        };
        let cfg = AmbiguityConfig::default();
        let icp_cfg = IcpConfig::default();
        let t = Isometry3::identity();
        // The query sees the middle 24 m of the street (its own window).
        let window = |pts: &[Vector3<f64>]| -> Vec<Vector3<f64>> {
            pts.iter().filter(|p| p.x.abs() < 12.0).copied().collect()
        };
        let periodic = street(false);
        let p = probe(&window(&periodic), &periodic, &t, &icp_cfg, &cfg);
        assert!(
            p.direction.x.abs() > 0.95,
            "along the street: {:?}",
            p.direction
        );
        let (offset, _) = p.other.expect("a second minimum");
        assert!((offset.abs() - 6.0).abs() < 0.5, "{p:?}");
        assert!(p.verdict(&cfg).is_some(), "{p:?}");
        let broken = street(true);
        let p = probe(&window(&broken), &broken, &t, &icp_cfg, &cfg);
        assert!(p.verdict(&cfg).is_none(), "{p:?}, ratio {}", p.ratio());
    }
}
