//! ORB features as ORB-SLAM's front end makes them: FAST-9 on a scale pyramid, a per-level
//! keypoint budget spread over a grid of cells (a lower FAST threshold where a cell has none),
//! the intensity-centroid orientation, and rotated BRIEF on the Gaussian-smoothed level.
//!
//! Written by hand on `image` (pyramid resampling) and `imageproc` (FAST-9 scores, Gaussian blur):
//! no maintained Rust crate has ORB's scale pyramid, grid budget or steered descriptor. The 256
//! test pairs are drawn once from a seeded isotropic Gaussian inside the patch (BRIEF's sampling
//! G II), not ORB's learned pattern, so descriptors are comparable across images and runs.

use image::GrayImage;
use imageproc::corners::corners_fast9;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// The detector and descriptor settings (`[indirect.orb]` in a tracking config).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OrbConfig {
    /// Keypoints wanted over all levels (ORB-SLAM: 1000 at 640x480; OpenCV's default 500).
    pub features: usize,
    /// Pyramid levels and the scale between two of them.
    pub levels: usize,
    pub scale_factor: f64,
    /// FAST-9 threshold, and the lower one tried in a cell with no corner (ORB-SLAM: 20 and 7 on
    /// real 640x480 images; 10 gave AUC 0.588 against 0.548 at 20 and 0.554 at 8 on the smoke
    /// benchmark's validation split).
    pub fast_threshold: u8,
    pub min_fast_threshold: u8,
    /// Side of the descriptor and orientation patch, pixels (odd; 0: 31, ORB's, on images of at
    /// least 384 px, 15 below, as a 31-px patch covers too much of a 128-px image: smoke val AUC
    /// 0.588 at 15, 0.583 at 21, 0.538 at 25 and 31).
    pub patch_size: usize,
    /// Side of the grid cells that spread the budget, pixels at each level.
    pub cell_px: usize,
    /// Rank a cell's corners by the Harris measure (ORB's and OpenCV's choice) instead of the
    /// FAST score (ORB-SLAM's; smoke val AUC 0.588 against 0.568 with Harris).
    pub harris: bool,
    /// Seed of the descriptor's test pairs.
    pub seed: u64,
}

impl Default for OrbConfig {
    fn default() -> Self {
        OrbConfig {
            features: 1000,
            levels: 8,
            scale_factor: 1.2,
            fast_threshold: 10,
            min_fast_threshold: 7,
            patch_size: 0,
            cell_px: 30,
            harris: false,
            seed: 0,
        }
    }
}

impl OrbConfig {
    /// The patch side used on an image of `w` x `h`.
    pub fn patch_for(&self, w: u32, h: u32) -> usize {
        match self.patch_size {
            0 if w.min(h) >= 384 => 31,
            0 => 15,
            p => p | 1,
        }
    }
}

/// A keypoint in level-0 pixels, its level, orientation (radians) and FAST score.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Keypoint {
    pub x: f64,
    pub y: f64,
    pub level: usize,
    /// The level's scale (`scale_factor^level`): level-0 pixels per level pixel.
    pub scale: f64,
    pub angle: f64,
    pub score: f32,
}

/// A 256-bit rotated-BRIEF descriptor.
pub type Descriptor = [u64; 4];

/// Hamming distance of two descriptors.
#[inline]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    (a[0] ^ b[0]).count_ones()
        + (a[1] ^ b[1]).count_ones()
        + (a[2] ^ b[2]).count_ones()
        + (a[3] ^ b[3]).count_ones()
}

/// The 256 test pairs `(x0, y0, x1, y1)`, patch-centred, inside the disk of radius `patch / 2 - 1`
/// (so that every rotation of a pair stays in the patch).
fn test_pairs(patch: usize, seed: u64) -> Vec<[f64; 4]> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x0b1e_f00d);
    let r = (patch / 2) as f64 - 1.0;
    let sigma = patch as f64 / 5.0;
    let mut point = || loop {
        let x = sigma * relockit_core::standard_normal(&mut rng);
        let y = sigma * relockit_core::standard_normal(&mut rng);
        if x * x + y * y <= r * r {
            return (x, y);
        }
    };
    (0..256)
        .map(|_| {
            let (a, b) = (point(), point());
            [a.0, a.1, b.0, b.1]
        })
        .collect()
}

/// The per-level budgets: geometric in the level's linear scale, summing to `total` (OpenCV's
/// and ORB-SLAM's `nfeaturesPerLevel`).
fn budgets(total: usize, levels: usize, scale: f64) -> Vec<usize> {
    let f = 1.0 / scale;
    let first = total as f64 * (1.0 - f) / (1.0 - f.powi(levels as i32));
    let mut out = Vec::with_capacity(levels);
    let mut sum = 0;
    for l in 0..levels {
        let n = if l + 1 == levels {
            total.saturating_sub(sum)
        } else {
            (first * f.powi(l as i32)).round() as usize
        };
        sum += n;
        out.push(n);
    }
    out
}

/// The intensity-centroid angle of the disk of radius `r` around `(x, y)`.
fn orientation(img: &GrayImage, x: u32, y: u32, r: i32) -> f64 {
    let (mut m01, mut m10) = (0.0f64, 0.0f64);
    for dy in -r..=r {
        let span = (((r * r - dy * dy) as f64).sqrt()) as i32;
        for dx in -span..=span {
            let v = f64::from(img.get_pixel((x as i32 + dx) as u32, (y as i32 + dy) as u32)[0]);
            m10 += f64::from(dx) * v;
            m01 += f64::from(dy) * v;
        }
    }
    m01.atan2(m10)
}

/// The steered descriptor of the smoothed level at `(x, y)` with orientation `angle`.
fn describe(smooth: &GrayImage, x: u32, y: u32, angle: f64, pairs: &[[f64; 4]]) -> Descriptor {
    let (s, c) = angle.sin_cos();
    let at = |px: f64, py: f64| {
        let u = (f64::from(x) + (c * px - s * py)).round() as u32;
        let v = (f64::from(y) + (s * px + c * py)).round() as u32;
        smooth.get_pixel(u, v)[0]
    };
    let mut d = [0u64; 4];
    for (k, p) in pairs.iter().enumerate() {
        if at(p[0], p[1]) < at(p[2], p[3]) {
            d[k / 64] |= 1 << (k % 64);
        }
    }
    d
}

/// FAST-9 corners of `img` with 3x3 non-maximum suppression on their scores, `margin` pixels
/// inside the border, at `threshold`.
fn fast(img: &GrayImage, threshold: u8, margin: u32) -> Vec<(u32, u32, f32)> {
    let (w, h) = img.dimensions();
    if w <= 2 * margin || h <= 2 * margin {
        return Vec::new();
    }
    let corners: Vec<_> = corners_fast9(img, threshold)
        .into_iter()
        .filter(|c| c.x >= margin && c.y >= margin && c.x + margin < w && c.y + margin < h)
        .collect();
    let mut score = vec![0.0f32; (w * h) as usize];
    for c in &corners {
        score[(c.y * w + c.x) as usize] = c.score;
    }
    corners
        .iter()
        .filter(|c| {
            let s = c.score;
            (-1i32..=1).all(|dy| {
                (-1i32..=1).all(|dx| {
                    let (u, v) = ((c.x as i32 + dx) as u32, (c.y as i32 + dy) as u32);
                    (dx == 0 && dy == 0) || score[(v * w + u) as usize] <= s
                })
            })
        })
        .map(|c| (c.x, c.y, c.score))
        .collect()
}

/// The Harris corner measure `det M - 0.04 tr(M)^2` of the 7x7 block around `(x, y)` (Sobel
/// gradients), ORB's ranking of FAST corners. `(x, y)` must be at least 4 pixels inside.
fn harris(img: &GrayImage, x: u32, y: u32) -> f32 {
    let at = |u: i32, v: i32| f32::from(img.get_pixel(u as u32, v as u32)[0]);
    let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
    for v in y as i32 - 3..=y as i32 + 3 {
        for u in x as i32 - 3..=x as i32 + 3 {
            let gx = (at(u + 1, v - 1) + 2.0 * at(u + 1, v) + at(u + 1, v + 1))
                - (at(u - 1, v - 1) + 2.0 * at(u - 1, v) + at(u - 1, v + 1));
            let gy = (at(u - 1, v + 1) + 2.0 * at(u, v + 1) + at(u + 1, v + 1))
                - (at(u - 1, v - 1) + 2.0 * at(u, v - 1) + at(u + 1, v - 1));
            a += gx * gx;
            b += gy * gy;
            c += gx * gy;
        }
    }
    a * b - c * c - 0.04 * (a + b) * (a + b)
}

/// Keypoints of one level spread over cells of `cell` pixels: corners at the normal threshold,
/// at the low one in cells without any, then the strongest of each cell in turn until `budget`.
fn spread(img: &GrayImage, cfg: &OrbConfig, margin: u32, budget: usize) -> Vec<(u32, u32, f32)> {
    let (w, h) = img.dimensions();
    let cell = cfg.cell_px.max(8) as u32;
    let (nx, ny) = (w.div_ceil(cell) as usize, h.div_ceil(cell) as usize);
    let mut cells: Vec<Vec<(u32, u32, f32)>> = vec![Vec::new(); nx * ny];
    let index = |x: u32, y: u32| (y / cell) as usize * nx + (x / cell) as usize;
    for c in fast(img, cfg.fast_threshold, margin) {
        cells[index(c.0, c.1)].push(c);
    }
    let empty: Vec<bool> = cells.iter().map(Vec::is_empty).collect();
    if empty.iter().any(|&e| e) && cfg.min_fast_threshold < cfg.fast_threshold {
        // Only the cells that found nothing at the normal threshold take weak corners.
        for c in fast(img, cfg.min_fast_threshold, margin) {
            let i = index(c.0, c.1);
            if empty[i] {
                cells[i].push(c);
            }
        }
    }
    for c in cells.iter_mut() {
        if cfg.harris {
            for k in c.iter_mut() {
                k.2 = harris(img, k.0, k.1);
            }
        }
        c.sort_by(|a, b| b.2.total_cmp(&a.2));
    }
    let mut out = Vec::with_capacity(budget);
    let mut round = 0;
    while out.len() < budget {
        let before = out.len();
        for c in &cells {
            if let Some(k) = c.get(round) {
                out.push(*k);
                if out.len() == budget {
                    break;
                }
            }
        }
        if out.len() == before {
            break;
        }
        round += 1;
    }
    out
}

/// ORB keypoints and descriptors of a gray image.
pub fn detect(img: &GrayImage, cfg: &OrbConfig) -> (Vec<Keypoint>, Vec<Descriptor>) {
    let (w, h) = img.dimensions();
    let patch = cfg.patch_for(w, h);
    let radius = (patch / 2) as i32;
    // Room for the patch, FAST's circle of radius 3 and Harris' 7x7 block of Sobel gradients.
    let margin = (radius as u32 + 1).max(5);
    let pairs = test_pairs(patch, cfg.seed);
    let budget = budgets(cfg.features, cfg.levels.max(1), cfg.scale_factor);
    let (mut kps, mut descs) = (Vec::new(), Vec::new());
    for (l, &n) in budget.iter().enumerate() {
        let scale = cfg.scale_factor.powi(l as i32);
        let (lw, lh) = (
            (f64::from(w) / scale).round() as u32,
            (f64::from(h) / scale).round() as u32,
        );
        if lw <= 2 * margin + 2 || lh <= 2 * margin + 2 {
            break;
        }
        let level = if l == 0 {
            img.clone()
        } else {
            image::imageops::resize(img, lw, lh, image::imageops::FilterType::Triangle)
        };
        let smooth = imageproc::filter::gaussian_blur_f32(&level, 2.0);
        for (x, y, score) in spread(&level, cfg, margin, n) {
            let angle = orientation(&level, x, y, radius);
            descs.push(describe(&smooth, x, y, angle, &pairs));
            kps.push(Keypoint {
                // The level pixel's centre in level-0 pixels.
                x: (f64::from(x) + 0.5) * scale - 0.5,
                y: (f64::from(y) + 0.5) * scale - 0.5,
                level: l,
                scale,
                angle,
                score,
            });
        }
    }
    (kps, descs)
}

/// The nearest and second-nearest of some candidate descriptors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Nearest {
    pub best: u32,
    /// `u32::MAX` with a single candidate (which then passes any ratio test).
    pub second: u32,
    /// The nearest candidate's index (`usize::MAX` with none).
    pub index: usize,
}

impl Nearest {
    /// The least and second-least of `(index, distance)` candidates.
    pub fn of(candidates: impl Iterator<Item = (usize, u32)>) -> Nearest {
        let mut n = Nearest {
            best: u32::MAX,
            second: u32::MAX,
            index: usize::MAX,
        };
        for (i, d) in candidates {
            if d < n.best {
                (n.second, n.best, n.index) = (n.best, d, i);
            } else if d < n.second {
                n.second = d;
            }
        }
        n
    }

    /// The nearest candidate's index if it is at most `max_dist` away and passes Lowe's ratio
    /// test against the second.
    pub fn accepted(&self, ratio: f64, max_dist: u32) -> Option<usize> {
        (self.index != usize::MAX
            && self.best <= max_dist
            && f64::from(self.best) < ratio * f64::from(self.second))
        .then_some(self.index)
    }
}

/// `(reference index, query index)` of the matches among `nr` reference and `nq` query
/// descriptors (`dist(r, q)` apart: Hamming bits, or another integer distance) that are mutual
/// nearest neighbours, at most `max_dist` apart and pass Lowe's ratio test against the query's
/// second-best reference.
pub fn match_mutual(
    nr: usize,
    nq: usize,
    dist: impl Fn(usize, usize) -> u32,
    ratio: f64,
    max_dist: u32,
) -> Vec<(usize, usize)> {
    let mut best_q_of_r = vec![(u32::MAX, usize::MAX); nr];
    let nearest_r_of_q: Vec<Nearest> = (0..nq)
        .map(|qi| {
            Nearest::of((0..nr).map(|ri| {
                let d = dist(ri, qi);
                if d < best_q_of_r[ri].0 {
                    best_q_of_r[ri] = (d, qi);
                }
                (ri, d)
            }))
        })
        .collect();
    nearest_r_of_q
        .iter()
        .enumerate()
        .filter_map(|(qi, n)| {
            let bi = n.accepted(ratio, max_dist)?;
            (best_q_of_r[bi].1 == qi).then_some((bi, qi))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_are_geometric_and_sum_to_the_total() {
        let b = budgets(1000, 8, 1.2);
        assert_eq!(b.iter().sum::<usize>(), 1000);
        assert_eq!(b.len(), 8);
        // n_0 = 1000 (1 - 1/1.2) / (1 - 1.2^-8) = 217.0, then / 1.2 per level.
        assert_eq!(b[0], 217);
        assert_eq!(b[1], 181);
        assert!(b.windows(2).all(|w| w[0] >= w[1]));
    }

    #[test]
    fn test_pairs_stay_inside_the_patch_under_any_rotation() {
        for patch in [15, 31] {
            let r = (patch / 2) as f64 - 1.0;
            for p in test_pairs(patch, 3) {
                assert!(p[0].hypot(p[1]) <= r && p[2].hypot(p[3]) <= r, "{p:?}");
            }
        }
    }

    /// A blob to the right of the keypoint points the orientation along +x, below it along +y;
    /// the descriptor of a rotated image, steered by its angle, stays close to the original's.
    #[test]
    fn orientation_follows_the_mass_and_steering_undoes_a_rotation() {
        let blob = |cx: f64, cy: f64| {
            GrayImage::from_fn(41, 41, |x, y| {
                let d = (f64::from(x) - cx).hypot(f64::from(y) - cy);
                image::Luma([(255.0 * (-d * d / 18.0).exp()) as u8])
            })
        };
        let a = orientation(&blob(26.0, 20.0), 20, 20, 7);
        let b = orientation(&blob(20.0, 26.0), 20, 20, 7);
        assert!(a.abs() < 1e-6, "{a}");
        assert!((b - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{b}");

        // An asymmetric texture and its 90-degree rotation about the centre pixel (20, 20).
        let tex = GrayImage::from_fn(41, 41, |x, y| {
            let (u, v) = (f64::from(x) - 20.0, f64::from(y) - 20.0);
            let t = 128.0
                + 60.0 * (0.5 * u + 0.2 * v).sin()
                + 50.0 * (0.3 * u * v / 8.0).cos()
                + 2.0 * u;
            image::Luma([t.clamp(0.0, 255.0) as u8])
        });
        // Rotating by +90 degrees (x right, y down): new(x, y) = old(y, 40 - x).
        let rot = GrayImage::from_fn(41, 41, |x, y| *tex.get_pixel(y, 40 - x));
        let pairs = test_pairs(15, 0);
        let (t0, t1) = (orientation(&tex, 20, 20, 7), orientation(&rot, 20, 20, 7));
        let turn = (t1 - t0).rem_euclid(2.0 * std::f64::consts::PI);
        assert!((turn - std::f64::consts::FRAC_PI_2).abs() < 1e-6, "{turn}");
        let (d0, d1) = (
            describe(&tex, 20, 20, t0, &pairs),
            describe(&rot, 20, 20, t1, &pairs),
        );
        let unsteered = describe(&rot, 20, 20, t0, &pairs);
        assert!(hamming(&d0, &d1) < 10, "{}", hamming(&d0, &d1));
        assert!(
            hamming(&d0, &unsteered) > 40,
            "{}",
            hamming(&d0, &unsteered)
        );
    }

    #[test]
    fn mutual_matching_keeps_only_consistent_distinct_matches() {
        let d = |v: u64| [v, !v, v.rotate_left(7), v ^ 0x5555];
        let r = [d(0), d(u64::MAX), d(0xF0F0_F0F0_F0F0_F0F0)];
        // q0 = r1 exactly; q1 = r2 with one bit flipped; q2 sits between r0 and nothing close.
        let mut q1 = d(0xF0F0_F0F0_F0F0_F0F0);
        q1[0] ^= 1;
        let q = [d(u64::MAX), q1, d(0x0000_0000_FFFF_FFFF)];
        let m = match_mutual(r.len(), q.len(), |a, b| hamming(&r[a], &q[b]), 0.8, 64);
        assert_eq!(m, vec![(1, 0), (2, 1)]);
    }
}
