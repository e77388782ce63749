//! The losses of GN-Net (von Stumberg et al., RA-L 2020, Sec. III), per pyramid level.
//!
//! With `F_a`, `F_b` the D-channel feature maps of the two images and a match `(u_a, u_b)`:
//!
//! * contrastive: `L_pos = mean |F_a(u_a) - F_b(u_b)|^2` over matches and
//!   `L_neg = mean max(0, M - |F_a(u_a) - F_b(v)|)^2` over non-matches `v`;
//! * Gauss-Newton: from a start `x_s` near `u_b`, with target `f_t = F_a(u_a)`, residual
//!   `r = F_b(x_s) - f_t` (D), Jacobian `J = dF_b/dx` at `x_s` (D x 2, central differences of the
//!   bilinear samples), `H = J^T J + eps I`, `b = J^T r`, one Gauss-Newton step gives
//!   `mu = x_s - H^-1 b`, and the loss is the negative log-likelihood of `u_b` under
//!   `N(mu, H^-1)`: `e = 1/2 (u_b - mu)^T H (u_b - mu) + log(2 pi) - 1/2 log|H|` (paper eq. 8).
//!
//! Positions are sampled bilinearly (`grid_sample_2d`, `align_corners = true`, border padding), so
//! every term is differentiable with respect to the feature maps and hence the network weights.
//! `H^-1` is the closed-form 2x2 inverse.

use burn::prelude::*;

use crate::config::LossConfig;

/// The sample positions of one level, as normalised grids (`x = 2 u / (W - 1) - 1`, likewise y).
pub struct LevelTargets {
    /// `[B, 1, N, 2]`: u_a.
    pub a_pos: Tensor<4>,
    /// `[B, 6, N, 2]`: u_b, x_s, x_s + h e_x, x_s - h e_x, x_s + h e_y, x_s - h e_y.
    pub b_pts: Tensor<4>,
    /// `[B, 1, N, 2]`: u_b - x_s in level pixels.
    pub start_to_true: Tensor<4>,
    /// `[B, 1, N]`: 1 for the Gauss-Newton samples that count, 0 for the masked ones.
    pub gn_mask: Tensor<3>,
    /// `[B, 1, M, 2]`: u_a and v of the non-matches.
    pub a_neg: Tensor<4>,
    pub b_neg: Tensor<4>,
}

/// One level's loss terms (scalars, shape `[1]`).
pub struct LevelLoss {
    pub positive: Tensor<1>,
    pub negative: Tensor<1>,
    pub gn: Tensor<1>,
    /// Mean |mu - u_b| after the Gauss-Newton step, level pixels (the validation proxy).
    pub gn_distance: Tensor<1>,
}

impl LevelLoss {
    /// `contrastive_weight * (L_pos + L_neg) + gn_weight * L_gn`, per the loss mode.
    pub fn total(&self, cfg: &LossConfig) -> Tensor<1> {
        self.total_with(cfg, 1.0)
    }

    /// [`Self::total`] with the Gauss-Newton term weighted by `gn_level_weight` too.
    pub fn total_with(&self, cfg: &LossConfig, gn_level_weight: f32) -> Tensor<1> {
        use crate::config::LossMode;
        let contrastive = (self.positive.clone() + self.negative.clone()) * cfg.contrastive_weight;
        let gn = self.gn.clone() * (cfg.gn_weight * gn_level_weight);
        match cfg.mode {
            LossMode::Both => contrastive + gn,
            LossMode::Contrastive => contrastive,
            LossMode::Gn => gn,
            // The pose term itself is added over all levels at once (`training/step.rs`).
            LossMode::Pose => {
                contrastive + self.gn.clone() * (cfg.pose_gn_weight * gn_level_weight)
            }
        }
    }
}

/// Bilinear samples of `f` (`[B, D, H, W]`, `H, W >= 2`) at `grid` (`[B, K, N, 2]`, data: no
/// gradient flows into it): `[B, D, K, N]`, as `grid_sample_2d` with `align_corners = true` and
/// border padding (the position clamped into the image); the tests compare the two.
///
/// Written as four `select`s of the feature columns at the corners' flat indices, weighted:
/// burn's `grid_sample_2d` is a reference composition of `gather`s whose indices are expanded
/// over every channel (and its backward a `scatter_add` of that size), about a sixth of a
/// training step on the CPU; a `select` shares one index per position across the channels.
pub fn sample(f: Tensor<4>, grid: Tensor<4>) -> Tensor<4> {
    let [b, d, h, w] = f.dims();
    let [gb, k, n, _] = grid.dims();
    assert!(
        gb == b && h >= 2 && w >= 2,
        "grid {:?} for maps {:?}",
        grid.dims(),
        f.dims()
    );
    let grid = grid.detach();
    // Level-pixel coordinates clamped into the image, their top-left corner (at most the
    // second-to-last pixel, so that the bottom-right one exists) and the fractions.
    let coord = |c: usize, size: usize| -> Tensor<4> {
        let max = (size - 1) as f32;
        ((grid.clone().slice(s![.., .., .., c..c + 1]) + 1.0) * (0.5 * max)).clamp(0.0, max)
    };
    let (x, y) = (coord(0, w), coord(1, h));
    let x0 = x.clone().floor().clamp_max((w - 2) as f32);
    let y0 = y.clone().floor().clamp_max((h - 2) as f32);
    let row = |t: Tensor<4>| t.reshape([1, b * k * n]);
    let (fx, fy) = (row(x - x0.clone()), row(y - y0.clone()));
    let (gx, gy) = (fx.clone().neg() + 1.0, fy.clone().neg() + 1.0);
    // Flat index of the top-left corner in `[D, B * H * W]`.
    let batch = Tensor::<1, Int>::arange(0..b as i64, &f.device())
        .mul_scalar((h * w) as i64)
        .reshape([b, 1, 1, 1]);
    let i00 = (batch + y0.int().mul_scalar(w as i64) + x0.int()).reshape([b * k * n]);
    // (One batch item, a training step's part on the CPU, needs no transposition.)
    let columns = if b == 1 {
        f.reshape([d, h * w])
    } else {
        f.swap_dims(0, 1).reshape([d, b * h * w])
    };
    let at = |offset: usize| {
        columns
            .clone()
            .select(1, i00.clone().add_scalar(offset as i64))
    };
    let out = at(0) * (gx.clone() * gy.clone())
        + at(1) * (fx.clone() * gy)
        + at(w) * (gx * fy.clone())
        + at(w + 1) * (fx * fy);
    if b == 1 {
        out.reshape([1, d, k, n])
    } else {
        out.reshape([d, b, k, n]).swap_dims(0, 1)
    }
}

/// Channel-summed product `sum_D x * y` of `[B, D, N]` tensors: `[B, 1, N]`.
fn dot(x: &Tensor<3>, y: &Tensor<3>) -> Tensor<3> {
    (x.clone() * y.clone()).sum_dim(1)
}

/// The loss terms of one level for feature maps `fa`, `fb` (`[B, D, H, W]`).
pub fn level_loss(fa: Tensor<4>, fb: Tensor<4>, t: &LevelTargets, cfg: &LossConfig) -> LevelLoss {
    let [b, d, _, _] = fa.dims();
    let n = t.a_pos.dims()[2];
    let m = t.a_neg.dims()[2];
    let three = |x: Tensor<4>, k: usize| -> Tensor<3> {
        x.slice(s![.., .., k..k + 1, ..]).reshape([b, d, n])
    };

    // Contrastive positives.
    let f_t = sample(fa.clone(), t.a_pos.clone()).reshape([b, d, n]);
    let fb_pts = sample(fb.clone(), t.b_pts.clone());
    let diff = f_t.clone() - three(fb_pts.clone(), 0);
    let positive = dot(&diff, &diff).mean();

    // Contrastive negatives.
    let fa_n = sample(fa, t.a_neg.clone()).reshape([b, d, m]);
    let fb_n = sample(fb, t.b_neg.clone()).reshape([b, d, m]);
    let dn = fa_n - fb_n;
    let dist = (dot(&dn, &dn) + 1e-12).sqrt();
    let negative = (dist.neg() + cfg.margin)
        .clamp_min(0.0)
        .powi_scalar(2)
        .mean();

    // Gauss-Newton step from x_s.
    let h2 = 2.0 * cfg.derivative_step;
    let r = three(fb_pts.clone(), 1) - f_t;
    let jx = (three(fb_pts.clone(), 2) - three(fb_pts.clone(), 3)) / h2;
    let jy = (three(fb_pts.clone(), 4) - three(fb_pts, 5)) / h2;
    let h11 = dot(&jx, &jx) + cfg.gn_eps;
    let h12 = dot(&jx, &jy);
    let h22 = dot(&jy, &jy) + cfg.gn_eps;
    let b1 = dot(&jx, &r);
    let b2 = dot(&jy, &r);
    let det = h11.clone() * h22.clone() - h12.clone().powi_scalar(2);
    // delta = H^-1 b; u_b - mu = (u_b - x_s) + delta.
    let delta_x = (h22.clone() * b1.clone() - h12.clone() * b2.clone()) / det.clone();
    let delta_y = (h11.clone() * b2 - h12.clone() * b1) / det.clone();
    let off = t.start_to_true.clone().reshape([b, n, 2]);
    let ex = off.clone().slice(s![.., .., 0..1]).reshape([b, 1, n]) + delta_x;
    let ey = off.slice(s![.., .., 1..2]).reshape([b, 1, n]) + delta_y;
    let quad = (h11 * ex.clone().powi_scalar(2)
        + h12 * ex.clone() * ey.clone() * 2.0
        + h22 * ey.clone().powi_scalar(2))
        * 0.5;
    // The mean over the samples that count (`gn_mask`; none: 0).
    let mask = t.gn_mask.clone();
    let counted = mask.clone().sum().clamp_min(1.0);
    let e = quad + (2.0 * std::f32::consts::PI).ln() - det.log() * 0.5;
    let gn = (e * mask.clone()).sum() / counted.clone();
    let gn_distance = ((ex.powi_scalar(2) + ey.powi_scalar(2)).sqrt() * mask).sum() / counted;
    let gn_distance = gn_distance.detach();
    LevelLoss {
        positive,
        negative,
        gn,
        gn_distance,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::LossMode;

    use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};

    /// burn's `grid_sample_2d` with [`sample`]'s options (the tests compare the two).
    fn reference_sample(f: Tensor<4>, grid: Tensor<4>) -> Tensor<4> {
        f.grid_sample_2d(
            grid,
            GridSampleOptions::new(InterpolateMode::Bilinear)
                .with_padding_mode(GridSamplePaddingMode::Border)
                .with_align_corners(true),
        )
    }

    /// `sample` equals burn's `grid_sample_2d` (bilinear, border padding, align corners) in value
    /// and in the gradient it passes to the feature map, on two batch items with positions inside,
    /// on the last row and column and outside the image.
    #[test]
    fn sample_matches_burns_grid_sample() {
        let ad = Device::flex().autodiff();
        let (w, h, d, n) = (9, 7, 3, 40);
        let f0: Vec<f32> = [
            texture(d, w, h, &ad),
            texture(d, w, h, &ad).mul_scalar(-0.5),
        ]
        .into_iter()
        .flat_map(|t| t.into_data().try_to_vec::<f32>().expect("f32"))
        .collect();
        let mut g = Vec::new();
        for i in 0..2 * 2 * n {
            // Normalised positions from -1.3 to 1.3 (outside on both sides), with exact edges.
            let v = ((i * 37 % 101) as f32 / 100.0) * 2.6 - 1.3;
            g.push(if i % 11 == 0 { 1.0 } else { v });
        }
        let grid = Tensor::<4>::from_data(TensorData::new(g, [2, 2, n / 2, 2]), &ad);
        let weights = Tensor::<4>::from_data(
            TensorData::new(
                (0..2 * d * n).map(|i| (i as f32 * 0.37).sin()).collect(),
                [2, d, 2, n / 2],
            ),
            &ad,
        );
        let run = |sampler: fn(Tensor<4>, Tensor<4>) -> Tensor<4>| {
            let f = Tensor::<4>::from_data(TensorData::new(f0.clone(), [2, d, h, w]), &ad)
                .require_grad();
            let out = sampler(f.clone(), grid.clone());
            let grads = (out.clone() * weights.clone()).sum().backward();
            let values: Vec<f32> = out.into_data().try_to_vec().expect("f32");
            let grad: Vec<f32> = f
                .grad(&grads)
                .expect("grad")
                .into_data()
                .try_to_vec()
                .expect("f32");
            (values, grad)
        };
        let (ours, theirs) = (run(sample), run(reference_sample));
        for (what, a, b) in [
            ("values", &ours.0, &theirs.0),
            ("gradient", &ours.1, &theirs.1),
        ] {
            assert_eq!(a.len(), b.len(), "{what}");
            for (i, (x, y)) in a.iter().zip(b.iter()).enumerate() {
                assert!((x - y).abs() < 1e-5, "{what} {i}: {x} against {y}");
            }
        }
    }

    fn cfg(eps: f32) -> LossConfig {
        LossConfig {
            gn_eps: eps,
            ..LossConfig::default()
        }
    }

    /// A grid tensor `[1, K, N, 2]` from level-pixel positions on a `w` x `h` map.
    fn grid(rows: &[Vec<[f32; 2]>], w: usize, h: usize, device: &Device) -> Tensor<4> {
        let (k, n) = (rows.len(), rows[0].len());
        let mut v = Vec::with_capacity(k * n * 2);
        for row in rows {
            for p in row {
                v.push(2.0 * p[0] / (w as f32 - 1.0) - 1.0);
                v.push(2.0 * p[1] / (h as f32 - 1.0) - 1.0);
            }
        }
        Tensor::from_data(TensorData::new(v, [1, k, n, 2]), device)
    }

    /// Feature map `[1, D, h, w]` from a function of the pixel (x, y) per channel.
    fn map(
        d: usize,
        w: usize,
        h: usize,
        f: impl Fn(usize, f32, f32) -> f32,
        dev: &Device,
    ) -> Tensor<4> {
        let mut v = Vec::with_capacity(d * w * h);
        for c in 0..d {
            for y in 0..h {
                for x in 0..w {
                    v.push(f(c, x as f32, y as f32));
                }
            }
        }
        Tensor::from_data(TensorData::new(v, [1, d, h, w]), dev)
    }

    /// Targets for one match u_a = u_b (same position in both maps), start x_s, negatives.
    fn targets(
        ua: [f32; 2],
        ub: [f32; 2],
        xs: [f32; 2],
        negs: &[[f32; 2]],
        w: usize,
        h: usize,
        dev: &Device,
    ) -> LevelTargets {
        let s = 1.0;
        let b_rows: Vec<Vec<[f32; 2]>> = [
            ub,
            xs,
            [xs[0] + s, xs[1]],
            [xs[0] - s, xs[1]],
            [xs[0], xs[1] + s],
            [xs[0], xs[1] - s],
        ]
        .iter()
        .map(|p| vec![*p])
        .collect();
        let off = Tensor::from_data(
            TensorData::new(vec![ub[0] - xs[0], ub[1] - xs[1]], [1, 1, 1, 2]),
            dev,
        );
        LevelTargets {
            a_pos: grid(&[vec![ua]], w, h, dev),
            b_pts: grid(&b_rows, w, h, dev),
            start_to_true: off,
            gn_mask: Tensor::ones([1, 1, 1], dev),
            a_neg: grid(&[vec![ua; negs.len()]], w, h, dev),
            b_neg: grid(&[negs.to_vec()], w, h, dev),
        }
    }

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data().try_to_vec::<f32>().expect("f32")[0]
    }

    /// One channel F_b(x, y) = x, F_a = 2 everywhere; match at (2, 2), start at (3, 3).
    /// By hand (eps = 0.01): J = (1, 0), r = F_b(3,3) - 2 = 1, H = diag(1.01, 0.01), b = (1, 0),
    /// delta = (1/1.01, 0), u_b - mu = (-1 + 1/1.01, -1) = (-0.00990099, -1),
    /// quad = 1/2 (1.01 * 0.00990099^2 + 0.01 * 1) = 0.00504950, log|H| = ln 0.0101 = -4.59522,
    /// e = 0.00504950 + ln(2 pi) + 2.29761 = 4.14054.
    /// Negatives at (0, 2) (distance 2 -> 0) and (1.5, 2) (distance 0.5 -> 0.25): L_neg = 0.125.
    #[test]
    fn one_channel_values_match_the_hand_computation() {
        let dev = Device::flex();
        let fa = map(1, 5, 5, |_, _, _| 2.0, &dev);
        let fb = map(1, 5, 5, |_, x, _| x, &dev);
        let t = targets(
            [2.0, 2.0],
            [2.0, 2.0],
            [3.0, 3.0],
            &[[0.0, 2.0], [1.5, 2.0]],
            5,
            5,
            &dev,
        );
        let l = level_loss(fa, fb, &t, &cfg(0.01));
        assert!(scalar(l.positive.clone()).abs() < 1e-6);
        assert!((scalar(l.negative.clone()) - 0.125).abs() < 1e-5);
        assert!(
            (scalar(l.gn.clone()) - 4.14054).abs() < 1e-4,
            "{}",
            scalar(l.gn.clone())
        );
        // |u_b - mu| = sqrt(0.00990099^2 + 1).
        assert!((scalar(l.gn_distance.clone()) - 1.000049).abs() < 1e-4);
    }

    /// Two channels F_b = (x, 2 y), F_a = F_b(2, 2) = (2, 4); start at (3, 3).
    /// J = [[1, 0], [0, 2]], r = (1, 2), H = diag(1.01, 4.01), b = (1, 4),
    /// delta = (0.990099, 0.997506), u_b - mu = (-0.00990099, -0.00249377),
    /// quad = 1/2 (1.01 * 9.80296e-5 + 4.01 * 6.21888e-6) = 6.19740e-5,
    /// log|H| = ln(4.0501) = 1.39874, e = 6.19740e-5 + 1.837877 - 0.69937 = 1.13857.
    #[test]
    fn two_channel_values_match_the_hand_computation() {
        let dev = Device::flex();
        let fa = map(2, 5, 5, |c, _, _| if c == 0 { 2.0 } else { 4.0 }, &dev);
        let fb = map(2, 5, 5, |c, x, y| if c == 0 { x } else { 2.0 * y }, &dev);
        let t = targets(
            [2.0, 2.0],
            [2.0, 2.0],
            [3.0, 3.0],
            &[[2.0, 2.0]],
            5,
            5,
            &dev,
        );
        let l = level_loss(fa, fb, &t, &cfg(0.01));
        assert!(
            (scalar(l.gn.clone()) - 1.13857).abs() < 1e-4,
            "{}",
            scalar(l.gn.clone())
        );
        // The negative coincides with the match: distance 0, loss M^2 = 1.
        assert!((scalar(l.negative) - 1.0).abs() < 1e-5);
        assert!(scalar(l.gn_distance) < 0.011);
    }

    /// A smooth, textured D-channel map (well conditioned everywhere).
    fn texture(d: usize, w: usize, h: usize, dev: &Device) -> Tensor<4> {
        map(
            d,
            w,
            h,
            |c, x, y| {
                let c = c as f32;
                (0.7 * x + 0.3 * c).sin() + (0.5 * y - 0.2 * c * x).cos() * 0.8
            },
            dev,
        )
    }

    fn random_targets(n: usize, w: usize, h: usize, dev: &Device, seed: u64) -> LevelTargets {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut pos = Vec::new();
        let mut b_rows: Vec<Vec<[f32; 2]>> = vec![Vec::new(); 6];
        let mut off = Vec::new();
        let mut negs = Vec::new();
        for _ in 0..n {
            let u = [
                rng.random_range(2.0..w as f32 - 3.0),
                rng.random_range(2.0..h as f32 - 3.0),
            ];
            let xs = [
                u[0] + rng.random_range(-1.5..1.5),
                u[1] + rng.random_range(-1.5..1.5),
            ];
            pos.push(u);
            b_rows[0].push(u);
            for (k, (dx, dy)) in [(0.0, 0.0), (1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)]
                .iter()
                .enumerate()
            {
                b_rows[k + 1].push([xs[0] + dx, xs[1] + dy]);
            }
            off.extend([u[0] - xs[0], u[1] - xs[1]]);
            negs.push([
                rng.random_range(0.0..w as f32 - 1.0),
                rng.random_range(0.0..h as f32 - 1.0),
            ]);
        }
        LevelTargets {
            a_pos: grid(&[pos.clone()], w, h, dev),
            b_pts: grid(&b_rows, w, h, dev),
            start_to_true: Tensor::from_data(TensorData::new(off, [1, 1, n, 2]), dev),
            gn_mask: Tensor::ones([1, 1, n], dev),
            a_neg: grid(&[pos], w, h, dev),
            b_neg: grid(&[negs], w, h, dev),
        }
    }

    #[test]
    fn matching_features_score_better_than_shuffled_ones() {
        let dev = Device::flex();
        let (w, h, d) = (16, 12, 4);
        let fa = texture(d, w, h, &dev);
        let t = random_targets(64, w, h, &dev, 3);
        let c = LossConfig::default();
        let matched = level_loss(fa.clone(), fa.clone(), &t, &c);
        // Shuffle F_b's pixels (a fixed permutation of the flattened positions).
        let flat = fa.clone().reshape([1, d, w * h]);
        let perm: Vec<i64> = (0..(w * h) as i64)
            .map(|i| (i * 37 + 11) % (w * h) as i64)
            .collect();
        let idx = Tensor::<1, Int>::from_data(TensorData::new(perm, [w * h]), &dev);
        let shuffled = flat.select(2, idx).reshape([1, d, h, w]);
        let mixed = level_loss(fa, shuffled, &t, &c);
        for (name, a, b) in [
            ("total", matched.total(&c), mixed.total(&c)),
            ("gn", matched.gn.clone(), mixed.gn.clone()),
            ("positive", matched.positive.clone(), mixed.positive.clone()),
        ] {
            let (a, b) = (scalar(a), scalar(b));
            assert!(a < b, "{name}: matched {a} vs shuffled {b}");
        }
        assert!(scalar(matched.gn_distance) < 0.5 * scalar(mixed.gn_distance));
    }

    /// Autodiff gradients of the total loss with respect to the feature values against central
    /// finite differences, for every loss mode.
    #[test]
    fn gradients_match_finite_differences() {
        let ad = Device::flex().autodiff();
        let plain = Device::flex();
        let (w, h, d) = (8, 7, 3);
        let fa0: Vec<f32> = texture(d, w, h, &plain)
            .into_data()
            .try_to_vec()
            .expect("f32");
        let fb0: Vec<f32> = texture(d, w, h, &plain)
            .mul_scalar(0.9)
            .add_scalar(0.05)
            .into_data()
            .try_to_vec()
            .expect("f32");
        for mode in [LossMode::Both, LossMode::Contrastive, LossMode::Gn] {
            let c = LossConfig {
                mode,
                margin: 1.5,
                ..LossConfig::default()
            };
            let loss_of = |fa: &[f32], fb: &[f32], dev: &Device| {
                let t = random_targets(10, w, h, dev, 5);
                let ta = Tensor::<4>::from_data(TensorData::new(fa.to_vec(), [1, d, h, w]), dev);
                let tb = Tensor::<4>::from_data(TensorData::new(fb.to_vec(), [1, d, h, w]), dev);
                (ta, tb, t)
            };
            let (ta, tb, t) = loss_of(&fa0, &fb0, &ad);
            let (ta, tb) = (ta.require_grad(), tb.require_grad());
            let loss = level_loss(ta.clone(), tb.clone(), &t, &c).total(&c);
            let grads = loss.backward();
            let ga: Vec<f32> = ta
                .grad(&grads)
                .expect("grad a")
                .into_data()
                .try_to_vec()
                .expect("f32");
            let gb: Vec<f32> = tb
                .grad(&grads)
                .expect("grad b")
                .into_data()
                .try_to_vec()
                .expect("f32");
            let eval = |fa: &[f32], fb: &[f32]| {
                let (ta, tb, t) = loss_of(fa, fb, &plain);
                f64::from(scalar(level_loss(ta, tb, &t, &c).total(&c)))
            };
            let step = 1e-2f32;
            let mut worst = 0.0f64;
            let scale = ga.iter().chain(&gb).fold(0.0f32, |m, g| m.max(g.abs())) as f64;
            for i in (0..fa0.len()).step_by(7) {
                for (which, g) in [(0, &ga), (1, &gb)] {
                    let (mut p, mut q) = (fa0.clone(), fb0.clone());
                    let (mut p2, mut q2) = (fa0.clone(), fb0.clone());
                    if which == 0 {
                        p[i] += step;
                        p2[i] -= step;
                    } else {
                        q[i] += step;
                        q2[i] -= step;
                    }
                    let fd = (eval(&p, &q) - eval(&p2, &q2)) / (2.0 * f64::from(step));
                    worst = worst.max((fd - f64::from(g[i])).abs() / scale.max(1e-6));
                }
            }
            assert!(scale > 1e-4, "{mode:?}: gradient vanished");
            assert!(
                worst < 2e-2,
                "{mode:?}: worst relative gradient error {worst}"
            );
        }
    }
}
