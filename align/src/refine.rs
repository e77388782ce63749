//! Drift-aware refinement of a window's solution with the rig's 3D lidar.
//!
//! A window accumulated along odometry is stretched and bent by the odometry's drift (about 1 %
//! of scale over 60 m is tens of centimetres at its ends), so the cloud-to-cloud registration of
//! two windows is off by centimetres to decimetres even when ICP converges perfectly. A spinning
//! lidar's scan is taken in one instant: it needs no odometry at all. So around each frame of the
//! pair a short local map is built from the 3D scans within `span_m` of travel, each scan placed
//! by scan-to-map ICP against the scans already in it (starting at the frame's own scan, with the
//! odometry as the starting guess: over a few metres it is off by millimetres to centimetres,
//! which the ICP removes), and the query's local map is registered to the reference's, starting
//! from the window's solution. The window's solution is kept where the local maps cannot pin it
//! (too few matches, or a direction the local geometry does not constrain).

use nalgebra::{Isometry3, Matrix6, Point3, Vector3};
use serde::{Deserialize, Serialize};

use crate::accumulate::SequenceScans;
use crate::grid::{VoxelCentroids, voxel_downsample};
use crate::icp::{IcpConfig, IcpResult, IcpStage, Levels, Prepared, icp, icp_prepared};
use crate::verdict::{FrameResult, Limits, judge};
use relockit_core::outputs::alignment::AlignPath;

/// How the window's solution is refined.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RefineConfig {
    /// Refine with the 3D lidar (off: the paper's procedure, accumulation + registration only).
    pub enabled: bool,
    /// The 3D lidar (empty = the rig's first spinning lidar; none in the rig = no refinement).
    pub lidar: String,
    /// Travel on either side of the frame whose scans form its local map, metres (0 = the frame's
    /// own scan only).
    pub span_m: f64,
    /// De-duplication voxel of each scan and of the local maps.
    pub voxel_m: f64,
    /// Scan-to-map ICP that places each scan of a local map.
    pub scan_icp: IcpConfig,
    /// Local-map-to-local-map ICP from the window's solution.
    pub icp: IcpConfig,
    /// Acceptance of the refined pose.
    pub min_fitness: f64,
    pub max_rmse_m: f64,
    pub min_translation_constraint: f64,
    /// How far the refinement may move the window's solution (the window's own error, from the
    /// odometry's drift over its 60 m, reaches about half a metre).
    pub max_move_m: f64,
    pub max_move_deg: f64,
    /// How far it may move the solution of a window whose translation was unconstrained (a
    /// corridor): such a window's position along the street is not known to half a metre.
    pub max_move_unconstrained_m: f64,
    /// Keep the window's solution of a pair the refinement cannot confirm (its local maps fail a
    /// check, or they move it beyond the limit). Off by default: such solutions were measured
    /// 0.08-0.62 m off (median per kind, two new towns), against 0.003 m for refined ones; a
    /// pair is then "could not align". On, a rig's labels keep more pairs at decimetre error.
    pub keep_window: bool,
    /// Added to a refined pose's ICP covariance, per axis (the ICP's counts every correspondence
    /// as independent, and the local maps' own placement error is not in it), so that the
    /// sigmas in `poses.csv` cover the true error: translation metres, rotation degrees (0.04:
    /// 95-97 % of medium's rotation errors within 2 sigma, against 64-67 % at 0.012; 0.004 m:
    /// with the scans a local map's ICP cannot place kept at their odometry placement, 75-79 %
    /// of medium `test_b`'s translation errors were within 2 sigma at 0.002).
    pub sigma_floor_m: f64,
    pub sigma_floor_deg: f64,
    /// The refined pose's covariance (floor included) is divided by `fitness^exponent`: the
    /// ICP's covariance counts every correspondence as independent, and the local maps' points
    /// that found no partner within reach are where its error hides. 2 (each sigma times
    /// 1/fitness) was chosen on the random towns 1001-1004, whose pairs beyond 5 sigma were
    /// low-fitness 3D-lidar pins; `docs/benchmarks/towns.md` has the towns measured with it.
    pub sigma_fitness_exponent: f64,
    /// The written sigma's translation floor is at least this fraction of the refined pose's
    /// inlier RMSE: on random towns 1005-1006 the refined pairs with an RMSE above 0.025 m (18
    /// camera pairs, a turn's distorted local maps) were 0.04-0.05 m off at 0.009 m sigma, the
    /// others 0.005 m (median) at 0.009 m. This and the next term are added to the sigma in
    /// `poses.csv` only: the sequence solution weighs the pairs by the ICP covariance and the
    /// floor above, so that they do not move a pose.
    pub sigma_floor_rmse_fraction: f64,
    /// The written sigma's share of the ICP's covariance is this many times the covariance: it
    /// counts each of its thousands of correspondences as an independent measurement, while the
    /// local maps' errors are shared by neighbouring points over metres. Where the geometry
    /// constrains a direction well the floor still dominates; along a weak one (a corridor the
    /// 3D lidar pinned) this term is what grows. 16 (those sigmas times 4) was chosen on towns
    /// 1005-1006, whose corridor pin beyond 5 sigma had an RMSE and fitness like the pins that
    /// were covered.
    pub sigma_correlation_factor: f64,
    /// A pair whose written translation sigma (`poses.csv`, the largest of its camera pairs) is
    /// above this (or not a number) is refused after the sequence solution, which runs with the
    /// refinement (without it, the window ICP's sigma is written unchecked): the largest error measured on the
    /// random towns 1005-1016 was 3.7 of its sigmas, so a pair at 0.025 m is within 0.1 m at 4
    /// sigmas. On towns 1007-1016 it refused 1.4 % of the camera pairs (5.6 % of town 1011's),
    /// among them a corridor pin 0.108 m off at a sigma of 0.031 m (`bench towns --max-sigma`).
    pub max_sigma_m: f64,
    /// A refined pose is accepted only when it is the only minimum of the local maps' cost along
    /// their weakest direction (a street that repeats along itself has several).
    pub ambiguity: crate::ambiguity::AmbiguityConfig,
}

fn stage(voxel_m: f64, max_correspondence_m: f64, iterations: usize) -> IcpStage {
    IcpStage {
        voxel_m,
        max_correspondence_m,
        iterations,
    }
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            enabled: true,
            lidar: String::new(),
            // 2.5 m, up from 1: denser local maps (medium `val_b` soft rain: 100 % of its pairs
            // aligned, p95 0.012 m, against 95 % and 0.022 m at 1 m).
            span_m: 2.5,
            voxel_m: 0.1,
            // Over 2.5 m of travel the odometry's rotation is good to ~0.05 deg, better than ICP
            // of sparse scans gives; its translation is off by its scale error: so the scans of
            // a local map are placed by their translation only.
            scan_icp: IcpConfig {
                stages: vec![stage(0.1, 0.2, 30)],
                translation_only: true,
                max_source_points: 5000,
                ..IcpConfig::default()
            },
            icp: IcpConfig {
                stages: vec![
                    stage(0.3, 0.8, 30),
                    stage(0.15, 0.3, 30),
                    stage(0.1, 0.15, 40),
                ],
                max_source_points: 5000,
                ..IcpConfig::default()
            },
            min_fitness: 0.1,
            max_rmse_m: 0.1,
            min_translation_constraint: 0.01,
            max_move_m: 1.0,
            max_move_deg: 2.0,
            max_move_unconstrained_m: 2.0,
            keep_window: false,
            sigma_floor_m: 0.004,
            sigma_floor_deg: 0.04,
            sigma_fitness_exponent: 2.0,
            sigma_floor_rmse_fraction: 0.25,
            sigma_correlation_factor: 16.0,
            max_sigma_m: 0.025,
            ambiguity: crate::ambiguity::AmbiguityConfig::default(),
        }
    }
}

impl RefineConfig {
    fn limits(&self) -> Limits {
        Limits {
            min_fitness: self.min_fitness,
            max_rmse_m: self.max_rmse_m,
            min_translation_constraint: self.min_translation_constraint,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        for (k, v, lo, hi) in [
            ("refine.span_m", self.span_m, 0.0, 100.0),
            ("refine.voxel_m", self.voxel_m, 0.0, 1.0),
            ("refine.min_fitness", self.min_fitness, 0.0, 1.0),
            ("refine.max_rmse_m", self.max_rmse_m, 0.0, 10.0),
            (
                "refine.min_translation_constraint",
                self.min_translation_constraint,
                0.0,
                1.0,
            ),
            ("refine.max_move_m", self.max_move_m, 0.0, 100.0),
            ("refine.max_move_deg", self.max_move_deg, 0.0, 180.0),
            ("refine.sigma_floor_m", self.sigma_floor_m, 0.0, 1.0),
            ("refine.sigma_floor_deg", self.sigma_floor_deg, 0.0, 10.0),
            (
                "refine.sigma_fitness_exponent",
                self.sigma_fitness_exponent,
                0.0,
                4.0,
            ),
            (
                "refine.sigma_floor_rmse_fraction",
                self.sigma_floor_rmse_fraction,
                0.0,
                10.0,
            ),
            (
                "refine.sigma_correlation_factor",
                self.sigma_correlation_factor,
                1.0,
                1e6,
            ),
            ("refine.max_sigma_m", self.max_sigma_m, 0.0, 100.0),
            (
                "refine.max_move_unconstrained_m",
                self.max_move_unconstrained_m,
                0.0,
                100.0,
            ),
        ] {
            relockit_core::config_file::check_range(k, v, lo, hi)?;
        }
        self.ambiguity.validate()
    }
}

/// The scans of a sequence's 3D lidar, for local maps around its frames.
pub struct LocalMaps<'a> {
    scans: &'a SequenceScans,
    cfg: &'a RefineConfig,
}

impl<'a> LocalMaps<'a> {
    pub fn new(scans: &'a SequenceScans, cfg: &'a RefineConfig) -> Self {
        LocalMaps { scans, cfg }
    }

    /// The local map around `frame` in that frame's vehicle coordinates: the scan nearest the
    /// frame (placed by odometry over less than a scan period), then the others within `span_m`
    /// in order of their distance from it, each placed by ICP against the map so far (by the
    /// odometry where the ICP cannot place it).
    pub fn around(&self, frame: usize) -> Vec<Vector3<f64>> {
        let s = self.scans;
        let frame = frame.min(s.frame_odom.len() - 1);
        let centre = s.frame_distance[frame];
        let vehicle_from_odom = s.frame_odom[frame].inverse();
        // Every scan by its travel from the frame (ties by index); those within the span, or
        // the nearest alone when the span is shorter than the scan spacing.
        let from_frame = |k: usize| (s.scan_distance[k] - centre).abs();
        let mut order: Vec<usize> = (0..s.scans.len()).collect();
        order.sort_by(|&a, &b| from_frame(a).total_cmp(&from_frame(b)).then(a.cmp(&b)));
        let within = order
            .iter()
            .take_while(|&&k| from_frame(k) <= self.cfg.span_m.max(0.0))
            .count();
        order.truncate(within.max(1));
        let place = |k: usize| -> Vec<Vector3<f64>> {
            let pts: Vec<Vector3<f64>> = s.scans[k]
                .iter()
                .map(|p| (vehicle_from_odom * Point3::from(*p)).coords)
                .collect();
            voxel_downsample(&pts, self.cfg.voxel_m)
        };
        // The map so far, downsampled (the scan ICP's target). When the scan ICP's voxels are
        // the map's, its inputs are already downsampled and go in as given; else it is given
        // the map's scans as they were added.
        let mut map = VoxelCentroids::new(self.cfg.voxel_m, 0);
        let as_given = self
            .cfg
            .scan_icp
            .stages
            .iter()
            .all(|st| st.voxel_m == self.cfg.voxel_m);
        let scan_icp = if as_given {
            IcpConfig {
                stages: (self.cfg.scan_icp.stages.iter())
                    .map(|st| IcpStage {
                        voxel_m: 0.0,
                        ..st.clone()
                    })
                    .collect(),
                ..self.cfg.scan_icp.clone()
            }
        } else {
            self.cfg.scan_icp.clone()
        };
        let mut added: Vec<Vector3<f64>> = Vec::new();
        for (i, &k) in order.iter().enumerate() {
            let scan = place(k);
            if i == 0 || scan_icp.stages.is_empty() {
                // The frame's own scan; or, without a scan ICP, placed by odometry alone (over
                // a short span it is off by millimetres).
                map.extend(&scan);
                if !as_given {
                    added.extend(&scan);
                }
                continue;
            }
            let target = if as_given {
                map.centroids_as_met()
            } else {
                added.clone()
            };
            let r = icp(&scan, &target, &Isometry3::identity(), &scan_icp);
            // A scan ICP cannot place (too little overlap, or a scan that sees mostly ground,
            // which leaves the translation unconstrained) keeps its odometry placement, off by
            // a centimetre or two over the span: dropping it left such places a single sparse
            // scan, whose rings the other sequence's scans do not meet within the ICP's reach.
            let placed: Vec<Vector3<f64>> = if judge(&r, &self.cfg.limits(), None).is_ok() {
                scan.iter()
                    .map(|p| (r.target_from_source * Point3::from(*p)).coords)
                    .collect()
            } else {
                scan
            };
            map.extend(&placed);
            if !as_given {
                added.extend(placed);
            }
        }
        map.centroids()
    }
}

/// The refined `refvehicle_from_queryvehicle`, or why the local maps cannot confirm the window's
/// solution; the move from a window whose translation was `unconstrained` may be larger.
pub fn refine(
    reference: &[Vector3<f64>],
    query: &[Vector3<f64>],
    window: &Isometry3<f64>,
    unconstrained: bool,
    cfg: &RefineConfig,
) -> Result<IcpResult, String> {
    let raw = icp(query, reference, window, &cfg.icp);
    refine_with_candidate(raw, window, unconstrained, cfg)
        .map(|(r, _)| r)
        .map_err(|(why, _)| why)
}

/// Why a refinement was refused, and its result as a candidate for the sequence solution.
type Refused = (String, Option<Box<crate::graph::Candidate>>);

/// `refine` from the local maps' ICP result `raw`, and for a refinement that failed only its fitness or translation-constraint check,
/// the result as a candidate for the sequence-level solution (`graph::Candidate`); an accepted
/// one with the variance its written sigma adds (`FrameResult::unmodelled`).
fn refine_with_candidate(
    raw: IcpResult,
    window: &Isometry3<f64>,
    unconstrained: bool,
    cfg: &RefineConfig,
) -> Result<(IcpResult, Matrix6<f64>), Refused> {
    // Scaled by 1/fitness^exponent (see `sigma_fitness_exponent`); a failed ICP's fitness may
    // be 0, and its result is refused below anyway.
    let inflate = raw.fitness.max(0.05).powf(-cfg.sigma_fitness_exponent);
    let floor = crate::graph::diagonal(
        cfg.sigma_floor_m.powi(2),
        cfg.sigma_floor_deg.to_radians().powi(2),
    ) * inflate;
    let raw = IcpResult {
        covariance: raw.covariance.map(|c| c * inflate),
        ..raw
    };
    let r = IcpResult {
        covariance: raw.covariance.map(|c| c + floor),
        ..raw.clone()
    };
    // What the written sigma adds (`sigma_correlation_factor`, `sigma_floor_rmse_fraction`); a
    // failed ICP's RMSE may be infinite, and its result is refused below anyway.
    let rmse = if raw.inlier_rmse.is_finite() {
        raw.inlier_rmse
    } else {
        0.0
    };
    let floor_excess =
        ((cfg.sigma_floor_rmse_fraction * rmse).powi(2) - cfg.sigma_floor_m.powi(2)).max(0.0);
    let unmodelled = raw.covariance.map_or(Matrix6::zeros(), |c| {
        c * (cfg.sigma_correlation_factor - 1.0)
    }) + crate::graph::diagonal(floor_excess, 0.0) * inflate;
    let max_move_m = if unconstrained {
        cfg.max_move_unconstrained_m
    } else {
        cfg.max_move_m
    };
    let prior = Some((
        window,
        max_move_m,
        cfg.max_move_deg,
        "the window's solution",
    ));
    judge(&r, &cfg.limits(), prior).map_err(|why| {
        let loose = Limits {
            min_fitness: 0.0,
            min_translation_constraint: 0.0,
            ..cfg.limits()
        };
        let candidate = judge(&r, &loose, prior)
            .is_ok()
            .then(|| {
                crate::graph::Candidate::from_icp(&raw, cfg.min_translation_constraint, &floor)
            })
            .flatten()
            .map(Box::new);
        (why, candidate)
    })?;
    Ok((r, unmodelled))
}

/// Where a refinement's time went, seconds (`window_NNNN/relockit.json`, `bench/open3d_align.py`).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct RefineSeconds {
    /// Building both local maps (scan-to-map ICP of the 3D scans within the span).
    pub local_maps: f64,
    /// The local-map-to-local-map ICP.
    pub icp: f64,
    /// The uniqueness test along the weakest direction.
    pub ambiguity: f64,
}

/// Refines a frame pair's solution in place from the two local maps: an accepted window solution
/// is replaced by the refined pose, or, when the local maps cannot confirm it, the pair fails
/// (unless `keep_window`); a pair that failed only because its window left the
/// translation unconstrained (a corridor) is aligned when the local maps pin it, and stays
/// failed, with both reasons, when they do not. A pair whose window gave no pose at all starts
/// from `guess` (the chained guess: the last solution moved by both odometries, off by
/// centimetres over a few metres) and is treated as a corridor's.
pub fn apply(
    r: &mut FrameResult,
    reference: &LocalMaps,
    query: &LocalMaps,
    cfg: &RefineConfig,
    guess: Option<(Isometry3<f64>, AlignPath)>,
) -> RefineSeconds {
    let mut seconds = RefineSeconds::default();
    // A corridor window's position along the street is arbitrary; the chained guess's is off
    // by the odometry's drift since the last solution: it is the better start.
    let (start, corridor, from_guess) = match (r.solution.pose, r.unconstrained, guess) {
        (Some(p), _, _) => (p, None, false),
        (None, Some((path, _)), Some((g, AlignPath::Chained))) => (g, Some(path), false),
        (None, Some((path, p)), _) => (p, Some(path), false),
        (None, None, Some((p, path))) => (p, Some(path), true),
        (None, None, None) => return seconds,
    };
    let clock = std::time::Instant::now();
    let (rm, qm) = rayon::join(
        || reference.around(r.ref_frame),
        || query.around(r.query_frame),
    );
    seconds.local_maps = clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    // The local maps prepared once for the refinement's ICP and the uniqueness test's.
    let (src, tgt) = rayon::join(
        || Levels::source(&qm, &cfg.icp),
        || Levels::target(&rm, &cfg.icp),
    );
    let prepared = Prepared::new(&tgt, &cfg.icp);
    let run = |from: &Isometry3<f64>| icp_prepared(&src, &prepared, from, &cfg.icp);
    let refined = refine_with_candidate(run(&start), &start, corridor.is_some(), cfg);
    seconds.icp = clock.elapsed().as_secs_f64();
    let clock = std::time::Instant::now();
    let refined = refined.map_err(|(why, candidate)| {
        r.candidate = candidate.map(|c| *c);
        why
    });
    // A pose that is one of several minima along the street is no answer, and no candidate for
    // the sequence solution either.
    let refined = refined.and_then(|(res, unmodelled)| {
        if !cfg.ambiguity.enabled {
            return Ok((res, unmodelled));
        }
        let p =
            crate::ambiguity::probe_with(&qm, &rm, &res.target_from_source, &run, &cfg.ambiguity);
        match p.verdict(&cfg.ambiguity) {
            Some(why) => {
                r.candidate = None;
                Err(why)
            }
            None => Ok((res, unmodelled)),
        }
    });
    seconds.ambiguity = clock.elapsed().as_secs_f64();
    match (refined, corridor) {
        (Ok((res, unmodelled)), None) => {
            r.solution.pose = Some(res.target_from_source);
            r.covariance = res.covariance;
            r.unmodelled = Some(unmodelled);
            r.solution.reason = format!(
                "refined with the 3D lidar (fitness {:.2}, RMSE {:.3} m)",
                res.fitness, res.inlier_rmse
            );
        }
        (Ok((res, unmodelled)), Some(path)) => {
            r.solution.path = path;
            r.solution.pose = Some(res.target_from_source);
            r.covariance = res.covariance;
            r.unmodelled = Some(unmodelled);
            r.solution.reason = format!(
                "{}, pinned by the 3D lidar (fitness {:.2}, RMSE {:.3} m)",
                if from_guess {
                    "window registration failed, started from the chained guess"
                } else {
                    "window translation unconstrained"
                },
                res.fitness,
                res.inlier_rmse
            );
        }
        (Err(why), None) if cfg.keep_window => {
            r.solution.reason = format!("window solution kept: the 3D lidar refinement {why}");
        }
        (Err(why), None) => {
            r.solution.path = AlignPath::Failed;
            r.solution.pose = None;
            r.covariance = None;
            r.unmodelled = None;
            r.solution.reason = format!(
                "window solution not confirmed: the 3D lidar refinement {why}: could not align"
            );
        }
        (Err(why), Some(_)) => {
            r.solution.reason = format!(
                "{}; the 3D lidar could not pin it either: {why}",
                r.solution.reason
            );
        }
    }
    seconds
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::street_cloud;

    /// On an open square the scans see only the ground, which leaves the scan-to-map ICP's
    /// translation free: the local map keeps every scan of the span at its odometry placement
    /// (a single scan's sparse rings are what another sequence's scans fail to meet).
    #[test]
    fn a_local_map_on_open_ground_keeps_every_scan() {
        let ring = |x: f64| -> Vec<Vector3<f64>> {
            let mut pts = Vec::new();
            for r in [4.0, 6.0, 8.0, 10.0] {
                for k in 0..180 {
                    let a = (k as f64 * 2.0).to_radians();
                    pts.push(Vector3::new(x + r * a.cos(), r * a.sin(), 0.0));
                }
            }
            pts
        };
        let xs: Vec<f64> = (0..5).map(|i| i as f64 * 0.4).collect();
        let scans = SequenceScans {
            sequence: "square".into(),
            frame_odom: xs
                .iter()
                .map(|&x| Isometry3::translation(x, 0.0, 0.0))
                .collect(),
            frame_distance: xs.clone(),
            scan_distance: xs.clone(),
            scans: xs.iter().map(|&x| ring(x)).collect(),
        };
        let cfg = RefineConfig::default();
        let one = voxel_downsample(&ring(0.0), cfg.voxel_m).len();
        let map = LocalMaps::new(&scans, &cfg).around(2);
        assert!(
            map.len() > 3 * one,
            "{} points in the map, {one} in one scan",
            map.len()
        );
        assert!(
            map.iter().all(|p| p.z.abs() < 1e-9),
            "every point on the ground"
        );
    }

    /// The written sigma's terms: none with a factor of 1 and no RMSE floor; with the defaults,
    /// the ICP's share 16 times and at least a quarter of the RMSE per axis; the pose and the
    /// covariance the sequence solution weighs by are the same either way.
    #[test]
    fn the_written_sigma_terms_leave_the_pose_alone() {
        let reference = street_cloud(30.0, 0.2, 4, 1);
        let truth = Isometry3::translation(0.3, 0.1, 0.0);
        // A second noisy copy: a residual of a few millimetres, so that the ICP has a covariance.
        let query: Vec<Vector3<f64>> = street_cloud(30.0, 0.2, 4, 2)
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let jitter = 0.004 * ((i as f64 * 0.73).sin());
                (truth.inverse() * Point3::from(*p)).coords + Vector3::new(0.0, jitter, jitter)
            })
            .collect();
        let run = |cfg: &RefineConfig| {
            let (src, tgt) = (
                Levels::source(&query, &cfg.icp),
                Levels::target(&reference, &cfg.icp),
            );
            let raw = icp_prepared(&src, &Prepared::new(&tgt, &cfg.icp), &truth, &cfg.icp);
            refine_with_candidate(raw, &truth, false, cfg).expect("refined")
        };
        let plain = RefineConfig {
            sigma_correlation_factor: 1.0,
            sigma_floor_rmse_fraction: 0.0,
            ..RefineConfig::default()
        };
        let (a, none) = run(&plain);
        assert!(
            none.norm() <= 1e-9 * a.covariance.map_or(1.0, |c| c.norm()),
            "{none}"
        );
        let cfg = RefineConfig::default();
        let (b, extra) = run(&cfg);
        // The same pose and covariance (to the rounding of the ICP's parallel sums).
        let moved = (a.target_from_source.inverse() * b.target_from_source)
            .translation
            .vector
            .norm();
        assert!(moved < 1e-12, "{moved} m");
        let cov = b.covariance.expect("a covariance");
        assert!((a.covariance.expect("a covariance") - cov).norm() <= 1e-9 * cov.norm());
        let floor = cfg.sigma_floor_m.powi(2) * b.fitness.powf(-cfg.sigma_fitness_exponent);
        for k in 0..3 {
            // The ICP's share (the covariance less its floor) enters 15 more times, and the
            // RMSE floor's excess over the fixed one on top.
            let share = cov[(k, k)] - floor;
            let rmse_floor = (cfg.sigma_floor_rmse_fraction * b.inlier_rmse).powi(2);
            let excess = (rmse_floor - cfg.sigma_floor_m.powi(2)).max(0.0)
                * b.fitness.powf(-cfg.sigma_fitness_exponent);
            let want = 15.0 * share + excess;
            assert!(
                (extra[(k, k)] - want).abs() <= 1e-9 * want.max(1e-12),
                "axis {k}: {} against {want}",
                extra[(k, k)]
            );
        }
        assert!(extra[(0, 0)] > 0.0);
    }

    /// A window 0.7 m off along the street: beyond a 0.5 m limit for a window that was accepted,
    /// within reach for one whose translation was unconstrained, and the refined pose is the truth.
    #[test]
    fn a_corridor_window_may_move_farther() {
        let reference = street_cloud(30.0, 0.2, 4, 1);
        let truth = Isometry3::translation(0.7, 0.1, 0.0);
        let query: Vec<Vector3<f64>> = street_cloud(30.0, 0.2, 4, 2)
            .iter()
            .map(|p| (truth.inverse() * Point3::from(*p)).coords)
            .collect();
        let cfg = RefineConfig {
            max_move_m: 0.5,
            ..RefineConfig::default()
        };
        let start = Isometry3::identity();
        let why = refine(&reference, &query, &start, false, &cfg).expect_err("a 0.7 m move");
        assert!(why.contains("moved"), "{why}");
        let r = refine(&reference, &query, &start, true, &cfg).expect("pinned");
        let off = (r.target_from_source.translation.vector - truth.translation.vector).norm();
        assert!(off < 0.03, "{off} m from the truth");
    }
}
