//! Reference points as DSO's coarse tracker has them: pixels of the reference gray image chosen by
//! DSO's pixel selector (gradient thresholds adapted per 32x32 block, cells whose best pixel may
//! come from a coarser level's gradient, a random preferred gradient direction per cell) among
//! the pixels with a valid depth, and on every coarser level the pixels under those points with
//! their mean inverse depth, dilated by one pixel (`coarse_points`). Gray and every feature method
//! track these same points; only the values read at them differ. Optional degradation emulates a
//! stereo VO system's depth: relative Gaussian noise and randomly dropped points.

use rand::{Rng, SeedableRng};
use relockit_core::depth::DepthMap;
use serde::{Deserialize, Serialize};

use crate::planes::{Planes, Sampler};

/// How reference points are chosen: DSO's pixel selector on the reference gray image (the same
/// points for gray and for every feature method) and its coarse-level construction.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PointConfig {
    /// Points wanted at level 0 (DSO's `setting_desiredPointDensity`).
    pub count: usize,
    /// Side of the blocks whose gradient histograms set the thresholds, pixels (DSO: 32).
    pub block_px: usize,
    /// A block's threshold: its median gradient magnitude plus this, gray units (DSO's
    /// `setting_minGradHistAdd`).
    pub gradient_add: f32,
    /// Factor on the squared threshold per selection level (DSO's `setting_gradDownweightPerLevel`).
    pub level_downweight: f32,
    /// The selection's first cell size, pixels (DSO's initial `currentPotential`).
    pub potential: usize,
    /// Relative depth noise (standard deviation as a fraction of the depth).
    pub depth_noise: f64,
    /// Fraction of the points dropped (holes in a VO depth map).
    pub depth_holes: f64,
    /// Seed of the selection's random directions and of the degradation.
    pub seed: u64,
    /// Points farther than this are not used, metres.
    pub max_depth_m: f64,
}

impl Default for PointConfig {
    fn default() -> Self {
        PointConfig {
            count: 2000,
            block_px: 32,
            gradient_add: 7.0,
            level_downweight: 0.75,
            potential: 3,
            depth_noise: 0.0,
            depth_holes: 0.0,
            seed: 0,
            max_depth_m: 80.0,
        }
    }
}

/// The reference points of one level.
#[derive(Clone, Debug, Default)]
pub struct RefPoints {
    pub channels: usize,
    /// Level pixel coordinates and z-depth, per point.
    pub u: Vec<f64>,
    pub v: Vec<f64>,
    pub z: Vec<f64>,
    /// `values[i * channels + c]`: the reference image at the point.
    pub values: Vec<f32>,
}

impl RefPoints {
    pub fn len(&self) -> usize {
        self.u.len()
    }
    pub fn is_empty(&self) -> bool {
        self.u.is_empty()
    }

    /// A fingerprint of the point set (pixels and depths, not values): equal for every method that
    /// tracks the same points.
    pub fn fingerprint(&self) -> String {
        let mut bytes = Vec::with_capacity(24 * self.len());
        for i in 0..self.len() {
            for v in [self.u[i], self.v[i], self.z[i]] {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        format!("{:016x}", relockit_core::hash::fnv1a_parts(&[&bytes]))
    }
}

impl RefPoints {
    /// The same pixels and depths as `template`, with their values read from another image of
    /// the same level size (a feature map instead of the gray image the points were chosen on).
    pub fn resampled(template: &RefPoints, sampler: &Sampler) -> RefPoints {
        let mut out = RefPoints {
            channels: sampler.channels,
            u: template.u.clone(),
            v: template.v.clone(),
            z: template.z.clone(),
            values: Vec::with_capacity(template.len() * sampler.channels),
        };
        let mut vals = vec![0.0f32; sampler.channels];
        for (u, v) in template.u.iter().zip(&template.v) {
            // Points are chosen on integer pixels of this level.
            sampler.values_at(*u as usize, *v as usize, &mut vals);
            out.values.extend_from_slice(&vals);
        }
        out
    }
}

/// Squared gradient magnitudes (`dx^2 + dy^2`, central differences, summed over channels) of a
/// level, row-major.
fn squared_gradients(p: &Planes) -> Vec<f32> {
    let mut g = Vec::with_capacity(p.width * p.height);
    for y in 0..p.height {
        for x in 0..p.width {
            g.push(p.gradient_sq(x, y));
        }
    }
    g
}

/// DSO's per-block gradient thresholds: per `block x block` block, the median gradient magnitude
/// (a 50-bin histogram of `min(|g|, 48)`) plus `add`, smoothed over the 3x3 neighbouring blocks,
/// squared. Returns the thresholds and the number of blocks per row.
fn block_thresholds(gsq: &[f32], w: usize, h: usize, block: usize, add: f32) -> (Vec<f32>, usize) {
    let (bw, bh) = ((w / block).max(1), (h / block).max(1));
    let mut ths = vec![0.0f32; bw * bh];
    for by in 0..bh {
        for bx in 0..bw {
            let mut hist = [0usize; 50];
            let mut n = 0usize;
            for y in by * block..((by + 1) * block).min(h) {
                for x in bx * block..((bx + 1) * block).min(w) {
                    if x < 1 || y < 1 || x > w - 2 || y > h - 2 {
                        continue;
                    }
                    let g = (gsq[y * w + x].sqrt() as usize).min(48);
                    hist[g + 1] += 1;
                    n += 1;
                }
            }
            // The 0.5 quantile as DSO's `computeHistQuantile`.
            let mut th = (n as f32 * 0.5 + 0.5) as i64;
            let mut q = 49usize;
            for (i, c) in hist[1..].iter().enumerate() {
                th -= *c as i64;
                if th < 0 {
                    q = i;
                    break;
                }
            }
            ths[by * bw + bx] = q as f32 + add;
        }
    }
    let mut smoothed = vec![0.0f32; bw * bh];
    for by in 0..bh {
        for bx in 0..bw {
            let (mut sum, mut n) = (0.0f32, 0.0f32);
            for y in by.saturating_sub(1)..(by + 2).min(bh) {
                for x in bx.saturating_sub(1)..(bx + 2).min(bw) {
                    sum += ths[y * bw + x];
                    n += 1.0;
                }
            }
            smoothed[by * bw + bx] = (sum / n) * (sum / n);
        }
    }
    (smoothed, bw)
}

/// A selected reference pixel (level 0) and the selection level that took it (1: a `pot` cell,
/// 2: a `2 pot` cell at the halved threshold's level, 4: a `4 pot` cell).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Selected {
    pub x: usize,
    pub y: usize,
    pub kind: u8,
}

/// DSO's pixel selector (`PixelSelector::select`) with cell size `pot`, restricted to pixels with a
/// usable depth: per `pot` cell the pixel whose gradient exceeds the block threshold and best
/// aligns with a random direction; where a `2 pot` cell got none, the best pixel whose level-1
/// gradient exceeds `0.75` of the threshold, and likewise for `4 pot` cells on level 2.
fn select_with_potential(
    (g, dims): ([&[f32]; 3], [(usize, usize); 3]),
    grad0: &Planes,
    ths: (&[f32], usize),
    usable: &dyn Fn(usize, usize) -> bool,
    pot: usize,
    cfg: &PointConfig,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Vec<Selected> {
    let (w, h) = dims[0];
    let (ths, bw) = ths;
    let bh = ths.len() / bw;
    let dw1 = cfg.level_downweight;
    let dw2 = dw1 * dw1;
    let block = cfg.block_px;
    let dir = |rng: &mut rand_chacha::ChaCha8Rng| {
        let a = std::f32::consts::PI * rng.random_range(0..16) as f32 / 16.0;
        (a.cos(), a.sin())
    };
    // |gradient . direction| at a level-0 pixel.
    let along = |x: usize, y: usize, d: (f32, f32)| {
        let (xm, xp) = (x - 1, x + 1);
        let (ym, yp) = (y - 1, y + 1);
        let mut s = 0.0f32;
        for c in 0..grad0.channels {
            let gx = 0.5 * (grad0.at(c, xp, y) - grad0.at(c, xm, y));
            let gy = 0.5 * (grad0.at(c, x, yp) - grad0.at(c, x, ym));
            s += (gx * d.0 + gy * d.1).abs();
        }
        s
    };
    let at = |l: usize, x: usize, y: usize| {
        let (wl, hl) = dims[l];
        let (xl, yl) = ((x >> l).min(wl - 1), (y >> l).min(hl - 1));
        g[l][yl * wl + xl]
    };
    let mut out = Vec::new();
    for y4 in (0..h).step_by(4 * pot) {
        for x4 in (0..w).step_by(4 * pot) {
            let mut best4: (Option<(usize, usize)>, f32, bool) = (None, 0.0, false);
            let dir4 = dir(rng);
            for y3 in (y4..(y4 + 4 * pot).min(h)).step_by(2 * pot) {
                for x3 in (x4..(x4 + 4 * pot).min(w)).step_by(2 * pot) {
                    let mut best3: (Option<(usize, usize)>, f32, bool) = (None, 0.0, false);
                    let dir3 = dir(rng);
                    for y2 in (y3..(y3 + 2 * pot).min(h)).step_by(pot) {
                        for x2 in (x3..(x3 + 2 * pot).min(w)).step_by(pot) {
                            let mut best2: (Option<(usize, usize)>, f32) = (None, 0.0);
                            let dir2 = dir(rng);
                            for yf in y2..(y2 + pot).min(h) {
                                for xf in x2..(x2 + pot).min(w) {
                                    if xf < 4 || xf + 5 >= w || yf < 4 || yf + 4 > h {
                                        continue;
                                    }
                                    if !usable(xf, yf) {
                                        continue;
                                    }
                                    let th0 = ths[((yf / block).min(bh - 1)) * bw
                                        + (xf / block).min(bw - 1)];
                                    let (th1, th2) = (th0 * dw1, th0 * dw1 * dw2);
                                    if at(0, xf, yf) > th0 {
                                        let v = along(xf, yf, dir2);
                                        if v > best2.1 {
                                            best2 = (Some((xf, yf)), v);
                                            best3.2 = true;
                                            best4.2 = true;
                                        }
                                    }
                                    if best3.2 {
                                        continue;
                                    }
                                    if at(1, xf, yf) > th1 {
                                        let v = along(xf, yf, dir3);
                                        if v > best3.1 {
                                            best3 = (Some((xf, yf)), v, false);
                                            best4.2 = true;
                                        }
                                    }
                                    if best4.2 {
                                        continue;
                                    }
                                    if at(2, xf, yf) > th2 {
                                        let v = along(xf, yf, dir4);
                                        if v > best4.1 {
                                            best4 = (Some((xf, yf)), v, false);
                                        }
                                    }
                                }
                            }
                            if let Some((x, y)) = best2.0 {
                                out.push(Selected { x, y, kind: 1 });
                            }
                        }
                    }
                    if let (Some((x, y)), _, false) = best3 {
                        out.push(Selected { x, y, kind: 2 });
                    }
                }
            }
            if let (Some((x, y)), _, false) = best4 {
                out.push(Selected { x, y, kind: 4 });
            }
        }
    }
    out
}

/// DSO's point selection (`PixelSelector::makeMaps`) on a gray image (0..255; a multi-channel
/// image sums its channels' squared gradients) with a depth test per pixel: select with cell size
/// `cfg.potential`, re-select once with the cell size that would give about `cfg.count` points
/// where far too many or too few came out, then thin randomly to `cfg.count`.
pub fn select_dso(
    image: &Planes,
    usable: &dyn Fn(usize, usize) -> bool,
    cfg: &PointConfig,
) -> Vec<Selected> {
    let (w, h) = (image.width, image.height);
    if w < 12 || h < 12 {
        return Vec::new();
    }
    let l1 = image.half();
    let l2 = l1.half();
    let (g0, g1, g2) = (
        squared_gradients(image),
        squared_gradients(&l1),
        squared_gradients(&l2),
    );
    let dims = [(w, h), (l1.width, l1.height), (l2.width, l2.height)];
    let (ths, bw) = block_thresholds(&g0, w, h, cfg.block_px.max(1), cfg.gradient_add);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xD50);
    let want = cfg.count.max(1) as f64;
    let mut pot = cfg.potential.max(1);
    let run = |pot: usize, rng: &mut rand_chacha::ChaCha8Rng| {
        select_with_potential(
            ([&g0, &g1, &g2], dims),
            image,
            (&ths, bw),
            usable,
            pot,
            cfg,
            rng,
        )
    };
    let mut points = run(pot, &mut rng);
    let have = points.len().max(1) as f64;
    let quotient = want / have;
    let ideal = ((have * ((pot + 1) * (pot + 1)) as f64 / want).sqrt() - 1.0).max(1.0) as usize;
    if quotient > 1.25 && pot > 1 {
        pot = ideal.min(pot - 1).max(1);
        points = run(pot, &mut rng);
    } else if quotient < 0.25 {
        pot = ideal.max(pot + 1);
        points = run(pot, &mut rng);
    }
    let quotient = want / points.len().max(1) as f64;
    if quotient < 0.95 {
        points.retain(|_| rng.random::<f64>() < quotient);
    }
    points
}

/// The reference points of every level from the selected level-0 pixels, as DSO's coarse tracker
/// builds them (`makeCoarseDepthL0`): inverse depths summed into each coarser pixel, empty pixels
/// next to points filled with their neighbours' mean (diagonal neighbours on levels 0 and 1, the 4
/// direct ones below), then every pixel with a depth and 2 pixels inside the border is a point of
/// its level, its value read from that level's image.
pub fn coarse_points(
    selected: &[(usize, usize, f64)],
    levels: &[Planes],
    samplers: &[Sampler],
) -> Vec<RefPoints> {
    let mut sums: Vec<(usize, usize, Vec<f64>, Vec<f64>)> = Vec::new();
    let (w0, h0) = (levels[0].width, levels[0].height);
    let (mut id, mut wt) = (vec![0.0f64; w0 * h0], vec![0.0f64; w0 * h0]);
    for &(x, y, z) in selected {
        id[y * w0 + x] += 1.0 / z;
        wt[y * w0 + x] += 1.0;
    }
    sums.push((w0, h0, id, wt));
    for l in 1..levels.len() {
        let (pw, _, pid, pwt) = &sums[l - 1];
        let (wl, hl) = (levels[l].width, levels[l].height);
        let (mut id, mut wt) = (vec![0.0; wl * hl], vec![0.0; wl * hl]);
        for y in 0..hl {
            for x in 0..wl {
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let j = (2 * y + dy) * pw + 2 * x + dx;
                    id[y * wl + x] += pid[j];
                    wt[y * wl + x] += pwt[j];
                }
            }
        }
        sums.push((wl, hl, id, wt));
    }
    let mut out = Vec::with_capacity(levels.len());
    for (l, (wl, hl, id, wt)) in sums.iter_mut().enumerate() {
        let (wl, hl) = (*wl, *hl);
        let before = wt.clone();
        let near: &[(isize, isize)] = if l < 2 {
            &[(1, 1), (-1, -1), (-1, 1), (1, -1)]
        } else {
            &[(1, 0), (-1, 0), (0, 1), (0, -1)]
        };
        for y in 1..hl.saturating_sub(1) {
            for x in 1..wl.saturating_sub(1) {
                let i = y * wl + x;
                if before[i] > 0.0 {
                    continue;
                }
                let (mut s, mut n, mut k) = (0.0, 0.0, 0.0);
                for (dx, dy) in near {
                    let j = ((y as isize + dy) as usize) * wl + (x as isize + dx) as usize;
                    if before[j] > 0.0 {
                        s += id[j];
                        n += before[j];
                        k += 1.0;
                    }
                }
                if k > 0.0 {
                    id[i] = s / k;
                    wt[i] = n / k;
                }
            }
        }
        let sampler = &samplers[l];
        let mut pts = RefPoints {
            channels: sampler.channels,
            ..RefPoints::default()
        };
        let mut vals = vec![0.0f32; sampler.channels];
        for y in 2..hl.saturating_sub(2) {
            for x in 2..wl.saturating_sub(2) {
                let i = y * wl + x;
                if wt[i] <= 0.0 {
                    continue;
                }
                let idepth = id[i] / wt[i];
                if !(idepth > 0.0 && idepth.is_finite()) {
                    continue;
                }
                sampler.values_at(x, y, &mut vals);
                pts.u.push(x as f64);
                pts.v.push(y as f64);
                pts.z.push(1.0 / idepth);
                pts.values.extend_from_slice(&vals);
            }
        }
        out.push(pts);
    }
    out
}

/// The reference points of every level of `levels` (the reference gray pyramid, or any image in
/// gray units): DSO's selection on level 0 among pixels with a depth in `(0, max_depth_m]`, the
/// optional depth degradation, then [`coarse_points`].
pub fn select(
    levels: &[Planes],
    samplers: &[Sampler],
    depth: &DepthMap,
    cfg: &PointConfig,
) -> Vec<RefPoints> {
    let (dw, dh) = (depth.width as usize, depth.height as usize);
    let usable = |x: usize, y: usize| {
        x < dw && y < dh && {
            let z = f64::from(depth.data[y * dw + x]);
            z > 0.0 && z <= cfg.max_depth_m
        }
    };
    let chosen = select_dso(&levels[0], &usable, cfg);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0de9);
    let mut pts = Vec::with_capacity(chosen.len());
    for s in chosen {
        if cfg.depth_holes > 0.0 && rng.random::<f64>() < cfg.depth_holes {
            continue;
        }
        let mut z = f64::from(depth.data[s.y * dw + s.x]);
        if cfg.depth_noise > 0.0 {
            z *= 1.0 + cfg.depth_noise * relockit_core::standard_normal(&mut rng);
            if z <= 0.0 {
                continue;
            }
        }
        pts.push((s.x, s.y, z));
    }
    coarse_points(&pts, levels, samplers)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planes(w: usize, h: usize, f: impl Fn(usize, usize) -> f32) -> Planes {
        let mut d = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                d.push(f(x, y));
            }
        }
        Planes::new(1, w, h, d)
    }

    /// The block threshold is the median gradient plus the offset, squared: a block of gradient
    /// 10 everywhere (a ramp) has threshold (10 + 7)^2.
    #[test]
    fn block_thresholds_are_median_plus_offset_squared() {
        let p = planes(64, 64, |x, _| 10.0 * x as f32);
        let g = squared_gradients(&p);
        let (ths, bw) = block_thresholds(&g, 64, 64, 32, 7.0);
        assert_eq!((bw, ths.len()), (2, 4));
        for t in ths {
            assert!((t - 17.0 * 17.0).abs() < 1e-3, "{t}");
        }
    }

    /// A vertical step edge in a flat image: every selected point lies on the edge (where the
    /// gradient exceeds the threshold), one per cell row at most, none where the depth is invalid.
    #[test]
    fn points_lie_on_the_edge_with_valid_depth() {
        let (w, h) = (64, 64);
        let p = planes(w, h, |x, _| if x < 30 { 50.0 } else { 200.0 });
        let cfg = PointConfig {
            count: 10_000,
            ..PointConfig::default()
        };
        let usable = |_x: usize, y: usize| y < 40;
        let sel = select_dso(&p, &usable, &cfg);
        assert!(!sel.is_empty());
        for s in &sel {
            assert!(s.x == 29 || s.x == 30, "{s:?}");
            assert!(s.y < 40 && s.y >= 4, "{s:?}");
            assert_eq!(s.kind, 1, "{s:?}");
        }
        // Cell size 1 after re-selection (10000 wanted): both edge columns of every usable row.
        assert_eq!(sel.len(), 2 * (40 - 4), "{sel:?}");
        // A flat image has no points.
        let flat = planes(w, h, |_, _| 90.0);
        assert!(select_dso(&flat, &|_, _| true, &cfg).is_empty());
    }

    /// Coarse levels: level-0 points at depth 2 and 4 in one 2x2 block give one level-1 point at
    /// the inverse-depth mean (1 / ((1/2 + 1/4) / 2) = 8/3), plus its dilated neighbours.
    #[test]
    fn coarse_points_average_inverse_depth() {
        let p = planes(32, 32, |x, y| (x + y) as f32);
        let levels = p.pyramid(2);
        let samplers: Vec<Sampler> = levels.iter().map(Sampler::new).collect();
        let pts = coarse_points(&[(10, 10, 2.0), (11, 10, 4.0)], &levels, &samplers);
        // Level 0: the two points and the diagonal neighbours filled next to them.
        let l0 = &pts[0];
        let at = |r: &RefPoints, x: f64, y: f64| {
            (0..r.len())
                .find(|&i| r.u[i] == x && r.v[i] == y)
                .map(|i| r.z[i])
        };
        assert_eq!(at(l0, 10.0, 10.0), Some(2.0));
        assert_eq!(at(l0, 11.0, 10.0), Some(4.0));
        assert_eq!(at(l0, 9.0, 9.0), Some(2.0));
        assert_eq!(
            at(l0, 10.0, 11.0),
            Some(4.0),
            "(11, 10) is its diagonal neighbour"
        );
        assert_eq!(
            at(l0, 10.0, 12.0),
            None,
            "no point among its diagonal neighbours"
        );
        let l1 = &pts[1];
        let z = at(l1, 5.0, 5.0).expect("level-1 point");
        assert!((z - 8.0 / 3.0).abs() < 1e-9, "{z}");
        let i = (0..l1.len())
            .find(|&i| (l1.u[i], l1.v[i]) == (5.0, 5.0))
            .expect("(5, 5)");
        assert_eq!(l1.values[i], levels[1].at(0, 5, 5));
    }
}
