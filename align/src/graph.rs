//! The sequence-level solution: every frame pair's registration and the two odometries between
//! consecutive pairs, solved together as a pose graph along the chain of pairs, so that a pair
//! whose own registration cannot pin it (a corridor the local maps do not constrain along the
//! street, local maps too sparse to confirm) takes its pose from its neighbours through the
//! odometry — with the covariance that says how well they pin it, and only when that is good.
//!
//! Unknowns: `T_k = refvehicle_from_queryvehicle` of pair `k` (pairs in the order they were
//! solved). Factors: a pair's own registration `Z_k` with its information (the ICP's inverse
//! covariance; for a registration whose translation was unconstrained, without its weak
//! directions), and between consecutive pairs `T_k = A_k T_{k-1} B_k` (`A_k` the reference
//! odometry from frame `r_{k-1}` to `r_k`, `B_k` the query odometry from `q_k` to `q_{k-1}`) with
//! the odometry's error model: white noise per frame step and a scale error per sequence that is
//! itself an unknown at every pair (a random walk along the chain, a prior at its start), so the
//! registered pairs measure each odometry's scale and a gap is carried with it removed. A chain:
//! the normal equations are block tridiagonal (8 unknowns per pair) and are solved, with the
//! marginal covariances, by a block Cholesky in O(n).
//!
//! Which registrations enter: every accepted one; a refinement that failed only its fitness or
//! translation-constraint check is a candidate and enters when it agrees with the solution of
//! the accepted ones (within `gate_m` / `gate_deg`, where that solution's own sigma is within
//! `gate_m`: a looser gate let candidates 0.1 m off into the medium preset's sparse pairs), grown
//! outward from them over a few rounds. A pair without an accepted registration
//! of its own takes the solution's pose when its sigma is within `max_sigma_m` / `max_sigma_deg`
//! ("bridged"), between registered pairs or past the last one alike (the sigma grows with the
//! odometry's travel from them); otherwise it stays "could not align", with its sigma in the reason.
//!
//! The settings are `graph/config.rs`; the block-tridiagonal solve `graph/chain.rs`.

use nalgebra::{Matrix3, Matrix6, SMatrix, Vector6};

use crate::accumulate::SequenceScans;
pub use crate::verdict::Candidate;
use crate::verdict::FrameResult;
use relockit_core::outputs::alignment::AlignPath;
use relockit_core::pose::{Pose, rotation_error_deg};
use relockit_core::solver::apply_left;

mod chain;
mod config;
pub(crate) use chain::diagonal;
pub use chain::{Block, ChainSolution, N, Part, solve_chain};
use chain::{adjoint, vee};
pub use config::GraphConfig;

/// One pair of the chain: its frames and what it measured of itself.
struct Node {
    ref_frame: usize,
    query_frame: usize,
    measurement: Option<(Pose, Matrix6<f64>)>,
}

/// The pose graph's solution at every pair: pose and covariance.
type Solved = Vec<(Pose, Matrix6<f64>)>;

/// The odometry of one sequence between two of its frames: `odom(to)^-1 odom(from)` (the motion
/// that takes `from`'s vehicle coordinates into `to`'s), the white part of its error (variance
/// per axis of the translation, of the rotation in rad^2) and the distance between them.
fn segment(s: &SequenceScans, from: usize, to: usize, cfg: &GraphConfig) -> (Pose, f64, f64, f64) {
    let motion = s.frame_odom[to].inverse() * s.frame_odom[from];
    let (lo, hi) = (from.min(to), from.max(to));
    let squares: f64 = (lo..hi)
        .map(|i| (s.frame_distance[i + 1] - s.frame_distance[i]).powi(2))
        .sum();
    let vt = cfg.odometry_translation_noise.powi(2) * squares;
    let vr = cfg.odometry_rotation_noise_deg_per_m.to_radians().powi(2) * squares;
    (motion, vt, vr, s.frame_distance[hi] - s.frame_distance[lo])
}

/// `a` with its translation divided by `1 + scale` (the odometry's scale error removed).
fn rescaled(a: &Pose, scale: f64) -> Pose {
    let mut out = *a;
    out.translation.vector /= 1.0 + scale;
    out
}

/// Between pairs `k-1` and `k`: `T_k = A_k T_{k-1} B_k` with `A_k` the reference odometry from
/// frame `r_{k-1}` to `r_k`, `B_k` the query odometry from `q_k` to `q_{k-1}` (both as reported),
/// the covariance of their white error at the residual, and the two travels.
struct Odometry {
    a: Pose,
    b: Pose,
    ref_var: (f64, f64),
    query_var: (f64, f64),
    ref_travel: f64,
    query_travel: f64,
}

/// Solves the chain with the measurements of `nodes` (Gauss-Newton, a few relinearisations);
/// `None` when no pair has a measurement.
fn solve(
    nodes: &[Node],
    rs: &SequenceScans,
    qs: &SequenceScans,
    cfg: &GraphConfig,
) -> Option<Solved> {
    let n = nodes.len();
    let first = nodes.iter().position(|x| x.measurement.is_some())?;
    let odom: Vec<Odometry> = (1..n)
        .map(|k| {
            let (p, c) = (&nodes[k - 1], &nodes[k]);
            let (a, rvt, rvr, ref_travel) = segment(rs, p.ref_frame, c.ref_frame, cfg);
            let (qinv, qvt, qvr, query_travel) = segment(qs, c.query_frame, p.query_frame, cfg);
            Odometry {
                a,
                b: qinv,
                ref_var: (rvt, rvr),
                query_var: (qvt, qvr),
                ref_travel,
                query_travel,
            }
        })
        .collect();
    // The linearisation point: each measured pair at its measurement, the others propagated by
    // odometry from the one before (before the first measured pair: back from it); no scale error.
    let mut t: Vec<Pose> = vec![Pose::identity(); n];
    let mut scale = vec![(0.0f64, 0.0f64); n];
    t[first] = nodes[first].measurement.as_ref()?.0;
    for k in (0..first).rev() {
        let o = &odom[k];
        t[k] = o.a.inverse() * t[k + 1] * o.b.inverse();
    }
    for k in first + 1..n {
        let o = &odom[k - 1];
        t[k] = match &nodes[k].measurement {
            Some((z, _)) => *z,
            None => o.a * t[k - 1] * o.b,
        };
    }
    let floor_t = cfg.odometry_translation_floor_m.powi(2);
    let floor_r = cfg.odometry_rotation_floor_deg.to_radians().powi(2);
    let walk = cfg.odometry_scale_walk_per_sqrt_m.powi(2);
    let mut cov = Vec::new();
    for _ in 0..6 {
        // A faint prior keeps a direction no factor constrains solvable; its sigma shows it.
        let mut diag = vec![Block::identity() * 1e-8; n];
        let mut sub = vec![Block::zeros(); n.saturating_sub(1)];
        let mut b = vec![Part::zeros(); n];
        for (k, node) in nodes.iter().enumerate() {
            if let Some((z, info)) = &node.measurement {
                // r = vee(Z T^-1) - d_k
                let r0 = vee(&(z * t[k].inverse()));
                let mut d = diag[k].fixed_view_mut::<6, 6>(0, 0);
                d += info;
                let mut bk = b[k].fixed_rows_mut::<6>(0);
                bk += info * r0;
            }
        }
        // The scale errors at the first pair: the prior.
        let w0 = cfg.odometry_scale_bias.powi(-2);
        for (i, s0) in [(6, scale[0].0), (7, scale[0].1)] {
            diag[0][(i, i)] += w0;
            b[0][i] -= w0 * s0;
        }
        for k in 1..n {
            let o = &odom[k - 1];
            let (sr, sq) = scale[k];
            let a = rescaled(&o.a, sr);
            let bb = rescaled(&o.b, sq);
            let at = a * t[k - 1];
            // r = vee(T_k (A T_{k-1} B)^-1) + d_k - Ad_A d_{k-1} + g_r ds_r + g_q ds_q
            let r0 = vee(&(t[k] * (at * bb).inverse()));
            let f = adjoint(&a);
            let mut jk = SMatrix::<f64, 6, N>::zeros();
            jk.fixed_view_mut::<6, 6>(0, 0)
                .copy_from(&Matrix6::identity());
            let gr = o.a.translation.vector / (1.0 + sr).powi(2);
            let gq = at.rotation * o.b.translation.vector / (1.0 + sq).powi(2);
            jk.fixed_view_mut::<3, 1>(0, 6).copy_from(&gr);
            jk.fixed_view_mut::<3, 1>(0, 7).copy_from(&gq);
            let mut jp = SMatrix::<f64, 6, N>::zeros();
            jp.fixed_view_mut::<6, 6>(0, 0).copy_from(&(-f));
            // The white errors: the reference's at the residual, the query's (at q_k) through T_k.
            let adq = adjoint(&(at * bb));
            let c = diagonal(o.ref_var.0 + floor_t, o.ref_var.1 + floor_r)
                + adq * diagonal(o.query_var.0, o.query_var.1) * adq.transpose();
            let w = c.try_inverse()?;
            diag[k] += jk.transpose() * w * jk;
            diag[k - 1] += jp.transpose() * w * jp;
            sub[k - 1] += jk.transpose() * w * jp;
            b[k] -= jk.transpose() * w * r0;
            b[k - 1] -= jp.transpose() * w * r0;
            // The scale errors' random walk from pair k-1 to k.
            for (i, travel, d) in [
                (6, o.ref_travel, sr - scale[k - 1].0),
                (7, o.query_travel, sq - scale[k - 1].1),
            ] {
                let ws = 1.0 / (walk * travel + 1e-12);
                diag[k][(i, i)] += ws;
                diag[k - 1][(i, i)] += ws;
                sub[k - 1][(i, i)] -= ws;
                b[k][i] -= ws * d;
                b[k - 1][i] += ws * d;
            }
        }
        let (dx, s) = solve_chain(&diag, &sub, &b)?;
        let step = dx.iter().map(|d| d.norm()).fold(0.0, f64::max);
        for k in 0..n {
            let d6: Vector6<f64> = dx[k].fixed_rows::<6>(0).into_owned();
            t[k] = apply_left(&d6, &t[k]);
            scale[k].0 += dx[k][6];
            scale[k].1 += dx[k][7];
        }
        cov = s;
        if step < 1e-9 {
            break;
        }
    }
    Some(
        t.into_iter()
            .zip(cov)
            .map(|(p, c)| (p, c.fixed_view::<6, 6>(0, 0).into_owned()))
            .collect(),
    )
}

/// The RMS norms of a covariance's translation and rotation parts (metres, degrees).
fn sigma(c: &Matrix6<f64>) -> (f64, f64) {
    let t = c.fixed_view::<3, 3>(0, 0).trace().max(0.0).sqrt();
    let r = c
        .fixed_view::<3, 3>(3, 3)
        .trace()
        .max(0.0)
        .sqrt()
        .to_degrees();
    (t, r)
}

/// What the sequence-level solution did, for the summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GraphReport {
    /// Candidate registrations that entered the solution.
    pub candidates_used: usize,
    /// Pairs without an accepted registration that took the solution's pose.
    pub bridged: usize,
    /// Pairs that stay "could not align".
    pub still_failed: usize,
    /// Of them, those before the first or after the last registered pair.
    pub open_ends: usize,
}

/// The information of an accepted pair's covariance (a default when it has none).
fn accepted_information(r: &FrameResult) -> Matrix6<f64> {
    r.covariance
        .and_then(|c| c.try_inverse())
        .unwrap_or_else(|| diagonal(0.01f64.powi(-2), 0.05f64.to_radians().powi(-2)))
}

/// Solves the pose graph over `results` (in chain order) and gives every pair without an
/// accepted registration the solution's pose where it is well constrained (`AlignPath::Bridged`);
/// accepted pairs take the solution too with `smooth_registered`, else keep their own
/// registration.
pub fn apply(
    results: &mut [FrameResult],
    rs: &SequenceScans,
    qs: &SequenceScans,
    cfg: &GraphConfig,
) -> GraphReport {
    let mut report = GraphReport::default();
    if !cfg.enabled || results.is_empty() {
        return report;
    }
    let mut nodes: Vec<Node> = results
        .iter()
        .map(|r| Node {
            ref_frame: r.ref_frame,
            query_frame: r.query_frame,
            measurement: r.solution.pose.map(|p| (p, accepted_information(r))),
        })
        .collect();
    let Some(mut solved) = solve(&nodes, rs, qs, cfg) else {
        report.still_failed = results.len();
        return report;
    };
    // Candidates enter where the solution without them agrees, grown outward over a few rounds.
    for _ in 0..8 {
        let mut added = 0;
        for (k, r) in results.iter().enumerate() {
            let (Some(c), None) = (&r.candidate, &nodes[k].measurement) else {
                continue;
            };
            let (pose, cov) = &solved[k];
            // Only where the others pin the pair well enough to judge: with a loose solution
            // (pairs metres apart) a candidate decimetres off would pass and be trusted.
            if sigma(cov).0 > cfg.gate_m {
                continue;
            }
            if c.gap(pose) <= cfg.gate_m && rotation_error_deg(pose, &c.pose) <= cfg.gate_deg {
                // The translation's information with the rotation marginalised out (a Schur
                // complement), and the rotation at `candidate_sigma_deg`.
                let i = &c.information;
                let tt: Matrix3<f64> = i.fixed_view::<3, 3>(0, 0).into_owned();
                let tr: Matrix3<f64> = i.fixed_view::<3, 3>(0, 3).into_owned();
                let rr: Matrix3<f64> = i.fixed_view::<3, 3>(3, 3).into_owned();
                let t = rr
                    .try_inverse()
                    .map_or(tt, |inv| tt - tr * inv * tr.transpose());
                let mut info = Matrix6::zeros();
                info.fixed_view_mut::<3, 3>(0, 0).copy_from(&t);
                if cfg.candidate_sigma_deg > 0.0 {
                    let w = cfg.candidate_sigma_deg.to_radians().powi(-2);
                    for a in 3..6 {
                        info[(a, a)] = w;
                    }
                }
                nodes[k].measurement = Some((c.pose, info));
                added += 1;
            }
        }
        if added == 0 {
            break;
        }
        report.candidates_used += added;
        match solve(&nodes, rs, qs, cfg) {
            Some(s) => solved = s,
            None => break,
        }
    }
    let measured: Vec<usize> = (0..nodes.len())
        .filter(|&k| nodes[k].measurement.is_some())
        .collect();
    let (first, last) = (measured[0], measured[measured.len() - 1]);
    for (k, (r, (pose, cov))) in results.iter_mut().zip(solved).enumerate() {
        if r.solution.pose.is_some() {
            if cfg.smooth_registered {
                r.solution.pose = Some(pose);
                r.covariance = Some(cov);
            }
            continue;
        }
        let (st, sr) = sigma(&cov);
        // Past an end of the registered pairs: (the side without them, the side with them).
        let end = if k < first {
            Some(("before", "after"))
        } else if k > last {
            Some(("after", "before"))
        } else {
            None
        };
        if st <= cfg.max_sigma_m && sr <= cfg.max_sigma_deg {
            r.solution.path = AlignPath::Bridged;
            r.solution.pose = Some(pose);
            r.covariance = Some(cov);
            r.solution.reason = format!(
                "bridged by the sequence solution (sigma {st:.3} m, {sr:.3} deg{}{}); on its own: {}",
                if r.candidate.is_some() {
                    ", with its own registration"
                } else {
                    ""
                },
                end.map_or(String::new(), |(_, side)| format!(
                    ", carried by odometry from the registered pairs {side} it"
                )),
                r.solution.reason.replace(": could not align", "")
            );
            report.bridged += 1;
        } else {
            r.solution.reason = format!(
                "{}; the sequence solution does not pin it either (sigma {st:.3} m, {sr:.3} deg{})",
                r.solution.reason,
                end.map_or(String::new(), |(none, _)| format!(
                    ", no registered pair {none} it along the sequence"
                ))
            );
            report.still_failed += 1;
            if end.is_some() {
                report.open_ends += 1;
            }
        }
    }
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::icp::IcpResult;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    use relockit_core::pose::translation_error;

    /// Scans of a straight drive along x with odometry `odom_from_vehicle`: frames `step` m apart.
    fn drive(n: usize, step: f64) -> SequenceScans {
        let frame_odom: Vec<Pose> = (0..n)
            .map(|i| {
                Isometry3::from_parts(
                    Translation3::new(i as f64 * step, 0.0, 0.0),
                    UnitQuaternion::identity(),
                )
            })
            .collect();
        SequenceScans {
            frame_distance: (0..n).map(|i| i as f64 * step).collect(),
            frame_odom,
            ..SequenceScans::default()
        }
    }

    fn result(k: usize, pose: Option<Pose>) -> FrameResult {
        FrameResult {
            ref_frame: k,
            query_frame: k,
            solution: relockit_core::outputs::alignment::Solution {
                path: if pose.is_some() {
                    AlignPath::Chained
                } else {
                    AlignPath::Failed
                },
                fitness: 0.5,
                inlier_rmse_m: 0.02,
                iterations: 10,
                pose,
                sigma: None,
                reason: if pose.is_some() {
                    String::new()
                } else {
                    "translation unconstrained: could not align".into()
                },
            },
            unconstrained: None,
            covariance: pose.map(|_| Matrix6::identity() * 1e-6),
            candidate: None,
            unmodelled: None,
        }
    }

    /// The query drive is 0.5 m to the side, its odometry 1 % long, frames 0.5 m apart: the
    /// registered pairs measure the scale error, so a gap of six pairs and the first pairs past
    /// the last registration are carried to within millimetres of the truth; the middle of a 50 m
    /// gap and the pairs 15 m or more past the end are not given a pose (the odometry's white
    /// noise alone leaves them several centimetres loose).
    #[test]
    fn gaps_and_open_ends_are_carried_only_as_far_as_the_odometry_pins_them() {
        let n = 300;
        let rs = drive(n, 0.5);
        let qs = drive(n, 0.505);
        let truth = Isometry3::translation(0.0, 0.5, 0.0);
        let gap = |k: usize| (10..16).contains(&k);
        let long_gap = |k: usize| (40..140).contains(&k);
        let last = 249;
        let mut results: Vec<FrameResult> = (0..n)
            .map(|k| result(k, (!gap(k) && !long_gap(k) && k <= last).then_some(truth)))
            .collect();
        let report = apply(&mut results, &rs, &qs, &GraphConfig::default());
        for (k, r) in results.iter().enumerate() {
            let why = &r.solution.reason;
            let carried = gap(k) || long_gap(k) || k > last;
            match r.solution.pose {
                Some(p) if carried => {
                    assert!(!(80..100).contains(&k) && k < last + 30, "pair {k}: {why}");
                    assert_eq!(r.solution.path, AlignPath::Bridged);
                    assert!(!why.contains("could not align"), "{why}");
                    let off = translation_error(&p, &truth);
                    assert!(off < 0.003, "pair {k}: {off} m");
                }
                Some(_) => {}
                None => {
                    assert!(carried && !gap(k), "pair {k}: {why}");
                    assert!(why.contains("does not pin it"), "pair {k}: {why}");
                    if k > last {
                        assert!(why.contains("no registered pair after"), "{why}");
                    }
                }
            }
        }
        assert!(results[last + 1].solution.pose.is_some(), "{report:?}");
        assert!(results[n - 1].solution.pose.is_none(), "{report:?}");
        assert!(results[90].solution.pose.is_none(), "{report:?}");
        assert!(
            report.open_ends > 0 && report.open_ends < n - last,
            "{report:?}"
        );
    }

    /// With odometry drawn by the generator (`relockit_gen::odometry`: white noise per step, a
    /// scale error that walks) with the graph's model, the carried pairs' true errors fall
    /// within their 2 sigma about as often as a Gaussian's do: the sigma the solution reports is
    /// neither optimistic nor needlessly loose.
    #[test]
    fn carried_pairs_are_within_two_sigma_as_often_as_a_gaussian() {
        use rand::SeedableRng;
        use relockit_core::standard_normal;
        use relockit_gen::odometry::{OdometryConfig, simulate_odometry};
        let cfg = GraphConfig::default();
        // The generator's own odometry, with the error model the graph assumes.
        let model = OdometryConfig {
            translation_noise: cfg.odometry_translation_noise,
            rotation_noise_deg_per_m: cfg.odometry_rotation_noise_deg_per_m,
            scale_bias: cfg.odometry_scale_bias,
            scale_walk_per_sqrt_m: cfg.odometry_scale_walk_per_sqrt_m,
        };
        let n = 80;
        let step = 0.7;
        let truth_r: Vec<Pose> = (0..n)
            .map(|i| Isometry3::translation(i as f64 * step, 0.0, 0.0))
            .collect();
        let truth_q: Vec<Pose> = (0..n)
            .map(|i| Isometry3::translation(i as f64 * step + 0.3, 1.5, 0.0))
            .collect();
        let truth = |k: usize| truth_r[k].inverse() * truth_q[k];
        let (mut within, mut count) = (0usize, 0usize);
        for seed in 0..40u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let as_scans = |odom: Vec<Pose>| SequenceScans {
                frame_distance: (0..n).map(|i| i as f64 * step).collect(),
                frame_odom: odom,
                ..SequenceScans::default()
            };
            let rs = as_scans(simulate_odometry(&truth_r, &model, 2 * seed));
            let qs = as_scans(simulate_odometry(&truth_q, &model, 2 * seed + 1));
            // Registered every 4th pair from 0 to 59 (1 mm, as their covariance says); the rest
            // carried, 20 pairs of them past the end.
            let mut results: Vec<FrameResult> = (0..n)
                .map(|k| {
                    let z = (k % 4 == 0 && k < 60).then(|| {
                        let mut z = truth(k);
                        z.translation.vector += Vector3::new(
                            standard_normal(&mut rng),
                            standard_normal(&mut rng),
                            standard_normal(&mut rng),
                        ) * 1e-3;
                        z
                    });
                    result(k, z)
                })
                .collect();
            apply(&mut results, &rs, &qs, &cfg);
            for (k, r) in results.iter().enumerate() {
                if r.solution.path != AlignPath::Bridged {
                    continue;
                }
                let p = r.solution.pose.expect("a bridged pose");
                let c = r.covariance.expect("its covariance");
                // The error's Mahalanobis distance in translation (3 dof): within the 2-sigma
                // ellipsoid of a Gaussian 73.8 % of the time.
                let e = p.translation.vector - truth(k).translation.vector;
                let ct: Matrix3<f64> = c.fixed_view::<3, 3>(0, 0).into_owned();
                let m = e.dot(&(ct.try_inverse().expect("invertible") * e));
                within += usize::from(m <= 4.0);
                count += 1;
            }
        }
        let fraction = within as f64 / count as f64;
        eprintln!("{within} of {count} carried pairs within 2 sigma ({fraction:.3})");
        assert!(count > 40 * 30, "{count} carried pairs");
        assert!(
            (0.62..=0.86).contains(&fraction),
            "{fraction}: within 2 sigma in 3 dof should be about 0.74"
        );
    }

    /// A corridor's registration: its weak direction along the street (x) carries no
    /// information in the candidate, the well-constrained ones keep theirs (the floor added).
    #[test]
    fn a_candidate_drops_its_weak_direction() {
        let mut cov = Matrix6::identity() * 1e-6;
        cov[(0, 0)] = 1e-2;
        let res = IcpResult {
            target_from_source: Isometry3::identity(),
            fitness: 0.3,
            inlier_rmse: 0.02,
            iterations: 10,
            // The normalised eigenvalue of x (y and z: 10^4 times it).
            translation_constraint: 0.005,
            scale: 1.0,
            covariance: Some(cov),
        };
        let floor = Matrix6::identity() * 1e-6;
        let c = Candidate::from_icp(&res, 0.01, &floor).expect("a covariance");
        assert_eq!(c.weak.len(), 1);
        assert!(c.weak[0].x.abs() > 0.999, "{:?}", c.weak);
        assert!(c.information[(0, 0)].abs() < 1e-6, "{}", c.information);
        assert!(
            (c.information[(1, 1)] - 5e5).abs() < 1.0,
            "{}",
            c.information
        );
        let strict = Candidate::from_icp(&res, 0.001, &floor).expect("a covariance");
        assert!(
            strict.weak.is_empty(),
            "0.005 is enough for a limit of 0.001"
        );
    }

    /// A corridor candidate (no information along the street) joins where it agrees with its
    /// neighbours, and one that is 0.3 m off along the side does not.
    #[test]
    fn candidates_enter_only_where_they_agree() {
        let n = 12;
        let rs = drive(n, 0.5);
        let qs = drive(n, 0.5);
        let truth = Isometry3::translation(0.0, 0.5, 0.0);
        let mut results: Vec<FrameResult> = (0..n)
            .map(|k| result(k, (!(3..=8).contains(&k)).then_some(truth)))
            .collect();
        let mut along = Matrix6::identity() * 1e6;
        along[(0, 0)] = 0.0;
        results[4].candidate = Some(Candidate {
            pose: Isometry3::translation(0.8, 0.5, 0.0),
            information: along,
            weak: vec![Vector3::x()],
        });
        results[6].candidate = Some(Candidate {
            pose: Isometry3::translation(0.0, 0.8, 0.0),
            information: along,
            weak: vec![Vector3::x()],
        });
        let report = apply(&mut results, &rs, &qs, &GraphConfig::default());
        assert_eq!(report.candidates_used, 1, "{report:?}");
        let p4 = results[4].solution.pose.expect("bridged");
        assert!(translation_error(&p4, &truth) < 0.005, "{p4:?}");
        let p6 = results[6].solution.pose.expect("bridged");
        assert!(translation_error(&p6, &truth) < 0.005, "{p6:?}");
    }
}
