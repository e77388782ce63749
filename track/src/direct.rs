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
//!
//! The inner loops (the energy of a state in f32 lanes, the normal equations of an accepted one)
//! are `direct/kernels.rs`; here the points, the pyramids and the level loop with its rules.

use nalgebra::{SVector, Vector6};
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::Pose;
use relockit_core::solver::{apply_left, lm_step};

use crate::planes::{Planes, Sampler};
use crate::points::{PointConfig, RefPoints, select};
use crate::{Result, TrackError};

pub use crate::config::{Thresholds, TrackConfig};

mod kernels;
pub use crate::result::TrackResult;
use kernels::{Energy, Scoring, State, WarpBuffer, dso_scaled_norm, energy, pose_only, system};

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
