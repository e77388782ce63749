//! Procedural textures (8-bit sRGB): asphalt with lane markings, pavers, grass, roofs, facades with
//! windows, bricks and signs, bark and leaves, and their weather variants (wet, snow-covered).
//!
//! Direct image alignment needs gradients, so every surface carries structure at several scales.
//! All randomness comes from the seed: the same seed gives byte-identical images.

use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::weather::Weather;

/// Physical tile sizes (metres) that the texture coordinates of the town are divided by.
pub const ROAD_TILE_ALONG_M: f64 = 12.0;
pub const PAVER_TILE_M: f64 = 4.0;
pub const GRASS_TILE_M: f64 = 8.0;
pub const ROOF_TILE_M: f64 = 8.0;
pub const FACADE_TILE_M: [f64; 2] = [16.0, 12.0];
pub const BARK_TILE_M: f64 = 2.0;
pub const CROSSWALK_TILE_M: f64 = 4.0;

/// Smooth value noise in `[0, 1]` with period `period` pixels, seeded.
fn value_noise(x: f64, y: f64, period: f64, seed: u64) -> f64 {
    let (fx, fy) = (x / period, y / period);
    let (x0, y0) = (fx.floor(), fy.floor());
    let (tx, ty) = (fx - x0, fy - y0);
    let h = |ix: f64, iy: f64| {
        let mut v = (ix as i64 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (iy as i64 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ seed.wrapping_mul(0x1656_67B1_9E37_79F9);
        v ^= v >> 29;
        v = v.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        v ^= v >> 32;
        (v & 0xFFFF) as f64 / 65535.0
    };
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(tx), s(ty));
    let a = h(x0, y0) * (1.0 - sx) + h(x0 + 1.0, y0) * sx;
    let b = h(x0, y0 + 1.0) * (1.0 - sx) + h(x0 + 1.0, y0 + 1.0) * sx;
    a * (1.0 - sy) + b * sy
}

/// Three octaves of value noise, `[0, 1]`.
fn fbm(x: f64, y: f64, period: f64, seed: u64) -> f64 {
    (value_noise(x, y, period, seed) * 0.5
        + value_noise(x, y, period / 2.0, seed + 1) * 0.3
        + value_noise(x, y, period / 4.0, seed + 2) * 0.2)
        .clamp(0.0, 1.0)
}

fn px(c: [f64; 3]) -> Rgb<u8> {
    Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
}

fn shade(c: [f64; 3], k: f64) -> [f64; 3] {
    c.map(|v| v * k)
}

fn fill_rect(
    img: &mut RgbImage,
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
    f: impl Fn(u32, u32) -> Rgb<u8>,
) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in y0.max(0)..y1.min(h) {
        for x in x0.max(0)..x1.min(w) {
            let c = f(x as u32, y as u32);
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

fn size(m: f64, px_per_m: f64) -> u32 {
    ((m * px_per_m).round() as u32).clamp(8, 4096)
}

fn noisy(w: u32, h: u32, base: [f64; 3], amp: f64, period: f64, seed: u64) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let n = fbm(x as f64, y as f64, period, seed) - 0.5;
        let fine = value_noise(x as f64, y as f64, 1.5, seed + 7) - 0.5;
        px(shade(base, 1.0 + amp * n + 0.35 * amp * fine))
    })
}

/// A street segment: u across the road (one tile = full width), v along it (`ROAD_TILE_ALONG_M`).
/// Solid edge lines, a dashed centre line (3 m dash, 9 m gap), worn asphalt.
pub fn road(road_width_m: f64, px_per_m: f64, seed: u64) -> RgbImage {
    let (w, h) = (
        size(road_width_m, px_per_m),
        size(ROAD_TILE_ALONG_M, px_per_m),
    );
    let mut img = noisy(w, h, [0.23, 0.23, 0.24], 0.45, 6.0 * px_per_m / 10.0, seed);
    let m = |v: f64| (v * px_per_m).round() as i64;
    let line_w = m(0.15).max(1);
    let white = |x: u32, y: u32| {
        let wear = value_noise(x as f64, y as f64, 3.0, seed + 3);
        px(shade([0.85, 0.85, 0.82], 0.75 + 0.25 * wear))
    };
    let edge = m(0.5);
    fill_rect(&mut img, edge, 0, edge + line_w, h as i64, white);
    fill_rect(
        &mut img,
        w as i64 - edge - line_w,
        0,
        w as i64 - edge,
        h as i64,
        white,
    );
    let c = w as i64 / 2;
    fill_rect(
        &mut img,
        c - line_w / 2 - 1,
        0,
        c + line_w / 2 + 1,
        m(3.0),
        white,
    );
    // Patches and cracks.
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..4 {
        let (x, y) = (rng.random_range(0..w) as i64, rng.random_range(0..h) as i64);
        let (pw, ph) = (
            rng.random_range(m(0.5)..m(2.0)),
            rng.random_range(m(0.5)..m(3.0)),
        );
        let k = rng.random_range(0.7..0.9);
        fill_rect(&mut img, x, y, x + pw, y + ph, |xx, yy| {
            let n = value_noise(xx as f64, yy as f64, 2.0, seed + 9);
            px(shade([0.2, 0.2, 0.21], k + 0.3 * n))
        });
    }
    img
}

/// Intersection asphalt with crosswalk stripes (tile `CROSSWALK_TILE_M`, stripes along v).
pub fn crosswalk(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(CROSSWALK_TILE_M, px_per_m);
    let mut img = noisy(s, s, [0.22, 0.22, 0.23], 0.45, 5.0, seed);
    let stripe = (0.5 * px_per_m).round() as i64;
    for k in 0..4 {
        let x0 = k * 2 * stripe + stripe / 2;
        fill_rect(&mut img, x0, 0, x0 + stripe, s as i64, |x, y| {
            let wear = value_noise(x as f64, y as f64, 4.0, seed + 5);
            px(shade([0.86, 0.86, 0.84], 0.7 + 0.3 * wear))
        });
    }
    img
}

/// Plain worn asphalt (intersection centres).
pub fn asphalt(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(CROSSWALK_TILE_M, px_per_m);
    noisy(s, s, [0.22, 0.22, 0.23], 0.5, 5.0, seed)
}

/// Concrete pavers in a staggered bond with dark joints.
pub fn pavers(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(PAVER_TILE_M, px_per_m);
    let cell = (s / 8).max(2);
    RgbImage::from_fn(s, s, |x, y| {
        let row = y / cell;
        let xo = x + if row % 2 == 1 { cell / 2 } else { 0 };
        let joint = x % cell == 0 || y % cell == 0 || xo % cell == 0;
        let id = ((xo / cell) * 31 + row * 17) as f64;
        let tone = 0.52 + 0.08 * (value_noise(id, id * 0.7, 1.0, seed) - 0.5);
        let n = value_noise(x as f64, y as f64, 2.0, seed + 1) - 0.5;
        if joint {
            px([0.3, 0.3, 0.3])
        } else {
            px(shade([tone, tone * 0.98, tone * 0.95], 1.0 + 0.2 * n))
        }
    })
}

pub fn grass(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(GRASS_TILE_M, px_per_m);
    RgbImage::from_fn(s, s, |x, y| {
        let n = fbm(x as f64, y as f64, 24.0, seed);
        let f = value_noise(x as f64, y as f64, 1.3, seed + 4);
        px([0.12 + 0.1 * n, 0.28 + 0.15 * n + 0.08 * f, 0.08 + 0.05 * f])
    })
}

pub fn roof(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(ROOF_TILE_M, px_per_m);
    let mut img = noisy(s, s, [0.36, 0.33, 0.31], 0.35, 10.0, seed);
    let step = (s / 4).max(2);
    for y in (0..s).step_by(step as usize) {
        fill_rect(&mut img, 0, y as i64, s as i64, y as i64 + 1, |_, _| {
            px([0.22, 0.2, 0.19])
        });
    }
    img
}

pub fn bark(px_per_m: f64, seed: u64) -> RgbImage {
    let s = size(BARK_TILE_M, px_per_m);
    RgbImage::from_fn(s, s, |x, y| {
        let n = fbm(x as f64 * 4.0, y as f64 * 0.5, 8.0, seed);
        px([0.25 * (0.6 + n), 0.17 * (0.6 + n), 0.1 * (0.6 + n)])
    })
}

pub fn leaves(seed: u64) -> RgbImage {
    RgbImage::from_fn(128, 64, |x, y| {
        let n = fbm(x as f64, y as f64, 6.0, seed);
        let f = value_noise(x as f64, y as f64, 1.2, seed + 1);
        px([0.08 + 0.1 * n, 0.22 + 0.2 * n + 0.1 * f, 0.06 + 0.06 * n])
    })
}

/// A facade tile of `FACADE_TILE_M` (16 m x 12 m: 4 floors of 3 m) in one of several styles:
/// brick with punched windows, plaster with shutters, or glass curtain wall; the ground floor
/// carries shop signs.
pub fn facade(style_index: u32, px_per_m: f64, seed: u64) -> RgbImage {
    let (w, h) = (
        size(FACADE_TILE_M[0], px_per_m),
        size(FACADE_TILE_M[1], px_per_m),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let style = style_index % 3;
    let m = |v: f64| (v * px_per_m).round() as i64;
    let palette = [
        [0.55, 0.27, 0.2],
        [0.72, 0.62, 0.48],
        [0.62, 0.6, 0.56],
        [0.5, 0.4, 0.32],
        [0.78, 0.74, 0.66],
        [0.42, 0.44, 0.48],
    ];
    let wall = palette[rng.random_range(0..palette.len())];
    let mut img = match style {
        0 => {
            // Bricks: 0.25 m x 0.08 m with mortar.
            let (bw, bh) = (m(0.25).max(3), m(0.08).max(2));
            let wall = [wall[0] * 1.1, wall[1] * 0.9, wall[2] * 0.85];
            RgbImage::from_fn(w, h, |x, y| {
                let row = y as i64 / bh;
                let xo = x as i64 + if row % 2 == 1 { bw / 2 } else { 0 };
                let mortar = y as i64 % bh == 0 || xo % bw == 0;
                let id = (xo / bw * 13 + row * 7) as f64;
                let k = 0.85 + 0.3 * value_noise(id, id * 1.3, 1.0, seed + 2);
                if mortar {
                    px([0.7, 0.68, 0.64])
                } else {
                    px(shade(wall, k))
                }
            })
        }
        1 => noisy(w, h, wall, 0.25, 20.0, seed + 3),
        _ => noisy(w, h, [0.3, 0.34, 0.38], 0.1, 30.0, seed + 3),
    };
    let floors = 4;
    let floor_h = h as i64 / floors;
    let bays = rng.random_range(3..6);
    let bay_w = w as i64 / bays;
    for f in 0..floors {
        let y0 = f * floor_h;
        let ground = f == floors - 1;
        // Floor band.
        fill_rect(&mut img, 0, y0, w as i64, y0 + m(0.2).max(1), |_, _| {
            px(shade(wall, 0.7))
        });
        for b in 0..bays {
            let x0 = b * bay_w;
            if ground {
                // Shop window with a sign above: blocky glyphs on a coloured board.
                let board = [
                    rng.random_range(0.1..0.9),
                    rng.random_range(0.1..0.9),
                    rng.random_range(0.1..0.9),
                ];
                let (sx0, sx1) = (x0 + m(0.3), x0 + bay_w - m(0.3));
                let (sy0, sy1) = (y0 + m(0.3), y0 + m(0.9));
                fill_rect(&mut img, sx0, sy0, sx1, sy1, |_, _| px(board));
                let glyph = m(0.3).max(2);
                let mut gx = sx0 + glyph / 2;
                while gx + glyph < sx1 - glyph / 2 {
                    let bits: u16 = rng.random();
                    for cell in 0..9 {
                        if bits >> cell & 1 == 1 {
                            let (cx, cy) = (
                                gx + (cell % 3) * glyph / 3,
                                sy0 + m(0.15) + (cell / 3) * glyph / 3,
                            );
                            fill_rect(&mut img, cx, cy, cx + glyph / 3, cy + glyph / 3, |_, _| {
                                px(shade(board, 0.25))
                            });
                        }
                    }
                    gx += glyph + glyph / 3;
                }
                let tint = rng.random_range(0.12..0.3);
                fill_rect(
                    &mut img,
                    sx0,
                    y0 + m(1.1),
                    sx1,
                    y0 + floor_h - m(0.05),
                    |x, y| {
                        let refl = value_noise(x as f64, y as f64, 12.0, seed + 11);
                        px([tint + 0.15 * refl, tint + 0.17 * refl, tint + 0.2 * refl])
                    },
                );
                continue;
            }
            let (ww, wh) = if style == 2 {
                (bay_w - m(0.3), floor_h - m(0.5))
            } else {
                (m(1.4), m(1.7))
            };
            let wx = x0 + (bay_w - ww) / 2;
            let wy = y0 + (floor_h - wh) / 2 + m(0.2);
            let lit = rng.random_bool(0.3);
            let blind = rng.random_range(0.0..0.7);
            let glass = if lit {
                [0.55, 0.5, 0.35]
            } else {
                [0.12, 0.15, 0.2]
            };
            fill_rect(
                &mut img,
                wx - m(0.1),
                wy - m(0.1),
                wx + ww + m(0.1),
                wy + wh + m(0.15),
                |_, _| px(shade(wall, 0.55)),
            );
            fill_rect(&mut img, wx, wy, wx + ww, wy + wh, |x, y| {
                let refl = value_noise(x as f64, y as f64, 10.0, seed + 13);
                let in_blind = (y as i64 - wy) < (blind * wh as f64) as i64;
                if in_blind {
                    let slat = (y as i64 - wy) % 3 == 0;
                    px(if slat {
                        [0.5, 0.48, 0.44]
                    } else {
                        [0.7, 0.68, 0.62]
                    })
                } else {
                    px([
                        glass[0] + 0.2 * refl,
                        glass[1] + 0.2 * refl,
                        glass[2] + 0.22 * refl,
                    ])
                }
            });
            // Mullion cross.
            fill_rect(
                &mut img,
                wx + ww / 2,
                wy,
                wx + ww / 2 + 1,
                wy + wh,
                |_, _| px([0.8, 0.8, 0.78]),
            );
            fill_rect(
                &mut img,
                wx,
                wy + wh / 3,
                wx + ww,
                wy + wh / 3 + 1,
                |_, _| px([0.8, 0.8, 0.78]),
            );
        }
    }
    img
}

/// How a surface responds to the weather.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SurfaceKind {
    /// Horizontal ground-like surfaces (road, pavers, grass, roofs): get wet and snow-covered.
    Ground,
    /// Everything else: unchanged.
    Other,
}

/// Whether `weather` changes the albedo of `kind`.
pub fn weather_changes(kind: SurfaceKind, weather: &Weather) -> bool {
    kind == SurfaceKind::Ground && (weather.wetness > 0.0 || weather.snow_cover > 0.0)
}

/// The weather variant of a ground texture: darker when wet (water fills the pores), patchy snow
/// cover (the snow mask is seeded and independent of the base texture).
pub fn weather_variant(base: &RgbImage, weather: &Weather, seed: u64) -> RgbImage {
    let dark = 1.0 - 0.45 * weather.wetness;
    let period = (base.width().min(base.height()) as f64 / 3.0).max(4.0);
    RgbImage::from_fn(base.width(), base.height(), |x, y| {
        let c = base.get_pixel(x, y).0.map(|v| v as f64 / 255.0);
        let mut c = shade(c, dark);
        if weather.snow_cover > 0.0 {
            let n = fbm(x as f64, y as f64, period, seed);
            let cover = ((weather.snow_cover * 1.3 - 0.3) + 0.6 * (n - 0.5)).clamp(0.0, 1.0);
            let snow = 0.88 + 0.08 * value_noise(x as f64, y as f64, 2.0, seed + 1);
            c = [0, 1, 2].map(|i| c[i] * (1.0 - cover) + snow * cover);
        }
        px(c)
    })
}
