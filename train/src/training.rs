//! The training loop: Adam on the summed per-level losses, checkpoints, validation, resume.
//!
//! Best checkpoint: at every checkpoint the model is validated on a fixed sample of the
//! validation split; the metric is the mean distance |mu - u_b| (level pixels, averaged over the
//! levels) after one Gauss-Newton step from the perturbed starts x_s (the same starts every time).
//! Lower is better; features that carry no information leave it at about the start distance
//! (2/3 of the start radius), exact features drive it to 0.
//!
//! The step's arithmetic (losses, gradients, validation) is `training/step.rs`.

use relockit_core::outputs::training as outputs;
use std::path::PathBuf;
use std::time::Instant;

use burn::grad_clipping::GradientClippingConfig;
use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::progress::Progress;

use crate::checkpoint::{self, CheckpointState};
use crate::config::TrainConfig;
use crate::data::{self, BatchSpec, HostBatch};
use crate::model::UNet;
use crate::recording::TrainRecorder;
use crate::{Error, Result};

mod step;
pub use step::{StepTerms, Terms, forward, gradients, validate};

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
        let pose_mode = cfg.loss.mode == crate::config::LossMode::Pose;
        let mut scalars = vec![
            ("loss/total", total),
            ("loss/positive", terms.positive),
            ("loss/negative", terms.negative),
            ("loss/gn", terms.gn),
            ("lr", lr),
        ];
        if pose_mode {
            scalars.push(("loss/pose", terms.pose));
            scalars.push(("loss/pose_error_px", terms.pose_error_px));
        }
        recorder.scalars(step, &scalars)?;
        progress.set_message(if pose_mode {
            format!(
                "loss {total:.3} (pos {:.3} neg {:.3} pose {:.3}, {:.1} px after the steps)  {rate:.2} pairs/s",
                terms.positive, terms.negative, terms.pose, terms.pose_error_px
            )
        } else {
            format!(
                "loss {total:.3} (pos {:.3} neg {:.3} gn {:.3})  {rate:.2} pairs/s",
                terms.positive, terms.negative, terms.gn
            )
        });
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
}
