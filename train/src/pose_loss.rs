//! A pose-level Gauss-Newton loss: the features trained through the tracker's own optimisation,
//! from the benchmark's real start (identity), instead of one pixel's step from a few pixels away.
//!
//! For a pair (image a with depth, image b) and points `X_i = z_i K_a^-1 u_a,i` of image a whose
//! true projections into image b are their correspondences `u_b,i`, start from identity (as the
//! evaluation does) and run, coarse to fine, `iterations` damped Gauss-Newton steps per level on
//! the direct tracker's residual, on SE(3):
//!
//! * `x_i = pi_l(T X_i)` (level-`l` intrinsics of b), `r_i = F_b(x_i) - F_a(u_a,i)` (D),
//! * `J_i = G_i Q_i`: `G_i = dF_b/dx` at `x_i` (D x 2, central differences of bilinear samples,
//!   as the per-pixel GN loss), `Q_i = d pi / d xi` (2 x 6, a left perturbation `exp(xi) T`),
//! * Huber weights `w_i` on `|r_i|` (threshold `huber` times the median `|r|`; detached),
//! * `H = sum w J^T J`, `b = sum w J^T r`, `H_lambda = H + lambda diag(H) + eps I` (DSO's damping),
//!   `delta = -H_lambda^-1 b`, `T <- exp(delta) T`.
//!
//! Each iteration's pose is scored by the points' robust reprojection error against their true
//! projections, `rho(e) = c ln(1 + e / c)` on level-0 pixels (`scale_px = c`: linear near the
//! truth, logarithmic far from it, so a far start still pulls but cannot dominate). The loss is
//! the mean over a level's iterations, weighted per level (weights normalised to sum to 1).
//!
//! The pose is detached between iterations (and so between levels): each step is trained to
//! improve on where the one before left it. A step's gradient reaches the features through its
//! `J`, `H` and `b` in closed form: with `g = dL/d delta` (central differences of the cheap
//! geometric score, 6 numbers) and `v = H_lambda^-1 g`, `dL/db = -v` and `dL/dH = -v delta^T`;
//! then `dL/dJ_i = w_i (J_i (A + A^T) + r_i (dL/db)^T)`, `dL/dr_i = w_i J_i dL/db`, and the samples
//! pass these to the maps' pixels with their bilinear weights.
//!
//! Everything here is host arithmetic in f64 on the level maps (`[D, H, W]`, channel-major), so
//! the loss is the same on every device: its gradient with respect to the maps goes back into the
//! network through the training step (`training/step.rs`).

use nalgebra::{Cholesky, Isometry3, Matrix6, Point2, Point3, SMatrix, Vector3, Vector6};
use relockit_core::camera::PinholeCamera;

/// One level's feature map of one image: `[D, H, W]`, channel-major.
#[derive(Clone, Copy, Debug)]
pub struct Map<'a> {
    pub d: usize,
    pub h: usize,
    pub w: usize,
    pub values: &'a [f32],
}

/// The geometry of one training pair.
#[derive(Clone, Debug, PartialEq)]
pub struct PosePair {
    /// Level-0 cameras of image a and of image b, in the batch's pixels (a crop shifts the
    /// principal point and sets the size).
    pub ka: PinholeCamera,
    pub kb: PinholeCamera,
    /// Points of image a: `(u_a, v_a, z_a, u_b, v_b)`, level-0 pixels and metres (z-depth).
    pub points: Vec<[f64; 5]>,
}

/// The loss's settings (`[loss] pose_*` in the training config).
#[derive(Clone, Debug)]
pub struct PoseSettings {
    pub iterations: usize,
    pub lambda: f64,
    pub huber: f64,
    pub scale_px: f64,
    /// Fine to coarse; missing entries weigh 1.
    pub level_weights: Vec<f32>,
    /// Step of the central differences of `G`, level pixels.
    pub step: f64,
}

/// The loss of one pair and its gradient with respect to every level map of both images.
#[derive(Clone, Debug)]
pub struct PoseLoss {
    pub loss: f64,
    /// Mean reprojection error of the points at the start (identity) and after the last step
    /// of the finest level, level-0 pixels (diagnostics, not differentiated).
    pub start_error_px: f64,
    pub final_error_px: f64,
    /// Per level, the same layout as the maps.
    pub grad_a: Vec<Vec<f32>>,
    pub grad_b: Vec<Vec<f32>>,
}

fn project(k: &PinholeCamera, p: &Point3<f64>) -> Option<(f64, f64)> {
    k.project(p).map(|uv| (uv.x, uv.y))
}

/// The 4 bilinear corners `(flat pixel index, weight)` of `(x, y)`, which must lie in
/// `[0, w - 1] x [0, h - 1]` (`w, h >= 2`).
fn corners(m: &Map, x: f64, y: f64) -> [(usize, f64); 4] {
    let x0 = (x.floor() as usize).min(m.w - 2);
    let y0 = (y.floor() as usize).min(m.h - 2);
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let i = y0 * m.w + x0;
    [
        (i, (1.0 - fx) * (1.0 - fy)),
        (i + 1, fx * (1.0 - fy)),
        (i + m.w, (1.0 - fx) * fy),
        (i + m.w + 1, fx * fy),
    ]
}

fn sample(m: &Map, x: f64, y: f64, out: &mut [f64]) {
    let c = corners(m, x, y);
    let plane = m.h * m.w;
    for (ch, o) in out.iter_mut().enumerate() {
        let base = ch * plane;
        *o = c
            .iter()
            .map(|&(i, wt)| wt * f64::from(m.values[base + i]))
            .sum();
    }
}

fn scatter(m: &Map, x: f64, y: f64, g: &[f64], scale: f64, out: &mut [f32]) {
    let c = corners(m, x, y);
    let plane = m.h * m.w;
    for (ch, gv) in g.iter().enumerate() {
        let base = ch * plane;
        for &(i, wt) in &c {
            out[base + i] += (scale * wt * gv) as f32;
        }
    }
}

fn inside(m: &Map, x: f64, y: f64, margin: f64) -> bool {
    x >= margin && y >= margin && x <= (m.w - 1) as f64 - margin && y <= (m.h - 1) as f64 - margin
}

/// `exp(delta) * pose` (translation first, then rotation vector).
fn retract(delta: &Vector6<f64>, pose: &Isometry3<f64>) -> Isometry3<f64> {
    Isometry3::new(
        Vector3::new(delta[0], delta[1], delta[2]),
        Vector3::new(delta[3], delta[4], delta[5]),
    ) * pose
}

/// The pair's points prepared: 3D in camera a, the true level-0 projections in b.
struct Points {
    x: Vec<Point3<f64>>,
    ua: Vec<(f64, f64)>,
    ub: Vec<(f64, f64)>,
}

impl Points {
    fn new(pair: &PosePair) -> Points {
        let mut p = Points {
            x: Vec::new(),
            ua: Vec::new(),
            ub: Vec::new(),
        };
        for r in &pair.points {
            p.x.push(pair.ka.unproject(&Point2::new(r[0], r[1]), r[2]));
            p.ua.push((r[0], r[1]));
            p.ub.push((r[3], r[4]));
        }
        p
    }

    /// Mean `rho` of the reprojection errors under `pose` and the mean error (level-0 px).
    fn score(&self, kb: &PinholeCamera, pose: &Isometry3<f64>, c: f64) -> (f64, f64) {
        // A point behind the camera counts as this far off (no gradient there).
        const BEHIND_PX: f64 = 1e3;
        let n = self.x.len().max(1) as f64;
        let (mut rho, mut err) = (0.0, 0.0);
        for (x, ub) in self.x.iter().zip(&self.ub) {
            let e = project(kb, &(pose * x)).map_or(BEHIND_PX, |(u, v)| (u - ub.0).hypot(v - ub.1));
            rho += c * (e / c).ln_1p();
            err += e;
        }
        (rho / n, err / n)
    }
}

/// One damped Gauss-Newton step from `pose` on level `l`: the new pose and the step's score; its
/// gradient, times `scale`, is added to `ga` and `gb`. `weights`: the Huber weights to use (the
/// ones computed are returned, for a test that holds them fixed).
#[allow(clippy::too_many_arguments)]
fn step(
    a: &Map,
    b: &Map,
    l: usize,
    pair: &PosePair,
    pts: &Points,
    pose: &Isometry3<f64>,
    s: &PoseSettings,
    weights: Option<&[f64]>,
    scale: f64,
    ga: &mut [f32],
    gb: &mut [f32],
) -> (Isometry3<f64>, f64, Vec<f64>) {
    let d = a.d;
    let kbl = pair.kb.at_level(l as u32);
    let to_level = |(u, v): (f64, f64)| {
        let sc = (1u32 << l) as f64;
        ((u + 0.5) / sc - 0.5, (v + 0.5) / sc - 0.5)
    };
    let h = s.step;
    // Per used point: its index, level position in b and in a, J (D x 6 row-major), r, Q.
    struct Used {
        xb: (f64, f64),
        xa: (f64, f64),
        j: Vec<[f64; 6]>,
        r: Vec<f64>,
        q: SMatrix<f64, 2, 6>,
    }
    let mut used: Vec<Used> = Vec::new();
    let (mut s0, mut sp, mut sm, mut fa) = (vec![0.0; d], vec![0.0; d], vec![0.0; d], vec![0.0; d]);
    let mut gx = vec![0.0; d];
    let mut gy = vec![0.0; d];
    for (x, &ua) in pts.x.iter().zip(&pts.ua) {
        let xa = to_level(ua);
        let p = pose * x;
        let Some(xb) = project(&kbl, &p) else {
            continue;
        };
        if !inside(a, xa.0, xa.1, 0.0) || !inside(b, xb.0, xb.1, h) {
            continue;
        }
        sample(a, xa.0, xa.1, &mut fa);
        sample(b, xb.0, xb.1, &mut s0);
        sample(b, xb.0 + h, xb.1, &mut sp);
        sample(b, xb.0 - h, xb.1, &mut sm);
        for c in 0..d {
            gx[c] = (sp[c] - sm[c]) / (2.0 * h);
        }
        sample(b, xb.0, xb.1 + h, &mut sp);
        sample(b, xb.0, xb.1 - h, &mut sm);
        for c in 0..d {
            gy[c] = (sp[c] - sm[c]) / (2.0 * h);
        }
        // Q = d pi / dP * [I | -[P]x].
        let dpi = kbl.project_jacobian(&p);
        let mut lift = SMatrix::<f64, 3, 6>::zeros();
        lift.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&nalgebra::Matrix3::identity());
        let pv = p.coords;
        lift.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(-pv.cross_matrix()));
        let q = dpi * lift;
        let j: Vec<[f64; 6]> = (0..d)
            .map(|c| std::array::from_fn(|k| gx[c] * q[(0, k)] + gy[c] * q[(1, k)]))
            .collect();
        let r: Vec<f64> = (0..d).map(|c| s0[c] - fa[c]).collect();
        used.push(Used { xb, xa, j, r, q });
    }
    let w: Vec<f64> = match weights {
        Some(w) => w.to_vec(),
        None => {
            let mut norms: Vec<f64> = used
                .iter()
                .map(|u| u.r.iter().map(|v| v * v).sum::<f64>().sqrt())
                .collect();
            let mut sorted = norms.clone();
            sorted.sort_by(f64::total_cmp);
            let thr = s.huber * sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
            for n in &mut norms {
                *n = if *n <= thr || *n == 0.0 {
                    1.0
                } else {
                    thr / *n
                };
            }
            norms
        }
    };
    let c = s.scale_px;
    let mut hm = Matrix6::<f64>::zeros();
    let mut bv = Vector6::<f64>::zeros();
    for (u, &wi) in used.iter().zip(&w) {
        for (row, &rc) in u.j.iter().zip(&u.r) {
            let jr = Vector6::from_row_slice(row);
            hm += wi * jr * jr.transpose();
            bv += wi * rc * jr;
        }
    }
    let diag = Matrix6::from_diagonal(&hm.diagonal());
    let eps = 1e-9 * (hm.trace() / 6.0).max(1e-12);
    let hl = hm + diag * s.lambda + Matrix6::identity() * eps;
    let Some(chol) = (used.len() >= 6).then(|| Cholesky::new(hl)).flatten() else {
        let (score, _) = pts.score(&pair.kb, pose, c);
        return (*pose, score, w);
    };
    let delta = -chol.solve(&bv);
    let new_pose = retract(&delta, pose);
    let (score, _) = pts.score(&pair.kb, &new_pose, c);
    if scale == 0.0 {
        return (new_pose, score, w);
    }
    // g = dL/d delta by central differences of the geometric score.
    let mut g = Vector6::zeros();
    for k in 0..6 {
        let hd = 1e-6;
        let mut dp = delta;
        dp[k] += hd;
        let mut dm = delta;
        dm[k] -= hd;
        let fp = pts.score(&pair.kb, &retract(&dp, pose), c).0;
        let fm = pts.score(&pair.kb, &retract(&dm, pose), c).0;
        g[k] = (fp - fm) / (2.0 * hd);
    }
    let v = chol.solve(&g);
    // dL/dH (of the undamped H: H_lambda = H + lambda diag(H)) and dL/db.
    let mut a_m = -v * delta.transpose();
    for k in 0..6 {
        a_m[(k, k)] *= 1.0 + s.lambda;
    }
    let sym = a_m + a_m.transpose();
    let beta = -v;
    let mut dr = vec![0.0; d];
    let mut dgx = vec![0.0; d];
    let mut dgy = vec![0.0; d];
    for (u, &wi) in used.iter().zip(&w) {
        for c in 0..d {
            let jr = Vector6::from_row_slice(&u.j[c]);
            // dL/dJ row c = w (J_c (A + A^T) + r_c beta^T); dL/dr_c = w J_c . beta.
            let dj = wi * (sym.transpose() * jr + u.r[c] * beta);
            dr[c] = wi * jr.dot(&beta);
            // dL/dG = dL/dJ Q^T.
            dgx[c] = (0..6).map(|k| dj[k] * u.q[(0, k)]).sum();
            dgy[c] = (0..6).map(|k| dj[k] * u.q[(1, k)]).sum();
        }
        scatter(b, u.xb.0, u.xb.1, &dr, scale, gb);
        scatter(a, u.xa.0, u.xa.1, &dr, -scale, ga);
        let k2 = scale / (2.0 * h);
        scatter(b, u.xb.0 + h, u.xb.1, &dgx, k2, gb);
        scatter(b, u.xb.0 - h, u.xb.1, &dgx, -k2, gb);
        scatter(b, u.xb.0, u.xb.1 + h, &dgy, k2, gb);
        scatter(b, u.xb.0, u.xb.1 - h, &dgy, -k2, gb);
    }
    (new_pose, score, w)
}

/// The pose loss of one pair on its level maps (`a[l]`, `b[l]`, fine to coarse), and its
/// gradient.
pub fn pose_loss(a: &[Map], b: &[Map], pair: &PosePair, s: &PoseSettings) -> PoseLoss {
    let levels = a.len().min(b.len());
    let mut grad_a: Vec<Vec<f32>> = a.iter().map(|m| vec![0.0; m.values.len()]).collect();
    let mut grad_b: Vec<Vec<f32>> = b.iter().map(|m| vec![0.0; m.values.len()]).collect();
    let pts = Points::new(pair);
    let mut pose = Isometry3::identity();
    let start_error_px = pts.score(&pair.kb, &pose, s.scale_px).1;
    let weight = |l: usize| f64::from(s.level_weights.get(l).copied().unwrap_or(1.0));
    let total_w: f64 = (0..levels).map(weight).sum::<f64>().max(1e-12);
    let iters = s.iterations.max(1);
    let mut loss = 0.0;
    if !pts.x.is_empty() {
        for l in (0..levels).rev() {
            let wl = weight(l) / total_w / iters as f64;
            for _ in 0..iters {
                let (next, score, _) = step(
                    &a[l],
                    &b[l],
                    l,
                    pair,
                    &pts,
                    &pose,
                    s,
                    None,
                    wl,
                    &mut grad_a[l],
                    &mut grad_b[l],
                );
                loss += wl * score;
                pose = next;
            }
        }
    }
    let final_error_px = pts.score(&pair.kb, &pose, s.scale_px).1;
    PoseLoss {
        loss,
        start_error_px,
        final_error_px,
        grad_a,
        grad_b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth random-looking map: sums of sinusoids per channel.
    fn map_values(d: usize, h: usize, w: usize, seed: f64) -> Vec<f32> {
        let mut v = Vec::with_capacity(d * h * w);
        for c in 0..d {
            let c = c as f64;
            for y in 0..h {
                for x in 0..w {
                    let (x, y) = (x as f64, y as f64);
                    v.push(
                        ((0.37 + 0.11 * c) * x + (0.23 - 0.05 * c) * y + seed + c).sin() as f32
                            + 0.5
                                * ((0.19 * x - 0.31 * y) * (1.0 + 0.2 * c) + 2.0 * seed).cos()
                                    as f32,
                    );
                }
            }
        }
        v
    }

    fn settings() -> PoseSettings {
        PoseSettings {
            iterations: 2,
            lambda: 0.1,
            huber: 1.0,
            scale_px: 4.0,
            level_weights: vec![],
            step: 1.0,
        }
    }

    /// A pair whose true pose moves the camera 0.3 m sideways and 0.2 m forward, turned 2 deg.
    fn pair(w: usize, h: usize) -> PosePair {
        let f = w as f64 * 0.6;
        let k = PinholeCamera {
            width: w as u32,
            height: h as u32,
            fx: f,
            fy: f,
            cx: 0.5 * (w as f64 - 1.0),
            cy: 0.5 * (h as f64 - 1.0),
        };
        let truth = Isometry3::new(
            Vector3::new(0.3, -0.05, 0.2),
            Vector3::new(0.0, 2f64.to_radians(), 0.0),
        );
        let mut points = Vec::new();
        for i in 0..60 {
            let u = 3.0 + (i * 7 % (w - 6)) as f64 + 0.3;
            let v = 3.0 + (i * 5 % (h - 6)) as f64 + 0.6;
            let z = 6.0 + (i % 5) as f64;
            let x = k.unproject(&Point2::new(u, v), z);
            let (ub, vb) = project(&k, &(truth * x)).expect("in front");
            points.push([u, v, z, ub, vb]);
        }
        PosePair {
            ka: k,
            kb: k,
            points,
        }
    }

    /// The closed-form gradient of one step (Huber weights held) against central differences of
    /// the step's score in the feature values of both maps.
    #[test]
    fn a_steps_gradient_matches_finite_differences() {
        let (d, w, h) = (3, 24, 20);
        let va = map_values(d, h, w, 0.0);
        let vb = map_values(d, h, w, 0.7);
        let pair = pair(w, h);
        let pts = Points::new(&pair);
        let s = settings();
        let start = Isometry3::new(Vector3::new(0.05, 0.0, 0.02), Vector3::zeros());
        let run = |va: &[f32], vb: &[f32], wts: Option<&[f64]>, scale: f64| {
            let a = Map {
                d,
                h,
                w,
                values: va,
            };
            let b = Map {
                d,
                h,
                w,
                values: vb,
            };
            let mut ga = vec![0.0f32; va.len()];
            let mut gb = vec![0.0f32; vb.len()];
            let (_, score, used) = step(
                &a, &b, 0, &pair, &pts, &start, &s, wts, scale, &mut ga, &mut gb,
            );
            (score, used, ga, gb)
        };
        let (_, weights, ga, gb) = run(&va, &vb, None, 1.0);
        assert!(weights.len() > 20, "{} points used", weights.len());
        let scale = ga.iter().chain(&gb).fold(0.0f32, |m, g| m.max(g.abs()));
        assert!(scale > 0.0, "no gradient at all");
        // The entries with the largest gradients and a spread of others.
        let mut checked = 0;
        for (which, grads) in [(0, &ga), (1, &gb)] {
            let mut idx: Vec<usize> = (0..grads.len()).collect();
            idx.sort_by(|&i, &j| grads[j].abs().total_cmp(&grads[i].abs()));
            for &i in idx.iter().take(12).chain(idx.iter().step_by(97).take(8)) {
                let eps = 1e-3f32;
                let mut plus = if which == 0 { va.clone() } else { vb.clone() };
                let mut minus = plus.clone();
                plus[i] += eps;
                minus[i] -= eps;
                let f = |m: &[f32]| {
                    if which == 0 {
                        run(m, &vb, Some(&weights), 0.0).0
                    } else {
                        run(&va, m, Some(&weights), 0.0).0
                    }
                };
                let fd = (f(&plus) - f(&minus)) / (2.0 * f64::from(eps));
                let an = f64::from(grads[i]);
                assert!(
                    (fd - an).abs() <= 2e-3 * f64::from(scale) + 1e-3 * fd.abs(),
                    "map {which} entry {i}: finite differences {fd}, closed form {an} (largest {scale})"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 40);
    }

    /// Maps that are the same function of the scene's rays in both images (b the warp of a under
    /// the true pose): the coarse-to-fine steps recover most of the start error.
    #[test]
    fn the_steps_recover_a_known_pose_on_consistent_maps() {
        let (d, w, h) = (3, 40, 32);
        let p = pair(w, h);
        let k = p.ka;
        let truth = Isometry3::new(
            Vector3::new(0.3, -0.05, 0.2),
            Vector3::new(0.0, 2f64.to_radians(), 0.0),
        );
        // A scene: a fronto-parallel textured plane at z = 8 in camera a.
        let texture = |x: f64, y: f64, c: usize| {
            let c = c as f64;
            ((1.3 + 0.2 * c) * x + 0.7 * y + c).sin() + 0.5 * ((0.9 - 0.1 * c) * y - 1.1 * x).cos()
        };
        let plane = 8.0;
        let maps = |pose_of_cam: &Isometry3<f64>, l: usize| -> Vec<f32> {
            let kl = k.at_level(l as u32);
            let (wl, hl) = (w >> l, h >> l);
            let inv = pose_of_cam.inverse();
            let mut v = Vec::with_capacity(d * wl * hl);
            for c in 0..d {
                for y in 0..hl {
                    for x in 0..wl {
                        // The ray of pixel (x, y) in this camera, met with the plane z = 8 of a.
                        let dir = kl.ray(&Point2::new(x as f64, y as f64));
                        let o = inv * Point3::origin();
                        let dv = inv.rotation * dir;
                        let t = (plane - o.z) / dv.z;
                        let hit = o + dv * t;
                        v.push(texture(hit.x, hit.y, c) as f32);
                    }
                }
            }
            v
        };
        let levels = 2;
        let va: Vec<Vec<f32>> = (0..levels)
            .map(|l| maps(&Isometry3::identity(), l))
            .collect();
        let vb: Vec<Vec<f32>> = (0..levels).map(|l| maps(&truth, l)).collect();
        let mut pair = p;
        for r in &mut pair.points {
            r[2] = plane;
            let x = k.unproject(&Point2::new(r[0], r[1]), plane);
            let (u, v) = project(&k, &(truth * x)).expect("in front");
            r[3] = u;
            r[4] = v;
        }
        let a: Vec<Map> = (0..levels)
            .map(|l| Map {
                d,
                h: h >> l,
                w: w >> l,
                values: &va[l],
            })
            .collect();
        let b: Vec<Map> = (0..levels)
            .map(|l| Map {
                d,
                h: h >> l,
                w: w >> l,
                values: &vb[l],
            })
            .collect();
        let s = PoseSettings {
            iterations: 6,
            ..settings()
        };
        let out = pose_loss(&a, &b, &pair, &s);
        assert!(
            out.final_error_px < 0.25 * out.start_error_px,
            "start {:.2} px, after the steps {:.2} px",
            out.start_error_px,
            out.final_error_px
        );
        assert!(out.loss.is_finite() && out.loss > 0.0);
        assert_eq!(out.grad_a[1].len(), va[1].len());
    }
}
