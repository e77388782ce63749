//! One training step's arithmetic: the forward pass and the per-level losses, the gradients (burn's
//! autodiff or relockit's own CPU pass, `cpu_backward.rs`, in parts for large batches), validation.

use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::config::TrainConfig;
use crate::cpu_backward::{LevelMap, NetGrad, Tape, TrainNet};
use crate::data::HostBatch;
use crate::loss::level_loss;
use crate::model::UNet;
/// The loss terms of one forward pass, summed over levels with the level weights.
pub struct Terms {
    /// What the backward pass differentiates: with loss mode `pose`, the pose term enters as
    /// `sum(F * dL/dF)` of its host-computed gradient, so its value is not the loss's (see
    /// [`Terms::total_value`]).
    pub total: Tensor<1>,
    pub positive: f64,
    pub negative: f64,
    pub gn: f64,
    /// Mean over levels of mean |mu - u_b|, level pixels.
    pub gn_distance: f64,
    /// Loss mode `pose`: the pose loss (mean over pairs), and the points' mean reprojection error
    /// after the last step, level-0 pixels.
    pub pose: f64,
    pub pose_error_px: f64,
    /// The loss's value minus `total`'s.
    value_offset: f64,
}

impl Terms {
    /// The loss's value.
    pub fn total_value(&self) -> f64 {
        value(self.total.clone().detach()) + self.value_offset
    }
}

/// The pose loss of a batch (`pose_loss.rs`) on its level maps, and its gradient in the maps'
/// layout (`[2B, D, H, W]` per level), already weighted by `pose_weight` and the pair mean.
struct PoseTerms {
    loss: f64,
    error_px: f64,
    grads: Vec<Vec<f32>>,
    /// `sum(F * grad)` over all levels: the value the surrogate adds to `total`.
    surrogate: f64,
}

fn pose_terms(pyramid: &[Tensor<4>], batch: &HostBatch, cfg: &TrainConfig) -> PoseTerms {
    use crate::pose_loss::{Map, PoseSettings, pose_loss};
    use rayon::prelude::*;
    let b = batch.shape[0];
    let host: Vec<(Vec<f32>, [usize; 4])> = pyramid
        .iter()
        .map(|f| {
            let v = f
                .clone()
                .detach()
                .into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("f32 level maps");
            (v, f.dims())
        })
        .collect();
    let l = &cfg.loss;
    let settings = PoseSettings {
        iterations: l.pose_iterations,
        lambda: l.pose_lambda.into(),
        huber: l.pose_huber.into(),
        scale_px: l.pose_scale_px.into(),
        level_weights: l.pose_level_weights.clone(),
        step: l.derivative_step.into(),
    };
    let maps = |img: usize| -> Vec<Map<'_>> {
        host.iter()
            .map(|(v, [_, d, h, w])| {
                let n = d * h * w;
                Map {
                    d: *d,
                    h: *h,
                    w: *w,
                    values: &v[img * n..(img + 1) * n],
                }
            })
            .collect()
    };
    let per: Vec<crate::pose_loss::PoseLoss> = (0..b)
        .into_par_iter()
        .map(|k| pose_loss(&maps(k), &maps(b + k), &batch.pose[k], &settings))
        .collect();
    let wt = f64::from(l.pose_weight) / b as f64;
    let mut surrogate = 0.0;
    let grads = host
        .iter()
        .enumerate()
        .map(|(lv, (v, [_, d, h, w]))| {
            let n = d * h * w;
            let mut g = vec![0.0f32; v.len()];
            for (k, p) in per.iter().enumerate() {
                for (slot, src) in [(k, &p.grad_a[lv]), (b + k, &p.grad_b[lv])] {
                    for (o, s) in g[slot * n..(slot + 1) * n].iter_mut().zip(src) {
                        *o = (f64::from(*s) * wt) as f32;
                    }
                }
            }
            surrogate += v
                .iter()
                .zip(&g)
                .map(|(x, y)| f64::from(*x) * f64::from(*y))
                .sum::<f64>();
            g
        })
        .collect();
    let with_points: Vec<&crate::pose_loss::PoseLoss> = per
        .iter()
        .zip(&batch.pose)
        .filter(|(_, p)| !p.points.is_empty())
        .map(|(r, _)| r)
        .collect();
    let m = with_points.len().max(1) as f64;
    PoseTerms {
        loss: per.iter().map(|p| p.loss).sum::<f64>() / b.max(1) as f64,
        error_px: with_points.iter().map(|p| p.final_error_px).sum::<f64>() / m,
        grads,
        surrogate,
    }
}

fn value(t: Tensor<1>) -> f64 {
    t.into_data()
        .try_to_vec::<f32>()
        .ok()
        .and_then(|v| v.first().copied())
        .map_or(f64::NAN, f64::from)
}

/// Forward pass of both images of every pair (one network call) and the loss of every level.
pub fn forward(model: &UNet, batch: &HostBatch, cfg: &TrainConfig, device: &Device) -> Terms {
    if crate::model::cpu_training(device)
        && let Some(net) = model.cpu_net()
    {
        // The images on the rayon pool through the CPU inference path (as a training step's).
        use rayon::prelude::*;
        let [b, c, h, w] = batch.shape;
        let maps: Vec<_> = (0..2 * b)
            .into_par_iter()
            .map(|i| net.forward(batch.image(i), c, h, w))
            .collect();
        let pyramid = (0..maps.first().map_or(0, Vec::len))
            .map(|l| {
                let (d, wl, hl, _) = maps[0][l];
                let values = maps.iter().flat_map(|m| m[l].3.iter().copied()).collect();
                Tensor::<4>::from_data(TensorData::new(values, [2 * b, d, hl, wl]), device)
            })
            .collect();
        return pyramid_loss(pyramid, batch, cfg, device);
    }
    burn_forward(model, batch, cfg, device)
}

/// [`forward`] through burn's forward pass (on an autodiff device: differentiable).
fn burn_forward(model: &UNet, batch: &HostBatch, cfg: &TrainConfig, device: &Device) -> Terms {
    let (ia, ib) = batch.images(device);
    let pyramid = model.forward(Tensor::cat(vec![ia, ib], 0));
    pyramid_loss(pyramid, batch, cfg, device)
}

/// The loss of every level of `pyramid` (`pyramid[l]`: `[2B, D, H_l, W_l]`, the batch's first
/// images then its second images).
fn pyramid_loss(
    pyramid: Vec<Tensor<4>>,
    batch: &HostBatch,
    cfg: &TrainConfig,
    device: &Device,
) -> Terms {
    let b = batch.shape[0];
    let mut total: Option<Tensor<1>> = None;
    let (mut pos, mut neg, mut gn, mut dist) = (0.0, 0.0, 0.0, 0.0);
    let levels = pyramid.len();
    let pyramid: Vec<Tensor<4>> = pyramid
        .into_iter()
        .map(|f| {
            if cfg.model.normalize {
                crate::model::l2_normalize(f)
            } else {
                f
            }
        })
        .collect();
    let pose = (cfg.loss.mode == crate::config::LossMode::Pose && batch.pose.len() == b)
        .then(|| pose_terms(&pyramid, batch, cfg));
    for (l, f) in pyramid.into_iter().enumerate() {
        // The pose term's gradient enters through `sum(F * dL/dF)`.
        let surrogate = pose.as_ref().map(|p| {
            let g = Tensor::<4>::from_data(TensorData::new(p.grads[l].clone(), f.dims()), device);
            (f.clone() * g).sum()
        });
        let fa = f.clone().slice(s![0..b, .., .., ..]);
        let fb = f.slice(s![b..2 * b, .., .., ..]);
        let t = batch.targets(l, device);
        let terms = level_loss(fa, fb, &t, &cfg.loss);
        let w = cfg.level_weight(l);
        let mut level_total = terms.total_with(&cfg.loss, cfg.gn_level_weight(l)) * w;
        if let Some(sg) = surrogate {
            level_total = level_total + sg;
        }
        total = Some(match total {
            Some(acc) => acc + level_total,
            None => level_total,
        });
        pos += value(terms.positive.detach());
        neg += value(terms.negative.detach());
        gn += value(terms.gn.detach());
        dist += value(terms.gn_distance);
    }
    let n = levels.max(1) as f64;
    Terms {
        total: total.unwrap_or_else(|| Tensor::zeros([1], device)),
        positive: pos / n,
        negative: neg / n,
        gn: gn / n,
        gn_distance: dist / n,
        pose: pose.as_ref().map_or(0.0, |p| p.loss),
        pose_error_px: pose.as_ref().map_or(0.0, |p| p.error_px),
        value_offset: pose.as_ref().map_or(0.0, |p| {
            f64::from(cfg.loss.pose_weight) * p.loss - p.surrogate
        }),
    }
}

/// The loss terms' values of a step (the total's tensor consumed by the backward pass).
#[derive(Clone, Copy, Debug, Default)]
pub struct StepTerms {
    pub total: f64,
    pub positive: f64,
    pub negative: f64,
    pub gn: f64,
    pub gn_distance: f64,
    pub pose: f64,
    pub pose_error_px: f64,
}

impl StepTerms {
    /// The values of `terms`, whose total (consumed by the backward pass) was `total`.
    fn of(terms: &Terms, total: f64) -> StepTerms {
        StepTerms {
            total,
            positive: terms.positive,
            negative: terms.negative,
            gn: terms.gn,
            gn_distance: terms.gn_distance,
            pose: terms.pose,
            pose_error_px: terms.pose_error_px,
        }
    }

    /// Adds `w` times `other`.
    fn add_scaled(&mut self, w: f64, other: &StepTerms) {
        self.total += w * other.total;
        self.positive += w * other.positive;
        self.negative += w * other.negative;
        self.gn += w * other.gn;
        self.gn_distance += w * other.gn_distance;
        self.pose += w * other.pose;
        self.pose_error_px += w * other.pose_error_px;
    }
}

/// One training step's gradients and loss terms. On the CPU each pair of the batch is a part of
/// its own, and the parts run forward and backward at once on the rayon pool (a step's burn ops
/// are mostly single-threaded); every term is a mean over the batch's pairs, so part `k`'s loss is
/// weighted by its share of the pairs and the parts' gradients, summed in part order, are the
/// whole batch's (up to rounding, and the same on every machine). On other devices: one part.
pub fn gradients(
    model: &UNet,
    batch: &HostBatch,
    cfg: &TrainConfig,
    device: &Device,
) -> (GradientsParams, StepTerms) {
    let b = batch.shape[0];
    if crate::model::cpu_training(device)
        && let Some(net) = model.cpu_net()
    {
        return gradients_on_cpu(model, &TrainNet::new(net), batch, cfg, device);
    }
    if device.clone().inner() == Device::flex() && b > 1 {
        let parts: Vec<HostBatch> = (0..b).map(|k| batch.slice(k..k + 1)).collect();
        gradients_of_parts(model, &parts, cfg, device, true)
    } else {
        gradients_of_parts(model, std::slice::from_ref(batch), cfg, device, false)
    }
}

/// [`gradients`] with the network's forward and backward passes outside burn
/// (`cpu_backward.rs`): every image's pass on the rayon pool, each pair's loss in burn at once
/// (the levels' maps as autodiff leaves, for their gradients), then every image's backward pass;
/// the images' gradients are summed in image order (the same on every machine).
fn gradients_on_cpu(
    model: &UNet,
    net: &TrainNet,
    batch: &HostBatch,
    cfg: &TrainConfig,
    device: &Device,
) -> (GradientsParams, StepTerms) {
    use rayon::prelude::*;
    let [b, c, h, w] = batch.shape;
    let passes: Vec<(Vec<LevelMap>, Tape)> = (0..2 * b)
        .into_par_iter()
        .map(|i| net.forward(batch.image(i), c, h, w))
        .collect();
    let share = 1.0 / b as f64;
    // Per pair: the gradients of its two images' levels, and its loss terms.
    let losses: Vec<([Vec<Vec<f32>>; 2], StepTerms)> = (0..b)
        .into_par_iter()
        .map(|k| {
            let part = batch.slice(k..k + 1);
            let leaves: Vec<Tensor<4>> = passes[k]
                .0
                .iter()
                .zip(&passes[b + k].0)
                .map(|(fa, fb)| {
                    let values = [fa.values.as_slice(), fb.values.as_slice()].concat();
                    Tensor::<4>::from_data(TensorData::new(values, [2, fa.d, fa.h, fa.w]), device)
                        .require_grad()
                })
                .collect();
            let terms = pyramid_loss(leaves.clone(), &part, cfg, device);
            let total = terms.total_value();
            let step_terms = StepTerms::of(&terms, total);
            let grads = (terms.total * share).backward();
            let mut d = [Vec::new(), Vec::new()];
            for (leaf, fa) in leaves.iter().zip(&passes[k].0) {
                let n = fa.values.len();
                let mut g = leaf
                    .grad(&grads)
                    .and_then(|g| g.into_data().try_to_vec::<f32>().ok())
                    .filter(|g| g.len() == 2 * n)
                    .unwrap_or_else(|| vec![0.0; 2 * n]);
                d[1].push(g.split_off(n));
                d[0].push(g);
            }
            (d, step_terms)
        })
        .collect();
    let image_grads: Vec<NetGrad> = passes
        .par_iter()
        .enumerate()
        .map(|(i, (_, tape))| net.backward(tape, &losses[i % b].0[i / b]))
        .collect();
    let mut images = image_grads.into_iter();
    let mut sum = images.next().expect("at least one image");
    for g in images {
        sum.add(&g);
    }
    let mut terms = StepTerms::default();
    for (_, t) in &losses {
        terms.add_scaled(share, t);
    }
    (model.cpu_gradients(sum, &device.clone().inner()), terms)
}

/// [`gradients`] of a batch cut into `parts`, run at once on the rayon pool (`parallel`) or one
/// after the other.
fn gradients_of_parts(
    model: &UNet,
    parts: &[HostBatch],
    cfg: &TrainConfig,
    device: &Device,
    parallel: bool,
) -> (GradientsParams, StepTerms) {
    use rayon::prelude::*;
    let b: usize = parts.iter().map(|p| p.shape[0]).sum();
    let share = |part: &HostBatch| part.shape[0] as f64 / b as f64;
    let run = |part: &HostBatch| {
        // The part's own copy of the parameters (the same ids and values, fresh autodiff
        // leaves): burn merges the graphs of tensors that meet, so parts sharing the parameters
        // would share one tape, and one part's backward would consume the other's.
        let local = model.valid().train();
        let terms = burn_forward(&local, part, cfg, device);
        let total = terms.total_value();
        let step_terms = StepTerms::of(&terms, total);
        let grads = GradientsParams::from_grads((terms.total * share(part)).backward(), &local);
        (grads, step_terms)
    };
    let done: Vec<(GradientsParams, StepTerms)> = if parallel {
        parts.par_iter().map(run).collect()
    } else {
        parts.iter().map(run).collect()
    };
    let mut sum = burn::optim::GradientsAccumulator::<UNet>::new();
    let mut terms = StepTerms::default();
    for ((grads, t), part) in done.into_iter().zip(parts) {
        let w = share(part);
        sum.accumulate(model, grads);
        terms.add_scaled(w, &t);
    }
    (sum.grads(), terms)
}

/// The validation metric (and mean total loss) of `model` on the fixed validation batches.
pub fn validate(
    model: &UNet,
    batches: &[HostBatch],
    cfg: &TrainConfig,
    device: &Device,
) -> (f64, f64) {
    let (mut metric, mut loss) = (0.0, 0.0);
    for b in batches {
        let t = forward(model, b, cfg, device);
        metric += t.gn_distance;
        loss += t.total_value();
    }
    let n = batches.len().max(1) as f64;
    (metric / n, loss / n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::model_weights;

    /// `ours` equals the nonzero gradient `want` to 1e-4 of its largest value.
    fn assert_close(ours: &[f32], want: &[f32]) {
        assert_eq!(ours.len(), want.len());
        let scale = want.iter().fold(0.0f32, |m, g| m.max(g.abs()));
        let worst = ours
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            scale > 0.0 && worst < 1e-4 * scale,
            "gradients differ by {worst} of {scale}"
        );
    }

    /// The network's training pass outside burn (`cpu_backward.rs`) gives burn autodiff's
    /// gradients and loss terms up to rounding, on a net whose widths and feature sizes fill no
    /// kernel block, an image whose rows have a tail past the last block, and two pairs.
    #[test]
    fn the_cpu_training_pass_gives_burns_gradients() {
        let mut cfg = TrainConfig::default();
        cfg.model.widths = vec![5, 12, 9];
        cfg.model.feature_dim = 6;
        cfg.model.feature_dims = vec![6, 3];
        cfg.data.batch_pairs = 2;
        cfg.data.positives = 48;
        cfg.data.negatives = 48;
        let mut batch = crate::bench::synthetic_batch(&cfg, 36, 5);
        // 36 x 20: level 0 rows of 20 pixels (two blocks and a tail), level 2 of 5.
        let [b, c, _, _] = batch.shape;
        let crop =
            |v: &[f32]| -> Vec<f32> { v.chunks(36).flat_map(|r| r[..20].to_vec()).collect() };
        batch.images_a = crop(&batch.images_a);
        batch.images_b = crop(&batch.images_b);
        batch.shape = [b, c, 36, 20];
        let ad = Device::flex().autodiff();
        ad.seed(4);
        let model = UNet::new(&cfg.model, &ad);
        let net = TrainNet::new(model.cpu_net().expect("plain layers"));
        let stepped = |grads: GradientsParams| {
            let mut sgd = burn::optim::SgdConfig::new().init();
            let next = sgd.step(1.0, model.clone(), grads);
            model_weights(&next)
        };
        let (ours, our_terms) = gradients_on_cpu(&model, &net, &batch, &cfg, &ad);
        let (burns, burn_terms) =
            gradients_of_parts(&model, std::slice::from_ref(&batch), &cfg, &ad, false);
        let before = model_weights(&model);
        let grad = |w: Vec<f32>| {
            w.iter()
                .zip(&before)
                .map(|(a, b)| a - b)
                .collect::<Vec<_>>()
        };
        let (ours, burns) = (grad(stepped(ours)), grad(stepped(burns)));
        assert_close(&ours, &burns);
        for (a, b) in [
            (our_terms.total, burn_terms.total),
            (our_terms.positive, burn_terms.positive),
            (our_terms.gn, burn_terms.gn),
            (our_terms.gn_distance, burn_terms.gn_distance),
        ] {
            assert!((a - b).abs() < 1e-4 * b.abs().max(1.0), "{a} against {b}");
        }
    }

    /// A step cut into parts: the parts run at once give exactly the gradients of the same parts
    /// run one after the other (no shared state between them), every time of 25, and the
    /// gradients of the whole batch in one part up to rounding.
    #[test]
    fn a_step_in_parts_gives_the_gradients_of_the_whole_batch() {
        let mut cfg = TrainConfig::default();
        cfg.model.widths = vec![8, 16];
        cfg.model.feature_dim = 4;
        cfg.data.batch_pairs = 3;
        cfg.data.positives = 64;
        cfg.data.negatives = 64;
        let batch = crate::bench::synthetic_batch(&cfg, 32, 7);
        let ad = Device::flex().autodiff();
        ad.seed(3);
        let model = UNet::new(&cfg.model, &ad);
        let stepped = |parts: Vec<HostBatch>, parallel: bool| {
            let (grads, terms) = gradients_of_parts(&model, &parts, &cfg, &ad, parallel);
            // Plain gradient descent with rate 1: the weights move by the gradient itself.
            let mut sgd = burn::optim::SgdConfig::new().init();
            let next = sgd.step(1.0, model.clone(), grads);
            (model_weights(&next), terms.total)
        };
        let per_pair = || (0..3).map(|k| batch.slice(k..k + 1)).collect::<Vec<_>>();
        let (in_turn, total) = stepped(per_pair(), false);
        let before = model_weights(&model);
        assert!(
            in_turn.iter().zip(&before).any(|(a, b)| a != b),
            "the step changed nothing"
        );
        // (Parts sharing one model's autodiff leaves failed here within a few repetitions: one
        // part's backward consumed the merged tape of the other.)
        for _ in 0..25 {
            assert_eq!(stepped(per_pair(), true), (in_turn.clone(), total));
        }
        let (whole, whole_total) = stepped(vec![batch.clone()], false);
        assert!((whole_total - total).abs() < 1e-5 * whole_total.abs().max(1.0));
        let grad = |w: &[f32]| {
            w.iter()
                .zip(&before)
                .map(|(a, b)| a - b)
                .collect::<Vec<_>>()
        };
        let (g_whole, g_parts) = (grad(&whole), grad(&in_turn));
        assert_close(&g_parts, &g_whole);
    }
}
