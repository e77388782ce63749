//! Timing of one training step (forward, backward, Adam) on a synthetic batch of the configured
//! shape: figures for `relockit bench train`, independent of any benchmark on disk.

use std::time::Instant;

use burn::prelude::*;
use rand::{Rng, SeedableRng};

use crate::data::{HostBatch, HostLevel};
use crate::model::UNet;
use crate::{Result, TrainConfig};

/// Median seconds per step (forward, backward and Adam, as training runs them) and of a forward
/// pass of the whole batch timed apart.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchResult {
    pub step_s: f64,
    pub forward_s: f64,
}

/// A batch of random images and random sample positions with the config's sizes.
pub fn synthetic_batch(cfg: &TrainConfig, size: u32, seed: u64) -> HostBatch {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (b, c, s) = (cfg.data.batch_pairs, cfg.model.in_channels, size as usize);
    let (n, m) = (cfg.data.positives, cfg.data.negatives);
    let mut img = || {
        (0..b * c * s * s)
            .map(|_| rng.random::<f32>())
            .collect::<Vec<f32>>()
    };
    let (images_a, images_b) = (img(), img());
    let mut grid = |k: usize| {
        (0..k)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect::<Vec<f32>>()
    };
    let levels = (0..cfg.model.levels())
        .map(|_| HostLevel {
            a_pos: grid(b * n * 2),
            b_pts: grid(b * 6 * n * 2),
            start_to_true: grid(b * n * 2),
            gn_mask: vec![1.0; b * n],
            a_neg: grid(b * m * 2),
            b_neg: grid(b * m * 2),
        })
        .collect();
    // Loss mode `pose`: random points at 4-20 m with random true projections, as many as the
    // config draws (the arithmetic does not depend on where they are).
    let pose = if cfg.loss.mode == crate::config::LossMode::Pose {
        let k = relockit_core::camera::PinholeCamera::from_hfov(s as u32, s as u32, 90.0);
        let mut px = || rng.random_range(0.0..(s - 1) as f64);
        (0..b)
            .map(|_| crate::pose_loss::PosePair {
                ka: k,
                kb: k,
                points: (0..cfg.loss.pose_points)
                    .map(|_| [px(), px(), 4.0 + 16.0 * px() / s as f64, px(), px()])
                    .collect(),
            })
            .collect()
    } else {
        Vec::new()
    };
    HostBatch {
        images_a,
        images_b,
        shape: [b, c, s, s],
        positives: n,
        negatives: m,
        levels,
        pairs: (0..b).collect(),
        pose,
    }
}

/// Runs `steps` training steps (after one warm-up step) and reports the medians.
pub fn time_steps(
    cfg: &TrainConfig,
    size: u32,
    steps: usize,
    device: &Device,
) -> Result<BenchResult> {
    crate::model::check_input_size(size, size, cfg.model.levels()).map_err(crate::Error::Data)?;
    let ad = device.clone().autodiff();
    ad.seed(cfg.run.seed);
    let mut model = UNet::new(&cfg.model, &ad);
    let mut optim = burn::optim::AdamConfig::new().init();
    let batch = synthetic_batch(cfg, size, 1);
    let (mut step_t, mut fwd_t) = (Vec::new(), Vec::new());
    for i in 0..steps + 1 {
        // The forward pass of the whole batch alone (the step's parts overlap forward and
        // backward on the CPU, `training::gradients`), then the step as training runs it.
        let t0 = Instant::now();
        let _ = crate::training::forward(&model, &batch, cfg, &ad)
            .total
            .into_data();
        let forward_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let (grads, _) = crate::training::gradients(&model, &batch, cfg, &ad);
        model = optim.step(1e-4, model, grads);
        // Wait for the device (a no-op on the CPU, a sync on a GPU).
        let _ = model.clone().valid().num_params();
        let _ = Tensor::<1>::zeros([1], &ad).into_data();
        if i > 0 {
            step_t.push(t1.elapsed().as_secs_f64());
            fwd_t.push(forward_s);
        }
    }
    Ok(BenchResult {
        step_s: median(step_t),
        forward_s: median(fwd_t),
    })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Median seconds of the network's forward pass on one random `size` x `size` image as
/// inference runs it (`FeatureNet::pyramid`: on the CPU the path of `cpu_forward.rs`, else burn's
/// forward; no autodiff), after one warm-up pass; and burn's forward pass timed the same way.
pub fn time_inference(
    cfg: &TrainConfig,
    size: u32,
    repeats: usize,
    device: &Device,
) -> Result<(f64, f64)> {
    crate::model::check_input_size(size, size, cfg.model.levels()).map_err(crate::Error::Data)?;
    device.seed(cfg.run.seed);
    let model = UNet::new(&cfg.model, device);
    let s = size as usize;
    let image = Tensor::<4>::random(
        [1, cfg.model.in_channels, s, s],
        burn::tensor::Distribution::Default,
        device,
    );
    let mut burn_times = Vec::new();
    for i in 0..repeats.max(1) + 1 {
        let t0 = Instant::now();
        let out = model.forward(image.clone());
        // Reading the coarsest level back waits for the device.
        let _ = out.last().map(|t| t.clone().into_data());
        if i > 0 {
            burn_times.push(t0.elapsed().as_secs_f64());
        }
    }
    let values = image.into_data().try_to_vec::<f32>().unwrap_or_default();
    let rgb = image::RgbImage::from_fn(size, size, |x, y| {
        let px = |c: usize| {
            let v = values
                .get((c * s + y as usize) * s + x as usize)
                .copied()
                .unwrap_or(0.0);
            (v * 255.0).round().clamp(0.0, 255.0) as u8
        };
        image::Rgb([px(0), px(1), px(2)])
    });
    let net = crate::inference::FeatureNet::new(model, cfg.clone(), device);
    let mut times = Vec::new();
    for i in 0..repeats.max(1) + 1 {
        let t0 = Instant::now();
        let _ = net.pyramid(&rgb)?;
        if i > 0 {
            times.push(t0.elapsed().as_secs_f64());
        }
    }
    Ok((median(times), median(burn_times)))
}
