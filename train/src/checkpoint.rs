//! The run folder and its checkpoints.
//!
//! ```text
//! <run>/config.json                     resolved config + benchmark + tool version
//! <run>/metrics.csv                     one row per step (losses, learning rate, pairs/s)
//! <run>/validation.csv                  one row per validation
//! <run>/checkpoints/step-NNNNNN/        model.bpk, optimizer.bpk, config.json, feature_stats.json, checksums.json, state.json
//! <run>/best/                           copy of the checkpoint with the lowest validation metric
//! <run>/recording.rrd                   Rerun recording (losses, validation, feature pictures)
//! ```
//!
//! A checkpoint folder is written under a temporary name and renamed when complete, so a killed
//! run never leaves a half-written checkpoint under a real name; `state.json` is its last file.
//! `checksums.json` holds the FNV-1a hash of each weight file, checked on every load: weights
//! damaged after they were written are an error, never a model.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};

use crate::config::{ModelConfig, TrainConfig};
use crate::model::UNet;
use crate::{Error, Result};

/// What a checkpoint knows besides the weights.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CheckpointState {
    /// Optimizer steps done.
    pub step: usize,
    /// Mean training loss over the steps since the previous checkpoint.
    pub train_loss: f64,
    /// Validation metric at this step, when validated (lower is better; see `training.rs`).
    pub val_metric: Option<f64>,
    /// Seconds of training so far (across resumes).
    pub elapsed_s: f64,
}

/// The contents of a checkpoint's `config.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CheckpointConfig {
    pub tool: serde_json::Value,
    pub benchmark: String,
    pub config: TrainConfig,
}

pub fn checkpoints_dir(run: &Path) -> PathBuf {
    run.join("checkpoints")
}

pub fn step_dir(run: &Path, step: usize) -> PathBuf {
    checkpoints_dir(run).join(format!("step-{step:06}"))
}

pub fn best_dir(run: &Path) -> PathBuf {
    run.join("best")
}

fn ck_err(path: &Path, message: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: message.into(),
    }
}

fn io(path: &Path, e: std::io::Error) -> Error {
    relockit_core::Error::io(path, e).into()
}

/// Writes the files of a checkpoint into `dir` atomically (temporary folder, then rename).
fn write_dir(dir: &Path, files: &[(&str, Vec<u8>)]) -> Result<()> {
    let parent = dir
        .parent()
        .ok_or_else(|| ck_err(dir, "no parent folder"))?;
    std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    let name = dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("checkpoint");
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| io(&tmp, e))?;
    for (file, bytes) in files {
        let p = tmp.join(file);
        std::fs::write(&p, bytes).map_err(|e| io(&p, e))?;
    }
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(|e| io(dir, e))?;
    }
    std::fs::rename(&tmp, dir).map_err(|e| io(dir, e))
}

/// Saves model, optimizer, resolved config and state as `checkpoints/step-NNNNNN` (and returns it).
pub fn save(
    run: &Path,
    model: &UNet,
    optim: &ModuleOptimizer,
    config_json: &[u8],
    state: &CheckpointState,
    stats: &crate::feature_stats::FeatureStats,
) -> Result<PathBuf> {
    let dir = step_dir(run, state.step);
    let model_bytes = model
        .clone()
        .into_record()
        .into_bytes()
        .map_err(|e| ck_err(&dir, e.to_string()))?;
    let optim_bytes = optim
        .into_bytes()
        .map_err(|e| ck_err(&dir, e.to_string()))?;
    let state_bytes = serde_json::to_vec_pretty(state).map_err(|e| ck_err(&dir, e.to_string()))?;
    let stats_bytes = serde_json::to_vec_pretty(stats).map_err(|e| ck_err(&dir, e.to_string()))?;
    let (model_bytes, optim_bytes) = (model_bytes.to_vec(), optim_bytes.to_vec());
    let sums: std::collections::BTreeMap<&str, String> = [
        ("model.bpk", checksum(&model_bytes)),
        ("optimizer.bpk", checksum(&optim_bytes)),
    ]
    .into();
    let sums = serde_json::to_vec_pretty(&sums).map_err(|e| ck_err(&dir, e.to_string()))?;
    write_dir(
        &dir,
        &[
            ("model.bpk", model_bytes),
            ("optimizer.bpk", optim_bytes),
            ("config.json", config_json.to_vec()),
            (crate::feature_stats::FILE, stats_bytes),
            (CHECKSUMS, sums),
            ("state.json", state_bytes),
        ],
    )?;
    Ok(dir)
}

/// The file of a checkpoint's weight checksums.
pub const CHECKSUMS: &str = "checksums.json";

/// The checksum of a weight file's bytes (FNV-1a, hex).
fn checksum(bytes: &[u8]) -> String {
    format!("{:016x}", relockit_core::hash::fnv1a(bytes))
}

/// Reads weight file `name` of checkpoint `dir`, checked against its `checksums.json` (a
/// checkpoint written before checksums has none to check).
fn read_checked(dir: &Path, name: &str) -> Result<Vec<u8>> {
    let p = dir.join(name);
    let bytes = std::fs::read(&p).map_err(|e| io(&p, e))?;
    let sums = dir.join(CHECKSUMS);
    if sums.exists() {
        let text = std::fs::read_to_string(&sums).map_err(|e| io(&sums, e))?;
        let map: std::collections::BTreeMap<String, String> = serde_json::from_str(&text)
            .map_err(|e| ck_err(&sums, format!("unreadable checksums: {e}")))?;
        if let Some(want) = map.get(name)
            && *want != checksum(&bytes)
        {
            return Err(ck_err(
                &p,
                format!(
                    "does not match its checksum in {CHECKSUMS} ({want}, the file has {}): the file was damaged after it was written; use another checkpoint or train again",
                    checksum(&bytes)
                ),
            ));
        }
    }
    Ok(bytes)
}

/// Copies checkpoint `from` to `<run>/best` (atomically).
pub fn mark_best(run: &Path, from: &Path) -> Result<()> {
    let mut files = Vec::new();
    for name in [
        "model.bpk",
        "config.json",
        crate::feature_stats::FILE,
        CHECKSUMS,
        "state.json",
    ] {
        let p = from.join(name);
        if (name == crate::feature_stats::FILE || name == CHECKSUMS) && !p.exists() {
            continue; // a checkpoint made before feature statistics or checksums were stored
        }
        files.push((name, std::fs::read(&p).map_err(|e| io(&p, e))?));
    }
    write_dir(&best_dir(run), &files)
}

/// Reads a checkpoint's `state.json`.
pub fn read_state(dir: &Path) -> Result<CheckpointState> {
    let p = dir.join("state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
    serde_json::from_str(&text).map_err(|e| ck_err(&p, format!("unreadable state: {e}")))
}

/// Reads a checkpoint's `config.json`.
pub fn read_config(dir: &Path) -> Result<CheckpointConfig> {
    let p = dir.join("config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        ck_err(
            dir,
            format!("no config.json ({e}): is this a relockit checkpoint folder (checkpoints/step-N or best)?"),
        )
    })?;
    serde_json::from_str(&text).map_err(|e| ck_err(&p, format!("unreadable config: {e}")))
}

/// The complete checkpoints of a run, oldest first.
pub fn list(run: &Path) -> Vec<(usize, PathBuf)> {
    let Ok(rd) = std::fs::read_dir(checkpoints_dir(run)) else {
        return Vec::new();
    };
    let mut out: Vec<(usize, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let step = name.strip_prefix("step-")?.parse().ok()?;
            Some((step, e.path()))
        })
        .filter(|(_, p)| p.join("state.json").is_file())
        .collect();
    out.sort();
    out
}

/// The model of checkpoint `dir`, built for `cfg` on `device`. A checkpoint of another model
/// configuration, or a truncated or corrupt `model.bpk`, is an error naming the file.
pub fn load_model(dir: &Path, cfg: &ModelConfig, device: &Device) -> Result<UNet> {
    let saved = read_config(dir)?;
    if &saved.config.model != cfg {
        return Err(ck_err(
            dir,
            format!(
                "trained with model {:?}, but the config asks for {:?}: use the checkpoint's own \
                 config (its config.json) or train a new run",
                saved.config.model, cfg
            ),
        ));
    }
    let p = dir.join("model.bpk");
    let bytes = read_checked(dir, "model.bpk")?;
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| ck_err(&p, format!("corrupt or truncated weights: {e}")))?;
    UNet::new(cfg, device)
        .try_load_record(record)
        .map_err(|e| ck_err(&p, format!("weights do not fit the model: {e}")))
}

/// The optimizer state of checkpoint `dir`.
pub fn load_optimizer(dir: &Path, optim: ModuleOptimizer) -> Result<ModuleOptimizer> {
    let p = dir.join("optimizer.bpk");
    let bytes = read_checked(dir, "optimizer.bpk")?;
    optim
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| ck_err(&p, format!("corrupt or truncated optimizer state: {e}")))
}

/// A checkpoint's model with its own configuration (for inference).
pub fn load_any(dir: &Path, device: &Device) -> Result<(UNet, TrainConfig)> {
    let saved = read_config(dir)?;
    let model = load_model(dir, &saved.config.model, device)?;
    Ok((model, saved.config))
}

/// All weights of a checkpoint's model as one vector, in module order (for comparing runs: the
/// `.bpk` bytes also hold random parameter ids, so equal weights do not mean equal files).
pub fn weights(dir: &Path, device: &Device) -> Result<Vec<f32>> {
    let (model, _) = load_any(dir, device)?;
    Ok(model_weights(&model))
}

/// All weights of `model` as one vector, in module order.
pub fn model_weights(model: &UNet) -> Vec<f32> {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Tensor;
    struct Collect(Vec<f32>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Ok(v) = param.val().into_data().try_to_vec::<f32>() {
                self.0.extend(v);
            }
        }
    }
    let mut c = Collect(Vec::new());
    model.visit(&mut c);
    c.0
}

/// Makes `<run>/best` a loadable copy of the checkpoint with the lowest validation metric among
/// the checkpoints that load (for a `best/` that was damaged after training). Returns the step
/// chosen, or `None` when no checkpoint of the run loads.
pub fn repair_best(run: &Path, device: &Device) -> Result<Option<usize>> {
    let mut chosen: Option<(f64, usize, PathBuf)> = None;
    for (step, dir) in list(run) {
        let Ok(state) = read_state(&dir) else {
            continue;
        };
        let Some(metric) = state.val_metric else {
            continue;
        };
        if load_any(&dir, device).is_err() {
            continue;
        }
        if chosen.as_ref().is_none_or(|(m, _, _)| metric < *m) {
            chosen = Some((metric, step, dir));
        }
    }
    match chosen {
        Some((_, step, dir)) => {
            mark_best(run, &dir)?;
            Ok(Some(step))
        }
        None => Ok(None),
    }
}
