//! Training data: image pairs of a split with their pixel correspondences (written by
//! `relockit align-sequences` to `alignment/<ref>__<query>/correspondences/`), turned into batches.
//!
//! A batch is a pure function of `(seed, step)`: the pairs, the matches, the Gauss-Newton starts
//! and the negatives all come from a ChaCha stream numbered by the step, so a resumed run sees
//! exactly the batches an uninterrupted one would.
//!
//! The split's pairs and the readers of their files are `data/split.rs`.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use relockit_core::dataset::Dataset;

use crate::config::{DataConfig, LossConfig};
use crate::loss::LevelTargets;
use crate::{Error, Result};

pub use relockit_core::outputs::alignment::PairKind;

mod split;
pub use split::{PairEntry, PairSet, image_to_chw, load_split, read_image, read_matches};

/// The random stream of training step `step` (and of validation batch `step` with `val`).
pub fn step_rng(seed: u64, step: usize, val: bool) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ if val { 0x5641_4c49_4441_5445 } else { 0 });
    rng.set_stream(step as u64);
    rng
}

/// One level's sample positions on the host (layouts as in [`LevelTargets`]).
#[derive(Clone, Debug, Default)]
pub struct HostLevel {
    pub a_pos: Vec<f32>,
    pub b_pts: Vec<f32>,
    pub start_to_true: Vec<f32>,
    /// `[B, 1, N]`: 1 where the Gauss-Newton sample counts (its target and its start's
    /// derivative stencil inside the map, or masking off), else 0.
    pub gn_mask: Vec<f32>,
    pub a_neg: Vec<f32>,
    pub b_neg: Vec<f32>,
}

/// A batch prepared on the host, ready to be moved to the device.
#[derive(Clone, Debug)]
pub struct HostBatch {
    /// `[B, C, H, W]`, values in [0, 1].
    pub images_a: Vec<f32>,
    pub images_b: Vec<f32>,
    pub shape: [usize; 4],
    pub positives: usize,
    pub negatives: usize,
    pub levels: Vec<HostLevel>,
    /// Indices into the pair set.
    pub pairs: Vec<usize>,
    /// Loss mode `pose`: each pair's points and intrinsics (empty otherwise).
    pub pose: Vec<crate::pose_loss::PosePair>,
}

impl HostBatch {
    pub fn images(&self, device: &Device) -> (Tensor<4>, Tensor<4>) {
        let t = |v: &Vec<f32>| Tensor::from_data(TensorData::new(v.clone(), self.shape), device);
        (t(&self.images_a), t(&self.images_b))
    }

    /// Image `i` of the `2B` (`[C, H, W]`): the first images of the pairs, then the second.
    pub fn image(&self, i: usize) -> &[f32] {
        let [b, c, h, w] = self.shape;
        let (all, k) = if i < b {
            (&self.images_a, i)
        } else {
            (&self.images_b, i - b)
        };
        &all[k * c * h * w..(k + 1) * c * h * w]
    }

    /// The batch of pairs `pairs` (a range of this batch's pairs), in the same layouts.
    pub fn slice(&self, pairs: std::ops::Range<usize>) -> HostBatch {
        let b = self.shape[0];
        let cut = |v: &Vec<f32>| {
            let per = v.len() / b;
            v[pairs.start * per..pairs.end * per].to_vec()
        };
        HostBatch {
            images_a: cut(&self.images_a),
            images_b: cut(&self.images_b),
            shape: [pairs.len(), self.shape[1], self.shape[2], self.shape[3]],
            positives: self.positives,
            negatives: self.negatives,
            levels: self
                .levels
                .iter()
                .map(|l| HostLevel {
                    a_pos: cut(&l.a_pos),
                    b_pts: cut(&l.b_pts),
                    start_to_true: cut(&l.start_to_true),
                    gn_mask: cut(&l.gn_mask),
                    a_neg: cut(&l.a_neg),
                    b_neg: cut(&l.b_neg),
                })
                .collect(),
            pose: if self.pose.is_empty() {
                Vec::new()
            } else {
                self.pose[pairs.clone()].to_vec()
            },
            pairs: self.pairs[pairs].to_vec(),
        }
    }

    pub fn targets(&self, level: usize, device: &Device) -> LevelTargets {
        let (b, n, m) = (self.shape[0], self.positives, self.negatives);
        let l = &self.levels[level];
        let t = |v: &Vec<f32>, k: usize, c: usize| {
            Tensor::from_data(TensorData::new(v.clone(), [b, k, c, 2]), device)
        };
        LevelTargets {
            a_pos: t(&l.a_pos, 1, n),
            b_pts: t(&l.b_pts, 6, n),
            start_to_true: t(&l.start_to_true, 1, n),
            gn_mask: Tensor::from_data(TensorData::new(l.gn_mask.clone(), [b, 1, n]), device),
            a_neg: t(&l.a_neg, 1, m),
            b_neg: t(&l.b_neg, 1, m),
        }
    }
}

/// Whether a Gauss-Newton sample's target `u_b` and its start `x_s` with the derivative stencil
/// (`x_s +- step` along both axes) lie inside a `w x h` level map (pixel centres `0..=w - 1`):
/// outside, `sample` clamps the positions into the map and J is wrong.
pub fn gn_sample_inside(ub: (f32, f32), xs: (f32, f32), step: f32, (w, h): (f32, f32)) -> bool {
    let inside = |(x, y): (f32, f32), margin: f32| {
        x >= margin && y >= margin && x <= w - 1.0 - margin && y <= h - 1.0 - margin
    };
    inside(ub, 0.0) && inside(xs, step)
}

/// Level-`l` pixel position of a level-0 one (pixel centres at integers).
fn to_level(u: f32, level: usize) -> f32 {
    (u + 0.5) / (1u32 << level) as f32 - 0.5
}

/// Everything a batch needs to know about the data and the loss.
#[derive(Clone, Debug)]
pub struct BatchSpec {
    pub data: DataConfig,
    pub loss: LossConfig,
    pub levels: usize,
    pub channels: usize,
    /// The Gauss-Newton start radius of each level, level pixels ([`start_radii`]).
    pub gn_radius: Vec<f32>,
}

impl BatchSpec {
    /// The spec of a run: `gn_radius` resolved by [`start_radii`] (`offsets`: the training
    /// pairs' start offsets, level-0 pixels).
    pub fn new(
        data: &DataConfig,
        loss: &LossConfig,
        levels: usize,
        channels: usize,
        offsets: &[f32],
    ) -> BatchSpec {
        BatchSpec {
            data: data.clone(),
            loss: loss.clone(),
            levels,
            channels,
            gn_radius: start_radii(loss, levels, offsets),
        }
    }

    /// The Gauss-Newton start radius of level `l`.
    pub fn gn_radius(&self, l: usize) -> f32 {
        self.gn_radius
            .get(l)
            .or(self.gn_radius.last())
            .copied()
            .unwrap_or(1.0)
    }
}

/// Each level's Gauss-Newton start radius, level pixels: `loss.gn_start_radius`, or with
/// `loss.gn_start_percentile > 0` that percentile of the training pairs' start offsets
/// (`offsets`, level-0 pixels) on each level (`/ 2^l`), at least `gn_start_radius[l]` and at most
/// `gn_start_cap_px`. The benchmark starts every pair from identity, so a point's start offset in
/// the query image is `|u_b - u_a|` of its correspondence: the loss then trains each level from
/// starts as far as the tracker's own.
pub fn start_radii(loss: &LossConfig, levels: usize, offsets: &[f32]) -> Vec<f32> {
    let q = if loss.gn_start_percentile > 0.0 && !offsets.is_empty() {
        let mut o: Vec<f32> = offsets.iter().copied().filter(|v| v.is_finite()).collect();
        o.sort_by(f32::total_cmp);
        let k = ((loss.gn_start_percentile / 100.0) * (o.len() - 1) as f32).round() as usize;
        o.get(k.min(o.len().saturating_sub(1))).copied()
    } else {
        None
    };
    (0..levels)
        .map(|l| {
            let given = loss
                .gn_start_radius
                .get(l)
                .or(loss.gn_start_radius.last())
                .copied()
                .unwrap_or(1.0);
            match q {
                Some(q) => (q / (1u32 << l) as f32).clamp(given, loss.gn_start_cap_px.max(given)),
                None => given,
            }
        })
        .collect()
}

/// The start offsets `|u_b - u_a|` (level-0 pixels) of up to `max_pairs` inter-sequence pairs of
/// `set` spread over it, up to 256 correspondences each: what a start from identity asks of a
/// point.
pub fn start_offsets(set: &PairSet, max_pairs: usize) -> Result<Vec<f32>> {
    let n = set.inter.len();
    let k = n.min(max_pairs);
    let mut out = Vec::new();
    for i in 0..k {
        let e = &set.entries[set.inter[i * n / k]];
        let rows = relockit_core::npy::read_npy_f32::<4>(&e.file)?;
        let stride = rows.len().div_ceil(256).max(1);
        out.extend(
            rows.iter()
                .step_by(stride)
                .map(|r| (r[2] - r[0]).hypot(r[3] - r[1])),
        );
    }
    Ok(out)
}

/// Builds the batch of `pairs` (indices into `set`), drawing matches, starts and negatives from
/// `rng`. Which image of a pair is `a` is drawn too, so the network sees both directions.
pub fn make_batch(
    ds: &Dataset,
    set: &PairSet,
    pairs: &[usize],
    spec: &BatchSpec,
    rng: &mut ChaCha8Rng,
) -> Result<HostBatch> {
    let (n, m) = (spec.data.positives, spec.data.negatives);
    let mut images_a = Vec::new();
    let mut images_b = Vec::new();
    let mut size: Option<(u32, u32)> = None;
    let mut levels = vec![HostLevel::default(); spec.levels];
    let mut pose = Vec::new();
    for &pi in pairs {
        let e = &set.entries[pi];
        let (ia, wa, ha) = read_image(ds, &e.a, spec.channels)?;
        let (ib, wb, hb) = read_image(ds, &e.b, spec.channels)?;
        if (wa, ha) != (wb, hb) {
            return Err(Error::Data(format!(
                "pair {:?} / {:?}: images of {wa}x{ha} and {wb}x{hb} (all cameras must have one image size)",
                e.a, e.b
            )));
        }
        let mut rows = read_matches(&e.file, wa, ha)?;
        let (mut ia, mut ib) = (ia, ib);
        let (mut id_a, mut id_b) = (&e.a, &e.b);
        if rng.random_bool(0.5) {
            for r in &mut rows {
                *r = [r[2], r[3], r[0], r[1]];
            }
            std::mem::swap(&mut ia, &mut ib);
            std::mem::swap(&mut id_a, &mut id_b);
        }
        let crop = spec.data.crop;
        let (ia, ib, rows, w, h, origins) = if crop > 0 && (crop < wa || crop < ha) {
            if crop > wa || crop > ha {
                return Err(Error::Data(format!(
                    "data.crop = {crop} is larger than the {wa}x{ha} images of {}",
                    e.file.display()
                )));
            }
            let (ca, cb, rows, oa, ob) =
                crop_pair(&ia, &ib, spec.channels, (wa, ha), &rows, crop, rng);
            (ca, cb, rows, crop, crop, (oa, ob))
        } else {
            (ia, ib, rows, wa, ha, ((0, 0), (0, 0)))
        };
        if spec.loss.mode == crate::config::LossMode::Pose {
            pose.push(pose_pair(
                ds,
                (id_a, id_b),
                &rows,
                origins,
                (w, h),
                spec.loss.pose_points,
                rng,
            )?);
        }
        let (w0, h0) = *size.get_or_insert((w, h));
        if (w, h) != (w0, h0) {
            return Err(Error::Data(format!(
                "pair {:?} / {:?}: images of {w}x{h} in a batch of {w0}x{h0} images \
                 (all cameras must have one image size, or set data.crop)",
                e.a, e.b
            )));
        }
        crate::model::check_input_size(w, h, spec.levels).map_err(Error::Data)?;
        images_a.extend(ia);
        images_b.extend(ib);
        let chosen: Vec<[f32; 4]> = (0..n)
            .map(|_| rows[rng.random_range(0..rows.len())])
            .collect();
        for (l, out) in levels.iter_mut().enumerate() {
            let (wl, hl) = ((w >> l) as f32, (h >> l) as f32);
            let norm = |x: f32, y: f32| [2.0 * x / (wl - 1.0) - 1.0, 2.0 * y / (hl - 1.0) - 1.0];
            let radius = spec.gn_radius(l);
            let step = spec.loss.derivative_step;

            let mut b_rows: [Vec<f32>; 6] = Default::default();
            let mut level_b = Vec::with_capacity(n);
            for r in &chosen {
                let (ua, va) = (to_level(r[0], l), to_level(r[1], l));
                let (ub, vb) = (to_level(r[2], l), to_level(r[3], l));
                level_b.push((ua, va, ub, vb));
                out.a_pos.extend(norm(ua, va));
                // x_s uniform in the disc of `radius` around u_b.
                let rad = radius * rng.random::<f32>().sqrt();
                let ang = rng.random::<f32>() * std::f32::consts::TAU;
                let (xs, ys) = (ub + rad * ang.cos(), vb + rad * ang.sin());
                out.start_to_true.extend([ub - xs, vb - ys]);
                let counts = !spec.loss.gn_mask_border
                    || gn_sample_inside((ub, vb), (xs, ys), step, (wl, hl));
                out.gn_mask.push(if counts { 1.0 } else { 0.0 });
                let pts = [
                    (ub, vb),
                    (xs, ys),
                    (xs + step, ys),
                    (xs - step, ys),
                    (xs, ys + step),
                    (xs, ys - step),
                ];
                for (k, (x, y)) in pts.into_iter().enumerate() {
                    b_rows[k].extend(norm(x, y));
                }
            }
            for row in &b_rows {
                out.b_pts.extend(row);
            }
            // Non-matches: u_a of a random match, v uniform over image b, away from the true u_b.
            for _ in 0..m {
                let (ua, va, ub, vb) = level_b[rng.random_range(0..level_b.len())];
                let mut v = (0.0, 0.0);
                for _ in 0..16 {
                    v = (
                        rng.random::<f32>() * (wl - 1.0),
                        rng.random::<f32>() * (hl - 1.0),
                    );
                    if (v.0 - ub).hypot(v.1 - vb) >= spec.loss.negative_min_distance {
                        break;
                    }
                }
                out.a_neg.extend(norm(ua, va));
                out.b_neg.extend(norm(v.0, v.1));
            }
        }
    }
    let (w, h) = size.ok_or_else(|| Error::Data("an empty batch".into()))?;
    Ok(HostBatch {
        images_a,
        images_b,
        shape: [pairs.len(), spec.channels, h as usize, w as usize],
        positives: n,
        negatives: m,
        levels,
        pairs: pairs.to_vec(),
        pose,
    })
}

/// The pose loss's points of a pair (`ids`: image a's and b's, after the draw of the direction):
/// up to `n` correspondences (`rows`, in the batch's pixels, `origins` the crop windows' corners)
/// where image a's depth is smooth, with a's depth, and both cameras' intrinsics shifted by the
/// windows. Fewer than 6 such points: none (the pair adds no pose term).
fn pose_pair(
    ds: &Dataset,
    ids: (&(String, usize, String), &(String, usize, String)),
    rows: &[[f32; 4]],
    origins: ((u32, u32), (u32, u32)),
    size: (u32, u32),
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Result<crate::pose_loss::PosePair> {
    let (a, b) = ids;
    let depth = ds.depth(&a.0, &a.2, a.1)?;
    // The batch's images: the crop windows (same size as the batch), or the whole images.
    let (w, h) = size;
    let k = |cam: &str, (ox, oy): (u32, u32)| -> Result<relockit_core::camera::PinholeCamera> {
        let c = ds.camera(cam)?.intrinsics;
        Ok(relockit_core::camera::PinholeCamera {
            width: w,
            height: h,
            cx: c.cx - f64::from(ox),
            cy: c.cy - f64::from(oy),
            ..c
        })
    };
    let (ka, kb) = (k(&a.2, origins.0)?, k(&b.2, origins.1)?);
    let mut points = Vec::with_capacity(n);
    if !rows.is_empty() {
        for _ in 0..4 * n {
            if points.len() == n {
                break;
            }
            let r = rows[rng.random_range(0..rows.len())];
            let (u, v) = (
                f64::from(r[0]) + f64::from(origins.0.0),
                f64::from(r[1]) + f64::from(origins.0.1),
            );
            // Not across a depth edge: the four neighbours within 5 %.
            if let Some(z) = depth.bilinear(u, v, 0.05) {
                points.push([
                    f64::from(r[0]),
                    f64::from(r[1]),
                    z,
                    f64::from(r[2]),
                    f64::from(r[3]),
                ]);
            }
        }
    }
    if points.len() < 6 {
        points.clear();
    }
    Ok(crate::pose_loss::PosePair { ka, kb, points })
}

/// Both images' crop windows, the matches inside both (window pixels) and the windows' corners.
type CroppedPair = (Vec<f32>, Vec<f32>, Vec<[f32; 4]>, (u32, u32), (u32, u32));

/// `crop` x `crop` windows of both images around a random match (jittered by up to a quarter of
/// the window, clamped to the image), the matches inside both windows in window pixels, and the
/// windows' top-left corners.
fn crop_pair(
    a: &[f32],
    b: &[f32],
    channels: usize,
    (w, h): (u32, u32),
    rows: &[[f32; 4]],
    crop: u32,
    rng: &mut ChaCha8Rng,
) -> CroppedPair {
    let anchor = rows[rng.random_range(0..rows.len())];
    let jitter = crop as f32 / 4.0;
    let origin = |u: f32, v: f32, rng: &mut ChaCha8Rng| {
        let x = (u + rng.random_range(-jitter..=jitter) - crop as f32 / 2.0).round();
        let y = (v + rng.random_range(-jitter..=jitter) - crop as f32 / 2.0).round();
        (
            x.clamp(0.0, (w - crop) as f32) as u32,
            y.clamp(0.0, (h - crop) as f32) as u32,
        )
    };
    let oa = origin(anchor[0], anchor[1], rng);
    let ob = origin(anchor[2], anchor[3], rng);
    let cut = |img: &[f32], (x0, y0): (u32, u32)| {
        let (w, h, c) = (w as usize, h as usize, crop as usize);
        let mut out = Vec::with_capacity(channels * c * c);
        for ch in 0..channels {
            for y in y0 as usize..y0 as usize + c {
                let row = ch * w * h + y * w + x0 as usize;
                out.extend_from_slice(&img[row..row + c]);
            }
        }
        out
    };
    let inside = |u: f32, v: f32, (x0, y0): (u32, u32)| {
        let (u, v) = (u - x0 as f32, v - y0 as f32);
        let hi = crop as f32 - 0.5;
        (u >= -0.5 && v >= -0.5 && u <= hi && v <= hi).then_some((u, v))
    };
    let kept: Vec<[f32; 4]> = rows
        .iter()
        .filter_map(|r| {
            let (ua, va) = inside(r[0], r[1], oa)?;
            let (ub, vb) = inside(r[2], r[3], ob)?;
            Some([ua, va, ub, vb])
        })
        .collect();
    (cut(a, oa), cut(b, ob), kept, oa, ob)
}

/// The pairs of training step `step`: intra pairs with probability `intra_fraction` (when there
/// are any), inter pairs otherwise.
pub fn choose_pairs(set: &PairSet, cfg: &DataConfig, rng: &mut ChaCha8Rng) -> Vec<usize> {
    (0..cfg.batch_pairs)
        .map(|_| {
            let intra = !set.intra.is_empty()
                && (set.inter.is_empty() || rng.random::<f32>() < cfg.intra_fraction);
            let pool = if intra { &set.intra } else { &set.inter };
            pool[rng.random_range(0..pool.len())]
        })
        .collect()
}

/// The training batch of `step`.
pub fn training_batch(
    ds: &Dataset,
    set: &PairSet,
    spec: &BatchSpec,
    seed: u64,
    step: usize,
) -> Result<HostBatch> {
    let mut rng = step_rng(seed, step, false);
    let pairs = choose_pairs(set, &spec.data, &mut rng);
    make_batch(ds, set, &pairs, spec, &mut rng)
}

/// The fixed validation batches: `val_pairs` inter pairs (all if fewer), spread evenly over the
/// split, in batches of `batch_pairs`.
pub fn validation_batches(
    ds: &Dataset,
    set: &PairSet,
    spec: &BatchSpec,
    seed: u64,
) -> Result<Vec<HostBatch>> {
    let pool = if set.inter.is_empty() {
        &set.intra
    } else {
        &set.inter
    };
    let k = spec.data.val_pairs.min(pool.len()).max(1);
    let picked: Vec<usize> = (0..k).map(|i| pool[i * pool.len() / k]).collect();
    picked
        .chunks(spec.data.batch_pairs)
        .enumerate()
        .map(|(i, chunk)| make_batch(ds, set, chunk, spec, &mut step_rng(seed, i, true)))
        .collect()
}

/// Produces the training batches of steps `start..end` on a thread of its own, `prefetch` ahead,
/// so that reading and decoding images overlaps the optimizer step.
pub fn spawn_loader(
    ds: Dataset,
    set: PairSet,
    spec: BatchSpec,
    seed: u64,
    start: usize,
    end: usize,
) -> std::sync::mpsc::Receiver<Result<HostBatch>> {
    let (tx, rx) = std::sync::mpsc::sync_channel(spec.data.prefetch.max(1));
    std::thread::spawn(move || {
        for step in start..end {
            let batch = training_batch(&ds, &set, &spec, seed, step);
            let failed = batch.is_err();
            if tx.send(batch).is_err() || failed {
                break;
            }
        }
    });
    rx
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Crops keep exactly the matches inside both windows, shifted by the windows' origins.
    #[test]
    fn border_samples_are_masked() {
        let size = (16.0, 16.0);
        // Well inside.
        assert!(gn_sample_inside((8.0, 8.0), (9.5, 7.0), 1.0, size));
        // The start's stencil reaches x = -0.5: clamped, masked.
        assert!(!gn_sample_inside((2.0, 8.0), (0.5, 8.0), 1.0, size));
        // Exactly one step from the border: the stencil ends on the first pixel centre.
        assert!(gn_sample_inside((2.0, 8.0), (1.0, 8.0), 1.0, size));
        // The stencil past the last pixel centre (15) in y.
        assert!(!gn_sample_inside((8.0, 14.0), (8.0, 14.5), 1.0, size));
        // The target itself outside.
        assert!(!gn_sample_inside((-0.3, 8.0), (3.0, 8.0), 1.0, size));
    }

    /// Start radii from the offsets' percentile, halved per level, between the given radius and
    /// the cap; without a percentile the given radii.
    #[test]
    fn start_radii_follow_the_offsets() {
        let offsets: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        let mut loss = LossConfig {
            gn_start_radius: vec![2.0, 2.0, 3.0, 3.0],
            ..LossConfig::default()
        };
        assert_eq!(start_radii(&loss, 4, &offsets), vec![2.0, 2.0, 3.0, 3.0]);
        loss.gn_start_percentile = 40.0;
        loss.gn_start_cap_px = 16.0;
        // 40 px at level 0: 40, 20, 10, 5 -> capped at 16, then 16, 10, 5.
        assert_eq!(start_radii(&loss, 4, &offsets), vec![16.0, 16.0, 10.0, 5.0]);
        loss.gn_start_percentile = 4.0;
        // 4 px: 4, 2, 1, 0.5 -> at least the given radii.
        assert_eq!(start_radii(&loss, 4, &offsets), vec![4.0, 2.0, 3.0, 3.0]);
    }

    #[test]
    fn crops_shift_matches_with_their_windows() {
        let (w, h, crop) = (40u32, 30u32, 16u32);
        let img: Vec<f32> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x + 1000 * y) as f32))
            .collect();
        let rows: Vec<[f32; 4]> = (0..200)
            .map(|i| {
                let (u, v) = ((i % 35) as f32, (i / 7 % 28) as f32);
                [u, v, (u + 3.0).min(39.0), (v + 1.0).min(29.0)]
            })
            .collect();
        let mut rng = step_rng(1, 0, false);
        for _ in 0..20 {
            let (ca, cb, kept, _, _) = crop_pair(&img, &img, 1, (w, h), &rows, crop, &mut rng);
            assert_eq!((ca.len(), cb.len()), (256, 256));
            assert!(!kept.is_empty());
            let origin = |c: &[f32]| ((c[0] as u32 % 1000) as f32, (c[0] as u32 / 1000) as f32);
            let (oa, ob) = (origin(&ca), origin(&cb));
            let expected: Vec<[f32; 4]> = rows
                .iter()
                .map(|r| [r[0] - oa.0, r[1] - oa.1, r[2] - ob.0, r[3] - ob.1])
                .filter(|r| r.iter().all(|v| *v >= -0.5 && *v <= crop as f32 - 0.5))
                .collect();
            assert_eq!(kept, expected);
        }
    }
}
