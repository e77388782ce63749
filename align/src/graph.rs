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

use nalgebra::{Isometry3, Matrix3, Matrix6, SMatrix, SVector, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::accumulate::SequenceScans;
use crate::icp::IcpResult;
use crate::register::FrameResult;
use relockit_core::outputs::alignment::AlignPath;
use relockit_core::pose::{Pose, rotation_error_deg};
use relockit_core::solver::apply_left;

/// The sequence-level solution's settings (`[graph]` of the alignment config).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Solve the pose graph (off: every pair stands on its own registration).
    pub enabled: bool,
    /// The odometries' error model, that of the simulated odometry (`gen/src/odometry.rs`) with
    /// its defaults: each frame step's translation is off by this fraction of its length per
    /// axis (white) ...
    pub odometry_translation_noise: f64,
    /// ... and its rotation by this many degrees per metre of the step, per axis ...
    pub odometry_rotation_noise_deg_per_m: f64,
    /// ... and all translations are scaled by `1 + b`, `b` a random walk over the distance
    /// driven starting with this standard deviation ...
    pub odometry_scale_bias: f64,
    /// ... and walking this much per square-root metre. The scale errors of both sequences are
    /// unknowns of the solution, so a gap or an open end is carried by odometry with its scale
    /// estimated from the registered pairs.
    pub odometry_scale_walk_per_sqrt_m: f64,
    /// Floors of the odometry's error between consecutive pairs (per axis).
    pub odometry_translation_floor_m: f64,
    pub odometry_rotation_floor_deg: f64,
    /// A candidate registration enters when it is this close to the solution without it, and
    /// that solution's sigma at its pair is within `gate_m`.
    pub gate_m: f64,
    pub gate_deg: f64,
    /// The rotation std per axis a candidate's rotation enters with, degrees (its ICP's
    /// covariance is not used for the rotation: the rotation of a sparse or corridor
    /// registration was measured several times its sigma off); 0 = its rotation stays out.
    pub candidate_sigma_deg: f64,
    /// A pair without an accepted registration takes the solution's pose when its standard
    /// deviation (RMS norm of the translation / rotation parts) is within these: between two
    /// registered pairs or past the last one (the odometry carries it, scale included).
    pub max_sigma_m: f64,
    pub max_sigma_deg: f64,
    /// A registered pair takes the solution too (its registration combined with its neighbours'
    /// through the odometry, and the solution's covariance) instead of its own registration.
    pub smooth_registered: bool,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig {
            enabled: true,
            odometry_translation_noise: 0.01,
            odometry_rotation_noise_deg_per_m: 0.02,
            odometry_scale_bias: 0.01,
            odometry_scale_walk_per_sqrt_m: 0.0005,
            odometry_translation_floor_m: 0.001,
            odometry_rotation_floor_deg: 0.002,
            gate_m: 0.05,
            gate_deg: 0.3,
            candidate_sigma_deg: 0.07,
            max_sigma_m: 0.05,
            max_sigma_deg: 0.2,
            smooth_registered: true,
        }
    }
}

impl GraphConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (k, v, lo, hi) in [
            (
                "graph.odometry_translation_noise",
                self.odometry_translation_noise,
                0.0,
                1.0,
            ),
            (
                "graph.odometry_scale_bias",
                self.odometry_scale_bias,
                1e-6,
                1.0,
            ),
            (
                "graph.odometry_scale_walk_per_sqrt_m",
                self.odometry_scale_walk_per_sqrt_m,
                1e-9,
                1.0,
            ),
            (
                "graph.odometry_translation_floor_m",
                self.odometry_translation_floor_m,
                1e-6,
                1.0,
            ),
            (
                "graph.odometry_rotation_noise_deg_per_m",
                self.odometry_rotation_noise_deg_per_m,
                0.0,
                10.0,
            ),
            (
                "graph.odometry_rotation_floor_deg",
                self.odometry_rotation_floor_deg,
                1e-6,
                10.0,
            ),
            ("graph.gate_m", self.gate_m, 0.0, 10.0),
            ("graph.gate_deg", self.gate_deg, 0.0, 180.0),
            (
                "graph.candidate_sigma_deg",
                self.candidate_sigma_deg,
                0.0,
                10.0,
            ),
            ("graph.max_sigma_m", self.max_sigma_m, 0.0, 10.0),
            ("graph.max_sigma_deg", self.max_sigma_deg, 0.0, 180.0),
        ] {
            relockit_core::config_file::check_range(k, v, lo, hi)?;
        }
        Ok(())
    }
}

/// A refinement that failed only its fitness or translation-constraint check: its pose and
/// information, the graph's candidate measurement (`FrameResult::candidate`).
#[derive(Clone, Debug)]
pub struct Candidate {
    pub pose: Pose,
    /// Information of the left perturbation, weak translation directions removed.
    pub information: Matrix6<f64>,
    /// The removed translation directions (unit vectors, reference vehicle frame).
    pub weak: Vec<Vector3<f64>>,
}

impl Candidate {
    /// From a refinement's ICP result (its covariance as the ICP gave it) and the covariance
    /// `floor` added to it; translation directions constrained less than `min_constraint` (the
    /// normalised eigenvalue `IcpResult::translation_constraint` uses) carry no information.
    /// `None` without a covariance.
    pub fn from_icp(
        res: &IcpResult,
        min_constraint: f64,
        floor: &Matrix6<f64>,
    ) -> Option<Candidate> {
        let raw = res.covariance?;
        let t: Matrix3<f64> = raw.try_inverse()?.fixed_view::<3, 3>(0, 0).into_owned();
        let info = (raw + floor).try_inverse()?;
        let eig = nalgebra::SymmetricEigen::new(t);
        let smallest = eig.eigenvalues.min();
        // Eigenvalues of the information scale with the normalised ones by one factor.
        let scale = if smallest > 0.0 && res.translation_constraint > 0.0 {
            res.translation_constraint / smallest
        } else {
            0.0
        };
        let mut p = Matrix6::identity();
        let mut weak = Vec::new();
        for i in 0..3 {
            if eig.eigenvalues[i] * scale < min_constraint {
                let u = eig.eigenvectors.column(i).into_owned();
                weak.push(u);
                let mut u6 = Vector6::zeros();
                u6.fixed_rows_mut::<3>(0).copy_from(&u);
                p -= u6 * u6.transpose();
            }
        }
        let information = p * info * p;
        Some(Candidate {
            pose: res.target_from_source,
            information: (information + information.transpose()) * 0.5,
            weak,
        })
    }
}

impl Candidate {
    /// How far the candidate is from `pose` in translation, along the directions it constrains.
    fn gap(&self, pose: &Pose) -> f64 {
        let mut d = self.pose.translation.vector - pose.translation.vector;
        for u in &self.weak {
            d -= u * u.dot(&d);
        }
        d.norm()
    }
}

/// The 6x6 diagonal with `t` on the three translation entries and `r` on the three rotation ones.
pub(crate) fn diagonal(t: f64, r: f64) -> Matrix6<f64> {
    Matrix6::from_diagonal(&Vector6::new(t, t, t, r, r, r))
}

/// The 6-vector `[translation; rotation scaled axis]` of a near-identity pose.
fn vee(e: &Isometry3<f64>) -> Vector6<f64> {
    let mut v = Vector6::zeros();
    v.fixed_rows_mut::<3>(0).copy_from(&e.translation.vector);
    v.fixed_rows_mut::<3>(3)
        .copy_from(&e.rotation.scaled_axis());
    v
}

/// The adjoint of `a` for the left perturbation `[v; w]`: `a exp(d) = exp(Ad d) a`.
fn adjoint(a: &Isometry3<f64>) -> Matrix6<f64> {
    let r = a.rotation.to_rotation_matrix().into_inner();
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    m.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(a.translation.vector.cross_matrix() * r));
    m
}

/// A pair's unknowns: the left perturbation of its pose (6) and the scale errors of the
/// reference and the query odometry at it.
const N: usize = 8;
/// A block of the chain's normal equations.
pub type Block = SMatrix<f64, N, N>;
/// A pair's part of a vector of unknowns.
pub type Part = SVector<f64, N>;

/// The solution of a chain and the diagonal blocks of its inverse.
pub type ChainSolution = (Vec<Part>, Vec<Block>);

/// Solves the symmetric positive definite block-tridiagonal system `H x = b` (`diag[k] = H_kk`,
/// `sub[k] = H_{k+1,k}`) by block Cholesky; returns `x` and the diagonal blocks of `H^-1`.
pub fn solve_chain(diag: &[Block], sub: &[Block], b: &[Part]) -> Option<ChainSolution> {
    let n = diag.len();
    // H = L L^T, L block lower bidiagonal: D_k on the diagonal, E_k = L_{k+1,k} below it.
    let mut dinv: Vec<Block> = Vec::with_capacity(n);
    let mut e: Vec<Block> = Vec::with_capacity(n.saturating_sub(1));
    for k in 0..n {
        let mut a = diag[k];
        if k > 0 {
            a -= e[k - 1] * e[k - 1].transpose();
        }
        let d = a.cholesky()?.l();
        let di = d.try_inverse()?;
        if k + 1 < n {
            e.push(sub[k] * di.transpose());
        }
        dinv.push(di);
    }
    // L y = b, then L^T x = y.
    let mut y: Vec<Part> = Vec::with_capacity(n);
    for k in 0..n {
        let mut r = b[k];
        if k > 0 {
            r -= e[k - 1] * y[k - 1];
        }
        y.push(dinv[k] * r);
    }
    let mut x = vec![Part::zeros(); n];
    let mut s = vec![Block::zeros(); n];
    for k in (0..n).rev() {
        let mut r = y[k];
        let mut inner = Block::identity();
        if k + 1 < n {
            r -= e[k].transpose() * x[k + 1];
            inner += e[k].transpose() * s[k + 1] * e[k];
        }
        x[k] = dinv[k].transpose() * r;
        // Sigma_kk = D^-T (I + E^T Sigma_{k+1,k+1} E) D^-1.
        s[k] = dinv[k].transpose() * inner * dinv[k];
    }
    Some((x, s))
}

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
    use nalgebra::{DMatrix, DVector, Translation3, UnitQuaternion};
    use relockit_core::pose::translation_error;

    fn random_block(seed: u64) -> Block {
        Block::from_fn(|i, j| (((seed * 31 + (i * N + j) as u64 * 17) % 97) as f64) / 97.0 - 0.5)
    }

    #[test]
    fn the_chain_solve_equals_the_dense_one() {
        let n = 5;
        let sub: Vec<Block> = (0..n - 1).map(|k| random_block(k as u64 + 1)).collect();
        let diag: Vec<Block> = (0..n)
            .map(|k| {
                let g = random_block(k as u64 + 11);
                g * g.transpose() + Block::identity() * 4.0
            })
            .collect();
        let b: Vec<Part> = (0..n)
            .map(|k| Part::from_fn(|i, _| (k * N + i) as f64 * 0.1 - 1.0))
            .collect();
        let mut h = DMatrix::<f64>::zeros(N * n, N * n);
        let mut rhs = DVector::<f64>::zeros(N * n);
        for k in 0..n {
            h.view_mut((N * k, N * k), (N, N)).copy_from(&diag[k]);
            rhs.rows_mut(N * k, N).copy_from(&b[k]);
            if k + 1 < n {
                h.view_mut((N * k + N, N * k), (N, N)).copy_from(&sub[k]);
                h.view_mut((N * k, N * k + N), (N, N))
                    .copy_from(&sub[k].transpose());
            }
        }
        let inv = h.clone().try_inverse().expect("invertible");
        let dense = &inv * &rhs;
        let (x, s) = solve_chain(&diag, &sub, &b).expect("positive definite");
        for k in 0..n {
            let dx = (x[k] - dense.rows(N * k, N)).norm();
            let ds = (s[k] - inv.view((N * k, N * k), (N, N))).norm();
            assert!(dx < 1e-9 && ds < 1e-9, "block {k}: {dx} {ds}");
        }
    }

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
