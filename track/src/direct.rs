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
//! sums, O(1) for the 6x6 update.
//!
//! The schedule is DSO's coarse tracker (`CoarseTracker::trackNewestCoarse`): coarse to fine, per
//! level the cutoff doubled while more than 60 % of the points in view are outliers, then LM
//! (lambda 0.01, x0.5 on success, x4 on failure, steps lengthened below lambda 1e-3), a step
//! accepted when it lowers the mean energy over the points in view, the level left when an
//! increment is at most 1e-3 or after its iterations (10, 20, 50, 50, 50 fine to coarse), and the
//! first level that needed a relaxed cutoff tracked once more. The result converged when, at the
//! finest level, enough points are in view and enough of those are inliers.

use nalgebra::{Matrix2, Matrix2x6, Point2, SVector, Vector2, Vector6};
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::Pose;
use relockit_core::solver::{Kernel, NormalEquationsN, apply_left, lm_step, point_jacobian};

use crate::planes::{Planes, Sampler};
use crate::points::{PointConfig, RefPoints, select};
use crate::{Result, TrackError};

pub use crate::config::{Thresholds, TrackConfig};
pub use crate::result::TrackResult;

/// What is tracked on: gray images (optionally with affine brightness) or feature maps, with the
/// feature model's thresholds (`TrackConfig::feature_thresholds`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Mode {
    Gray,
    Features(Thresholds),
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
        Ok(Reference { pyramid, points })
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
        Ok(Reference { pyramid, points })
    }
}

/// The state being optimised.
#[derive(Clone, Copy, Debug)]
struct State {
    t: Pose,
    a: f64,
    b: f64,
}

/// One linearisation at a state: energy, normal equations and counts.
struct Linear {
    energy: f64,
    eq: NormalEquationsN<8>,
    in_view: usize,
    inliers: usize,
    inlier_sq: f64,
}

impl Linear {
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
/// the border margin; `system: false` computes the energy and counts only (a trial step, as DSO's
/// `calcRes`), `true` the normal equations too (DSO's `calcGSSSE`, after an accepted step).
#[derive(Clone, Copy, Debug)]
struct Scoring {
    affine: bool,
    huber: f64,
    cutoff: f64,
    border: f64,
    system: bool,
}

fn linearize(
    pts: &RefPoints,
    cam: &PinholeCamera,
    query: &Sampler,
    s: &State,
    sc: Scoring,
    buf: &mut Vec<f32>,
) -> Linear {
    let Scoring {
        affine,
        huber,
        cutoff,
        border,
        system,
    } = sc;
    let c = pts.channels;
    buf.resize(3 * c, 0.0);
    let kernel = Kernel::Huber(huber);
    let out_cost = kernel.cost(cutoff);
    let ea = s.a.exp();
    let mut lin = Linear {
        energy: 0.0,
        eq: NormalEquationsN::default(),
        in_view: 0,
        inliers: 0,
        inlier_sq: 0.0,
    };
    let (mut h6, mut g6) = (nalgebra::Matrix6::<f64>::zeros(), Vector6::<f64>::zeros());
    // A rotation matrix is cheaper per point than the quaternion.
    let (rot, tr) = (
        s.t.rotation.to_rotation_matrix().into_inner(),
        s.t.translation.vector,
    );
    for i in 0..pts.len() {
        let p = cam.unproject(&Point2::new(pts.u[i], pts.v[i]), pts.z[i]);
        let q = nalgebra::Point3::from(rot * p.coords + tr);
        let uv = if q.z > 1e-3 { cam.project(&q) } else { None };
        let Some(uv) = uv.filter(|uv| query.inside(uv.x, uv.y, border)) else {
            continue;
        };
        lin.in_view += 1;
        query.sample(uv.x, uv.y, buf);
        let refv = &pts.values[i * c..(i + 1) * c];
        let mut sq = 0.0f64;
        for ch in 0..c {
            let r = f64::from(buf[3 * ch])
                - if affine {
                    ea * f64::from(refv[ch]) + s.b
                } else {
                    f64::from(refv[ch])
                };
            sq += r * r;
        }
        let norm = sq.sqrt();
        if norm > cutoff {
            lin.energy += out_cost;
            continue;
        }
        lin.inliers += 1;
        lin.inlier_sq += sq;
        lin.energy += kernel.cost(norm);
        if !system {
            continue;
        }
        let w = kernel.weight(norm);
        let jgeo: Matrix2x6<f64> = cam.project_jacobian(&q) * point_jacobian(&q.coords);
        if affine {
            for ch in 0..c {
                let g = Vector2::new(f64::from(buf[3 * ch + 1]), f64::from(buf[3 * ch + 2]));
                let r = f64::from(buf[3 * ch]) - (ea * f64::from(refv[ch]) + s.b);
                let j6 = jgeo.transpose() * g;
                let mut j = SVector::<f64, 8>::zeros();
                j.fixed_rows_mut::<6>(0).copy_from(&j6);
                j[6] = -ea * f64::from(refv[ch]);
                j[7] = -1.0;
                lin.eq.add_weighted(&j, r, w);
            }
        } else {
            // sum_c g_c g_c^T and sum_c g_c r_c, then one 6x6 update.
            let (mut a2, mut b2) = (Matrix2::<f64>::zeros(), Vector2::<f64>::zeros());
            for ch in 0..c {
                let g = Vector2::new(f64::from(buf[3 * ch + 1]), f64::from(buf[3 * ch + 2]));
                let r = f64::from(buf[3 * ch]) - f64::from(refv[ch]);
                a2 += g * g.transpose();
                b2 += g * r;
            }
            h6 += jgeo.transpose() * a2 * jgeo * w;
            g6 += jgeo.transpose() * b2 * w;
            lin.eq.count += 1;
        }
    }
    if !affine {
        lin.eq.h.fixed_view_mut::<6, 6>(0, 0).copy_from(&h6);
        lin.eq.g.fixed_rows_mut::<6>(0).copy_from(&g6);
    }
    lin.eq.cost = lin.energy;
    lin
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

/// Tracks `query` against `reference` from `init` (`querycam_from_refcam`; identity in the paper's
/// protocol) on the levels both pyramids have.
pub fn track(
    reference: &Reference,
    query: &Pyramid,
    mode: Mode,
    init: &Pose,
    cfg: &TrackConfig,
) -> TrackResult {
    let affine = mode == Mode::Gray && cfg.affine;
    let base = match mode {
        Mode::Gray => cfg.gray_thresholds(),
        Mode::Features(t) => t,
    };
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
    let mut buf = Vec::new();
    let mut last: Option<Linear> = None;
    let mut repeated = false;
    let mut l = levels;
    while l > 0 {
        let lvl = l - 1;
        let pts = &reference.points[lvl];
        if pts.is_empty() {
            l -= 1;
            continue;
        }
        let cam = &query.cams[lvl];
        let sampler = &query.samplers[lvl];
        let mut lin_at = |st: &State, cutoff: f64, system: bool| {
            let sc = Scoring {
                affine,
                huber: base.huber,
                cutoff,
                border: cfg.border_px,
                system,
            };
            linearize(pts, cam, sampler, st, sc, &mut buf)
        };
        // DSO: while most points in view are outliers, relax this level's cutoff.
        let mut factor = 1.0;
        let mut lin = lin_at(&s, base.cutoff, false);
        while lin.outlier_fraction() > cfg.cutoff_relax_fraction && factor < cfg.cutoff_relax_max {
            factor *= 2.0;
            lin = lin_at(&s, base.cutoff * factor, false);
        }
        let cutoff = base.cutoff * factor;
        lin = lin_at(&s, cutoff, true);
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
                lm_step(&lin.eq, lambda)
            } else {
                lm_step(&pose_only(&lin.eq), lambda).map(|d| {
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
            let new = lin_at(&trial, cutoff, false);
            if new.mean_energy() < lin.mean_energy() {
                s = trial;
                lin = lin_at(&s, cutoff, true);
                lambda *= 0.5;
            } else {
                lambda *= 4.0;
                if lambda < limit {
                    lambda = limit;
                }
            }
            // (A non-finite increment was zeroed above.)
            if inc.norm() <= cfg.step_tolerance {
                break;
            }
        }
        if lvl == 0 && factor > 1.0 {
            lin = lin_at(&s, base.cutoff, false);
        }
        last = Some(lin);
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
    } else if !s.t.translation.vector.iter().all(|v| v.is_finite()) {
        reason = "the pose is not finite".into();
    }
    TrackResult {
        refcam_from_querycam: s.t.inverse(),
        affine: (s.a, s.b),
        rms,
        inliers,
        points,
        in_view,
        iterations,
        converged: reason.is_empty(),
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Point3, Vector3};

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
        let j = cam.project_jacobian(&q) * point_jacobian(&q.coords);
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
