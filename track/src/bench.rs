//! Timing of the tracker (`relockit bench track`) on a synthetic pair with exact truth: a textured
//! plane 5 m in front of the camera, seen from the reference and from a query camera moved by a
//! known small motion, rendered analytically (no files). Feature mode gets D channels of the same
//! kind of texture.

use std::time::Instant;

use nalgebra::{Isometry3, Point2, Vector3};
use rayon::prelude::*;
use relockit_core::camera::PinholeCamera;
use relockit_core::depth::DepthMap;
use relockit_core::pose::{Pose, translation_error};
use serde::Serialize;

use crate::direct::{Mode, Pyramid, Reference, TrackConfig, track};
use crate::planes::Planes;

/// A texture on the plane (world x, y in metres), channel `c`.
fn texture(c: usize, x: f64, y: f64) -> f32 {
    let c = c as f64;
    let v = (3.1 * x + 0.7 * c).sin() * (2.3 * y - 0.4 * c).cos()
        + 0.5 * (7.3 * x + 5.1 * y + c).sin()
        + 0.25 * (13.7 * x - 11.3 * y + 2.0 * c).cos();
    (128.0 + 60.0 * v) as f32
}

/// The image of the plane z = 5 (reference frame) seen from `cam_from_ref`, `channels` channels.
fn render(cam: &PinholeCamera, cam_from_ref: &Pose, channels: usize) -> Planes {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let ref_from_cam = cam_from_ref.inverse();
    let o = ref_from_cam.translation.vector;
    let mut data = vec![0.0f32; channels * w * h];
    for y in 0..h {
        for x in 0..w {
            let d = ref_from_cam.rotation * cam.ray(&Point2::new(x as f64, y as f64));
            let s = (5.0 - o.z) / d.z;
            let p = o + d * s;
            for c in 0..channels {
                data[(c * h + y) * w + x] = texture(c, p.x, p.y);
            }
        }
    }
    Planes::new(channels, w, h, data)
}

/// Tracks one small synthetic pair (64x64, a textured plane, a known motion) with `cfg` in every
/// mode: gray, 3-channel features and the indirect baseline (the same plane as RGB); for tests
/// that any accepted config runs in bounded time.
pub fn track_small_pair(cfg: &TrackConfig) -> Vec<crate::result::TrackResult> {
    let size = 64;
    let cam = PinholeCamera::from_hfov(size, size, 70.0);
    let truth: Pose = Isometry3::new(Vector3::new(0.05, -0.02, 0.08), Vector3::zeros());
    let depth = DepthMap {
        width: size,
        height: size,
        data: vec![5.0; (size * size) as usize],
    };
    let mut out = Vec::new();
    for (mode, d) in [(Mode::Gray, 1), (Mode::features(cfg.gray_thresholds()), 3)] {
        let levels = cfg.levels_for(size, size);
        let pyr = |pose: &Pose| {
            Pyramid::new(render(&cam, pose, d).pyramid(levels), &cam).expect("pyramid sizes")
        };
        if let Ok(reference) = Reference::new(pyr(&Pose::identity()), &depth, &cfg.points) {
            out.push(track(
                &reference,
                &pyr(&truth),
                &mode,
                &Pose::identity(),
                cfg,
            ));
        }
    }
    let rgb = |pose: &Pose| {
        let p = render(&cam, pose, 1);
        image::RgbImage::from_fn(size, size, |x, y| {
            let v = p.data[(y * size + x) as usize].clamp(0.0, 255.0) as u8;
            image::Rgb([v, v, v])
        })
    };
    out.push(crate::indirect::track_indirect(
        &rgb(&Pose::identity()),
        &depth,
        &cam,
        &rgb(&truth),
        &cam,
        &cfg.indirect,
    ));
    out
}

/// One timing figure.
#[derive(Clone, Debug, Serialize)]
pub struct TrackTiming {
    pub mode: String,
    pub channels: usize,
    /// Reference points at level 0 and on all levels together.
    pub points: usize,
    pub points_all_levels: usize,
    /// Pyramid levels tracked (DSO's rule) and LM iterations of the last run, all levels.
    pub levels: usize,
    pub iterations: usize,
    /// Median milliseconds of one `track` call on one core.
    pub ms_single: f64,
    /// The fastest call on one core (the least disturbed by other load on a shared machine).
    pub ms_single_min: f64,
    /// Milliseconds per pair with pairs tracked in parallel on all cores.
    pub ms_parallel: f64,
    pub translation_error_m: f64,
}

/// Times `track` at `size` x `size` for gray and for each of `dims` channels and `counts` points.
pub fn run(size: u32, dims: &[usize], counts: &[usize], repeats: usize) -> Vec<TrackTiming> {
    let cam = PinholeCamera::from_hfov(size, size, 70.0);
    let truth: Pose = Isometry3::new(
        Vector3::new(0.06, -0.03, 0.12),
        Vector3::new(0.004, -0.006, 0.003),
    );
    let depth = DepthMap {
        width: size,
        height: size,
        data: vec![5.0; (size * size) as usize],
    };
    let mut out = Vec::new();
    // The synthetic channels are in gray units: feature mode uses gray's thresholds.
    let cfg0 = TrackConfig::default();
    let mut cases: Vec<(Mode, usize, usize)> = counts.iter().map(|&n| (Mode::Gray, 1, n)).collect();
    for &d in dims {
        for &n in counts {
            cases.push((Mode::features(cfg0.gray_thresholds()), d, n));
        }
    }
    for (mode, d, n) in cases {
        let mut cfg = TrackConfig::default();
        cfg.points.count = n;
        let levels = cfg.levels_for(size, size);
        let pyr = |pose: &Pose| {
            let p = render(&cam, pose, d);
            Pyramid::new(p.pyramid(levels), &cam).expect("pyramid sizes")
        };
        let reference =
            Reference::new(pyr(&Pose::identity()), &depth, &cfg.points).expect("reference");
        let query = pyr(&truth);
        let mut times = Vec::new();
        let mut err = f64::NAN;
        let mut iterations = 0;
        for _ in 0..repeats.max(1) {
            let t0 = Instant::now();
            let r = track(&reference, &query, &mode, &Pose::identity(), &cfg);
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            err = translation_error(&r.refcam_from_querycam, &truth.inverse());
            iterations = r.iterations.iter().sum();
        }
        times.sort_by(f64::total_cmp);
        let jobs = 4 * rayon::current_num_threads();
        let t0 = Instant::now();
        (0..jobs).into_par_iter().for_each(|_| {
            let _ = track(&reference, &query, &mode, &Pose::identity(), &cfg);
        });
        let par = t0.elapsed().as_secs_f64() * 1e3 / jobs as f64;
        out.push(TrackTiming {
            mode: if matches!(mode, Mode::Gray) {
                "gray".into()
            } else {
                "features".into()
            },
            channels: d,
            points: reference.points[0].len(),
            points_all_levels: reference.points.iter().map(|p| p.len()).sum(),
            levels,
            iterations,
            ms_single: times[times.len() / 2],
            ms_single_min: times[0],
            ms_parallel: par,
            translation_error_m: err,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The synthetic pair is tracked to the known motion (it is the bench's own check).
    #[test]
    fn the_synthetic_pair_is_tracked_exactly() {
        let t = run(96, &[4], &[800], 1);
        for r in &t {
            assert!(r.translation_error_m < 2e-3, "{r:?}");
        }
    }
}
