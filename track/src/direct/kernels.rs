//! The tracker's inner loops (DSO's `calcRes` and `calcGSSSE`): the energy of a state over the
//! reference points eight at a time in f32 lanes, with the warped points kept for the normal
//! equations of an accepted state, and the increment's norm and the pose-only system.

use std::ops::{Add, Div, Mul, Neg};

use nalgebra::SVector;
use relockit_core::camera::PinholeCamera;
use relockit_core::pose::Pose;
use relockit_core::solver::{Kernel, NormalEquationsN};
use wide::f32x8;

use super::Lanes;
use crate::planes::Sampler;
use crate::points::RefPoints;

/// The state being optimised.
#[derive(Clone, Copy, Debug)]
pub(super) struct State {
    pub(super) t: Pose,
    pub(super) a: f64,
    pub(super) b: f64,
}

/// The energy of one state: its sum and counts (DSO's `calcRes`).
#[derive(Clone, Copy, Debug)]
pub(super) struct Energy {
    pub(super) energy: f64,
    pub(super) in_view: usize,
    pub(super) inliers: usize,
    pub(super) inlier_sq: f64,
}

impl Energy {
    /// DSO's acceptance measure: the mean energy over the points in view (outliers included).
    pub(super) fn mean_energy(&self) -> f64 {
        if self.in_view == 0 {
            f64::INFINITY
        } else {
            self.energy / self.in_view as f64
        }
    }

    /// The fraction of the points in view that are outliers.
    pub(super) fn outlier_fraction(&self) -> f64 {
        if self.in_view == 0 {
            1.0
        } else {
            1.0 - self.inliers as f64 / self.in_view as f64
        }
    }
}

/// How residuals are scored: affine brightness or not, the Huber threshold, the outlier cutoff,
/// the border margin.
#[derive(Clone, Copy, Debug)]
pub(super) struct Scoring {
    pub(super) affine: bool,
    pub(super) huber: f64,
    pub(super) cutoff: f64,
    pub(super) border: f64,
}

/// Every point of the last energy evaluation, in its blocks of eight: what the normal-equation
/// terms need (DSO's `buf_warped_*`: `calcRes` keeps the interpolated gradients with the
/// residuals), so that an accepted state's system is built without projecting or sampling again.
/// Only the inliers have a weight; the others (outliers, points out of view, the padding) have
/// weight 0 and finite terms, so they add nothing, and the buffer is written in whole lanes
/// without compacting it.
#[derive(Default)]
pub(super) struct WarpBuffer {
    pub(super) blocks: Vec<Warped>,
    /// The inliers among them.
    pub(super) inliers: usize,
    /// One point's residuals (feature mode).
    pub(super) scratch: Vec<f32>,
    /// `sqrt(w) J` per parameter, for [`system`].
    pub(super) columns: [Vec<f32>; 8],
}

/// One block of [`WarpBuffer`].
#[derive(Clone, Copy)]
pub(super) struct Warped {
    /// The point in the query camera (`(0, 0, 1)` for a point out of view).
    pub(super) q: [f32x8; 3],
    /// Gray: the bilinear gradient (d/dx, d/dy), the residual and the reference value; feature
    /// mode: the 2x2 system's terms `sum_c` (gx^2, gx gy, gy^2, gx r, gy r), 0 off the inliers.
    pub(super) terms: [f32x8; 5],
    /// The Huber weight of the residual norm; 0 unless an inlier.
    pub(super) w: f32x8,
}

/// The energy of state `s` on `pts` (whose reference-camera points are `lanes`); `buf` keeps its
/// inliers for [`system`].
pub(super) fn energy(
    pts: &RefPoints,
    lanes: &Lanes,
    cam: &PinholeCamera,
    query: &Sampler,
    s: &State,
    sc: Scoring,
    buf: &mut WarpBuffer,
) -> Energy {
    // Gray (one channel) gets its own instance, all in lanes.
    if pts.channels == 1 {
        energy_n::<1>(pts, lanes, cam, query, s, sc, buf)
    } else {
        energy_n::<0>(pts, lanes, cam, query, s, sc, buf)
    }
}

/// [`energy`] for `N` channels (`0`: as many as `pts` has), eight points at a time: the
/// projection, the bilinear corners, robust costs and weights in f32 lanes (DSO's `calcRes` is
/// float SSE too); gray's lookups and residuals in lanes too, feature mode's per point; every block
/// stored in `buf` as it is.
#[inline(always)]
pub(super) fn energy_n<const N: usize>(
    pts: &RefPoints,
    lanes: &Lanes,
    cam: &PinholeCamera,
    query: &Sampler,
    s: &State,
    sc: Scoring,
    buf: &mut WarpBuffer,
) -> Energy {
    let c = if N > 0 { N } else { pts.channels };
    buf.blocks.clear();
    buf.scratch.resize(c, 0.0);
    let (huber, cutoff) = (sc.huber as f32, sc.cutoff as f32);
    let out_cost = Kernel::Huber(sc.huber).cost(sc.cutoff) as f32;
    let (ea, b) = if sc.affine {
        (s.a.exp() as f32, s.b as f32)
    } else {
        (1.0, 0.0)
    };
    let mut e = Energy {
        energy: 0.0,
        in_view: 0,
        inliers: 0,
        inlier_sq: 0.0,
    };
    let r = s.t.rotation.to_rotation_matrix().into_inner().cast::<f32>();
    let [r00, r10, r20, r01, r11, r21, r02, r12, r22]: [f32; 9] =
        r.as_slice().try_into().expect("3x3");
    let t = s.t.translation.vector.cast::<f32>();
    let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
    let margin = sc.border as f32;
    let sp = f32x8::splat;
    for (block, ((xs, ys), zs)) in lanes.x.iter().zip(&lanes.y).zip(&lanes.z).enumerate() {
        let (x, y, z) = (f32x8::new(*xs), f32x8::new(*ys), f32x8::new(*zs));
        let qx = sp(r00) * x + sp(r01) * y + sp(r02) * z + sp(t.x);
        let qy = sp(r10) * x + sp(r11) * y + sp(r12) * z + sp(t.y);
        let qz = sp(r20) * x + sp(r21) * y + sp(r22) * z + sp(t.z);
        let iz = sp(1.0) / qz;
        let (u, v) = (sp(fx) * qx * iz + sp(cx), sp(fy) * qy * iz + sp(cy));
        // In front and `margin` inside the image; the padding's NaN never is. The lanes out of
        // view look up the first pixel inside the margin (and are never kept).
        let seen = qz.simd_gt(sp(1e-3)) & query.inside(u, v, margin);
        let seen_bits = seen.to_bitmask();
        let corners = query.corners(seen.select(u, sp(margin)), seen.select(v, sp(margin)));
        // The residuals' squared norms and what the system needs: gray in lanes, feature mode
        // per point (the gradient sums of its inliers only).
        let (sqv, terms) = if N == 1 {
            let reference = f32x8::new(lanes.value[block]);
            let r = query.interpolate_lanes(&corners, 0) - (sp(ea) * reference + sp(b));
            let gx = query.interpolate_lanes(&corners, 1);
            let gy = query.interpolate_lanes(&corners, 2);
            (r * r, [gx, gy, r, reference, sp(0.0)])
        } else {
            let mut sq = [0.0f32; 8];
            let mut terms = [[0.0f32; 8]; 5];
            for k in 0..8 {
                if seen_bits & (1 << k) == 0 {
                    continue;
                }
                let refv = &pts.values[(block * 8 + k) * c..(block * 8 + k + 1) * c];
                let corner = corners.get(k);
                sq[k] = query.residuals(&corner, refv, &mut buf.scratch);
                if sq[k].sqrt() <= cutoff {
                    for (d, v) in terms
                        .iter_mut()
                        .zip(query.gradient_sums(&corner, &buf.scratch))
                    {
                        d[k] = v;
                    }
                }
            }
            (f32x8::new(sq), terms.map(f32x8::new))
        };
        // Huber cost and weight of the residual norm; the cutoff's cost for an outlier.
        let norm = sqv.sqrt();
        let inlier = seen & norm.simd_le(sp(cutoff));
        let (huber_cost, w) = huber_lanes(sqv, norm, huber);
        let cost = inlier.select(huber_cost, seen.select(sp(out_cost), sp(0.0)));
        let inlier_bits = inlier.to_bitmask();
        e.energy += f64::from(cost.reduce_add());
        e.in_view += seen_bits.count_ones() as usize;
        e.inliers += inlier_bits.count_ones() as usize;
        e.inlier_sq += f64::from(inlier.select(sqv, sp(0.0)).reduce_add());
        buf.blocks.push(Warped {
            q: [
                seen.select(qx, sp(0.0)),
                seen.select(qy, sp(0.0)),
                seen.select(qz, sp(1.0)),
            ],
            terms,
            w: inlier.select(w, sp(0.0)),
        });
    }
    buf.inliers = e.inliers;
    e
}

/// `Kernel::Huber(k)`'s cost and weight of eight residual norms (`norm` the square root of `sq`).
#[inline(always)]
pub(super) fn huber_lanes(sq: f32x8, norm: f32x8, k: f32) -> (f32x8, f32x8) {
    let sp = f32x8::splat;
    let quadratic = norm.simd_le(sp(k));
    (
        quadratic.select(sp(0.5) * sq, sp(k) * (norm - sp(0.5 * k))),
        quadratic.select(sp(1.0), sp(k) / norm),
    )
}

/// The rows of `d u' / d delta` (2x6) at the query-camera point `q`: `d pi / d P' [I | -[P']_x]`
/// (for f64, or for f32 lanes).
#[inline(always)]
pub(super) fn projection_rows<T>(fx: T, fy: T, q: [T; 3], zero: T, one: T) -> ([T; 6], [T; 6])
where
    T: Copy + Add<Output = T> + Mul<Output = T> + Div<Output = T> + Neg<Output = T>,
{
    let [x, y, z] = q;
    let iz = one / z;
    let (xi, yi) = (x * iz, y * iz);
    let (fx, fy) = (fx * iz, fy * iz);
    (
        [fx, zero, -fx * xi, -fx * xi * y, fx * (z + x * xi), -fx * y],
        [zero, fy, -fy * yi, -fy * (z + y * yi), fy * x * yi, fy * x],
    )
}

/// The normal equations (`sum w J^T J`, `sum w J^T r`) of the inliers the last [`energy`] call
/// kept; `s` must be the state it evaluated.
pub(super) fn system(
    cam: &PinholeCamera,
    s: &State,
    channels: usize,
    affine: bool,
    buf: &mut WarpBuffer,
) -> NormalEquationsN<8> {
    match (channels, affine) {
        (1, true) => system_n::<true, true>(cam, s, buf),
        (1, false) => system_n::<true, false>(cam, s, buf),
        (_, false) => system_n::<false, false>(cam, s, buf),
        (_, true) => panic!("the affine brightness terms are gray's, of one channel"),
    }
}

/// [`system`] from gray's terms (`GRAY`: gradient, residual, reference value) or feature mode's
/// 2x2 systems, with or without the affine terms, in the buffer's blocks of eight: the Jacobian
/// rows in f32 lanes.
#[inline(always)]
pub(super) fn system_n<const GRAY: bool, const AFFINE: bool>(
    cam: &PinholeCamera,
    s: &State,
    buf: &mut WarpBuffer,
) -> NormalEquationsN<8> {
    let n = if AFFINE { 8 } else { 6 };
    // Rows of sqrt(w) J, one column per parameter (two rows per point in feature mode: the
    // Cholesky factor of sum_c g_c g_c^T), then H = the columns' dot products.
    let per = if AFFINE { 1 } else { 2 };
    let rows = per * 8 * buf.blocks.len();
    for col in buf.columns.iter_mut().take(n) {
        col.resize(rows, 0.0);
    }
    let (fx, fy) = (cam.fx as f32, cam.fy as f32);
    let ea = s.a.exp() as f32;
    let sp = f32x8::splat;
    let mut g = [0.0f64; 8];
    for (block, b) in buf.blocks.iter().enumerate() {
        let at = block * 8;
        let t = b.terms;
        // The Jacobian rows in lanes: sqrt(w) J per parameter (gray) or the two rows L^T d u'/d
        // delta of the 2x2 system's Cholesky factor (features), and w J^T r.
        let (r0, r1) = projection_rows(sp(fx), sp(fy), b.q, sp(0.0), sp(1.0));
        let w = b.w;
        if AFFINE {
            // One channel (gray): J = [g^T d u'/d delta, -e^a I_r, -1].
            let (dx, dy, r) = (t[0], t[1], t[2]);
            let mut j = [sp(0.0); 8];
            for m in 0..6 {
                j[m] = dx * r0[m] + dy * r1[m];
            }
            j[6] = sp(-ea) * t[3];
            j[7] = sp(-1.0);
            let (sw, wr) = (w.sqrt(), w * r);
            for m in 0..8 {
                buf.columns[m][at..at + 8].copy_from_slice(&(sw * j[m]).to_array());
                g[m] += f64::from((wr * j[m]).reduce_add());
            }
        } else {
            let (axx, axy, ayy, bx, by) = if GRAY {
                let (dx, dy, r) = (t[0], t[1], t[2]);
                (
                    w * dx * dx,
                    w * dx * dy,
                    w * dy * dy,
                    w * dx * r,
                    w * dy * r,
                )
            } else {
                (w * t[0], w * t[1], w * t[2], w * t[3], w * t[4])
            };
            // [[axx, axy], [axy, ayy]] = L L^T.
            let l11 = axx.sqrt();
            let l21 = l11.simd_gt(sp(0.0)).select(axy / l11, sp(0.0));
            let l22 = (ayy - l21 * l21).max(sp(0.0)).sqrt();
            // Rows 2k and 2k + 1 of a point; H only needs the columns' dot products, so the
            // block's first rows and then its second rows.
            for m in 0..6 {
                let col = &mut buf.columns[m][2 * at..2 * at + 16];
                col[..8].copy_from_slice(&(l11 * r0[m] + l21 * r1[m]).to_array());
                col[8..].copy_from_slice(&(l22 * r1[m]).to_array());
                g[m] += f64::from((bx * r0[m] + by * r1[m]).reduce_add());
            }
        }
    }
    let mut eq = NormalEquationsN::<8>::default();
    for (a, ga) in g.iter().enumerate().take(n) {
        for bb in a..n {
            let v = dot(&buf.columns[a][..rows], &buf.columns[bb][..rows]);
            eq.h[(a, bb)] = v;
            eq.h[(bb, a)] = v;
        }
        eq.g[a] = *ga;
    }
    eq.count = buf.inliers;
    eq
}

/// `sum_k a_k b_k`: eight f32 lanes over blocks of 256, each block's sum added in f64.
#[inline(always)]
pub(super) fn dot(a: &[f32], b: &[f32]) -> f64 {
    let mut total = 0.0f64;
    for (ba, bb) in a.chunks(256).zip(b.chunks(256)) {
        let ((ea, ra), (eb, rb)) = (ba.as_chunks::<8>(), bb.as_chunks::<8>());
        let mut lanes = f32x8::splat(0.0);
        for (x, y) in ea.iter().zip(eb) {
            lanes += f32x8::new(*x) * f32x8::new(*y);
        }
        let rest: f64 = ra.iter().zip(rb).map(|(x, y)| f64::from(x * y)).sum();
        total += f64::from(lanes.reduce_add()) + rest;
    }
    total
}

/// The norm of an increment `[translation; rotation; a; b]` in the units DSO solves in, which its
/// stopping test measures: `trackNewestCoarse` scales the first three (Sophus' translation) by
/// `SCALE_XI_ROT` = 1, the next three (rotation) by `SCALE_XI_TRANS` = 0.5, `a` by `SCALE_A` = 10
/// and `b` by `SCALE_B` = 1000, so one unit is 1 m, 0.5 rad, 10 and 1000 gray levels (a step of
/// one gray level in `b` counts 0.001).
pub(super) fn dso_scaled_norm(inc: &SVector<f64, 8>) -> f64 {
    const UNITS: [f64; 8] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 10.0, 1000.0];
    inc.iter()
        .zip(UNITS)
        .map(|(v, u)| (v / u).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// The 6-parameter system inside an 8-parameter one (no affine terms).
pub(super) fn pose_only(eq: &NormalEquationsN<8>) -> NormalEquationsN<6> {
    NormalEquationsN {
        h: eq.h.fixed_view::<6, 6>(0, 0).into_owned(),
        g: eq.g.fixed_rows::<6>(0).into_owned(),
        cost: eq.cost,
        count: eq.count,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Vector3, Vector6};
    use relockit_core::solver::apply_left;

    /// The lanes' Huber cost and weight are `Kernel::Huber`'s.
    #[test]
    fn huber_lanes_match_the_kernel() {
        let norms = [0.0f32, 0.5, 2.9, 3.0, 3.1, 7.0, 20.0, 100.0];
        let n = f32x8::new(norms);
        let (cost, weight) = huber_lanes(n * n, n, 3.0);
        let kernel = Kernel::Huber(3.0);
        for (k, &r) in norms.iter().enumerate() {
            let (c, w) = (kernel.cost(f64::from(r)), kernel.weight(f64::from(r)));
            assert!(
                (f64::from(cost.to_array()[k]) - c).abs() < 1e-4 * c.max(1.0),
                "{r}"
            );
            assert!((f64::from(weight.to_array()[k]) - w).abs() < 1e-6, "{r}");
        }
    }

    /// d u' / d delta of `u' = pi(exp(delta) T P)` against finite differences.
    #[test]
    fn projected_point_jacobian_matches_finite_differences() {
        let cam = PinholeCamera::from_hfov(64, 48, 70.0);
        let t = Isometry3::new(
            Vector3::new(0.1, -0.2, 0.3),
            Vector3::new(0.02, -0.05, 0.03),
        );
        let p = Point3::new(0.7, -0.4, 5.0);
        let q = t * p;
        let (r0, r1) = projection_rows(cam.fx, cam.fy, [q.x, q.y, q.z], 0.0, 1.0);
        let j = nalgebra::Matrix2x6::from_row_slice(&[r0, r1].concat());
        for i in 0..6 {
            let mut d = Vector6::zeros();
            d[i] = 1e-6;
            let up = cam.project(&(apply_left(&d, &t) * p)).expect("in front");
            let dn = cam.project(&(apply_left(&(-d), &t) * p)).expect("in front");
            let fd = (up - dn) / 2e-6;
            for r in 0..2 {
                assert!(
                    (fd[r] - j[(r, i)]).abs() < 1e-5,
                    "({r}, {i}): {} vs {}",
                    fd[r],
                    j[(r, i)]
                );
            }
        }
    }
}
