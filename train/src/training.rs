//! The training loop: Adam on the summed per-level losses, checkpoints, validation, resume.
//!
//! Best checkpoint: at every checkpoint the model is validated on a fixed sample of the
//! validation split; the metric is the mean distance |mu - u_b| (level pixels, averaged over the
//! levels) after one Gauss-Newton step from the perturbed starts x_s (the same starts every time).
//! Lower is better; features that carry no information leave it at about the start distance
//! (2/3 of the start radius), exact features drive it to 0.

use relockit_core::outputs::training as outputs;
use std::path::PathBuf;
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::progress::Progress;

use crate::checkpoint::{self, CheckpointState};
use crate::config::TrainConfig;
use crate::cpu_backward::{LevelMap, NetGrad, Tape, TrainNet};
use crate::data::{self, BatchSpec, HostBatch};
use crate::loss::level_loss;
use crate::model::UNet;
use crate::recording::TrainRecorder;
use crate::{Error, Result};

/// What `relockit train` was asked to do.
pub struct TrainOptions<'a> {
    pub benchmark: PathBuf,
    /// Folder with the `<ref>__<query>/correspondences` of `align-sequences`.
    pub alignment: PathBuf,
    pub out: PathBuf,
    pub config: TrainConfig,
    pub resume: bool,
    /// The plain (non-autodiff) device.
    pub device: Device,
    pub record: bool,
    pub progress: bool,
    pub say: &'a dyn Fn(&str),
    /// Stop before `config.run.steps` when a score of the checkpoints stops improving.
    pub early_stop: Option<EarlyStop<'a>>,
}

/// Early stopping on a score of the saved checkpoints (higher is better; `reproduce` gives the
/// validation tracking AUC). The learning-rate schedule still spans `run.steps`, so a stopped run
/// is the same as the first steps of a full one.
pub struct EarlyStop<'a> {
    /// Stop once this many checkpoints in a row have not beaten the best score so far.
    pub patience: usize,
    /// The score of the checkpoint saved at `step` in `dir`. Called once per new checkpoint, and
    /// on a resumed run again for the checkpoints it starts after (cache it).
    pub score: &'a dyn Fn(usize, &std::path::Path) -> Result<f64>,
}

/// The scores of a run's checkpoints so far and whether they stop it (`early_stop.json`).
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct EarlyStopRecord {
    pub patience: usize,
    /// `(step, score)` of every checkpoint, in step order.
    pub scores: Vec<(usize, f64)>,
    /// The best-scoring checkpoint's step (the first of equal scores).
    pub best_step: Option<usize>,
    /// The step the run stopped at, when it stopped before its last step.
    pub stopped_at: Option<usize>,
}

impl EarlyStopRecord {
    /// The first checkpoint with the highest score (a NaN score, a checkpoint that could not be
    /// scored, is never the best).
    fn best(&self) -> Option<(usize, f64)> {
        self.scores
            .iter()
            .copied()
            .filter(|(_, v)| !v.is_nan())
            .fold(None, |b: Option<(usize, f64)>, (s, v)| match b {
                Some((_, bv)) if bv >= v => b,
                _ => Some((s, v)),
            })
    }

    /// Whether the last `patience` checkpoints all came after the best one.
    fn exhausted(&self) -> bool {
        let Some((best, _)) = self.best() else {
            return false;
        };
        self.scores.iter().filter(|(s, _)| *s > best).count() >= self.patience.max(1)
    }

    fn push(&mut self, step: usize, score: f64) {
        self.scores.push((step, score));
        self.best_step = self.best().map(|b| b.0);
    }
}

/// What a run did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrainSummary {
    pub out: PathBuf,
    pub started_at_step: usize,
    pub steps: usize,
    pub train_pairs: usize,
    pub val_pairs: usize,
    pub first_loss: Option<f64>,
    pub last_loss: Option<f64>,
    pub best_step: Option<usize>,
    pub best_metric: Option<f64>,
    pub pairs_per_s: f64,
    pub recording: Option<PathBuf>,
    /// With early stopping: every checkpoint's score and where the run stopped.
    pub early_stop: Option<EarlyStopRecord>,
}

/// The loss terms of one forward pass, summed over levels with the level weights.
pub struct Terms {
    pub total: Tensor<1>,
    pub positive: f64,
    pub negative: f64,
    pub gn: f64,
    /// Mean over levels of mean |mu - u_b|, level pixels.
    pub gn_distance: f64,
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
    for (l, f) in pyramid.into_iter().enumerate() {
        let f = if cfg.model.normalize {
            crate::model::l2_normalize(f)
        } else {
            f
        };
        let fa = f.clone().slice(s![0..b, .., .., ..]);
        let fb = f.slice(s![b..2 * b, .., .., ..]);
        let t = batch.targets(l, device);
        let terms = level_loss(fa, fb, &t, &cfg.loss);
        let w = cfg.level_weight(l);
        let level_total = terms.total_with(&cfg.loss, cfg.gn_level_weight(l)) * w;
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
        }
    }

    /// Adds `w` times `other`.
    fn add_scaled(&mut self, w: f64, other: &StepTerms) {
        self.total += w * other.total;
        self.positive += w * other.positive;
        self.negative += w * other.negative;
        self.gn += w * other.gn;
        self.gn_distance += w * other.gn_distance;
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
            let total = value(terms.total.clone().detach());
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
        let total = value(terms.total.clone().detach());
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
        loss += value(t.total);
    }
    let n = batches.len().max(1) as f64;
    (metric / n, loss / n)
}

/// A picture of the first validation pair: RGB a | RGB b above, PCA of level-0 features below.
pub fn feature_picture(model: &UNet, batch: &HostBatch, device: &Device) -> image::RgbImage {
    let [_, c, h, w] = batch.shape;
    let n = c * h * w;
    let one =
        |v: &[f32]| Tensor::<4>::from_data(TensorData::new(v[..n].to_vec(), [1, c, h, w]), device);
    let pa = model.forward(one(&batch.images_a));
    let pb = model.forward(one(&batch.images_b));
    let host = |t: &Tensor<4>| {
        t.clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default()
    };
    let (fa, fb) = (host(&pa[0]), host(&pb[0]));
    let d = pa[0].dims()[1];
    let maps = [
        crate::pca::FeatureMap {
            data: &fa,
            channels: d,
            width: w,
            height: h,
        },
        crate::pca::FeatureMap {
            data: &fb,
            channels: d,
            width: w,
            height: h,
        },
    ];
    let pcas = crate::pca::pca_rgb(&maps);
    let rgb = |v: &[f32]| {
        image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let i = y as usize * w + x as usize;
            image::Rgb(std::array::from_fn(|k| {
                let ch = if c == 1 { 0 } else { k };
                (v[ch * h * w + i] * 255.0).round().clamp(0.0, 255.0) as u8
            }))
        })
    };
    let top = crate::pca::side_by_side(&[rgb(&batch.images_a), rgb(&batch.images_b)]);
    let bottom = crate::pca::side_by_side(&pcas);
    let mut out = image::RgbImage::new(top.width(), top.height() + bottom.height());
    image::imageops::replace(&mut out, &top, 0, 0);
    image::imageops::replace(&mut out, &bottom, 0, i64::from(top.height()));
    out
}

fn optimizer(cfg: &TrainConfig) -> ModuleOptimizer {
    let o = &cfg.optim;
    let mut a = AdamConfig::new()
        .with_beta_1(o.beta_1)
        .with_beta_2(o.beta_2)
        .with_epsilon(o.epsilon);
    if o.grad_clip_norm > 0.0 {
        a = a.with_grad_clipping(Some(GradientClippingConfig::Norm(o.grad_clip_norm)));
    }
    a.init()
}

/// `config.json` of the run (also copied into each checkpoint).
fn resolved_config(opts: &TrainOptions) -> Result<Vec<u8>> {
    let v = checkpoint::CheckpointConfig {
        tool: serde_json::json!({"name": "relockit", "version": relockit_core::TOOL_VERSION}),
        benchmark: opts.benchmark.display().to_string(),
        config: opts.config.clone(),
    };
    serde_json::to_vec_pretty(&v).map_err(|e| Error::Other(format!("config.json: {e}")))
}

/// Checks an existing run folder against this run: same config, and `--resume` when it has
/// checkpoints. Returns its checkpoints, oldest first (none for a new run).
fn check_run_folder(opts: &TrainOptions) -> Result<Vec<(usize, PathBuf)>> {
    let cfg_path = opts.out.join("config.json");
    if cfg_path.is_file() {
        let saved = checkpoint::read_config(&opts.out)?;
        if saved.config != opts.config {
            return Err(Error::Config {
                file: cfg_path.display().to_string(),
                message: "this run folder was started with another training config; resume with \
                          the same config (see its config.json) or choose another --out"
                    .into(),
            });
        }
    }
    let found = checkpoint::list(&opts.out);
    if found.is_empty() {
        return Ok(found);
    }
    if !opts.resume {
        return Err(Error::Other(format!(
            "{} already holds checkpoints (up to step {}): pass --resume to continue it, or choose \
             another --out",
            opts.out.display(),
            found.last().map_or(0, |c| c.0)
        )));
    }
    Ok(found)
}

/// Trains (or continues) a run; see the module docs.
pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    let cfg = &opts.config;
    cfg.validate().map_err(|message| Error::Config {
        file: "training config".into(),
        message,
    })?;
    let ds = Dataset::open(&opts.benchmark)?;
    let train_set = data::load_split(&ds, &opts.alignment, &cfg.run.train_split, &cfg.data)?;
    let val_set = data::load_split(&ds, &opts.alignment, &cfg.run.val_split, &cfg.data)?;
    let offsets = if cfg.loss.gn_start_percentile > 0.0 {
        data::start_offsets(&train_set, 64)?
    } else {
        Vec::new()
    };
    let spec = BatchSpec::new(
        &cfg.data,
        &cfg.loss,
        cfg.model.levels(),
        cfg.model.in_channels,
        &offsets,
    );
    (opts.say)(&format!(
        "Gauss-Newton start radius per level (level pixels, fine to coarse): {}",
        spec.gn_radius
            .iter()
            .map(|r| format!("{r:.1}"))
            .collect::<Vec<_>>()
            .join(", ")
    ));
    let checkpoints = check_run_folder(opts)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| relockit_core::Error::io(&opts.out, e))?;
    let config_json = resolved_config(opts)?;
    relockit_core::atomic::write_bytes(&opts.out.join("config.json"), &config_json)?;

    let ad = opts.device.clone().autodiff();
    ad.seed(cfg.run.seed);
    let mut model = UNet::new(&cfg.model, &ad);
    let mut optim = optimizer(cfg);
    let (mut start, mut elapsed0) = (0usize, 0.0f64);
    let mut best: Option<(usize, f64)> = None;
    let mut resumed_from = None;
    if !checkpoints.is_empty() {
        // Newest first; a checkpoint that does not load is named and skipped (it is redone).
        for (step, dir) in checkpoints.into_iter().rev() {
            let loaded = checkpoint::read_state(&dir).and_then(|st| {
                let m = checkpoint::load_model(&dir, &cfg.model, &ad)?;
                let o = checkpoint::load_optimizer(&dir, optimizer(cfg))?;
                Ok((st, m, o))
            });
            match loaded {
                Ok((st, m, o)) => {
                    model = m;
                    optim = o;
                    start = step;
                    elapsed0 = st.elapsed_s;
                    resumed_from = Some(dir);
                    break;
                }
                Err(e) => (opts.say)(&format!(
                    "warning: skipping checkpoint {}: {e}",
                    dir.display()
                )),
            }
        }
        if let Ok(st) = checkpoint::read_state(&checkpoint::best_dir(&opts.out))
            && st.step <= start
        {
            best = st.val_metric.map(|m| (st.step, m));
        }
    }
    match &resumed_from {
        Some(dir) => (opts.say)(&format!("resuming from step {start} ({})", dir.display())),
        None => (opts.say)(&format!(
            "training from scratch: {} training pairs ({} inter, {} intra), {} validation pairs",
            train_set.entries.len(),
            train_set.inter.len(),
            train_set.intra.len(),
            val_set.entries.len()
        )),
    }
    let steps = cfg.run.steps;
    // The images each checkpoint's feature scale is measured on: 8 reference images spread over
    // the training pairs.
    let stat_images: Vec<image::RgbImage> = {
        let n = train_set.entries.len();
        let k = n.min(8);
        let mut picked: Vec<&(String, usize, String)> =
            (0..k).map(|i| &train_set.entries[i * n / k].a).collect();
        picked.dedup();
        picked
            .into_iter()
            .map(|(seq, frame, cam)| ds.rgb(seq, cam, *frame))
            .collect::<std::result::Result<_, _>>()?
    };
    let val_batches = data::validation_batches(&ds, &val_set, &spec, cfg.run.seed)?;
    let mut metrics = outputs::read_metrics_before(&opts.out, start)?;
    let mut val_rows = outputs::read_validation_before(&opts.out, start + 1)?;
    let recorder = TrainRecorder::new(&opts.out, opts.record)?;
    // A resumed run's recording starts with the history so far (training and validation).
    for row in &metrics {
        recorder.scalars(
            row.step,
            &[
                ("loss/total", row.total),
                ("loss/positive", row.positive),
                ("loss/negative", row.negative),
                ("loss/gn", row.gn),
                ("lr", row.lr),
            ],
        )?;
    }
    for row in &val_rows {
        recorder.scalars(
            row.step,
            &[
                ("val/gn_distance_px", row.gn_distance_px),
                ("val/total", row.total),
            ],
        )?;
    }

    // Early stopping: the scores of the checkpoints a resumed run starts after, again.
    let mut stop_record = match &opts.early_stop {
        Some(es) => {
            let mut r = EarlyStopRecord {
                patience: es.patience,
                ..EarlyStopRecord::default()
            };
            for (step, dir) in checkpoint::list(&opts.out) {
                if step <= start {
                    r.push(step, (es.score)(step, &dir)?);
                }
            }
            if start < steps && r.exhausted() {
                r.stopped_at = Some(start);
                (opts.say)(&format!(
                    "stopped early at step {start} before: the best validation score is step {}'s",
                    r.best_step.unwrap_or(0)
                ));
            }
            Some(r)
        }
        None => None,
    };
    let stop_file = opts.out.join("early_stop.json");
    let write_stop = |r: &EarlyStopRecord| -> Result<()> {
        let json = serde_json::to_vec_pretty(r).map_err(|e| Error::Other(e.to_string()))?;
        Ok(relockit_core::atomic::write_bytes(&stop_file, &json)?)
    };
    if let Some(r) = &stop_record {
        write_stop(r)?;
    }
    let stopped = stop_record.as_ref().is_some_and(|r| r.stopped_at.is_some());
    let end = if stopped { start } else { steps };
    let rx = data::spawn_loader(
        ds.clone(),
        train_set.clone(),
        spec.clone(),
        cfg.run.seed,
        start,
        steps,
    );
    let progress = Progress::new(steps, start, opts.progress, "trained", "steps");
    let t0 = Instant::now();
    let mut window = (0.0f64, 0usize);
    let (mut first_loss, mut last_loss) = (None, None);
    let mut rate = 0.0f64;
    let plain = opts.device.clone();
    let mut check = |model: &UNet,
                     step: usize,
                     optim: &ModuleOptimizer,
                     metrics: &[outputs::MetricsRow],
                     window: &mut (f64, usize),
                     best: &mut Option<(usize, f64)>|
     -> Result<()> {
        let valid = model.valid();
        let (metric, vloss) = validate(&valid, &val_batches, cfg, &plain);
        val_rows.push(outputs::ValidationRow {
            step,
            gn_distance_px: metric,
            total: vloss,
        });
        recorder.scalars(
            step,
            &[("val/gn_distance_px", metric), ("val/total", vloss)],
        )?;
        let vis = cfg.run.visualize_every;
        if (step == steps || (vis > 0 && step.is_multiple_of(vis)))
            && let Some(b) = val_batches.first()
        {
            let png = relockit_core::image_io::encode_rgb_png(&feature_picture(&valid, b, &plain))?;
            recorder.picture(step, "val_pair_0", png)?;
        }
        let state = CheckpointState {
            step,
            train_loss: if window.1 > 0 {
                window.0 / window.1 as f64
            } else {
                f64::NAN
            },
            val_metric: Some(metric),
            elapsed_s: elapsed0 + t0.elapsed().as_secs_f64(),
        };
        *window = (0.0, 0);
        outputs::write_metrics(&opts.out, metrics)?;
        outputs::write_validation(&opts.out, &val_rows)?;
        let stats = crate::feature_stats::measure(&valid, &stat_images, &cfg.model, &plain)?;
        let dir = checkpoint::save(&opts.out, model, optim, &config_json, &state, &stats)?;
        if best.is_none_or(|(_, m)| metric < m) {
            *best = Some((step, metric));
            checkpoint::mark_best(&opts.out, &dir)?;
        }
        Ok(())
    };
    for step in start..end {
        let ts = Instant::now();
        let batch = rx
            .recv()
            .map_err(|_| Error::Other("the data loader stopped".into()))??;
        let lr = cfg.optim.lr_at(step, steps);
        let (grads, terms) = gradients(&model, &batch, cfg, &ad);
        let total = terms.total;
        if !total.is_finite() {
            return Err(Error::Other(format!(
                "step {step}: the loss is {total} (pairs {:?}); lower optim.lr or raise loss.gn_eps",
                batch
                    .pairs
                    .iter()
                    .map(|&i| &train_set.entries[i].file)
                    .collect::<Vec<_>>()
            )));
        }
        model = optim.step(lr, model, grads);
        let dt = ts.elapsed().as_secs_f64();
        let pairs_per_s = batch.shape[0] as f64 / dt.max(1e-9);
        rate = if rate == 0.0 {
            pairs_per_s
        } else {
            0.9 * rate + 0.1 * pairs_per_s
        };
        first_loss.get_or_insert(total);
        last_loss = Some(total);
        window.0 += total;
        window.1 += 1;
        metrics.push(outputs::MetricsRow {
            step,
            lr,
            total,
            positive: terms.positive,
            negative: terms.negative,
            gn: terms.gn,
            gn_distance_px: terms.gn_distance,
            pairs_per_s,
        });
        recorder.scalars(
            step,
            &[
                ("loss/total", total),
                ("loss/positive", terms.positive),
                ("loss/negative", terms.negative),
                ("loss/gn", terms.gn),
                ("lr", lr),
            ],
        )?;
        progress.set_message(format!(
            "loss {total:.3} (pos {:.3} neg {:.3} gn {:.3})  {rate:.2} pairs/s",
            terms.positive, terms.negative, terms.gn
        ));
        progress.inc();
        let done = step + 1;
        if done.is_multiple_of(cfg.run.checkpoint_every) || done == steps {
            check(&model, done, &optim, &metrics, &mut window, &mut best)?;
            if let (Some(es), Some(r)) = (&opts.early_stop, stop_record.as_mut()) {
                let score = (es.score)(done, &checkpoint::step_dir(&opts.out, done))?;
                r.push(done, score);
                if done < steps && r.exhausted() {
                    r.stopped_at = Some(done);
                }
                write_stop(r)?;
                if let Some(at) = r.stopped_at {
                    progress.finish();
                    (opts.say)(&format!(
                        "stopping early at step {at} of {steps}: {} checkpoints without a better validation score than step {}'s ({:.4})",
                        r.patience,
                        r.best_step.unwrap_or(0),
                        r.best().map_or(f64::NAN, |b| b.1)
                    ));
                    break;
                }
            }
        }
    }
    progress.finish();
    // A run resumed after its last step trains nothing: its recording still gets the features.
    if start >= steps
        && let Some(b) = val_batches.first()
    {
        let png =
            relockit_core::image_io::encode_rgb_png(&feature_picture(&model.valid(), b, &plain))?;
        recorder.picture(steps, "val_pair_0", png)?;
    }
    let recording = recorder.finish()?;
    let summary = TrainSummary {
        out: opts.out.clone(),
        started_at_step: start,
        steps: stop_record
            .as_ref()
            .and_then(|r| r.stopped_at)
            .unwrap_or(steps),
        train_pairs: train_set.entries.len(),
        val_pairs: val_set.entries.len(),
        first_loss,
        last_loss,
        best_step: best.map(|b| b.0),
        best_metric: best.map(|b| b.1),
        pairs_per_s: rate,
        recording,
        early_stop: stop_record,
    };
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::model_weights;

    /// The stopping rule: the first of equal best scores counts, NaN scores never do, and the
    /// rule needs `patience` checkpoints after the best.
    #[test]
    fn early_stopping_counts_checkpoints_after_the_best() {
        let mut r = EarlyStopRecord {
            patience: 2,
            ..EarlyStopRecord::default()
        };
        for (step, score) in [(1, 0.2), (2, f64::NAN), (3, 0.5), (4, 0.5)] {
            r.push(step, score);
        }
        assert_eq!(r.best_step, Some(3));
        assert!(!r.exhausted(), "one checkpoint after the best");
        r.push(5, f64::NAN);
        assert!(r.exhausted(), "two after the best, one of them unscored");
        let mut only_nan = EarlyStopRecord {
            patience: 1,
            ..EarlyStopRecord::default()
        };
        only_nan.push(1, f64::NAN);
        only_nan.push(2, f64::NAN);
        assert_eq!(only_nan.best_step, None);
        assert!(!only_nan.exhausted(), "nothing scored: no stop");
    }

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
