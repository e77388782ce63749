//! The pinhole camera model: projection, unprojection and per-level intrinsics for pyramids.
//!
//! Pixel `(0, 0)` is the centre of the top-left pixel; the camera frame is x right, y down, z forward.
//! `u = fx * x / z + cx`, `v = fy * y / z + cy`.

use nalgebra::{Matrix2x3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics of an undistorted pinhole camera, in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl PinholeCamera {
    /// A camera with square pixels, the principal point at the image centre and the given
    /// horizontal field of view in degrees.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let fx = 0.5 * width as f64 / (0.5 * hfov_deg.to_radians()).tan();
        PinholeCamera {
            width,
            height,
            fx,
            fy: fx,
            cx: 0.5 * (width as f64 - 1.0),
            cy: 0.5 * (height as f64 - 1.0),
        }
    }

    /// Horizontal field of view in degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * (0.5 * self.width as f64 / self.fx).atan().to_degrees()
    }

    /// Projects a point in the camera frame; `None` behind (or on) the image plane.
    pub fn project(&self, p_cam: &Point3<f64>) -> Option<Point2<f64>> {
        if p_cam.z <= 1e-9 {
            return None;
        }
        Some(Point2::new(
            self.fx * p_cam.x / p_cam.z + self.cx,
            self.fy * p_cam.y / p_cam.z + self.cy,
        ))
    }

    /// `d project / d p_cam` (2x3) at `p_cam` (in front of the camera).
    pub fn project_jacobian(&self, p_cam: &Point3<f64>) -> Matrix2x3<f64> {
        let iz = 1.0 / p_cam.z;
        Matrix2x3::new(
            self.fx * iz,
            0.0,
            -self.fx * p_cam.x * iz * iz,
            0.0,
            self.fy * iz,
            -self.fy * p_cam.y * iz * iz,
        )
    }

    /// The 3D point in the camera frame at pixel `uv` with z-depth `z`.
    pub fn unproject(&self, uv: &Point2<f64>, z: f64) -> Point3<f64> {
        Point3::from(self.ray(uv) * z)
    }

    /// The viewing ray through pixel `uv`, scaled so that its z component is 1.
    pub fn ray(&self, uv: &Point2<f64>) -> Vector3<f64> {
        Vector3::new((uv.x - self.cx) / self.fx, (uv.y - self.cy) / self.fy, 1.0)
    }

    /// Whether `uv` lies inside the image (pixel areas included: `[-0.5, W - 0.5)`).
    pub fn contains(&self, uv: &Point2<f64>) -> bool {
        uv.x >= -0.5
            && uv.y >= -0.5
            && uv.x < self.width as f64 - 0.5
            && uv.y < self.height as f64 - 0.5
    }

    /// Intrinsics of pyramid level `level` (level 0 = this camera; each level halves the size).
    ///
    /// With pixel centres at integers, a level-`l` pixel covers `2^l` fine pixels, so
    /// `u_l = (u + 0.5) / 2^l - 0.5`, hence `cx_l = (cx + 0.5) / 2^l - 0.5` and `fx_l = fx / 2^l`.
    pub fn at_level(&self, level: u32) -> PinholeCamera {
        let s = f64::from(1u32 << level);
        PinholeCamera {
            width: (self.width >> level).max(1),
            height: (self.height >> level).max(1),
            fx: self.fx / s,
            fy: self.fy / s,
            cx: (self.cx + 0.5) / s - 0.5,
            cy: (self.cy + 0.5) / s - 0.5,
        }
    }

    /// Whether all parameters are finite and positive where they must be.
    pub fn is_valid(&self) -> bool {
        self.width > 0
            && self.height > 0
            && self.fx.is_finite()
            && self.fy.is_finite()
            && self.fx > 0.0
            && self.fy > 0.0
            && self.cx.is_finite()
            && self.cy.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_unproject_round_trip() {
        let cam = PinholeCamera::from_hfov(64, 48, 90.0);
        assert!((cam.fx - 32.0).abs() < 1e-12);
        assert!((cam.cx - 31.5).abs() < 1e-12 && (cam.cy - 23.5).abs() < 1e-12);
        let p = Point3::new(0.3, -0.2, 2.5);
        let uv = cam.project(&p).expect("in front");
        let q = cam.unproject(&uv, 2.5);
        assert!((p - q).norm() < 1e-12);
        // The optical axis hits the principal point.
        let c = cam.project(&Point3::new(0.0, 0.0, 1.0)).expect("in front");
        assert_eq!((c.x, c.y), (31.5, 23.5));
        assert!(cam.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
        assert!((cam.hfov_deg() - 90.0).abs() < 1e-9);
    }

    #[test]
    fn pyramid_level_maps_pixel_areas() {
        let cam = PinholeCamera::from_hfov(64, 48, 70.0);
        let l1 = cam.at_level(1);
        assert_eq!((l1.width, l1.height), (32, 24));
        // The same 3D point projects to u_l = (u + 0.5) / 2 - 0.5 at level 1.
        let p = Point3::new(0.4, 0.1, 3.0);
        let uv0 = cam.project(&p).expect("front");
        let uv1 = l1.project(&p).expect("front");
        assert!((uv1.x - ((uv0.x + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
        assert!((uv1.y - ((uv0.y + 0.5) / 2.0 - 0.5)).abs() < 1e-12);
        // The image centre stays the image centre.
        assert!((l1.cx - 15.5).abs() < 1e-12);
    }
}
