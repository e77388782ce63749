//! From Mitsuba's linear radiance to the stored 8-bit sRGB image: fog (from the exact depth), falling
//! rain or snow, exposure, sRGB encoding. Deterministic given the seed.

use image::RgbImage;
use nalgebra::Point2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use relockit_core::PinholeCamera;

use crate::weather::Weather;

/// The sRGB transfer function of one linear value in `[0, 1]`.
pub fn linear_to_srgb(v: f64) -> f64 {
    let v = v.clamp(0.0, 1.0);
    if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    }
}

/// Applies the weather's atmosphere and precipitation to linear `rgb` (`H*W*3`) with z-depth
/// `depth` (`H*W`, 0 = sky) and encodes sRGB.
///
/// Fog (Koschmieder): `L = L0 * exp(-sigma * d) + fog * (1 - exp(-sigma * d))`, `d` the ray length
/// to the surface; sky pixels take the fog colour. Rain: thin bright streaks; snow: soft flakes.
pub fn finish_image(
    rgb: &[f32],
    depth: &[f32],
    cam: &PinholeCamera,
    weather: &Weather,
    seed: u64,
) -> RgbImage {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut lin: Vec<[f64; 3]> = (0..w * h)
        .map(|i| {
            [
                f64::from(rgb[3 * i]),
                f64::from(rgb[3 * i + 1]),
                f64::from(rgb[3 * i + 2]),
            ]
        })
        .collect();
    if weather.fog_density > 0.0 {
        for (i, px) in lin.iter_mut().enumerate() {
            let z = f64::from(depth[i]);
            let t = if z > 0.0 {
                let uv = Point2::new((i % w) as f64, (i / w) as f64);
                (-weather.fog_density * z * cam.ray(&uv).norm()).exp()
            } else {
                0.0
            };
            for (c, fog) in px.iter_mut().zip(weather.fog_color) {
                *c = *c * t + fog * (1.0 - t);
            }
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let scale = (w.max(h) as f64 / 256.0).max(0.25);
    if weather.rain > 0.0 {
        let n = (weather.rain * 500.0 * (w * h) as f64 / 65536.0).round() as usize;
        let slant: f64 = rng.random_range(0.1..0.25);
        for _ in 0..n {
            let (x0, y0) = (
                rng.random_range(0.0..w as f64),
                rng.random_range(-10.0..h as f64),
            );
            let len = rng.random_range(6.0..18.0) * scale;
            let alpha = rng.random_range(0.08..0.22);
            let steps = len.ceil() as usize;
            for s in 0..steps {
                let (x, y) = (x0 + slant * s as f64, y0 + s as f64);
                if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
                    let p = &mut lin[y as usize * w + x as usize];
                    for c in p.iter_mut() {
                        *c = *c * (1.0 - alpha) + 0.85 * alpha;
                    }
                }
            }
        }
    }
    if weather.snowfall > 0.0 {
        let n = (weather.snowfall * 300.0 * (w * h) as f64 / 65536.0).round() as usize;
        for _ in 0..n {
            let (cx, cy) = (
                rng.random_range(0.0..w as f64),
                rng.random_range(0.0..h as f64),
            );
            let r = rng.random_range(0.6..2.0) * scale;
            let alpha = rng.random_range(0.4..0.85);
            let (x0, x1) = (
                (cx - r).floor().max(0.0) as usize,
                ((cx + r).ceil() as usize).min(w - 1),
            );
            let (y0, y1) = (
                (cy - r).floor().max(0.0) as usize,
                ((cy + r).ceil() as usize).min(h - 1),
            );
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let d = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
                    let a = alpha * (1.0 - d / r).clamp(0.0, 1.0);
                    let p = &mut lin[y * w + x];
                    for c in p.iter_mut() {
                        *c = *c * (1.0 - a) + 0.95 * a;
                    }
                }
            }
        }
    }
    RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let p = lin[y as usize * w + x as usize];
        image::Rgb(p.map(|v| (linear_to_srgb(v * weather.exposure) * 255.0).round() as u8))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_endpoints_and_fog_limits() {
        assert_eq!(linear_to_srgb(0.0), 0.0);
        assert!((linear_to_srgb(1.0) - 1.0).abs() < 1e-12);
        assert!((linear_to_srgb(0.2140) - 0.5).abs() < 1e-3);
        let cam = PinholeCamera::from_hfov(2, 1, 90.0);
        let fog = Weather {
            fog_density: 1.0,
            fog_color: [0.5, 0.5, 0.5],
            ..Weather::default()
        };
        // Sky pixel: pure fog colour; a surface at 100 m: practically fog colour too.
        let img = finish_image(
            &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            &[0.0, 100.0],
            &cam,
            &fog,
            1,
        );
        let grey = (linear_to_srgb(0.5) * 255.0).round() as u8;
        assert_eq!(img.get_pixel(0, 0).0, [grey; 3]);
        assert_eq!(img.get_pixel(1, 0).0, [grey; 3]);
        let clear = Weather::default();
        let img = finish_image(
            &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            &[0.0, 100.0],
            &cam,
            &clear,
            1,
        );
        assert_eq!(img.get_pixel(1, 0).0, [255; 3]);
    }
}
