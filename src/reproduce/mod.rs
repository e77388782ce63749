//! `relockit reproduce <preset>`: the paper's experiment end to end, resumable, with a report.
//!
//! ```text
//! OUT/benchmark/                     generate-benchmark (the preset's scene)
//! OUT/benchmark/alignment/<r>__<q>/  align-sequences --all (lidar ground truth + correspondences)
//! OUT/benchmark/training/gn/         train --loss both        (GN-Net)
//! OUT/benchmark/training/contrastive train --loss contrastive (the ablation)
//! OUT/benchmark/evaluation/val-select/<run>-step-N/  select: every checkpoint on a fixed spread
//!                                    subset of validation pairs; each run's best AUC is chosen
//! OUT/benchmark/evaluation/test/     evaluate: identity (no tracking), indirect, gray, both
//!                                    models' chosen checkpoints; every statistic of the report
//! OUT/stages.json                    per stage: seconds (summed over runs), runs, done
//! OUT/report/                        README.md, report.json, cumulative plots, configs/
//! ```
//!
//! Every stage is checked before its output is reused: benchmark images and depth maps must
//! decode (a corrupt one is named, deleted and rendered again), an alignment's files and every
//! correspondence `.npy` must read with the counts of its index (else the pair is aligned again),
//! a training run resumes from its newest loadable checkpoint and its `best/` must load (else it is
//! rebuilt from the checkpoints), and an evaluation's rows must parse and have been made with the
//! chosen checkpoint and the same tracker config (else they are tracked again).

mod journal;
mod methods;
mod preset;
mod report;
mod select;
mod stages;

use std::path::PathBuf;

use anyhow::{Context, Result, anyhow};
use relockit_core::dataset::Dataset;

use journal::Stages;
use methods::method_specs;
use preset::{preset, scene_file};
use report::write_report;
use select::select_stage;
use stages::{align_stage, evaluate_stage, generate_stage, train_stage};

pub struct Options {
    pub preset: String,
    pub out: PathBuf,
    pub steps: Option<usize>,
    /// About this many spread validation pairs choose each model's checkpoint.
    pub select_pairs: usize,
    pub device: String,
    pub progress: bool,
}

pub fn reproduce(opts: &Options) -> Result<()> {
    let p = preset(&opts.preset)?;
    let scene = scene_file(p.scene)?;
    std::fs::create_dir_all(&opts.out).with_context(|| opts.out.display().to_string())?;
    let bench = opts.out.join("benchmark");
    let mut stages = Stages::open(opts.out.join("stages.json"))?;

    stages.run("generate", || generate_stage(&scene, &bench, opts.progress))?;
    let ds = Dataset::open(&bench).with_context(|| format!("opening {}", bench.display()))?;
    let pairs = crate::align::all_alignment_pairs(&ds);
    stages.run("align", || align_stage(&bench, &pairs))?;

    let mut runs = Vec::new();
    use relockit_train::config::LossMode;
    for (loss, name) in [
        (LossMode::Both, "gn"),
        (LossMode::Contrastive, "contrastive"),
    ] {
        let mut cfg = crate::train::resolve_config(
            p.train_preset,
            None,
            Some(loss),
            opts.steps.or((p.steps > 0).then_some(p.steps)),
            None,
        )?;
        if let Some(c) = p.crop {
            cfg.data.crop = c;
        }
        cfg.validate()
            .map_err(|m| anyhow!("training config of preset {}: {m}", opts.preset))?;
        let run = bench.join("training").join(name);
        stages.run(&format!("train-{name}"), || {
            train_stage(&bench, &run, cfg, &opts.device, opts.progress)
        })?;
        runs.push(run);
    }

    let selection = stages.run("select", || {
        select_stage(&bench, &runs, opts.select_pairs, &opts.device)
    })?;
    let specs = method_specs(&runs, &selection)?;
    let summary = stages.run("evaluate", || evaluate_stage(&bench, &specs, &opts.device))?;
    let so_far = stages.stages.clone();
    stages.run("report", || {
        write_report(
            opts, &scene, &bench, &pairs, &runs, &summary, &selection, &so_far,
        )
        .map(|dir| ((), format!("report in {}", dir.display())))
    })?;
    let report = opts.out.join("report");
    println!(
        "report written to {} (README.md, report.json, cumulative.png/svg, configs/)",
        report.display()
    );
    println!(
        "open everything in the Rerun viewer: relockit view {}",
        bench.display()
    );
    Ok(())
}
