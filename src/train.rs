//! `relockit train`, `relockit features` and `relockit bench train`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use relockit_train::TrainConfig;
use relockit_train::config::LossMode;

/// The config of a run: a preset, then a TOML file, then command-line overrides.
pub fn resolve_config(
    preset: &str,
    file: Option<&Path>,
    loss: Option<LossMode>,
    steps: Option<usize>,
    seed: Option<u64>,
) -> Result<TrainConfig> {
    let mut cfg = match file {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            if preset != "default" {
                bail!("give either --preset or --config, not both");
            }
            TrainConfig::from_toml(&text, &p.display().to_string())?
        }
        None => TrainConfig::preset(preset)?,
    };
    if let Some(l) = loss {
        cfg.loss.mode = l;
    }
    if let Some(s) = steps {
        cfg.run.steps = s;
    }
    if let Some(s) = seed {
        cfg.run.seed = s;
    }
    cfg.validate()
        .map_err(|m| anyhow::anyhow!("training config: {m}"))?;
    Ok(cfg)
}

/// The default run folder of a loss mode.
pub fn default_out(benchmark: &Path, mode: LossMode) -> PathBuf {
    let name = match mode {
        LossMode::Both => "gn",
        LossMode::Contrastive => "contrastive",
        LossMode::Gn => "gn-only",
        LossMode::Pose => "pose",
    };
    benchmark.join("training").join(name)
}

#[allow(clippy::too_many_arguments)]
pub fn train(
    benchmark: &Path,
    alignment: Option<&Path>,
    out: Option<&Path>,
    cfg: TrainConfig,
    resume: bool,
    device: &str,
    record: bool,
    progress: bool,
    early_stop: Option<relockit_train::training::EarlyStop<'_>>,
) -> Result<relockit_train::training::TrainSummary> {
    let alignment = alignment.map_or_else(|| benchmark.join("alignment"), Path::to_path_buf);
    let out = out.map_or_else(|| default_out(benchmark, cfg.loss.mode), Path::to_path_buf);
    let say = |m: &str| eprintln!("{m}");
    let opts = relockit_train::training::TrainOptions {
        benchmark: benchmark.to_path_buf(),
        alignment,
        out: out.clone(),
        config: cfg,
        resume,
        device: relockit_train::device(device)?,
        record,
        progress,
        say: &say,
        early_stop,
    };
    let t = Instant::now();
    let s = relockit_train::training::train(&opts)
        .with_context(|| format!("training into {}", out.display()))?;
    println!(
        "trained steps {}..{} in {:.1} s ({:.2} pairs/s); loss {} -> {}",
        s.started_at_step,
        s.steps,
        t.elapsed().as_secs_f64(),
        s.pairs_per_s,
        s.first_loss.map_or("-".into(), |v| format!("{v:.4}")),
        s.last_loss.map_or("-".into(), |v| format!("{v:.4}")),
    );
    if let (Some(step), Some(m)) = (s.best_step, s.best_metric) {
        println!(
            "best checkpoint: step {step}, validation |mu - u_b| {m:.3} px -> {}",
            relockit_train::checkpoint::best_dir(&out).display()
        );
    }
    let summary = out.join("summary.json");
    relockit_core::atomic::write_bytes(&summary, serde_json::to_string_pretty(&s)?.as_bytes())?;
    Ok(s)
}

pub fn features(checkpoint: &Path, image: &Path, out: &Path, device: &str) -> Result<()> {
    let dev = relockit_train::device(device)?;
    let files = relockit_train::inference::write_features(checkpoint, image, out, &dev)
        .with_context(|| {
            format!(
                "features of {} with {}",
                image.display(),
                checkpoint.display()
            )
        })?;
    for f in files {
        println!("{}", f.display());
    }
    Ok(())
}

/// Forward + backward + Adam step timing on random images of the config's size, and the forward
/// pass alone on one image of each of `inference_sizes`.
pub fn bench(
    cfg: &TrainConfig,
    size: u32,
    steps: usize,
    device: &str,
    inference_sizes: &[u32],
    json: bool,
) -> Result<()> {
    use relockit_train::bench::{time_inference, time_steps};
    let dev = relockit_train::device(device)?;
    let r = time_steps(cfg, size, steps, &dev)?;
    let inference = inference_sizes
        .iter()
        .map(|&s| time_inference(cfg, s, steps, &dev).map(|t| (s, t)))
        .collect::<relockit_train::Result<Vec<_>>>()?;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let rss = relockit_core::memory::peak_rss_mib();
    if json {
        let v = serde_json::json!({
            "config": cfg,
            "size": size,
            "device": device,
            "threads": threads,
            "backend_conv": relockit_train::model::backend_conv(),
            "burn_autodiff": relockit_train::model::burn_autodiff(),
            "steps": steps,
            "step_s": r.step_s,
            "forward_s": r.forward_s,
            "pairs_per_s": cfg.data.batch_pairs as f64 / r.step_s,
            "inference": inference.iter().map(|(s, (t, b))| serde_json::json!({"size": s, "forward_s": t, "burn_forward_s": b})).collect::<Vec<_>>(),
            "peak_rss_mib": rss,
        });
        println!("{v}");
        return Ok(());
    }
    let loss = match cfg.loss.mode {
        LossMode::Pose => format!(
            "loss pose: {} points, {} steps per level",
            cfg.loss.pose_points, cfg.loss.pose_iterations
        ),
        m => format!("loss {m:?}").to_lowercase(),
    };
    println!(
        "train step ({} pairs of {size}x{size}, widths {:?}, D = {} (per level {:?}), {} matches + {} non-matches per pair, {loss}, device {device}, {threads} threads, {}):",
        cfg.data.batch_pairs,
        cfg.model.widths,
        cfg.model.feature_dim,
        cfg.model.feature_dims,
        cfg.data.positives,
        cfg.data.negatives,
        relockit_train::model::training_pass(&dev),
    );
    println!(
        "  median {:.3} s per step (forward + backward + Adam; the forward pass alone {:.3} s) -> {:.2} pairs/s",
        r.step_s,
        r.forward_s,
        cfg.data.batch_pairs as f64 / r.step_s,
    );
    for (s, (t, b)) in &inference {
        println!(
            "  inference, one {s}x{s} image: median {t:.4} s (forward only, as `features` and the tracker run it; burn's forward {b:.4} s)"
        );
    }
    println!(
        "  peak RSS {}",
        rss.map_or("?".into(), |m| format!("{m:.0} MiB"))
    );
    Ok(())
}
