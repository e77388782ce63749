//! Pixel correspondences between two images with depth and a relative pose, as in the GN-Net
//! benchmark: reference pixels with enough image gradient and valid depth, away from the border,
//! projected into the other image; kept only if the other image's depth agrees (occlusion check)
//! and the point projects back to where it started (forward-backward check).

use image::GrayImage;
use nalgebra::{Isometry3, Point2};
use relockit_core::PinholeCamera;
use relockit_core::depth::DepthMap;
use serde::{Deserialize, Serialize};

/// Thresholds of the correspondence search.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CorrespondenceConfig {
    /// Minimum gradient magnitude (central differences of 8-bit gray, per pixel).
    pub min_gradient: f64,
    /// Pixels closer than this to the border are skipped.
    pub border_px: u32,
    /// Relative depth agreement needed in the other image (occlusion check).
    pub max_depth_ratio_error: f64,
    /// Forward-backward check, pixels.
    pub max_fb_px: f64,
    /// At most this many per pair (an even subsample of the candidates).
    pub max_per_pair: usize,
}

impl Default for CorrespondenceConfig {
    fn default() -> Self {
        CorrespondenceConfig {
            min_gradient: 8.0,
            border_px: 4,
            max_depth_ratio_error: 0.03,
            max_fb_px: 2.0,
            max_per_pair: 2000,
        }
    }
}

/// Bilinear depth at `uv`, or `None` if a neighbour is invalid or the four disagree by more than
/// `ratio` (a depth edge).
pub fn depth_at(d: &DepthMap, uv: &Point2<f64>, ratio: f64) -> Option<f64> {
    d.bilinear(uv.x, uv.y, ratio)
}

fn gradient(img: &GrayImage, u: u32, v: u32) -> f64 {
    let g = |x: u32, y: u32| f64::from(img.get_pixel(x, y).0[0]);
    let gx = 0.5 * (g(u + 1, v) - g(u - 1, v));
    let gy = 0.5 * (g(u, v + 1) - g(u, v - 1));
    (gx * gx + gy * gy).sqrt()
}

/// What a search produced: kept `(u_ref, v_ref, u_query, v_query)` and how many candidates each
/// check rejected.
#[derive(Clone, Debug, Default)]
pub struct Correspondences {
    pub rows: Vec<[f32; 4]>,
    pub candidates: usize,
    pub rejected_out_of_view: usize,
    pub rejected_occluded: usize,
    pub rejected_forward_backward: usize,
}

/// Correspondences from the reference image into the query image; `querycam_from_refcam` maps
/// reference-camera points into the query camera.
pub fn find_correspondences(
    ref_gray: &GrayImage,
    ref_depth: &DepthMap,
    ref_cam: &PinholeCamera,
    query_depth: &DepthMap,
    query_cam: &PinholeCamera,
    querycam_from_refcam: &Isometry3<f64>,
    cfg: &CorrespondenceConfig,
) -> Correspondences {
    let mut out = Correspondences::default();
    let b = cfg.border_px.max(1);
    let refcam_from_querycam = querycam_from_refcam.inverse();
    let mut kept = Vec::new();
    for v in b..ref_cam.height.saturating_sub(b) {
        for u in b..ref_cam.width.saturating_sub(b) {
            let z = f64::from(ref_depth.at(u, v));
            if z <= 0.0 || gradient(ref_gray, u, v) < cfg.min_gradient {
                continue;
            }
            out.candidates += 1;
            let uv_ref = Point2::new(f64::from(u), f64::from(v));
            let p_q = querycam_from_refcam * ref_cam.unproject(&uv_ref, z);
            let Some(uv_q) = query_cam.project(&p_q) else {
                out.rejected_out_of_view += 1;
                continue;
            };
            if !query_cam.contains(&uv_q) {
                out.rejected_out_of_view += 1;
                continue;
            }
            let Some(zq) = depth_at(query_depth, &uv_q, cfg.max_depth_ratio_error) else {
                out.rejected_occluded += 1;
                continue;
            };
            if (zq - p_q.z).abs() > cfg.max_depth_ratio_error * p_q.z {
                out.rejected_occluded += 1;
                continue;
            }
            // Back with the query's own depth.
            let back = refcam_from_querycam * query_cam.unproject(&uv_q, zq);
            match ref_cam.project(&back) {
                Some(uv_back) if (uv_back - uv_ref).norm() <= cfg.max_fb_px => {
                    kept.push([
                        uv_ref.x as f32,
                        uv_ref.y as f32,
                        uv_q.x as f32,
                        uv_q.y as f32,
                    ]);
                }
                _ => out.rejected_forward_backward += 1,
            }
        }
    }
    // An even, deterministic subsample.
    if kept.len() > cfg.max_per_pair && cfg.max_per_pair > 0 {
        let step = kept.len() as f64 / cfg.max_per_pair as f64;
        kept = (0..cfg.max_per_pair)
            .map(|i| kept[(i as f64 * step) as usize])
            .collect();
    }
    out.rows = kept;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// Depth of a scene seen by `cam` at `world_from_cam`: a wall at world z = 10 (the cameras look
    /// along +z) and, optionally, an occluding square at z = 4 covering world x, y in [-1, 1].
    fn render_depth(
        cam: &PinholeCamera,
        world_from_cam: &Isometry3<f64>,
        occluder: bool,
    ) -> DepthMap {
        let mut data = Vec::new();
        for v in 0..cam.height {
            for u in 0..cam.width {
                let ray =
                    world_from_cam.rotation * cam.ray(&Point2::new(f64::from(u), f64::from(v)));
                let o = world_from_cam.translation.vector;
                let hit = |zw: f64| o + ray * ((zw - o.z) / ray.z);
                let mut t_world = hit(10.0);
                if occluder {
                    let h = hit(4.0);
                    if h.x.abs() <= 1.0 && h.y.abs() <= 1.0 {
                        t_world = h;
                    }
                }
                let p_cam = world_from_cam.inverse() * nalgebra::Point3::from(t_world);
                data.push(p_cam.z as f32);
            }
        }
        DepthMap {
            width: cam.width,
            height: cam.height,
            data,
        }
    }

    fn texture(cam: &PinholeCamera) -> GrayImage {
        GrayImage::from_fn(cam.width, cam.height, |u, v| {
            image::Luma([((u * 37 + v * 91) % 255) as u8])
        })
    }

    #[test]
    fn occluded_points_are_rejected_and_visible_ones_kept_exactly() {
        let cam = PinholeCamera::from_hfov(80, 60, 70.0);
        let world_from_ref = Isometry3::identity();
        let world_from_query = Isometry3::from_parts(
            Translation3::new(1.5, 0.2, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, -0.05, 0.0)),
        );
        // The occluder stands only in the query's view of the wall (the reference sees just the wall).
        let ref_depth = render_depth(&cam, &world_from_ref, false);
        let query_depth = render_depth(&cam, &world_from_query, true);
        let querycam_from_refcam = world_from_query.inverse() * world_from_ref;
        let cfg = CorrespondenceConfig {
            max_per_pair: 0,
            ..CorrespondenceConfig::default()
        };
        let c = find_correspondences(
            &texture(&cam),
            &ref_depth,
            &cam,
            &query_depth,
            &cam,
            &querycam_from_refcam,
            &cfg,
        );
        assert!(c.rejected_occluded > 100, "{c:?}");
        assert!(c.rows.len() > 500);
        for r in &c.rows {
            // A kept point is a wall point visible in the query: its query pixel is not on the occluder.
            let p_ref = cam.unproject(&Point2::new(f64::from(r[0]), f64::from(r[1])), 10.0);
            let p_w = world_from_ref * p_ref;
            let seg = world_from_query.translation.vector - p_w.coords;
            let s = (4.0 - p_w.z) / seg.z;
            let at = p_w.coords + seg * s;
            assert!(
                !(at.x.abs() < 0.99 && at.y.abs() < 0.99),
                "kept an occluded point {r:?}"
            );
            let uv = cam
                .project(&(world_from_query.inverse() * p_w))
                .expect("in front");
            assert!((uv.x - f64::from(r[2])).abs() < 1e-3 && (uv.y - f64::from(r[3])).abs() < 1e-3);
        }
        // Without the occluder nothing is rejected as occluded (away from the image edges).
        let clear = render_depth(&cam, &world_from_query, false);
        let c2 = find_correspondences(
            &texture(&cam),
            &ref_depth,
            &cam,
            &clear,
            &cam,
            &querycam_from_refcam,
            &cfg,
        );
        assert!(c2.rejected_occluded < c.rejected_occluded / 10, "{c2:?}");
    }
}
