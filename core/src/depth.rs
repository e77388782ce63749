//! 16-bit depth PNGs: `value = round(z * scale)` for z-depth `z` in metres, 0 = invalid.

use std::path::Path;

use image::{ImageBuffer, ImageFormat, Luma};

use crate::image_io::check_size;
use crate::{Error, Result, atomic};

/// The default depth scale: 1/256 m steps, 256 m range.
pub const DEFAULT_DEPTH_SCALE: f64 = 256.0;

/// A z-depth map in metres, row-major; 0 marks invalid pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub data: Vec<f32>,
}

impl DepthMap {
    /// Depth at integer pixel `(u, v)`; 0 where invalid.
    pub fn at(&self, u: u32, v: u32) -> f32 {
        self.data[(v * self.width + u) as usize]
    }

    /// Bilinear depth at `(u, v)`, or `None` if a neighbour is invalid, the point is outside the
    /// map, or the four neighbours disagree by more than `ratio` of the nearest (a depth edge).
    pub fn bilinear(&self, u: f64, v: f64, ratio: f64) -> Option<f64> {
        if !(u >= 0.0
            && v >= 0.0
            && u <= f64::from(self.width) - 1.001
            && v <= f64::from(self.height) - 1.001)
        {
            return None;
        }
        let (x0, y0) = (u.floor() as u32, v.floor() as u32);
        let (fx, fy) = (u - f64::from(x0), v - f64::from(y0));
        let c = [
            self.at(x0, y0),
            self.at(x0 + 1, y0),
            self.at(x0, y0 + 1),
            self.at(x0 + 1, y0 + 1),
        ]
        .map(f64::from);
        let (lo, hi) = c
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
        if lo <= 0.0 || hi - lo > ratio * lo || !hi.is_finite() {
            return None;
        }
        Some(
            c[0] * (1.0 - fx) * (1.0 - fy)
                + c[1] * fx * (1.0 - fy)
                + c[2] * (1.0 - fx) * fy
                + c[3] * fx * fy,
        )
    }
}

/// Quantises metres to the stored 16-bit values; depths that do not fit (or are not finite or not
/// positive) become 0 = invalid.
pub fn quantize(depth_m: &[f32], scale: f64) -> Vec<u16> {
    depth_m
        .iter()
        .map(|&z| {
            let q = (f64::from(z) * scale).round();
            if z.is_finite() && z > 0.0 && q >= 1.0 && q <= f64::from(u16::MAX) {
                q as u16
            } else {
                0
            }
        })
        .collect()
}

/// Encodes quantised depth as a 16-bit grayscale PNG.
pub fn encode_depth_png(values: &[u16], width: u32, height: u32) -> Result<Vec<u8>> {
    let img: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_raw(width, height, values.to_vec()).ok_or_else(|| {
            Error::Other(format!(
                "depth buffer of {} values is not {width}x{height}",
                values.len()
            ))
        })?;
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), ImageFormat::Png)
        .map_err(|e| Error::Other(format!("PNG encoding failed: {e}")))?;
    Ok(bytes)
}

/// Writes z-depth in metres as a 16-bit PNG with `scale`, atomically.
pub fn write_depth_png(path: &Path, depth: &DepthMap, scale: f64) -> Result<()> {
    let bytes = encode_depth_png(&quantize(&depth.data, scale), depth.width, depth.height)?;
    atomic::write_bytes(path, &bytes)
}

/// Reads a 16-bit depth PNG into metres; `expected` = `(width, height)` is checked when given.
pub fn read_depth_png(path: &Path, scale: f64, expected: Option<(u32, u32)>) -> Result<DepthMap> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let img = image::load_from_memory_with_format(&bytes, ImageFormat::Png)
        .map_err(|e| Error::format(path, format!("not a readable PNG: {e}")))?;
    let image::DynamicImage::ImageLuma16(img) = img else {
        return Err(Error::format(
            path,
            format!(
                "expected a 16-bit grayscale depth PNG, found {:?}",
                img.color()
            ),
        ));
    };
    check_size(path, img.dimensions(), expected)?;
    let (width, height) = img.dimensions();
    let data = img
        .into_raw()
        .into_iter()
        .map(|v| (f64::from(v) / scale) as f32)
        .collect();
    Ok(DepthMap {
        width,
        height,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_within_quantisation() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("d.png");
        let depth = DepthMap {
            width: 3,
            height: 2,
            data: vec![0.0, 1.0, 2.001, 255.9, 300.0, f32::NAN],
        };
        write_depth_png(&path, &depth, DEFAULT_DEPTH_SCALE).expect("write");
        let back = read_depth_png(&path, DEFAULT_DEPTH_SCALE, Some((3, 2))).expect("read");
        assert_eq!(back.data[0], 0.0);
        assert_eq!(back.data[1], 1.0);
        assert!((back.data[2] - 2.001).abs() <= 0.5 / 256.0);
        assert!((back.data[3] - 255.9).abs() <= 0.5 / 256.0);
        assert_eq!(back.data[4], 0.0, "beyond range is invalid");
        assert_eq!(back.data[5], 0.0, "NaN is invalid");
    }

    #[test]
    fn wrong_size_and_corrupt_files_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("d.png");
        let depth = DepthMap {
            width: 2,
            height: 2,
            data: vec![1.0; 4],
        };
        write_depth_png(&path, &depth, 256.0).expect("write");
        let e = read_depth_png(&path, 256.0, Some((4, 4)))
            .expect_err("size")
            .to_string();
        assert!(e.contains("d.png") && e.contains("expected 4x4"), "{e}");
        std::fs::write(&path, b"\x89PNG garbage").expect("write");
        let e = read_depth_png(&path, 256.0, None)
            .expect_err("corrupt")
            .to_string();
        assert!(
            e.contains("d.png") && e.contains("not a readable PNG"),
            "{e}"
        );
    }
}
