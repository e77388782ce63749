//! One pair of the evaluation: its inputs read and prepared for its method, tracked from identity
//! and scored against the truth.

use std::time::Instant;

use relockit_core::dataset::Dataset;
use relockit_core::outputs::evaluation as outputs;
use relockit_core::pairs::Pair;
use relockit_core::pose::{Pose, rotation_error_deg, translation_error};
use serde::Serialize;

use super::cache::{Cached, FeatureCache, image_keys};
use super::{Method, MethodKind, PairResult};
use crate::direct::{Mode, Pyramid, Reference, TrackConfig, TrackResult, track};
use crate::indirect::{KeypointSet, Matching};
use crate::planes::Planes;
use crate::{Result, TrackError};

fn weather_pair(ds: &Dataset, p: &Pair) -> String {
    let w = |s: &str| {
        ds.manifest
            .sequence(s)
            .map_or_else(|| s.to_string(), |i| i.weather.clone())
    };
    format!("{} -> {}", w(&p.ref_sequence), w(&p.query_sequence))
}

/// Inputs of one pair, ready to track.
pub(super) enum Prepared {
    Direct {
        reference: Reference,
        query: Pyramid,
    },
    Indirect {
        ref_rgb: image::RgbImage,
        depth: relockit_core::depth::DepthMap,
        ref_cam: relockit_core::camera::PinholeCamera,
        query_rgb: image::RgbImage,
        query_cam: relockit_core::camera::PinholeCamera,
    },
    Keypoints {
        reference: KeypointSet,
        depth: relockit_core::depth::DepthMap,
        ref_cam: relockit_core::camera::PinholeCamera,
        query: KeypointSet,
        query_cam: relockit_core::camera::PinholeCamera,
        matching: Matching,
    },
    Identity,
}

/// A pair's reference and query feature pyramids.
pub(super) type PairFeatures = (Result<Vec<Planes>>, Result<Vec<Planes>>);

/// A pair's reference and query keypoints (a learned detector's).
pub(super) type PairKeypoints = (Result<KeypointSet>, Result<KeypointSet>);

/// The reference and query image's values of `p` (pair number `position`) from `cache`, made by
/// `f` when missing.
fn pair_cached<T: Cached, F: Fn(&image::RgbImage) -> Result<T> + ?Sized>(
    ds: &Dataset,
    p: &Pair,
    f: &F,
    cache: &mut FeatureCache<T>,
    position: usize,
) -> (Result<T>, Result<T>) {
    let (ref_key, query_key) = image_keys(p);
    let r = cache.get(&ref_key, position, || {
        f(&ds.rgb(&p.ref_sequence, &p.ref_camera, p.ref_frame)?)
    });
    let q = cache.get(&query_key, position, || {
        f(&ds.rgb(&p.query_sequence, &p.query_camera, p.query_frame)?)
    });
    (r, q)
}

/// The keypoints of the pair at `position` from `cache` (detected when missing); `None` for a
/// method without a detector.
pub(super) fn pair_keypoints(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cache: &mut FeatureCache<KeypointSet>,
    position: usize,
) -> Option<PairKeypoints> {
    let MethodKind::Keypoints(f, _) = kind else {
        return None;
    };
    Some(pair_cached(ds, p, f.as_ref(), cache, position))
}

/// The feature pyramids of the pair at `position` from `cache` (computed when missing); `None`
/// for a method without features.
pub(super) fn pair_features(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cache: &mut FeatureCache<Vec<Planes>>,
    position: usize,
) -> Option<PairFeatures> {
    let MethodKind::Features(f) = kind else {
        return None;
    };
    Some(pair_cached(ds, p, f.as_ref(), cache, position))
}

/// A pair's inputs for its method (`features` from [`pair_features`] for a feature method,
/// `keypoints` from [`pair_keypoints`] for a detector).
pub(super) fn prepare(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cfg: &TrackConfig,
    features: Option<PairFeatures>,
    keypoints: Option<PairKeypoints>,
) -> Result<Prepared> {
    let rig = ds.manifest.rig();
    let no_camera = |c: &str| TrackError::Pairs(format!("no camera '{c}' in the rig"));
    let rc = rig
        .camera(&p.ref_camera)
        .ok_or_else(|| no_camera(&p.ref_camera))?;
    let qc = rig
        .camera(&p.query_camera)
        .ok_or_else(|| no_camera(&p.query_camera))?;
    if matches!(kind, MethodKind::Identity) {
        return Ok(Prepared::Identity);
    }
    let depth = || ds.depth(&p.ref_sequence, &p.ref_camera, p.ref_frame);
    if let MethodKind::Keypoints(_, matching) = kind {
        // The detector's keypoints come from the cache: the images themselves are not needed.
        let (r, q) = keypoints.ok_or_else(|| TrackError::Features("no keypoints".into()))?;
        let reference = r?;
        let depth = depth()?;
        return Ok(Prepared::Keypoints {
            reference,
            depth,
            ref_cam: rc.intrinsics,
            query: q?,
            query_cam: qc.intrinsics,
            matching: *matching,
        });
    }
    let rgb_r = ds.rgb(&p.ref_sequence, &p.ref_camera, p.ref_frame)?;
    let depth = depth()?;
    let rgb_q = || ds.rgb(&p.query_sequence, &p.query_camera, p.query_frame);
    if matches!(kind, MethodKind::Indirect) {
        return Ok(Prepared::Indirect {
            ref_rgb: rgb_r,
            depth,
            ref_cam: rc.intrinsics,
            query_rgb: rgb_q()?,
            query_cam: qc.intrinsics,
        });
    }
    // Every direct method tracks the points DSO's selector chooses on the reference gray image:
    // gray on DSO's levels for the image size, a feature method on every level its network
    // outputs (`TrackConfig::feature_levels`), the points of the coarser levels made from the
    // finest level's as DSO makes them.
    let (w, h) = (rc.intrinsics.width, rc.intrinsics.height);
    let features = match kind {
        MethodKind::Features(_) => {
            let (fr, fq) =
                features.ok_or_else(|| TrackError::Features("no feature pyramids".into()))?;
            Some((fr?, fq?))
        }
        _ => None,
    };
    let levels = match &features {
        Some((fr, _)) => cfg.feature_levels_for(fr.len(), w, h),
        None => cfg.levels_for(w, h),
    };
    let gray = Reference::new(
        Pyramid::gray(&rgb_r, &rc.intrinsics, levels)?,
        &depth,
        &cfg.points,
    )?;
    let (reference, query) = match features {
        Some((mut fr, mut fq)) => {
            fr.truncate(levels);
            fq.truncate(levels);
            (
                Reference::with_points_of(Pyramid::new(fr, &rc.intrinsics)?, &gray)?,
                Pyramid::new(fq, &qc.intrinsics)?,
            )
        }
        None => (
            gray,
            Pyramid::gray(
                &rgb_q()?,
                &qc.intrinsics,
                cfg.levels_for(qc.intrinsics.width, qc.intrinsics.height),
            )?,
        ),
    };
    Ok(Prepared::Direct { reference, query })
}

/// Tracks a prepared pair from identity.
fn run_prepared(prep: &Prepared, mode: &Mode, cfg: &TrackConfig) -> TrackResult {
    match prep {
        Prepared::Identity => TrackResult {
            refcam_from_querycam: Pose::identity(),
            affine: (0.0, 0.0),
            rms: f64::NAN,
            inliers: 0,
            points: 0,
            in_view: 0,
            iterations: Vec::new(),
            converged: true,
            reason: String::new(),
        },
        Prepared::Direct { reference, query } => {
            track(reference, query, mode, &Pose::identity(), cfg)
        }
        Prepared::Indirect {
            ref_rgb,
            depth,
            ref_cam,
            query_rgb,
            query_cam,
        } => crate::indirect::track_indirect(
            ref_rgb,
            depth,
            ref_cam,
            query_rgb,
            query_cam,
            &cfg.indirect,
        ),
        Prepared::Keypoints {
            reference,
            depth,
            ref_cam,
            query,
            query_cam,
            matching,
        } => crate::indirect::track_keypoints(
            reference,
            depth,
            ref_cam,
            query,
            query_cam,
            *matching,
            &cfg.indirect,
        ),
    }
}

pub(super) fn run_pair(
    ds: &Dataset,
    p: &Pair,
    index: usize,
    prep: &Result<Prepared>,
    mode: &Mode,
    cfg: &TrackConfig,
) -> (PairResult, Option<(TrackResult, Pose)>) {
    let mut r = PairResult::untracked(index, p, weather_pair(ds, p));
    let (prep, truth) = match (prep, p.refcam_from_querycam) {
        (Ok(prep), Some(t)) => (prep, t),
        (Err(e), _) => {
            // Too few points to track is the method's failure (scored at its start, as DSO);
            // anything else is an input that could not be read, which has no score.
            r.reason = match e {
                TrackError::Points(_) => e.to_string(),
                _ => format!("{}{e}", outputs::UNREADABLE),
            };
            return (r, None);
        }
        (_, None) => {
            r.reason = "no ground truth".into();
            return (r, None);
        }
    };
    let t0 = Instant::now();
    let t = run_prepared(prep, mode, cfg);
    r.ms = t0.elapsed().as_secs_f64() * 1e3;
    r.converged = t.converged;
    r.inliers = t.inliers;
    r.in_view = t.in_view;
    r.points = t.points;
    r.iterations = t.iterations.iter().sum();
    if let Prepared::Direct { reference, .. } = prep {
        r.point_set = reference.points[0].fingerprint();
        r.levels = t.iterations.len();
    }
    r.reason.clone_from(&t.reason);
    // The pose the tracker returned: for a failed track, its start (`converged` says which, for
    // the convention failed = infinite error).
    r.translation_error_m = translation_error(&t.refcam_from_querycam, &truth);
    r.rotation_error_deg = rotation_error_deg(&t.refcam_from_querycam, &truth);
    (r, Some((t, truth)))
}

/// One pair tracked by one method, with its errors (for `relockit track`).
#[derive(Clone, Debug, Serialize)]
pub struct SinglePair {
    pub method: String,
    pub result: TrackResult,
    pub translation_error_m: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub ms: f64,
}

pub fn track_pair(
    ds: &Dataset,
    p: &Pair,
    method: &Method,
    cfg: &TrackConfig,
) -> Result<SinglePair> {
    let cfg = &method.config(cfg);
    let feats = pair_features(ds, p, &method.kind, &mut FeatureCache::new(&[]), 0);
    let kps = pair_keypoints(ds, p, &method.kind, &mut FeatureCache::new(&[]), 0);
    let prep = prepare(ds, p, &method.kind, cfg, feats, kps)?;
    let t0 = Instant::now();
    let result = run_prepared(&prep, &method.mode(cfg)?, cfg);
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let truth = p.refcam_from_querycam;
    Ok(SinglePair {
        method: method.name.clone(),
        translation_error_m: truth.map(|t| translation_error(&result.refcam_from_querycam, &t)),
        rotation_error_deg: truth.map(|t| rotation_error_deg(&result.refcam_from_querycam, &t)),
        result,
        ms,
    })
}
