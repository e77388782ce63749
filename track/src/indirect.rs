//! The indirect baseline, as ORB-SLAM's front end: ORB keypoints on a scale pyramid with a grid
//! budget and steered BRIEF (`orb.rs`), mutual Hamming matching with a ratio test, PnP in RANSAC
//! with a minimal P3P solver against the reference depth, and Levenberg-Marquardt on the inliers'
//! reprojection errors with Huber weights (`core::solver`), re-selecting the inliers between
//! rounds (ORB-SLAM's `PoseOptimization`).
//!
//! P3P is written here (Grunert's formulation: the law of cosines on the three viewing rays,
//! reduced to a quartic by polynomial arithmetic, its real roots from the companion matrix, the
//! pose from the three camera points by Kabsch): the P3P crate that exists (`lambda-twist`) is from
//! 2020 and pulls nalgebra 0.21 and cv-core. Errors are in full-resolution pixels by default, or
//! divided by the keypoint's level scale (`level_scaled_errors`), as ORB-SLAM weights a keypoint by
//! its octave.

use image::GrayImage;
use nalgebra::{DMatrix, Point2, Point3, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::{Pose, is_finite, kabsch};
use relockit_core::solver::{Kernel, NormalEquations, apply_left, lm_step, point_jacobian};
use serde::{Deserialize, Serialize};

use crate::orb::{Descriptor, Keypoint, Nearest, OrbConfig, detect, hamming, match_mutual};
use crate::result::TrackResult;

/// One image's keypoints (level-0 pixels) and their descriptors, from ORB or a learned detector.
#[derive(Clone, Debug, Default)]
pub struct KeypointSet {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Descriptors,
}

impl KeypointSet {
    /// A learned detector's keypoints (level 0, no orientation) with unit descriptors of `dim`
    /// values each, in the keypoints' order.
    pub fn unit(xy: &[[f64; 2]], scores: &[f32], dim: usize, values: Vec<f32>) -> KeypointSet {
        KeypointSet {
            keypoints: xy
                .iter()
                .zip(scores)
                .map(|(&[x, y], &score)| Keypoint {
                    x,
                    y,
                    level: 0,
                    scale: 1.0,
                    angle: 0.0,
                    score,
                })
                .collect(),
            descriptors: Descriptors::Unit { dim, values },
        }
    }
}

/// Descriptors of a [`KeypointSet`], one per keypoint.
#[derive(Clone, Debug)]
pub enum Descriptors {
    /// 256-bit binary (ORB): Hamming distance.
    Binary(Vec<Descriptor>),
    /// Unit vectors of `dim` values (XFeat): distance `1e6 (1 - cos)`, an integer in
    /// [0, 2e6] so that the matching code is the same.
    Unit { dim: usize, values: Vec<f32> },
}

impl Default for Descriptors {
    fn default() -> Self {
        Descriptors::Binary(Vec::new())
    }
}

impl Descriptors {
    pub fn len(&self) -> usize {
        match self {
            Descriptors::Binary(d) => d.len(),
            Descriptors::Unit { dim, values } => values.len() / dim.max(&1),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every distance of `self`'s descriptors to `other`'s, query-major (`[j * self.len() + i]`),
    /// for unit descriptors of the same length: the dot products as a matrix product (the
    /// reference descriptors transposed, each query's row accumulated over the dimensions, which
    /// vectorises along the references), as [`Descriptors::distance`] would give them up to
    /// rounding. `None` for binary descriptors (Hamming distances are cheap one at a time).
    pub fn distance_table(&self, other: &Descriptors) -> Option<Vec<u32>> {
        let (Descriptors::Unit { dim, values: a }, Descriptors::Unit { dim: d2, values: b }) =
            (self, other)
        else {
            return None;
        };
        if dim != d2 || *dim == 0 {
            return None;
        }
        let (nr, nq) = (a.len() / dim, b.len() / dim);
        let mut at = vec![0.0f32; dim * nr];
        for i in 0..nr {
            for d in 0..*dim {
                at[d * nr + i] = a[i * dim + d];
            }
        }
        let mut out = vec![0u32; nq * nr];
        let mut acc = vec![0.0f32; nr];
        for (j, row) in out.chunks_exact_mut(nr.max(1)).enumerate().take(nq) {
            acc.fill(0.0);
            for (d, col) in at.chunks_exact(nr.max(1)).enumerate() {
                let v = b[j * dim + d];
                for (s, &x) in acc.iter_mut().zip(col) {
                    *s += v * x;
                }
            }
            for (o, &dot) in row.iter_mut().zip(&acc) {
                *o = unit_distance(dot);
            }
        }
        Some(out)
    }

    /// The distance of descriptor `i` of `self` to descriptor `j` of `other` (of the same kind;
    /// `u32::MAX` between kinds).
    pub fn distance(&self, i: usize, other: &Descriptors, j: usize) -> u32 {
        match (self, other) {
            (Descriptors::Binary(a), Descriptors::Binary(b)) => hamming(&a[i], &b[j]),
            (Descriptors::Unit { dim, values: a }, Descriptors::Unit { dim: d2, values: b })
                if dim == d2 =>
            {
                unit_distance(dot_f32(
                    &a[i * dim..(i + 1) * dim],
                    &b[j * dim..(j + 1) * dim],
                ))
            }
            _ => u32::MAX,
        }
    }
}

/// The integer distance of two unit descriptors whose dot product is `dot`: `1e6 (1 - dot)`.
fn unit_distance(dot: f32) -> u32 {
    ((1.0 - f64::from(dot)).max(0.0) * 1e6).round() as u32
}

/// `a . b` with eight partial sums, so that the compiler vectorises it (a plain sum of products
/// is one dependent chain of f32 additions; it was a fifth of `relockit track --method xfeat`'s
/// samples in `perf record`).
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// How two [`KeypointSet`]s are matched: mutual nearest neighbours at most `max_dist` apart that
/// pass Lowe's `ratio` (also in the search by projection).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Matching {
    pub ratio: f64,
    pub max_dist: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IndirectConfig {
    /// The detector and descriptor.
    pub orb: OrbConfig,
    /// Lowe's ratio: best Hamming distance < ratio * second best (with the mutual check; smoke
    /// val AUC 0.588 at 0.9, 0.531 at 0.8, 0.585 at 0.95).
    pub ratio: f64,
    /// Matches farther apart than this are dropped (ORB-SLAM's `TH_HIGH` is 100, OpenCV's
    /// cross-checked matcher has none).
    pub max_hamming: u32,
    /// RANSAC: at most this many P3P samples, fewer once `confidence` is reached.
    pub ransac_iterations: usize,
    pub confidence: f64,
    /// Inlier reprojection error, pixels (at the keypoint's level with `level_scaled_errors`;
    /// smoke val AUC at full resolution: 0.581 at 2.5 px, 0.593 at 3, 0.567 at 4).
    pub inlier_px: f64,
    /// Refinement rounds on the inliers (each re-selects them).
    pub refine_rounds: usize,
    /// After the refinement, ORB-SLAM's search by projection: every reference keypoint with a
    /// depth is projected with the pose and matched to the query keypoint of least Hamming
    /// distance within this radius (level-0 pixels times the query keypoint's level scale; the
    /// ratio test and `max_hamming` among those candidates, one reference keypoint per query
    /// keypoint), and the refinement runs again on those matches when they have more inliers; 0:
    /// off (smoke val AUC 0.714 off, 0.759 at 3 px, 0.758 at 5, 0.760 at 8, 0.757 at 12, 0.756 at
    /// 16; failures 2 off, 0 with it).
    pub guided_radius_px: f64,
    /// Converged: at least this many inliers.
    pub min_inliers: usize,
    /// Reference points farther than this are not used, metres.
    pub max_depth_m: f64,
    /// Measure a match's reprojection error in pixels of its query keypoint's level (ORB-SLAM's
    /// octave weighting) rather than in full-resolution pixels (OpenCV's `solvePnPRansac`; smoke
    /// val AUC 0.593 at 3 px against 0.588 level-scaled at 2 px).
    pub level_scaled_errors: bool,
    pub seed: u64,
    /// The learned baseline's detector and matching (`--method xfeat`); the PnP settings above
    /// are shared with ORB.
    pub xfeat: XFeatSettings,
}

/// XFeat's detection and matching settings (`[indirect.xfeat]`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct XFeatSettings {
    /// At most this many keypoints per image, best first (XFeat's default 4096).
    pub top_k: usize,
    /// Minimum keypoint probability (XFeat's default 0.05).
    pub detection_threshold: f32,
    /// Upsample images whose shorter side is below this many pixels before detection (0: never;
    /// XFeat was trained on images of about 640 x 480). Chosen on the smoke benchmark's val split
    /// (264 pairs of 128 x 128, AUC): as is 0.553, 256 px 0.785, 384 px 0.847, 480 px 0.856, 640
    /// px 0.883 (209 ms per pair against 4 ms as is).
    pub min_side: usize,
    /// Matches need at least this cosine similarity; -1: none (XFeat's `match_xfeat` default;
    /// its `match` uses 0.82; smoke val AUC as is 0.553, 0.555 with 0.82).
    pub min_cossim: f64,
    /// Lowe's ratio on `1 - cos`; 1: only a strictly nearest neighbour (XFeat's matcher has no
    /// ratio test; smoke val AUC as is 0.575 with 0.9).
    pub ratio: f64,
}

impl Default for XFeatSettings {
    fn default() -> Self {
        XFeatSettings {
            top_k: 4096,
            detection_threshold: 0.05,
            min_side: 640,
            min_cossim: -1.0,
            ratio: 1.0,
        }
    }
}

impl XFeatSettings {
    /// The [`Matching`] of unit descriptors these settings ask for.
    pub fn matching(&self) -> Matching {
        Matching {
            ratio: self.ratio,
            max_dist: ((1.0 - self.min_cossim.clamp(-1.0, 1.0)) * 1e6).round() as u32,
        }
    }
}

impl IndirectConfig {
    /// Ranges of every setting (the upper limits bound the time and memory a pair may take).
    pub fn validate(&self) -> Result<(), String> {
        use relockit_core::config_file::check_range;
        let o = &self.orb;
        check_range("indirect.orb.features", o.features as f64, 1.0, 100_000.0)?;
        check_range("indirect.orb.levels", o.levels as f64, 1.0, 16.0)?;
        check_range("indirect.orb.scale_factor", o.scale_factor, 1.01, 4.0)?;
        check_range("indirect.orb.patch_size", o.patch_size as f64, 0.0, 255.0)?;
        check_range("indirect.orb.cell_px", o.cell_px as f64, 4.0, 4096.0)?;
        if o.min_fast_threshold > o.fast_threshold {
            return Err(format!(
                "indirect.orb.min_fast_threshold = {} must not exceed indirect.orb.fast_threshold = {}",
                o.min_fast_threshold, o.fast_threshold
            ));
        }
        check_range("indirect.ratio", self.ratio, 1e-6, 1.0)?;
        check_range(
            "indirect.max_hamming",
            f64::from(self.max_hamming),
            0.0,
            256.0,
        )?;
        check_range(
            "indirect.ransac_iterations",
            self.ransac_iterations as f64,
            1.0,
            100_000.0,
        )?;
        check_range("indirect.confidence", self.confidence, 1e-6, 1.0)?;
        check_range("indirect.inlier_px", self.inlier_px, 1e-3, 1000.0)?;
        check_range(
            "indirect.refine_rounds",
            self.refine_rounds as f64,
            0.0,
            100.0,
        )?;
        check_range(
            "indirect.guided_radius_px",
            self.guided_radius_px,
            0.0,
            1000.0,
        )?;
        check_range(
            "indirect.min_inliers",
            self.min_inliers as f64,
            1.0,
            100_000.0,
        )?;
        check_range("indirect.max_depth_m", self.max_depth_m, 1e-3, 10_000.0)?;
        let x = &self.xfeat;
        check_range("indirect.xfeat.top_k", x.top_k as f64, 1.0, 100_000.0)?;
        check_range(
            "indirect.xfeat.detection_threshold",
            f64::from(x.detection_threshold),
            0.0,
            1.0,
        )?;
        check_range("indirect.xfeat.min_side", x.min_side as f64, 0.0, 4096.0)?;
        check_range("indirect.xfeat.min_cossim", x.min_cossim, -1.0, 1.0)?;
        check_range("indirect.xfeat.ratio", x.ratio, 1e-6, 1.0)
    }
}

impl Default for IndirectConfig {
    fn default() -> Self {
        IndirectConfig {
            orb: OrbConfig::default(),
            ratio: 0.9,
            max_hamming: 100,
            ransac_iterations: 1000,
            confidence: 0.999,
            inlier_px: 3.0,
            refine_rounds: 4,
            guided_radius_px: 8.0,
            min_inliers: 15,
            max_depth_m: 80.0,
            level_scaled_errors: false,
            seed: 0,
            xfeat: XFeatSettings::default(),
        }
    }
}

/// A correspondence: a 3D point in the reference camera, the query pixel (level 0), and the
/// query keypoint's level scale.
#[derive(Clone, Copy, Debug)]
struct Corr {
    p: Point3<f64>,
    uv: Point2<f64>,
    scale: f64,
}

/// `p(x) q(x)`, coefficients from the constant term up.
fn poly_mul(p: &[f64], q: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; p.len() + q.len() - 1];
    for (i, a) in p.iter().enumerate() {
        for (j, b) in q.iter().enumerate() {
            out[i + j] += a * b;
        }
    }
    out
}

fn poly_add(p: &[f64], q: &[f64], k: f64) -> Vec<f64> {
    let mut out = vec![0.0; p.len().max(q.len())];
    for (i, a) in p.iter().enumerate() {
        out[i] += a;
    }
    for (i, b) in q.iter().enumerate() {
        out[i] += k * b;
    }
    out
}

fn poly_eval(p: &[f64], x: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

/// The real roots of a polynomial of degree <= 4 (companion-matrix eigenvalues, each polished by
/// Newton steps).
fn real_roots(p: &[f64]) -> Vec<f64> {
    let scale = p.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if scale == 0.0 || !scale.is_finite() {
        return Vec::new();
    }
    let mut deg = p.len() - 1;
    while deg > 0 && p[deg].abs() <= 1e-12 * scale {
        deg -= 1;
    }
    if deg == 0 {
        return Vec::new();
    }
    let lead = p[deg];
    let mut m = DMatrix::<f64>::zeros(deg, deg);
    for i in 0..deg {
        m[(0, i)] = -p[deg - 1 - i] / lead;
        if i + 1 < deg {
            m[(i + 1, i)] = 1.0;
        }
    }
    let dp: Vec<f64> = (1..=deg).map(|i| i as f64 * p[i]).collect();
    m.complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-6 * (1.0 + z.re.abs()))
        .map(|z| {
            let mut x = z.re;
            for _ in 0..3 {
                let d = poly_eval(&dp, x);
                if d != 0.0 {
                    x -= poly_eval(&p[..=deg], x) / d;
                }
            }
            x
        })
        .filter(|x| x.is_finite())
        .collect()
}

/// The poses `querycam_from_refcam` (up to four) that map three reference points onto three
/// query viewing rays (unit vectors).
fn p3p(x: [Point3<f64>; 3], f: [Vector3<f64>; 3]) -> Vec<Pose> {
    let (d12, d13, d23) = (
        (x[0] - x[1]).norm_squared(),
        (x[0] - x[2]).norm_squared(),
        (x[1] - x[2]).norm_squared(),
    );
    if d12.min(d13).min(d23) < 1e-12 {
        return Vec::new();
    }
    let (c12, c13, c23) = (f[0].dot(&f[1]), f[0].dot(&f[2]), f[1].dot(&f[2]));
    // Depths s_i along the rays, s2 = u s1, s3 = v s1:
    //   s1^2 (1 + u^2 - 2 u c12) = d12, s1^2 q(v) = d13 with q(v) = 1 + v^2 - 2 v c13,
    //   s1^2 (u^2 + v^2 - 2 u v c23) = d23.
    // With a = d23 / d13, b = d12 / d13, the difference of the first and third gives
    //   u = N(v) / D(v), N = (a - b) q(v) + 1 - v^2, D = 2 (c12 - c23 v),
    // and the first becomes N^2 - 2 c12 N D + (1 - b q(v)) D^2 = 0, a quartic in v.
    let (a, b) = (d23 / d13, d12 / d13);
    let q = [1.0, -2.0 * c13, 1.0];
    let n = poly_add(&[1.0, 0.0, -1.0], &q, a - b);
    let d = [2.0 * c12, -2.0 * c23];
    let quartic = poly_add(
        &poly_add(&poly_mul(&n, &n), &poly_mul(&n, &d), -2.0 * c12),
        &poly_mul(&poly_add(&[1.0], &q, -b), &poly_mul(&d, &d)),
        1.0,
    );
    let mut out = Vec::new();
    for v in real_roots(&quartic) {
        let (dv, qv) = (poly_eval(&d, v), poly_eval(&q, v));
        if v <= 0.0 || dv.abs() < 1e-12 || qv <= 0.0 {
            continue;
        }
        let u = poly_eval(&n, v) / dv;
        if u <= 0.0 {
            continue;
        }
        let s1 = (d13 / qv).sqrt();
        let c = [f[0] * s1, f[1] * (u * s1), f[2] * (v * s1)];
        if let Some(t) = kabsch(&x.map(|p| p.coords), &c).filter(is_finite) {
            out.push(t);
        }
    }
    out
}

/// The reprojection error of `c` under `t`, in pixels of the keypoint's level.
fn error(cam: &PinholeCamera, t: &Pose, c: &Corr) -> Option<f64> {
    cam.project(&(t * c.p)).map(|q| (q - c.uv).norm() / c.scale)
}

/// LM on the level-scaled reprojection errors of `corr` with Huber weights.
fn refine(cam: &PinholeCamera, init: Pose, corr: &[Corr], huber: f64) -> Pose {
    let kernel = Kernel::Huber(huber);
    let mut t = init;
    let mut lambda = 1e-3;
    let cost = |t: &Pose| -> f64 {
        corr.iter()
            .map(|c| error(cam, t, c).map_or(huber * huber * 10.0, |e| kernel.cost(e)))
            .sum()
    };
    let mut current = cost(&t);
    for _ in 0..20 {
        let mut eq = NormalEquations::default();
        for c in corr {
            let q = t * c.p;
            let Some(proj) = cam.project(&q) else {
                continue;
            };
            let j = cam.project_jacobian(&q) * point_jacobian(&q.coords) / c.scale;
            let r = (proj - c.uv) / c.scale;
            let w = kernel.weight(r.norm());
            for k in 0..2 {
                let row: Vector6<f64> = j.row(k).transpose();
                eq.add_weighted(&row, r[k], w);
            }
        }
        let Some(d) = lm_step(&eq, lambda) else { break };
        let trial = apply_left(&d, &t);
        let ct = cost(&trial);
        if ct < current {
            t = trial;
            current = ct;
            lambda *= 0.5;
            if d.norm() < 1e-10 {
                break;
            }
        } else {
            lambda *= 4.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    t
}

/// The correspondences whose reprojection error through `t` is below `px`.
fn inliers(cam: &PinholeCamera, t: &Pose, corr: &[Corr], px: f64) -> Vec<usize> {
    (0..corr.len())
        .filter(|&i| error(cam, t, &corr[i]).is_some_and(|e| e < px))
        .collect()
}

/// [`refine`] on the inliers `inl` of `corr`, re-selecting them after each round, for at most
/// `refine_rounds` rounds: the last inliers and pose.
fn refine_rounds(
    cam: &PinholeCamera,
    mut t: Pose,
    corr: &[Corr],
    mut inl: Vec<usize>,
    cfg: &IndirectConfig,
) -> (Vec<usize>, Pose) {
    for _ in 0..cfg.refine_rounds.max(1) {
        let pts: Vec<Corr> = inl.iter().map(|&i| corr[i]).collect();
        t = refine(cam, t, &pts, cfg.inlier_px);
        let next = inliers(cam, &t, corr, cfg.inlier_px);
        let same = next == inl;
        inl = next;
        if same || inl.len() < 4 {
            break;
        }
    }
    (inl, t)
}

/// ORB-SLAM's search by projection (`SearchByProjection`): each reference point `refs` (keypoint
/// index, point in the reference camera) projected through `t` takes, among the query keypoints
/// within `guided_radius_px` times their level scale, the one of least Hamming distance if it
/// passes `max_hamming` and the ratio test against the second; a query keypoint keeps only its
/// closest reference keypoint. `(reference, query)` index pairs.
fn search_by_projection(
    refs: &[(usize, Point3<f64>)],
    r: &KeypointSet,
    q: &KeypointSet,
    cam: &PinholeCamera,
    t: &Pose,
    matching: Matching,
    cfg: &IndirectConfig,
) -> Vec<(usize, usize)> {
    let kq = &q.keypoints;
    let mut best_of_q: Vec<Option<(u32, usize)>> = vec![None; kq.len()];
    for &(ri, p) in refs {
        let Some(uv) = cam.project(&(t * p)) else {
            continue;
        };
        let near = Nearest::of(kq.iter().enumerate().filter_map(|(qi, k)| {
            let radius = cfg.guided_radius_px * k.scale;
            ((k.x - uv.x).powi(2) + (k.y - uv.y).powi(2) <= radius * radius)
                .then(|| (qi, r.descriptors.distance(ri, &q.descriptors, qi)))
        }));
        let Some(bi) = near.accepted(matching.ratio, matching.max_dist) else {
            continue;
        };
        let best = near.best;
        if best_of_q[bi].is_none_or(|(d, _)| best < d) {
            best_of_q[bi] = Some((best, ri));
        }
    }
    best_of_q
        .iter()
        .enumerate()
        .filter_map(|(qi, b)| b.map(|(_, ri)| (ri, qi)))
        .collect()
}

/// A pair that could not be tracked, with its reason.
fn failed(points: usize, reason: String) -> TrackResult {
    TrackResult {
        refcam_from_querycam: Pose::identity(),
        affine: (0.0, 0.0),
        rms: f64::NAN,
        inliers: 0,
        points,
        in_view: points,
        iterations: vec![0],
        converged: false,
        reason,
    }
}

fn gray(rgb: &image::RgbImage) -> GrayImage {
    image::DynamicImage::ImageRgb8(rgb.clone()).to_luma8()
}

/// The sizes of a pair's inputs against their cameras: the first that disagrees.
fn size_mismatch(inputs: &[(&str, (u32, u32), &PinholeCamera)]) -> Option<String> {
    let dims = |w: u32, h: u32| format!("{w}x{h}");
    inputs.iter().find_map(|&(what, (w, h), cam)| {
        ((w, h) != (cam.width, cam.height)).then(|| {
            format!(
                "the {what} is {}, its camera {}",
                dims(w, h),
                dims(cam.width, cam.height)
            )
        })
    })
}

/// ORB's keypoints and descriptors of an RGB image.
pub fn orb_keypoints(rgb: &image::RgbImage, cfg: &OrbConfig) -> KeypointSet {
    let (keypoints, d) = detect(&gray(rgb), cfg);
    KeypointSet {
        keypoints,
        descriptors: Descriptors::Binary(d),
    }
}

/// Tracks the query image against the reference image and depth: ORB matches, P3P RANSAC, LM.
/// Bad input (sizes that disagree with the cameras, too few matches) is a failed result with its
/// reason.
pub fn track_indirect(
    ref_rgb: &image::RgbImage,
    ref_depth: &DepthMap,
    ref_cam: &PinholeCamera,
    query_rgb: &image::RgbImage,
    query_cam: &PinholeCamera,
    cfg: &IndirectConfig,
) -> TrackResult {
    if let Some(reason) = size_mismatch(&[
        ("reference image", ref_rgb.dimensions(), ref_cam),
        (
            "reference depth",
            (ref_depth.width, ref_depth.height),
            ref_cam,
        ),
        ("query image", query_rgb.dimensions(), query_cam),
    ]) {
        return failed(0, reason);
    }
    let matching = Matching {
        ratio: cfg.ratio,
        max_dist: cfg.max_hamming,
    };
    track_keypoints(
        &orb_keypoints(ref_rgb, &cfg.orb),
        ref_depth,
        ref_cam,
        &orb_keypoints(query_rgb, &cfg.orb),
        query_cam,
        matching,
        cfg,
    )
}

/// The PnP half of [`track_indirect`] on keypoints from any detector (reference keypoints in
/// `ref_cam`'s pixels, with `ref_depth`; query keypoints in `query_cam`'s): mutual matching,
/// P3P RANSAC, LM on the inliers, the search by projection. Too few matches or inliers, or a
/// depth that disagrees with its camera, is a failed result with its reason.
pub fn track_keypoints(
    r: &KeypointSet,
    ref_depth: &DepthMap,
    ref_cam: &PinholeCamera,
    q: &KeypointSet,
    query_cam: &PinholeCamera,
    matching: Matching,
    cfg: &IndirectConfig,
) -> TrackResult {
    let depth_size = (ref_depth.width, ref_depth.height);
    if let Some(reason) = size_mismatch(&[("reference depth", depth_size, ref_cam)]) {
        return failed(0, reason);
    }
    let (kr, kq) = (&r.keypoints, &q.keypoints);
    if r.descriptors.len() != kr.len() || q.descriptors.len() != kq.len() {
        return failed(0, "keypoints and descriptors differ in number".into());
    }
    // Reference keypoint `ri` in the reference camera, if its depth is valid and at most
    // `max_depth_m`; and matched to query keypoint `qi`.
    let ref_point = |ri: usize| -> Option<Point3<f64>> {
        let r = kr[ri];
        let (x, y) = (r.x.round(), r.y.round());
        if x < 0.0 || y < 0.0 || x >= f64::from(ref_depth.width) || y >= f64::from(ref_depth.height)
        {
            return None;
        }
        let z = f64::from(ref_depth.at(x as u32, y as u32));
        (z > 0.0 && z <= cfg.max_depth_m).then(|| ref_cam.unproject(&Point2::new(r.x, r.y), z))
    };
    let corr_of = |ri: usize, qi: usize| -> Option<Corr> {
        let q = kq[qi];
        Some(Corr {
            p: ref_point(ri)?,
            uv: Point2::new(q.x, q.y),
            scale: if cfg.level_scaled_errors {
                q.scale
            } else {
                1.0
            },
        })
    };
    let matches = match r.descriptors.distance_table(&q.descriptors) {
        Some(table) => {
            let dist = |ri: usize, qi: usize| table[qi * kr.len() + ri];
            match_mutual(kr.len(), kq.len(), dist, matching.ratio, matching.max_dist)
        }
        None => {
            let dist = |ri: usize, qi: usize| r.descriptors.distance(ri, &q.descriptors, qi);
            match_mutual(kr.len(), kq.len(), dist, matching.ratio, matching.max_dist)
        }
    };
    let corr: Vec<Corr> = matches
        .iter()
        .filter_map(|&(ri, qi)| corr_of(ri, qi))
        .collect();
    if corr.len() < 4 {
        return failed(
            corr.len(),
            format!(
                "{} matches with depth (P3P RANSAC needs at least 4; {} and {} keypoints)",
                corr.len(),
                kr.len(),
                kq.len()
            ),
        );
    }
    let mut result = failed(corr.len(), String::new());
    let rays: Vec<Vector3<f64>> = corr
        .iter()
        .map(|c| query_cam.ray(&c.uv).normalize())
        .collect();
    let inliers_of = |t: &Pose| inliers(query_cam, t, &corr, cfg.inlier_px);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: (Vec<usize>, Pose) = (Vec::new(), Pose::identity());

    let mut needed = cfg.ransac_iterations;
    let mut it = 0;
    while it < needed.min(cfg.ransac_iterations) {
        it += 1;
        let mut idx = [0usize; 3];
        let mut k = 0;
        while k < 3 {
            let c = rng.random_range(0..corr.len());
            if !idx[..k].contains(&c) {
                idx[k] = c;
                k += 1;
            }
        }
        for t in p3p(idx.map(|i| corr[i].p), idx.map(|i| rays[i])) {
            let inl = inliers_of(&t);
            if inl.len() > best.0.len() {
                best = (inl, t);
                // Samples needed to draw three inliers once with probability `confidence`.
                let w = best.0.len() as f64 / corr.len() as f64;
                let miss = 1.0 - w.powi(3);
                needed = if miss <= 0.0 {
                    it
                } else {
                    ((1.0 - cfg.confidence).ln() / miss.ln()).ceil().max(1.0) as usize
                };
            }
        }
    }
    result.iterations[0] = it;
    if best.0.len() < 4 {
        result.reason = format!(
            "RANSAC found {} inliers of {} matches",
            best.0.len(),
            corr.len()
        );
        return result;
    }
    let (mut inl, mut t) = refine_rounds(query_cam, best.1, &corr, best.0, cfg);
    let mut corr = corr;
    if cfg.guided_radius_px > 0.0 && inl.len() >= 4 {
        let refs: Vec<(usize, Point3<f64>)> = (0..kr.len())
            .filter_map(|ri| Some((ri, ref_point(ri)?)))
            .collect();
        let guided: Vec<Corr> = search_by_projection(&refs, r, q, query_cam, &t, matching, cfg)
            .into_iter()
            .filter_map(|(ri, qi)| corr_of(ri, qi))
            .collect();
        let start = inliers(query_cam, &t, &guided, cfg.inlier_px);
        if start.len() > inl.len() {
            (inl, t) = refine_rounds(query_cam, t, &guided, start, cfg);
            corr = guided;
        }
    }
    let sq: f64 = inl
        .iter()
        .filter_map(|&i| error(query_cam, &t, &corr[i]))
        .map(|e| e * e)
        .sum();
    result.rms = (sq / inl.len().max(1) as f64).sqrt();
    result.inliers = inl.len();
    result.refcam_from_querycam = t.inverse();
    if !t.translation.vector.iter().all(|v| v.is_finite()) {
        result.reason = "the pose is not finite".into();
    } else if inl.len() < cfg.min_inliers {
        result.reason = format!("{} inliers of {} matches", inl.len(), corr.len());
    } else {
        result.converged = true;
    }
    if !result.converged {
        // A failed track answers with the protocol's start, as a failed direct track does.
        result.refcam_from_querycam = Pose::identity();
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Isometry3;

    fn random_points(n: usize, seed: u64) -> Vec<Point3<f64>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                Point3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-2.0..2.0),
                    rng.random_range(4.0..12.0),
                )
            })
            .collect()
    }

    #[test]
    fn quartic_roots_are_found_and_polished() {
        // (x - 1)(x + 2)(x - 0.5)(x^2 + 1) has degree 5: use (x - 1)(x + 2)(x - 0.5)(x - 3).
        let p = poly_mul(
            &poly_mul(&[-1.0, 1.0], &[2.0, 1.0]),
            &poly_mul(&[-0.5, 1.0], &[-3.0, 1.0]),
        );
        let mut r = real_roots(&p);
        r.sort_by(f64::total_cmp);
        let want = [-2.0, 0.5, 1.0, 3.0];
        assert_eq!(r.len(), 4, "{r:?}");
        for (a, b) in r.iter().zip(want) {
            assert!((a - b).abs() < 1e-10, "{r:?}");
        }
        // x^2 + 1 has none; a zero leading coefficient lowers the degree.
        assert!(real_roots(&[1.0, 0.0, 1.0]).is_empty());
        assert_eq!(real_roots(&[-2.0, 1.0, 0.0, 0.0]).len(), 1);
    }

    #[test]
    fn p3p_has_the_true_pose_among_its_solutions() {
        for seed in 0..20 {
            let t = Isometry3::new(
                Vector3::new(0.3, -0.1, 0.5) * (1.0 + seed as f64 * 0.1),
                Vector3::new(0.05, -0.1, 0.02 * seed as f64),
            );
            let x = random_points(3, seed);
            let f = [0, 1, 2].map(|i| (t * x[i]).coords.normalize());
            let sols = p3p([x[0], x[1], x[2]], f);
            assert!(
                !sols.is_empty() && sols.len() <= 4,
                "seed {seed}: {}",
                sols.len()
            );
            let best = sols
                .iter()
                .map(|s| {
                    (s.translation.vector - t.translation.vector).norm()
                        + s.rotation.angle_to(&t.rotation)
                })
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "seed {seed}: {best}");
        }
    }

    #[test]
    fn the_distance_table_is_the_pairwise_distance() {
        let unit = |n: usize, seed: u64| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut v: Vec<f32> = (0..n * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
            for d in v.chunks_exact_mut(64) {
                let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                d.iter_mut().for_each(|x| *x /= norm);
            }
            Descriptors::Unit { dim: 64, values: v }
        };
        let (r, q) = (unit(37, 1), unit(11, 2));
        let table = r.distance_table(&q).expect("unit descriptors");
        assert_eq!(table.len(), 37 * 11);
        for j in 0..11 {
            for i in 0..37 {
                let d = i64::from(table[j * 37 + i]) - i64::from(r.distance(i, &q, j));
                assert!(d.abs() <= 2, "{i} {j}: {d}");
            }
        }
        assert!(
            Descriptors::Binary(vec![[0; 4]])
                .distance_table(&Descriptors::Binary(vec![[0; 4]]))
                .is_none()
        );
    }

    #[test]
    fn the_lane_dot_product_is_the_plain_one() {
        for n in [64usize, 13, 8, 3] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let plain: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot_f32(&a, &b) - plain).abs() < 1e-5, "{n}");
        }
    }

    /// Keypoints from any detector: too few, a depth of the wrong size, or descriptors that do
    /// not match the keypoints in number are failed results with their reasons, not panics.
    #[test]
    fn bad_keypoint_input_is_a_failed_pair_with_its_reason() {
        let cam = PinholeCamera::from_hfov(64, 48, 70.0);
        let depth = DepthMap {
            width: 64,
            height: 48,
            data: vec![5.0; 64 * 48],
        };
        let cfg = IndirectConfig::default();
        let m = cfg.xfeat.matching();
        let two = KeypointSet::unit(
            &[[3.0, 4.0], [10.0, 20.0]],
            &[1.0, 1.0],
            2,
            vec![1.0, 0.0, 0.0, 1.0],
        );
        let r = track_keypoints(&two, &depth, &cam, &two, &cam, m, &cfg);
        assert!(
            !r.converged && r.reason.contains("2 matches with depth"),
            "{}",
            r.reason
        );
        let small = DepthMap {
            width: 32,
            height: 48,
            data: vec![5.0; 32 * 48],
        };
        let r = track_keypoints(&two, &small, &cam, &two, &cam, m, &cfg);
        assert!(!r.converged && r.reason.contains("32x48"), "{}", r.reason);
        let mut odd = two.clone();
        odd.keypoints.pop();
        let r = track_keypoints(&odd, &depth, &cam, &two, &cam, m, &cfg);
        assert!(
            !r.converged && r.reason.contains("differ in number"),
            "{}",
            r.reason
        );
        // Unit descriptors: distance 1e6 (1 - cos); min_cossim 0.82 allows at most 180000.
        assert_eq!(two.descriptors.distance(0, &two.descriptors, 1), 1_000_000);
        assert_eq!(two.descriptors.distance(1, &two.descriptors, 1), 0);
        let strict = XFeatSettings {
            min_cossim: 0.82,
            ..XFeatSettings::default()
        };
        assert_eq!(strict.matching().max_dist, 180_000);
    }

    /// RANSAC + refinement on exact correspondences with 40 % gross outliers.
    #[test]
    fn ransac_and_refinement_reject_outliers() {
        let cam = PinholeCamera::from_hfov(320, 240, 70.0);
        let t = Isometry3::new(
            Vector3::new(0.2, 0.05, -0.3),
            Vector3::new(0.02, 0.04, -0.01),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let corr: Vec<Corr> = random_points(200, 5)
            .into_iter()
            .enumerate()
            .filter_map(|(i, p)| {
                let mut uv = cam.project(&(t * p))?;
                if i % 5 < 2 {
                    uv += nalgebra::Vector2::new(
                        rng.random_range(-60.0..60.0),
                        rng.random_range(-60.0..60.0),
                    );
                }
                Some(Corr { p, uv, scale: 1.0 })
            })
            .collect();
        let cfg = IndirectConfig::default();
        let rays: Vec<Vector3<f64>> = corr.iter().map(|c| cam.ray(&c.uv).normalize()).collect();
        // The sample of three true correspondences gives the pose; refinement keeps it.
        let good: Vec<usize> = (0..corr.len()).filter(|i| i % 5 >= 2).take(3).collect();
        let sols = p3p(
            [0, 1, 2].map(|k| corr[good[k]].p),
            [0, 1, 2].map(|k| rays[good[k]]),
        );
        let init = sols
            .into_iter()
            .max_by_key(|s| {
                corr.iter()
                    .filter(|c| error(&cam, s, c).is_some_and(|e| e < 2.0))
                    .count()
            })
            .expect("a solution");
        let inliers: Vec<Corr> = corr
            .iter()
            .copied()
            .filter(|c| error(&cam, &init, c).is_some_and(|e| e < cfg.inlier_px))
            .collect();
        assert!(inliers.len() >= 100, "{}", inliers.len());
        let est = refine(&cam, init, &inliers, cfg.inlier_px);
        assert!((est.translation.vector - t.translation.vector).norm() < 1e-6);
    }

    /// Search by projection against known truth: each reference point's query keypoint (its
    /// descriptor with a few bits flipped) is found from a pose 2 cm off; a keypoint beyond the
    /// radius, one with too distant a descriptor and a second claimant of a query keypoint are not.
    #[test]
    fn search_by_projection_finds_the_true_keypoints() {
        let cam = PinholeCamera::from_hfov(320, 240, 70.0);
        let t = Isometry3::new(Vector3::new(0.1, 0.0, -0.2), Vector3::new(0.0, 0.03, 0.0));
        let off = Isometry3::new(Vector3::new(0.12, 0.0, -0.2), Vector3::new(0.0, 0.03, 0.0));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let (mut refs, mut dr, mut kq, mut dq, mut truth) =
            (vec![], vec![], vec![], vec![], vec![]);
        for p in random_points(60, 3) {
            let Some(uv) = cam.project(&(t * p)) else {
                continue;
            };
            let d: Descriptor = std::array::from_fn(|_| rng.random());
            let mut q = d;
            q[0] ^= 0b1011; // 3 bits
            truth.push((dr.len(), kq.len()));
            refs.push((dr.len(), p));
            dr.push(d);
            kq.push(Keypoint {
                x: uv.x,
                y: uv.y,
                level: 0,
                scale: 1.0,
                angle: 0.0,
                score: 1.0,
            });
            dq.push(q);
        }
        let n = truth.len();
        assert!(n > 30, "{n}");
        // Point 0's keypoint moved 20 px away; point 1's descriptor unrelated (~128 bits off).
        kq[0].x += 20.0;
        dq[1] = std::array::from_fn(|_| rng.random());
        // A second reference point at point 2's position with a worse descriptor (10 bits off).
        let mut d2 = dq[2];
        d2[1] ^= 0x3ff;
        refs.push((dr.len(), refs[2].1));
        dr.push(d2);
        let cfg = IndirectConfig::default();
        let set = |keypoints: Vec<Keypoint>, d: Vec<Descriptor>| KeypointSet {
            keypoints,
            descriptors: Descriptors::Binary(d),
        };
        let matching = Matching {
            ratio: cfg.ratio,
            max_dist: cfg.max_hamming,
        };
        let (r, q) = (set(vec![Keypoint::default(); dr.len()], dr), set(kq, dq));
        let found = search_by_projection(&refs, &r, &q, &cam, &off, matching, &cfg);
        let mut want: Vec<(usize, usize)> = truth[2..].to_vec();
        want.sort();
        let mut got = found.clone();
        got.sort();
        assert_eq!(got, want);
    }
}
