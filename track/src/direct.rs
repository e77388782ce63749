//! Direct image alignment of a query image to a reference image with known depth, as DSO's coarse
//! tracker, on gray images or D-channel feature maps.
//!
//! Unknowns: `T = querycam_from_refcam` (left perturbation on SE(3), `core::solver`) and, for gray
//! images, an affine brightness change `(a, b)`. For a reference point `p` at pixel `u` with depth
//! `z`: `P = z K^-1 u`, `P' = T P`, `u' = pi(P')`, and the residual per channel is
//!
//! * gray: `r = I_q(u') - (e^a I_r(u) + b)`,
//! * features: `r_c = F_q,c(u') - F_r,c(u)`.
//!
//! `d r_c / d delta = g_c^T (d pi / d P') [I | -[P']_x]` with `g_c` the bilinear image gradient at
//! `u'`. A point's robust weight is the Huber weight of its residual norm `|r|` (one weight for all
//! channels); points with `|r|` above the outlier cutoff cost the cutoff's Huber cost and add
//! nothing to the normal equations; points projecting outside the image (2 px margin) are skipped.
//! Without the affine terms the D channels reduce to a 2x2 system per point (`sum_c g_c g_c^T`,
//! `sum_c g_c r_c`), so the cost per point does not grow with the Jacobian's size: O(D) for the
//! sums, O(1) for the 6x6 update (two rows of the 2x2 system's Cholesky factor).
//!
//! Speed (DSO's `calcRes` / `calcGSSSE` split, and its float SSE): an energy evaluation projects
//! the reference points eight at a time in f32 lanes (`wide::f32x8`; the points kept as lanes of
//! `z K^-1 u` in the reference), computes their bilinear corners in lanes, samples and scores them
//! (gray's values and gradients in lanes too, feature mode's eight channels at a time per point)
//! and keeps, as DSO's `buf_warped_*`, every block's query-camera points, weights (0 off the
//! inliers) and what the normal equations need from the image: gray's interpolated gradient,
//! residual and reference value, or feature mode's 2x2 system per inlier. The normal equations of
//! an accepted state are built from that buffer alone (no projection, no image lookup) as rows of
//! `sqrt(w) J` in f32 columns whose dot products (f32 lanes, f64 per block of 256) give `H`.
//!
//! The schedule is DSO's coarse tracker (`CoarseTracker::trackNewestCoarse`): coarse to fine, per
//! level the cutoff doubled while more than 60 % of the points in view are outliers, then LM
//! (lambda 0.01, x0.5 on success, x4 on failure, steps lengthened below lambda 1e-3), a step
//! accepted when it lowers the mean energy over the points in view, the level left when an
//! increment is at most 1e-3 in DSO's scaled units ([`dso_scaled_norm`]) or after its iterations
//! (10, 20, 50, 50, 50 fine to coarse), and the first level that needed a relaxed cutoff tracked
//! once more. The result converged when, at the finest level, enough points are in view and enough
//! of those are inliers.

use std::ops::{Add, Div, Mul, Neg};

use nalgebra::{SVector, Vector6};
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::Pose;
use relockit_core::solver::{Kernel, NormalEquationsN, apply_left, lm_step};

use crate::planes::{Planes, Sampler};
use crate::points::{PointConfig, RefPoints, select};
use crate::{Result, TrackError};
use wide::f32x8;

pub use crate::config::{Thresholds, TrackConfig};
pub use crate::result::TrackResult;

/// What is tracked on: gray images (optionally with affine brightness; one-channel pyramids such
/// as [`Pyramid::gray`]) or feature maps, with the feature model's thresholds per level, fine to
/// coarse (`TrackConfig::feature_thresholds`; a level past the last entry uses the last).
#[derive(Clone, Debug, PartialEq)]
pub enum Mode {
    Gray,
    Features(Vec<Thresholds>),
}

impl Mode {
    /// Feature mode with the same thresholds on every level.
    pub fn features(t: Thresholds) -> Mode {
        Mode::Features(vec![t])
    }

    /// The thresholds of level `level`.
    fn thresholds(&self, level: usize, cfg: &TrackConfig) -> Thresholds {
        match self {
            Mode::Gray => cfg.gray_thresholds(),
            Mode::Features(t) => t
                .get(level)
                .or(t.last())
                .copied()
                .unwrap_or_else(|| cfg.gray_thresholds()),
        }
    }
}

/// An image pyramid with its per-level intrinsics.
pub struct Pyramid {
    pub planes: Vec<Planes>,
    pub samplers: Vec<Sampler>,
    pub cams: Vec<PinholeCamera>,
}

impl Pyramid {
    /// `levels[l]` must be `cam.at_level(l)`'s size.
    pub fn new(levels: Vec<Planes>, cam: &PinholeCamera) -> Result<Pyramid> {
        let mut cams = Vec::new();
        for (l, p) in levels.iter().enumerate() {
            let c = cam.at_level(l as u32);
            if (p.width, p.height) != (c.width as usize, c.height as usize) {
                return Err(TrackError::Size(format!(
                    "level {l} is {}x{}, the camera's level {l} is {}x{}",
                    p.width, p.height, c.width, c.height
                )));
            }
            cams.push(c);
        }
        let samplers = levels.iter().map(Sampler::new).collect();
        Ok(Pyramid {
            planes: levels,
            samplers,
            cams,
        })
    }

    /// The gray pyramid of an RGB image with `levels` levels (fewer where a side would turn odd
    /// or the coarsest be under 8 pixels); `TrackConfig::levels_for` gives DSO's depth.
    pub fn gray(rgb: &image::RgbImage, cam: &PinholeCamera, levels: usize) -> Result<Pyramid> {
        let (w, h) = rgb.dimensions();
        if (w, h) != (cam.width, cam.height) {
            return Err(TrackError::Size(format!(
                "the image is {w}x{h}, the camera {}x{}",
                cam.width, cam.height
            )));
        }
        let mut n = 1;
        while n < levels
            && (w >> (n - 1)) % 2 == 0
            && (h >> (n - 1)) % 2 == 0
            && (w.min(h) >> n) >= 8
        {
            n += 1;
        }
        Pyramid::new(Planes::gray(rgb).pyramid(n), cam)
    }

    pub fn levels(&self) -> usize {
        self.planes.len()
    }
}

/// A reference image: its pyramid and the points of every level.
pub struct Reference {
    pub pyramid: Pyramid,
    pub points: Vec<RefPoints>,
    /// Each level's points in the reference camera, for [`energy`].
    lanes: Vec<Lanes>,
}

/// One level's reference points in the reference camera (`z K^-1 u`), in f32 blocks of eight
/// (DSO's float SSE buffers) so that the projection of a block vectorises; the lanes past the
/// last point are NaN, which is never in view.
struct Lanes {
    x: Vec<[f32; 8]>,
    y: Vec<[f32; 8]>,
    z: Vec<[f32; 8]>,
    /// The first channel's reference value (gray's only one; 0 past the last point).
    value: Vec<[f32; 8]>,
}

impl Lanes {
    fn new(pts: &RefPoints, cam: &PinholeCamera) -> Lanes {
        let blocks = pts.len().div_ceil(8);
        let mut l = Lanes {
            x: vec![[f32::NAN; 8]; blocks],
            y: vec![[f32::NAN; 8]; blocks],
            z: vec![[f32::NAN; 8]; blocks],
            value: vec![[0.0; 8]; blocks],
        };
        for i in 0..pts.len() {
            let z = pts.z[i];
            let (b, k) = (i / 8, i % 8);
            l.x[b][k] = ((pts.u[i] - cam.cx) / cam.fx * z) as f32;
            l.y[b][k] = ((pts.v[i] - cam.cy) / cam.fy * z) as f32;
            l.z[b][k] = z as f32;
            l.value[b][k] = pts.values[i * pts.channels];
        }
        l
    }

    fn of(points: &[RefPoints], cams: &[PinholeCamera]) -> Vec<Lanes> {
        points
            .iter()
            .zip(cams)
            .map(|(p, c)| Lanes::new(p, c))
            .collect()
    }
}

impl Reference {
    /// Selects the reference points of every level on `pyramid` (in gray units: the reference gray
    /// image); an error if the finest level has fewer than 10.
    pub fn new(pyramid: Pyramid, depth: &DepthMap, cfg: &PointConfig) -> Result<Reference> {
        let c0 = &pyramid.cams[0];
        if (depth.width, depth.height) != (c0.width, c0.height) {
            return Err(TrackError::Size(format!(
                "the depth map is {}x{}, the image {}x{}",
                depth.width, depth.height, c0.width, c0.height
            )));
        }
        let points = select(&pyramid.planes, &pyramid.samplers, depth, cfg);
        if points[0].len() < 10 {
            return Err(TrackError::Points(format!(
                "the reference has {} usable points (valid depth and gradient) at the finest level",
                points[0].len()
            )));
        }
        let lanes = Lanes::of(&points, &pyramid.cams);
        Ok(Reference {
            pyramid,
            points,
            lanes,
        })
    }

    /// A reference on `pyramid` (e.g. a feature pyramid) tracking the points of `selected` (the
    /// reference chosen on the gray image of the same frame): the same pixels and depths on every
    /// level both have, with the values of `pyramid`.
    pub fn with_points_of(pyramid: Pyramid, selected: &Reference) -> Result<Reference> {
        let levels = pyramid.levels().min(selected.pyramid.levels());
        let mut points = Vec::with_capacity(levels);
        for l in 0..levels {
            let (a, b) = (&pyramid.planes[l], &selected.pyramid.planes[l]);
            if (a.width, a.height) != (b.width, b.height) {
                return Err(TrackError::Size(format!(
                    "level {l} is {}x{}, the gray level the points were chosen on {}x{}",
                    a.width, a.height, b.width, b.height
                )));
            }
            points.push(RefPoints::resampled(
                &selected.points[l],
                &pyramid.samplers[l],
            ));
        }
        let mut pyramid = pyramid;
        pyramid.planes.truncate(levels);
        pyramid.samplers.truncate(levels);
        pyramid.cams.truncate(levels);
        let lanes = Lanes::of(&points, &pyramid.cams);
        Ok(Reference {
            pyramid,
            points,
            lanes,
        })
    }
}

/// The state being optimised.
#[derive(Clone, Copy, Debug)]
struct State {
    t: Pose,
    a: f64,
    b: f64,
}

/// The energy of one state: its sum and counts (DSO's `calcRes`).
#[derive(Clone, Copy, Debug)]
struct Energy {
    energy: f64,
    in_view: usize,
    inliers: usize,
    inlier_sq: f64,
}

impl Energy {
    /// DSO's acceptance measure: the mean energy over the points in view (outliers included).
    fn mean_energy(&self) -> f64 {
        if self.in_view == 0 {
            f64::INFINITY
        } else {
            self.energy / self.in_view as f64
        }
    }

    /// The fraction of the points in view that are outliers.
    fn outlier_fraction(&self) -> f64 {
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
struct Scoring {
    affine: bool,
    huber: f64,
    cutoff: f64,
    border: f64,
}

/// Every point of the last energy evaluation, in its blocks of eight: what the normal-equation
/// terms need (DSO's `buf_warped_*`: `calcRes` keeps the interpolated gradients with the
/// residuals), so that an accepted state's system is built without projecting or sampling again.
/// Only the inliers have a weight; the others (outliers, points out of view, the padding) have
/// weight 0 and finite terms, so they add nothing, and the buffer is written in whole lanes
/// without compacting it.
#[derive(Default)]
struct WarpBuffer {
    blocks: Vec<Warped>,
    /// The inliers among them.
    inliers: usize,
    /// One point's residuals (feature mode).
    scratch: Vec<f32>,
    /// `sqrt(w) J` per parameter, for [`system`].
    columns: [Vec<f32>; 8],
}

/// One block of [`WarpBuffer`].
#[derive(Clone, Copy)]
struct Warped {
    /// The point in the query camera (`(0, 0, 1)` for a point out of view).
    q: [f32x8; 3],
    /// Gray: the bilinear gradient (d/dx, d/dy), the residual and the reference value; feature
    /// mode: the 2x2 system's terms `sum_c` (gx^2, gx gy, gy^2, gx r, gy r), 0 off the inliers.
    terms: [f32x8; 5],
    /// The Huber weight of the residual norm; 0 unless an inlier.
    w: f32x8,
}

/// The energy of state `s` on `pts` (whose reference-camera points are `lanes`); `buf` keeps its
/// inliers for [`system`].
fn energy(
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
fn energy_n<const N: usize>(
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
fn huber_lanes(sq: f32x8, norm: f32x8, k: f32) -> (f32x8, f32x8) {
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
fn projection_rows<T>(fx: T, fy: T, q: [T; 3], zero: T, one: T) -> ([T; 6], [T; 6])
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
fn system(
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
fn system_n<const GRAY: bool, const AFFINE: bool>(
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
fn dot(a: &[f32], b: &[f32]) -> f64 {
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
fn dso_scaled_norm(inc: &SVector<f64, 8>) -> f64 {
    const UNITS: [f64; 8] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 10.0, 1000.0];
    inc.iter()
        .zip(UNITS)
        .map(|(v, u)| (v / u).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// The 6-parameter system inside an 8-parameter one (no affine terms).
fn pose_only(eq: &NormalEquationsN<8>) -> NormalEquationsN<6> {
    NormalEquationsN {
        h: eq.h.fixed_view::<6, 6>(0, 0).into_owned(),
        g: eq.g.fixed_rows::<6>(0).into_owned(),
        cost: eq.cost,
        count: eq.count,
    }
}

/// DSO's bound on a tracked affine brightness change (`CoarseTracker::trackNewestCoarse`: a
/// result with `|a| > 1.2` or `|b| > 200` is a failed track).
pub const DSO_MAX_AFFINE: (f64, f64) = (1.2, 200.0);

/// Tracks `query` against `reference` from `init` (`querycam_from_refcam`; identity in the paper's
/// protocol) on the levels both pyramids have.
///
/// A failed track (too few points in view or inliers at the finest level, a pose that is not
/// finite, for gray an affine brightness change beyond DSO's bound, and with
/// `TrackConfig::energy_test` a pose that does not lower the finest level's mean energy below the
/// start's) returns `init`, as DSO keeps the predicted pose when tracking fails, with
/// `converged = false` and the reason.
pub fn track(
    reference: &Reference,
    query: &Pyramid,
    mode: &Mode,
    init: &Pose,
    cfg: &TrackConfig,
) -> TrackResult {
    let affine = *mode == Mode::Gray && cfg.affine;
    let mut levels = reference.pyramid.levels().min(query.levels());
    if cfg.max_levels > 0 {
        levels = levels.min(cfg.max_levels);
    }
    let mut s = State {
        t: *init,
        a: 0.0,
        b: 0.0,
    };
    let mut iterations = vec![0; levels];
    let mut buf = WarpBuffer::default();
    let score_at = |lvl: usize, cutoff: f64| Scoring {
        affine,
        huber: mode.thresholds(lvl, cfg).huber,
        cutoff,
        border: cfg.border_px,
    };
    // The start's energy on the finest level, for the energy test.
    let start_energy =
        (cfg.energy_test && levels > 0 && !reference.points[0].is_empty()).then(|| {
            energy(
                &reference.points[0],
                &reference.lanes[0],
                &query.cams[0],
                &query.samplers[0],
                &s,
                score_at(0, mode.thresholds(0, cfg).cutoff),
                &mut buf,
            )
        });
    let mut last: Option<Energy> = None;
    let mut repeated = false;
    let mut l = levels;
    while l > 0 {
        let lvl = l - 1;
        let (pts, lanes) = (&reference.points[lvl], &reference.lanes[lvl]);
        if pts.is_empty() {
            l -= 1;
            continue;
        }
        let cam = &query.cams[lvl];
        let sampler = &query.samplers[lvl];
        let base = mode.thresholds(lvl, cfg);
        let score = |cutoff: f64| score_at(lvl, cutoff);
        // DSO: while most points in view are outliers, relax this level's cutoff.
        let mut factor = 1.0;
        let mut e = energy(pts, lanes, cam, sampler, &s, score(base.cutoff), &mut buf);
        while e.outlier_fraction() > cfg.cutoff_relax_fraction && factor < cfg.cutoff_relax_max {
            factor *= 2.0;
            e = energy(
                pts,
                lanes,
                cam,
                sampler,
                &s,
                score(base.cutoff * factor),
                &mut buf,
            );
        }
        let cutoff = base.cutoff * factor;
        let mut eq = system(cam, &s, pts.channels, affine, &mut buf);
        let max_it = cfg
            .iterations
            .get(lvl)
            .or(cfg.iterations.last())
            .copied()
            .unwrap_or(20);
        let limit = cfg.lambda_extrapolation_limit;
        let mut lambda = cfg.lambda_initial;
        for _ in 0..max_it {
            iterations[lvl] += 1;
            let step: Option<SVector<f64, 8>> = if affine {
                lm_step(&eq, lambda)
            } else {
                lm_step(&pose_only(&eq), lambda).map(|d| {
                    let mut v = SVector::<f64, 8>::zeros();
                    v.fixed_rows_mut::<6>(0).copy_from(&d);
                    v
                })
            };
            let Some(mut inc) = step else { break };
            if lambda < limit {
                inc *= (limit / lambda).sqrt().sqrt();
            }
            if !inc.iter().all(|v| v.is_finite()) {
                inc.fill(0.0);
            }
            let d6: Vector6<f64> = inc.fixed_rows::<6>(0).into_owned();
            let trial = State {
                t: apply_left(&d6, &s.t),
                a: s.a + inc[6],
                b: s.b + inc[7],
            };
            let new = energy(pts, lanes, cam, sampler, &trial, score(cutoff), &mut buf);
            if new.mean_energy() < e.mean_energy() {
                s = trial;
                e = new;
                eq = system(cam, &s, pts.channels, affine, &mut buf);
                lambda *= 0.5;
            } else {
                lambda *= 4.0;
                if lambda < limit {
                    lambda = limit;
                }
            }
            // (A non-finite increment was zeroed above.)
            if dso_scaled_norm(&inc) <= cfg.step_tolerance {
                break;
            }
        }
        if lvl == 0 && factor > 1.0 {
            e = energy(pts, lanes, cam, sampler, &s, score(base.cutoff), &mut buf);
        }
        last = Some(e);
        if factor > 1.0 && !repeated {
            // DSO repeats the first level that needed a relaxed cutoff, once.
            repeated = true;
            continue;
        }
        l -= 1;
    }
    let points = reference.points.first().map_or(0, RefPoints::len);
    let (in_view, inliers, rms) = last.as_ref().map_or((0, 0, f64::NAN), |l| {
        (
            l.in_view,
            l.inliers,
            (l.inlier_sq / l.inliers.max(1) as f64).sqrt(),
        )
    });
    let mut reason = String::new();
    if (in_view as f64) < cfg.min_in_view * points as f64 {
        reason = format!("{in_view} of {points} points in view");
    } else if (inliers as f64) < cfg.min_inliers * in_view as f64 {
        reason = format!("{inliers} of {in_view} points in view are inliers");
    } else if !s.t.translation.vector.iter().all(|v| v.is_finite())
        || !s.t.rotation.coords.iter().all(|v| v.is_finite())
    {
        reason = "the pose is not finite".into();
    } else if affine && (s.a.abs() > DSO_MAX_AFFINE.0 || s.b.abs() > DSO_MAX_AFFINE.1) {
        reason = format!(
            "affine brightness a = {:.2}, b = {:.1} beyond DSO's bound (|a| <= {}, |b| <= {})",
            s.a, s.b, DSO_MAX_AFFINE.0, DSO_MAX_AFFINE.1
        );
    } else if let (Some(start), Some(end)) = (start_energy, last)
        && end.mean_energy() >= start.mean_energy()
    {
        reason = format!(
            "the tracked pose does not lower the finest level's mean energy ({:.4} against {:.4} at the start)",
            end.mean_energy(),
            start.mean_energy()
        );
    }
    let converged = reason.is_empty();
    // DSO's failure semantics: a failed track keeps the pose it started from.
    let (t, a, b) = if converged {
        (s.t, s.a, s.b)
    } else {
        (*init, 0.0, 0.0)
    };
    TrackResult {
        refcam_from_querycam: t.inverse(),
        affine: (a, b),
        rms,
        inliers,
        points,
        in_view,
        iterations,
        converged,
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Vector3};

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
