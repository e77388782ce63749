//! The training configuration: one typed struct per concern, defaults in code, TOML files override.
//!
//! The defaults train in minutes on a 2-core CPU at 128x128; `presets/paper.toml` is the
//! paper-scale model (wider, 512x512 images) meant for a GPU (`--features cuda`).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Everything `relockit train` needs besides the benchmark; written as `config.json` beside every
/// checkpoint.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub loss: LossConfig,
    pub data: DataConfig,
    pub optim: OptimConfig,
    pub run: RunConfig,
}

/// The U-Net: encoder widths per level (level 0 = full resolution), one feature head per level.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Input channels: 3 (RGB) or 1 (gray).
    pub in_channels: usize,
    /// Channels of the encoder (and decoder) block at each level, fine to coarse; the number of
    /// entries is the number of pyramid levels.
    pub widths: Vec<usize>,
    /// Feature channels D of every output level ...
    pub feature_dim: usize,
    /// ... unless given per level here (fine to coarse; missing levels use `feature_dim`).
    pub feature_dims: Vec<usize>,
    /// Divide every pixel's feature vector by its L2 norm (the network's output, for the loss and
    /// the tracker alike).
    pub normalize: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            in_channels: 3,
            widths: vec![8, 16, 32, 64],
            feature_dim: 16,
            feature_dims: vec![],
            normalize: false,
        }
    }
}

impl ModelConfig {
    pub fn levels(&self) -> usize {
        self.widths.len()
    }

    /// D of level `level`.
    pub fn dim(&self, level: usize) -> usize {
        self.feature_dims
            .get(level)
            .copied()
            .unwrap_or(self.feature_dim)
    }
}

/// Which loss terms are trained.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LossMode {
    /// Contrastive + lambda * Gauss-Newton (GN-Net).
    #[value(alias = "gn-net")]
    Both,
    /// The paper's ablation: contrastive only.
    Contrastive,
    /// Gauss-Newton only.
    Gn,
    /// Contrastive + `pose_weight` * the pose-level Gauss-Newton loss (`pose_loss.rs`: features
    /// trained through the tracker's own steps from identity), and the per-pixel Gauss-Newton
    /// term at `pose_gn_weight` (0.1 by default, as GN-Net's `gn_weight`).
    Pose,
}

/// The two losses of GN-Net (see `loss.rs` for the equations).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    pub mode: LossMode,
    /// Weight of the contrastive loss (L_pos + L_neg).
    pub contrastive_weight: f32,
    /// lambda: weight of the Gauss-Newton loss.
    pub gn_weight: f32,
    /// Contrastive margin M.
    pub margin: f32,
    /// eps in H = J^T J + eps I.
    pub gn_eps: f32,
    /// Radius (level pixels) of the random start x_s around the true match, per level fine to
    /// coarse (with `gn_start_percentile`: the smallest radius of each level).
    pub gn_start_radius: Vec<f32>,
    /// When > 0, each level's radius is this percentile of the training pairs' start offsets
    /// (`|u_b - u_a|` of their correspondences: a start from identity) on that level, between
    /// `gn_start_radius` and `gn_start_cap_px` (`data::start_radii`).
    pub gn_start_percentile: f32,
    pub gn_start_cap_px: f32,
    /// Leave out the Gauss-Newton samples whose target or start derivative stencil lies outside
    /// the map (their samples are clamped into it, so their J is wrong).
    pub gn_mask_border: bool,
    /// Weight of each level's Gauss-Newton term, fine to coarse (missing entries weigh 1), on top
    /// of `level_weights`.
    pub gn_level_weights: Vec<f32>,
    /// Step h of the central differences J = (F(x+h) - F(x-h)) / 2h, level pixels.
    pub derivative_step: f32,
    /// Weight of each level's loss, fine to coarse (missing entries weigh 1).
    pub level_weights: Vec<f32>,
    /// Negatives are at least this far from the true match, level pixels.
    pub negative_min_distance: f32,
    /// Mode `pose`: weight of the pose-level loss beside the contrastive terms (1, chosen on
    /// smoke's validation split: AUC 0.851 against 0.603 at 0.1, 1500 steps, seed 0;
    /// `scripts/ablation.sh runs/smoke 200 pose-steps-1500 pose-weight-1-steps-1500`).
    pub pose_weight: f32,
    /// Mode `pose`: weight of the per-pixel Gauss-Newton term beside it (0: left out). 0.1,
    /// chosen on smoke's validation split: it raised both seeds (0.851 -> 0.880, 0.853 -> 0.861
    /// AUC, 1500 steps; `scripts/ablation.sh runs/smoke 200 pose-plus-gn-steps-1500
    /// pose-plus-gn-steps-1500-seed1`).
    pub pose_gn_weight: f32,
    /// Mode `pose`: points per pair, drawn from its correspondences where image a's depth is
    /// smooth (its 2x2 neighbourhood within 5 %).
    pub pose_points: usize,
    /// Mode `pose`: damped Gauss-Newton steps per level, coarse to fine from identity.
    pub pose_iterations: usize,
    /// Mode `pose`: damping lambda of `H + lambda diag(H)` (DSO's Levenberg-Marquardt form).
    pub pose_lambda: f32,
    /// Mode `pose`: Huber threshold of the residuals, times the step's median residual norm.
    pub pose_huber: f32,
    /// Mode `pose`: `c` of the score `rho(e) = c ln(1 + e / c)` of a point's reprojection error
    /// `e` against its true projection, level-0 pixels.
    pub pose_scale_px: f32,
    /// Mode `pose`: weight of each level's pose term, fine to coarse (missing entries weigh 1).
    pub pose_level_weights: Vec<f32>,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            mode: LossMode::Both,
            contrastive_weight: 1.0,
            gn_weight: 0.1,
            margin: 1.0,
            gn_eps: 0.01,
            gn_start_radius: vec![2.0, 2.0, 3.0, 3.0],
            gn_start_percentile: 0.0,
            gn_start_cap_px: 8.0,
            gn_mask_border: false,
            gn_level_weights: vec![],
            derivative_step: 1.0,
            level_weights: vec![],
            negative_min_distance: 2.0,
            pose_weight: 1.0,
            pose_gn_weight: 0.1,
            pose_points: 256,
            pose_iterations: 4,
            pose_lambda: 0.1,
            pose_huber: 1.0,
            pose_scale_px: 4.0,
            pose_level_weights: vec![],
        }
    }
}

/// What a batch holds.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Image pairs per optimizer step.
    pub batch_pairs: usize,
    /// Matches N_pos per pair (drawn with replacement when a pair has fewer).
    pub positives: usize,
    /// Non-matches N_neg per pair and level.
    pub negatives: usize,
    /// Fraction of intra-sequence pairs (same weather, at most `max_intra_offset` frames apart).
    pub intra_fraction: f32,
    pub max_intra_offset: usize,
    /// Pairs with fewer correspondences are not used.
    pub min_matches: usize,
    /// Validation pairs (a fixed, seeded sample of the validation split).
    pub val_pairs: usize,
    /// Batches prepared ahead by the loader thread.
    pub prefetch: usize,
    /// Train on random `crop` x `crop` windows of the images (0 = whole images): a window in
    /// image a, and the window of image b centred on where its matches land.
    pub crop: u32,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            batch_pairs: 2,
            positives: 512,
            negatives: 512,
            intra_fraction: 0.3,
            max_intra_offset: 5,
            min_matches: 32,
            val_pairs: 24,
            prefetch: 4,
            crop: 0,
        }
    }
}

/// Learning-rate schedule.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    Constant,
    /// Cosine decay from `lr` to `lr * final_lr_fraction` over the run, after the warm-up.
    Cosine,
}

/// Adam and its learning-rate schedule.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    pub lr: f64,
    pub schedule: Schedule,
    pub warmup_steps: usize,
    pub final_lr_fraction: f64,
    pub beta_1: f32,
    pub beta_2: f32,
    pub epsilon: f32,
    /// Clip the gradient norm of each parameter tensor (0 = off).
    pub grad_clip_norm: f32,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            lr: 1e-3,
            schedule: Schedule::Cosine,
            warmup_steps: 20,
            final_lr_fraction: 0.05,
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-8,
            grad_clip_norm: 1.0,
        }
    }
}

impl OptimConfig {
    /// The learning rate at `step` (0-based) of a run of `steps`.
    pub fn lr_at(&self, step: usize, steps: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            Schedule::Constant => self.lr,
            Schedule::Cosine => {
                let span = steps.saturating_sub(self.warmup_steps).max(1) as f64;
                let t = ((step - self.warmup_steps) as f64 / span).min(1.0);
                let lo = self.lr * self.final_lr_fraction;
                lo + 0.5 * (self.lr - lo) * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }
}

/// Length of the run and how often it checkpoints, validates and logs.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    pub steps: usize,
    pub seed: u64,
    /// Checkpoint (and validate on the validation split) every this many steps and at the end.
    pub checkpoint_every: usize,
    /// Feature visualisations to Rerun every this many steps (0 = only at the end).
    pub visualize_every: usize,
    /// Which training split and which validation split.
    pub train_split: String,
    pub val_split: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            steps: 600,
            seed: 0,
            checkpoint_every: 100,
            visualize_every: 200,
            train_split: "train".into(),
            val_split: "val".into(),
        }
    }
}

/// The paper-scale preset (a file in the source tree, compiled in).
pub const PAPER_PRESET: &str = include_str!("../presets/paper.toml");

impl TrainConfig {
    /// Parses a TOML override file (`name` is used in messages).
    pub fn from_toml(text: &str, name: &str) -> Result<TrainConfig> {
        let cfg: TrainConfig = toml::from_str(text).map_err(|e| Error::Config {
            file: name.to_string(),
            message: e.to_string(),
        })?;
        cfg.validate().map_err(|message| Error::Config {
            file: name.to_string(),
            message,
        })?;
        Ok(cfg)
    }

    /// A named preset: `default` or `paper`.
    pub fn preset(name: &str) -> Result<TrainConfig> {
        match name {
            "default" => Ok(TrainConfig::default()),
            "paper" => TrainConfig::from_toml(PAPER_PRESET, "presets/paper.toml"),
            other => Err(Error::Config {
                file: other.to_string(),
                message: "unknown preset (known: default, paper)".into(),
            }),
        }
    }

    /// Checks the values that would otherwise fail deep inside training.
    /// Every number within bounds that keep a run's memory and time finite, the key named in the
    /// message; the relations between keys are checked by [`TrainConfig::validate`] after this.
    fn check_bounds(&self) -> std::result::Result<(), String> {
        use relockit_core::config_file::check_range;
        let (m, l, d, o, r) = (&self.model, &self.loss, &self.data, &self.optim, &self.run);
        let mut checks: Vec<(String, f64, f64, f64)> = vec![
            ("model.in_channels".into(), m.in_channels as f64, 1.0, 3.0),
            ("model.feature_dim".into(), m.feature_dim as f64, 1.0, 512.0),
            (
                "loss.contrastive_weight".into(),
                l.contrastive_weight.into(),
                0.0,
                1e3,
            ),
            ("loss.gn_weight".into(), l.gn_weight.into(), 0.0, 1e3),
            ("loss.margin".into(), l.margin.into(), 0.0, 1e3),
            ("loss.gn_eps".into(), l.gn_eps.into(), 0.0, 1e3),
            (
                "loss.gn_start_percentile".into(),
                l.gn_start_percentile.into(),
                0.0,
                100.0,
            ),
            (
                "loss.gn_start_cap_px".into(),
                l.gn_start_cap_px.into(),
                0.0,
                256.0,
            ),
            (
                "loss.derivative_step".into(),
                l.derivative_step.into(),
                0.0,
                16.0,
            ),
            (
                "loss.negative_min_distance".into(),
                l.negative_min_distance.into(),
                0.0,
                1e3,
            ),
            ("loss.pose_weight".into(), l.pose_weight.into(), 0.0, 1e3),
            (
                "loss.pose_gn_weight".into(),
                l.pose_gn_weight.into(),
                0.0,
                1e3,
            ),
            (
                "loss.pose_points".into(),
                l.pose_points as f64,
                6.0,
                65536.0,
            ),
            (
                "loss.pose_iterations".into(),
                l.pose_iterations as f64,
                1.0,
                100.0,
            ),
            ("loss.pose_lambda".into(), l.pose_lambda.into(), 0.0, 1e6),
            ("loss.pose_huber".into(), l.pose_huber.into(), 0.0, 1e6),
            (
                "loss.pose_scale_px".into(),
                l.pose_scale_px.into(),
                0.01,
                1e4,
            ),
            ("data.batch_pairs".into(), d.batch_pairs as f64, 1.0, 256.0),
            ("data.positives".into(), d.positives as f64, 1.0, 65536.0),
            ("data.negatives".into(), d.negatives as f64, 1.0, 65536.0),
            (
                "data.intra_fraction".into(),
                d.intra_fraction.into(),
                0.0,
                1.0,
            ),
            (
                "data.max_intra_offset".into(),
                d.max_intra_offset as f64,
                0.0,
                1000.0,
            ),
            ("data.min_matches".into(), d.min_matches as f64, 0.0, 1e6),
            ("data.val_pairs".into(), d.val_pairs as f64, 0.0, 1e5),
            ("data.prefetch".into(), d.prefetch as f64, 0.0, 64.0),
            ("data.crop".into(), d.crop as f64, 0.0, 4096.0),
            ("optim.lr".into(), o.lr, 0.0, 10.0),
            ("optim.warmup_steps".into(), o.warmup_steps as f64, 0.0, 1e8),
            (
                "optim.final_lr_fraction".into(),
                o.final_lr_fraction,
                0.0,
                1.0,
            ),
            ("optim.beta_1".into(), o.beta_1.into(), 0.0, 1.0),
            ("optim.beta_2".into(), o.beta_2.into(), 0.0, 1.0),
            ("optim.epsilon".into(), o.epsilon.into(), 0.0, 1.0),
            (
                "optim.grad_clip_norm".into(),
                o.grad_clip_norm.into(),
                0.0,
                1e6,
            ),
            ("run.steps".into(), r.steps as f64, 1.0, 1e8),
            (
                "run.checkpoint_every".into(),
                r.checkpoint_every as f64,
                1.0,
                1e8,
            ),
            (
                "run.visualize_every".into(),
                r.visualize_every as f64,
                0.0,
                1e8,
            ),
        ];
        for (i, w) in m.widths.iter().enumerate() {
            checks.push((format!("model.widths[{i}]"), *w as f64, 1.0, 1024.0));
        }
        if m.widths.len() > 8 {
            return Err(format!(
                "model.widths has {} levels, at most 8",
                m.widths.len()
            ));
        }
        for (i, w) in m.feature_dims.iter().enumerate() {
            checks.push((format!("model.feature_dims[{i}]"), *w as f64, 1.0, 512.0));
        }
        for (name, list, hi) in [
            ("loss.gn_start_radius", &l.gn_start_radius, 64.0),
            ("loss.gn_level_weights", &l.gn_level_weights, 1e3),
            ("loss.level_weights", &l.level_weights, 1e3),
            ("loss.pose_level_weights", &l.pose_level_weights, 1e3),
        ] {
            for (i, v) in list.iter().enumerate() {
                checks.push((format!("{name}[{i}]"), (*v).into(), 0.0, hi));
            }
        }
        for (key, v, lo, hi) in checks {
            check_range(&key, v, lo, hi)?;
        }
        Ok(())
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        self.check_bounds()?;
        let m = &self.model;
        if m.widths.is_empty() || m.widths.contains(&0) {
            return Err("model.widths must list at least one positive width".into());
        }
        if m.feature_dim == 0
            || m.feature_dims.contains(&0)
            || !(m.in_channels == 1 || m.in_channels == 3)
        {
            return Err("model.feature_dim must be > 0 and model.in_channels 1 or 3".into());
        }
        let l = &self.loss;
        if l.gn_start_radius.len() < m.levels() {
            return Err(format!(
                "loss.gn_start_radius has {} entries, the model has {} levels",
                l.gn_start_radius.len(),
                m.levels()
            ));
        }
        if l.gn_start_cap_px <= 0.0 {
            return Err("loss.gn_start_cap_px must be positive".into());
        }
        if !(l.gn_eps > 0.0 && l.derivative_step > 0.0 && l.margin > 0.0) {
            return Err("loss.gn_eps, loss.derivative_step and loss.margin must be > 0".into());
        }
        let d = &self.data;
        if d.batch_pairs == 0 || d.positives == 0 || d.negatives == 0 {
            return Err("data.batch_pairs, data.positives and data.negatives must be > 0".into());
        }
        if d.crop > 0 && !d.crop.is_multiple_of(1 << (m.levels() - 1)) {
            return Err(format!(
                "data.crop = {} must be divisible by {} for a {}-level model",
                d.crop,
                1 << (m.levels() - 1),
                m.levels()
            ));
        }
        if !(0.0..=1.0).contains(&d.intra_fraction) {
            return Err("data.intra_fraction must lie in [0, 1]".into());
        }
        if !(self.optim.lr > 0.0 && self.optim.lr.is_finite()) {
            return Err("optim.lr must be a positive number".into());
        }
        if self.run.steps == 0 || self.run.checkpoint_every == 0 {
            return Err("run.steps and run.checkpoint_every must be > 0".into());
        }
        Ok(())
    }

    /// Weight of level `l`'s loss.
    pub fn level_weight(&self, level: usize) -> f32 {
        self.loss.level_weights.get(level).copied().unwrap_or(1.0)
    }

    /// Weight of level `l`'s Gauss-Newton term (on top of [`Self::level_weight`]).
    pub fn gn_level_weight(&self, level: usize) -> f32 {
        self.loss
            .gn_level_weights
            .get(level)
            .copied()
            .unwrap_or(1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_typos_are_named() {
        let paper = TrainConfig::preset("paper").expect("paper preset");
        assert!(paper.model.widths.len() >= 4);
        let err = TrainConfig::from_toml("[model]\nwidth = [8]\n", "my.toml")
            .expect_err("must be refused");
        let msg = err.to_string();
        assert!(msg.contains("my.toml") && msg.contains("width"), "{msg}");
        let err = TrainConfig::from_toml("[loss]\ngn_start_radius = [1.0]\n", "r.toml")
            .expect_err("must be refused")
            .to_string();
        assert!(err.contains("gn_start_radius"), "{err}");
    }

    /// Every numeric key of the training config (from the struct, so a new key is covered) set to
    /// NaN, infinity, -1, 0 and 1e12: refused with a message naming the key, or one real training
    /// step of that config on a small synthetic batch runs in bounded time without a panic.
    #[test]
    fn every_numeric_training_key_is_checked_or_bounded() {
        use relockit_core::config_file::{
            HOSTILE_NUMBERS, KeyStep, key_name, numeric_keys, with_number,
        };
        let doc = toml::Value::try_from(TrainConfig::default()).expect("as TOML");
        let keys = numeric_keys(&doc);
        assert!(keys.len() > 20, "{} keys", keys.len());
        let mut problems = Vec::new();
        for path in &keys {
            let name = key_name(path);
            let leaf = path
                .iter()
                .rev()
                .find_map(|s| match s {
                    KeyStep::Key(k) => Some(k.clone()),
                    KeyStep::Index(_) => None,
                })
                .unwrap_or_default();
            for v in HOSTILE_NUMBERS {
                let text = toml::to_string(&with_number(&doc, path, v)).expect("serialise");
                let cfg = match TrainConfig::from_toml(&text, "train.toml") {
                    Err(e) => {
                        if !e.to_string().contains(&leaf) {
                            problems.push(format!("{name} = {v}: refused without naming it: {e}"));
                        }
                        continue;
                    }
                    Ok(c) => c,
                };
                // (Named first: an allocation abort would end the process with no other word.)
                eprintln!("bounded run: {name} = {v}");
                let (tx, rx) = std::sync::mpsc::channel();
                std::thread::spawn(move || {
                    let r = std::panic::catch_unwind(|| {
                        let size = 1u32 << cfg.model.levels().clamp(3, 6);
                        crate::bench::time_steps(&cfg, size, 1, &burn::tensor::Device::flex())
                            .map(|_| ())
                    });
                    let _ = tx.send(r);
                });
                match rx.recv_timeout(std::time::Duration::from_secs(60)) {
                    Err(_) => problems.push(format!("{name} = {v}: no answer in 60 s (a hang)")),
                    Ok(Err(_)) => problems.push(format!("{name} = {v}: panicked")),
                    Ok(Ok(Err(e))) if !e.to_string().contains(&leaf) => problems.push(format!(
                        "{name} = {v}: accepted, then failed without naming it: {e}"
                    )),
                    Ok(Ok(_)) => {}
                }
            }
        }
        assert!(problems.is_empty(), "{}", problems.join("\n"));
    }

    #[test]
    fn schedule_warms_up_and_decays() {
        let o = OptimConfig::default();
        assert!(o.lr_at(0, 100) < o.lr_at(10, 100));
        assert!((o.lr_at(o.warmup_steps, 100) - o.lr).abs() < 1e-12);
        let end = o.lr_at(99, 100);
        assert!(end < 0.1 * o.lr && end >= o.lr * o.final_lr_fraction - 1e-12);
    }
}
