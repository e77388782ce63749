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
//!
//! Here the matching, PnP-RANSAC and refinement; the keypoint sets and their distances are
//! `indirect/keypoints.rs`, the settings `indirect/config.rs`, P3P `indirect/p3p.rs`.

use image::GrayImage;
use nalgebra::{Point2, Point3, Vector3, Vector6};
use rand::{Rng, SeedableRng};
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::Pose;
use relockit_core::solver::{Kernel, NormalEquations, apply_left, lm_step, point_jacobian};

use crate::orb::{Nearest, OrbConfig, detect, match_mutual};
use crate::result::TrackResult;

mod config;
mod keypoints;
mod p3p;

pub use config::{IndirectConfig, XFeatSettings};
pub use keypoints::{Descriptors, KeypointSet, Matching};
use p3p::p3p;

/// A correspondence: a 3D point in the reference camera, the query pixel (level 0), and the
/// query keypoint's level scale.
#[derive(Clone, Copy, Debug)]
struct Corr {
    p: Point3<f64>,
    uv: Point2<f64>,
    scale: f64,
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
pub(crate) mod tests {
    use super::*;
    use crate::orb::{Descriptor, Keypoint};
    use nalgebra::Isometry3;

    pub(crate) fn random_points(n: usize, seed: u64) -> Vec<Point3<f64>> {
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
