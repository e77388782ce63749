//! Multi-channel float images for direct alignment: a gray image is one channel, a feature map D.
//!
//! [`Planes`] is the planar layout in which images and network features arrive (`[C, H, W]`);
//! [`Sampler`] re-packs a level pixel by pixel as the `C` values, the `C` d/dx and the `C` d/dy, so
//! that a bilinear lookup of the values alone, or of the gradients alone, touches four contiguous
//! runs.
//! Gradients are central differences (one-sided at the border), as in DSO.

use wide::{f32x8, i32x8};

/// A `[C, H, W]` float image.
#[derive(Clone, Debug, PartialEq)]
pub struct Planes {
    pub channels: usize,
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Planes {
    pub fn new(channels: usize, width: usize, height: usize, data: Vec<f32>) -> Planes {
        assert_eq!(
            data.len(),
            channels * width * height,
            "planes of the wrong size"
        );
        Planes {
            channels,
            width,
            height,
            data,
        }
    }

    /// Gray (0..255, as DSO) from 8-bit RGB: `0.299 R + 0.587 G + 0.114 B`.
    pub fn gray(rgb: &image::RgbImage) -> Planes {
        let (w, h) = rgb.dimensions();
        let data = rgb
            .pixels()
            .map(|p| 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]))
            .collect();
        Planes::new(1, w as usize, h as usize, data)
    }

    #[inline]
    pub fn at(&self, c: usize, x: usize, y: usize) -> f32 {
        self.data[(c * self.height + y) * self.width + x]
    }

    /// The next pyramid level: 2x2 means (odd last rows/columns dropped), which matches
    /// `PinholeCamera::at_level` (`u_l = (u + 0.5) / 2 - 0.5`).
    pub fn half(&self) -> Planes {
        let (w, h) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity(self.channels * w * h);
        for c in 0..self.channels {
            for y in 0..h {
                for x in 0..w {
                    let s = self.at(c, 2 * x, 2 * y)
                        + self.at(c, 2 * x + 1, 2 * y)
                        + self.at(c, 2 * x, 2 * y + 1)
                        + self.at(c, 2 * x + 1, 2 * y + 1);
                    data.push(0.25 * s);
                }
            }
        }
        Planes::new(self.channels, w, h, data)
    }

    /// This image and `levels - 1` halvings, fine to coarse.
    pub fn pyramid(self, levels: usize) -> Vec<Planes> {
        let mut out = vec![self];
        while out.len() < levels {
            let next = out[out.len() - 1].half();
            out.push(next);
        }
        out
    }

    /// Squared gradient magnitude summed over channels at an integer pixel.
    pub fn gradient_sq(&self, x: usize, y: usize) -> f32 {
        let (xm, xp) = (x.saturating_sub(1), (x + 1).min(self.width - 1));
        let (ym, yp) = (y.saturating_sub(1), (y + 1).min(self.height - 1));
        (0..self.channels)
            .map(|c| {
                let gx = (self.at(c, xp, y) - self.at(c, xm, y)) / (xp - xm).max(1) as f32;
                let gy = (self.at(c, x, yp) - self.at(c, x, ym)) / (yp - ym).max(1) as f32;
                gx * gx + gy * gy
            })
            .sum()
    }
}

/// A level packed for bilinear lookups of values and gradients.
#[derive(Clone, Debug)]
pub struct Sampler {
    pub channels: usize,
    pub width: usize,
    pub height: usize,
    /// Per pixel `y * W + x`, `3 C` floats: the `C` values, then the `C` d/dx, then the `C` d/dy.
    data: Vec<f32>,
}

/// The four pixels around a sub-pixel position and their bilinear weights.
#[derive(Clone, Copy, Debug)]
pub struct Corners {
    /// Offset of the top-left pixel's floats.
    pub base: usize,
    /// `w00, w01, w10, w11` (top-left, top-right, bottom-left, bottom-right).
    pub w: [f32; 4],
}

/// The corners of eight sub-pixel positions (`Sampler::corners`): per lane the top-left pixel's
/// float offset and the four bilinear weights.
#[derive(Clone, Copy, Debug)]
pub struct CornerLanes {
    pub base: [usize; 8],
    pub w: [f32x8; 4],
}

impl CornerLanes {
    /// Lane `k`'s corners.
    #[inline(always)]
    pub fn get(&self, k: usize) -> Corners {
        Corners {
            base: self.base[k],
            w: self.w.map(|w| w.as_array()[k]),
        }
    }
}

impl Sampler {
    pub fn new(p: &Planes) -> Sampler {
        let (w, h, c) = (p.width, p.height, p.channels);
        let mut data = vec![0.0f32; w * h * c * 3];
        for y in 0..h {
            let (ym, yp) = (y.saturating_sub(1), (y + 1).min(h - 1));
            for x in 0..w {
                let (xm, xp) = (x.saturating_sub(1), (x + 1).min(w - 1));
                let i = (y * w + x) * c * 3;
                for ch in 0..c {
                    data[i + ch] = p.at(ch, x, y);
                    data[i + c + ch] =
                        (p.at(ch, xp, y) - p.at(ch, xm, y)) / (xp - xm).max(1) as f32;
                    data[i + 2 * c + ch] =
                        (p.at(ch, x, yp) - p.at(ch, x, ym)) / (yp - ym).max(1) as f32;
                }
            }
        }
        Sampler {
            channels: c,
            width: w,
            height: h,
            data,
        }
    }

    /// Per lane, whether a bilinear lookup at `(u, v)` stays `margin` pixels inside the image
    /// (never for NaN): a mask, all bits set where it does.
    #[inline(always)]
    pub fn inside(&self, u: f32x8, v: f32x8, margin: f32) -> f32x8 {
        let sp = f32x8::splat;
        u.simd_ge(sp(margin))
            & v.simd_ge(sp(margin))
            & u.simd_le(sp(self.width as f32 - 1.0 - margin))
            & v.simd_le(sp(self.height as f32 - 1.0 - margin))
    }

    /// The bilinear corners of eight positions, which must be [`inside`](Self::inside) with
    /// margin 0.
    #[inline(always)]
    pub fn corners(&self, u: f32x8, v: f32x8) -> CornerLanes {
        // Truncation is the floor for the non-negative coordinates inside the image.
        let x0 = u
            .trunc_int()
            .min(i32x8::splat(self.width as i32 - 2))
            .max(i32x8::splat(0));
        let y0 = v
            .trunc_int()
            .min(i32x8::splat(self.height as i32 - 2))
            .max(i32x8::splat(0));
        let (fx, fy) = (u - f32x8::from_i32x8(x0), v - f32x8::from_i32x8(y0));
        let one = f32x8::splat(1.0);
        let (x0, y0) = (x0.to_array(), y0.to_array());
        let k = self.channels * 3;
        CornerLanes {
            base: std::array::from_fn(|j| (y0[j] as usize * self.width + x0[j] as usize) * k),
            w: [
                (one - fx) * (one - fy),
                fx * (one - fy),
                (one - fx) * fy,
                fx * fy,
            ],
        }
    }

    /// Per lane, the bilinear interpolation of the float `offset` floats into each corner pixel
    /// (channel `c`'s value at `c`, its d/dx at `C + c`, its d/dy at `2 C + c`).
    #[inline(always)]
    pub fn interpolate_lanes(&self, c: &CornerLanes, offset: usize) -> f32x8 {
        let k = self.channels * 3;
        let row = self.width * k;
        let mut px = [[0.0f32; 8]; 4];
        for (j, &base) in c.base.iter().enumerate() {
            let s = &self.data[base + offset..base + offset + row + k + 1];
            px[0][j] = s[0];
            px[1][j] = s[k];
            px[2][j] = s[row];
            px[3][j] = s[row + k];
        }
        let [a, b, e, f] = px.map(f32x8::new);
        c.w[0] * a + c.w[1] * b + c.w[2] * e + c.w[3] * f
    }

    /// The `n` floats that start `offset` floats into each of the four corner pixels (top-left,
    /// top-right, bottom-left, bottom-right).
    #[inline(always)]
    fn corner_runs(&self, c: &Corners, offset: usize, n: usize) -> [&[f32]; 4] {
        let k = self.channels * 3;
        let i00 = c.base + offset;
        let i10 = i00 + self.width * k;
        let d = &self.data;
        [
            &d[i00..i00 + n],
            &d[i00 + k..i00 + k + n],
            &d[i10..i10 + n],
            &d[i10 + k..i10 + k + n],
        ]
    }

    /// Feature mode's residuals at `c`: `out = F(u') - reference` over the `C` channels, and
    /// their squared norm; eight channels at a time (the lanes' sum is another order of the same
    /// terms), then the rest.
    #[inline(always)]
    pub fn residuals(&self, c: &Corners, reference: &[f32], out: &mut [f32]) -> f32 {
        let n = self.channels;
        let runs = self.corner_runs(c, 0, n);
        let (reference, out) = (&reference[..n], &mut out[..n]);
        let w = c.w.map(f32x8::splat);
        let mut sq = f32x8::splat(0.0);
        let lanes = n / 8 * 8;
        for j in (0..lanes).step_by(8) {
            let r = bilinear8(&runs, &w, j) - lane8(reference, j);
            out[j..j + 8].copy_from_slice(r.as_array());
            sq += r * r;
        }
        let mut total = sq.reduce_add();
        for j in lanes..n {
            out[j] = bilinear1(&runs, &c.w, j) - reference[j];
            total += out[j] * out[j];
        }
        total
    }

    /// Feature mode's 2x2 system terms at `c` with residuals `r` (one per channel): `sum gx^2,
    /// sum gx gy, sum gy^2, sum gx r, sum gy r` of the bilinear gradients, eight channels at a
    /// time, then the rest.
    #[inline(always)]
    pub fn gradient_sums(&self, c: &Corners, r: &[f32]) -> [f32; 5] {
        let n = self.channels;
        let (gx, gy) = (self.corner_runs(c, n, n), self.corner_runs(c, 2 * n, n));
        let r = &r[..n];
        let w = c.w.map(f32x8::splat);
        let mut acc = [f32x8::splat(0.0); 5];
        let lanes = n / 8 * 8;
        for j in (0..lanes).step_by(8) {
            let (dx, dy, r) = (bilinear8(&gx, &w, j), bilinear8(&gy, &w, j), lane8(r, j));
            acc[0] += dx * dx;
            acc[1] += dx * dy;
            acc[2] += dy * dy;
            acc[3] += dx * r;
            acc[4] += dy * r;
        }
        let mut t = acc.map(f32x8::reduce_add);
        for j in lanes..n {
            let (dx, dy, r) = (bilinear1(&gx, &c.w, j), bilinear1(&gy, &c.w, j), r[j]);
            t[0] += dx * dx;
            t[1] += dx * dy;
            t[2] += dy * dy;
            t[3] += dx * r;
            t[4] += dy * r;
        }
        t
    }

    /// The values (no gradients) of every channel at an integer pixel.
    pub fn values_at(&self, x: usize, y: usize, out: &mut [f32]) {
        let i = (y * self.width + x) * self.channels * 3;
        out[..self.channels].copy_from_slice(&self.data[i..i + self.channels]);
    }
}

/// Floats `j..j + 8` of `x`.
#[inline(always)]
fn lane8(x: &[f32], j: usize) -> f32x8 {
    f32x8::new(x[j..j + 8].try_into().expect("eight floats"))
}

/// The bilinear mix of floats `j..j + 8` of the four corner runs with weights `w`.
#[inline(always)]
fn bilinear8(runs: &[&[f32]; 4], w: &[f32x8; 4], j: usize) -> f32x8 {
    w[0] * lane8(runs[0], j)
        + w[1] * lane8(runs[1], j)
        + w[2] * lane8(runs[2], j)
        + w[3] * lane8(runs[3], j)
}

/// The bilinear mix of float `j` of the four corner runs.
#[inline(always)]
fn bilinear1(runs: &[&[f32]; 4], w: &[f32; 4], j: usize) -> f32 {
    w[0] * runs[0][j] + w[1] * runs[1][j] + w[2] * runs[2][j] + w[3] * runs[3][j]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_values_and_gradients_of_a_plane_are_exact() {
        // Two channels: 2x + 3y and 5 - y; central differences of a plane are exact inside.
        let (w, h) = (9, 7);
        let mut data = Vec::new();
        for c in 0..2 {
            for y in 0..h {
                for x in 0..w {
                    data.push(if c == 0 {
                        2.0 * x as f32 + 3.0 * y as f32
                    } else {
                        5.0 - y as f32
                    });
                }
            }
        }
        let s = Sampler::new(&Planes::new(2, w, h, data));
        // Lane k looks up (3.25 + k / 2, 2.5 - k / 4); the last lane is on the last column.
        let u = f32x8::new(std::array::from_fn(|k| 3.25 + 0.5 * k as f32));
        let v = f32x8::new(std::array::from_fn(|k| 2.5 - 0.25 * k as f32));
        let lanes = s.corners(u, v);
        for k in 0..8 {
            let (x, y) = (u.as_array()[k], v.as_array()[k]);
            let c = lanes.get(k);
            // Residuals against (1, 2): the values less those; gradients (2, 0) and (3, -1).
            let mut res = [0.0f32; 2];
            let sq = s.residuals(&c, &[1.0, 2.0], &mut res);
            let values = [2.0 * x + 3.0 * y, 5.0 - y];
            let expect = [values[0] - 1.0, values[1] - 2.0];
            for (a, b) in res.iter().zip(expect) {
                assert!((a - b).abs() < 1e-5, "lane {k}: {res:?}");
            }
            assert!((sq - (expect[0].powi(2) + expect[1].powi(2))).abs() < 1e-3);
            let sums = s.gradient_sums(&c, &[1.0, 2.0]);
            for (a, b) in sums.iter().zip([4.0, 6.0, 10.0, 2.0, 1.0]) {
                assert!((a - b).abs() < 1e-4, "lane {k}: {sums:?}");
            }
            let grads = [2.0, 0.0, 3.0, -1.0];
            for (o, want) in values.iter().chain(&grads).enumerate() {
                let lane = s.interpolate_lanes(&lanes, o).as_array()[k];
                assert!(
                    (lane - want).abs() < 1e-4,
                    "lane {k}, float {o}: {lane} {want}"
                );
            }
        }
        let u = f32x8::new([0.0, 8.5, f32::NAN, 8.0, 0.0, 0.0, 0.0, 0.0]);
        let v = f32x8::new([0.0, 1.0, 1.0, 6.0, 6.5, 0.0, 0.0, 0.0]);
        assert_eq!(s.inside(u, v, 0.0).to_bitmask(), 0b1110_1001);
    }

    #[test]
    fn halving_matches_the_level_convention() {
        // A ramp in x: level-1 pixel x holds the mean of fine x = 2x and 2x + 1, i.e. the value
        // at fine u = 2x + 0.5 = (x + 0.5) * 2 - 0.5.
        let p = Planes::new(1, 8, 4, (0..32).map(|i| (i % 8) as f32).collect());
        let q = p.half();
        assert_eq!((q.width, q.height), (4, 2));
        assert!((q.at(0, 1, 0) - 2.5).abs() < 1e-6);
        assert_eq!(p.pyramid(3).len(), 3);
    }
}
