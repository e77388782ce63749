//! `relockit reproduce <preset>`: the paper's experiment end to end, resumable, with a report.
//!
//! ```text
//! OUT/benchmark/                     generate-benchmark (the preset's scene)
//! OUT/benchmark/alignment/<r>__<q>/  align-sequences --all (lidar ground truth + correspondences)
//! OUT/benchmark/training/gn/         train --loss both        (GN-Net)
//! OUT/benchmark/training/contrastive train --loss contrastive (the ablation)
//! OUT/benchmark/evaluation/val-select/<run>-step-N/  select: every checkpoint on a fixed spread
//!                                    subset of validation pairs; each run's best AUC is chosen
//!                                    (selection.json: the choice, for the jobs after it)
//! OUT/benchmark/evaluation/test/     evaluate: identity (no tracking), indirect, xfeat, gray, both
//!                                    models' chosen checkpoints; every statistic of the report
//!                                    (shards/I-of-N/: an evaluation job's slice of the pairs)
//! OUT/stages.json                    per stage: seconds (summed over runs), runs, done
//! OUT/jobs/<stage>[-I-of-N].json     the same per job of `--stage` (host, Slurm job id)
//! OUT/report/                        README.md, report.json, cumulative plots, configs/
//! ```
//!
//! `--stage S [--shard I/N]` runs one stage (or a slice of it) alone, for a batch scheduler
//! (`relockit slurm` chains the jobs); the earlier stages must be done. A plain `reproduce` then
//! checks and reuses everything, merges the evaluation's shards and writes the report.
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

use anyhow::{Context, Result, anyhow, bail};
use relockit_core::dataset::Dataset;
use relockit_core::shard::Shard;

use journal::Stages;
use methods::method_specs;
pub use preset::resolve;
use report::write_report;
use select::select_stage;
pub(crate) use select::{checkpoint_auc, select_subset};
use stages::{align_stage, evaluate_stage, generate_stage, train_stage};

/// One stage of the pipeline, run alone by `reproduce --stage` (a cluster job); the report is
/// written by a plain `reproduce`, which checks and reuses every stage's output and merges the
/// evaluation's shards.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Stage {
    Generate,
    Align,
    TrainGn,
    TrainContrastive,
    TrainPose,
    Select,
    Evaluate,
}

impl Stage {
    /// The stage's name in `stages.json` and job names.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Generate => "generate",
            Stage::Align => "align",
            Stage::TrainGn => "train-gn",
            Stage::TrainContrastive => "train-contrastive",
            Stage::TrainPose => "train-pose",
            Stage::Select => "select",
            Stage::Evaluate => "evaluate",
        }
    }

    /// Whether `--shard` splits this stage.
    pub fn shards(self) -> bool {
        matches!(self, Stage::Generate | Stage::Align | Stage::Evaluate)
    }
}

pub struct Options {
    /// A preset name (smoke, medium, paper) or a scene file.
    pub preset: String,
    pub out: PathBuf,
    pub steps: Option<usize>,
    /// About this many spread validation pairs choose each model's checkpoint.
    pub select_pairs: usize,
    pub device: String,
    pub progress: bool,
    /// Only this stage (the earlier ones must be done).
    pub stage: Option<Stage>,
    /// With `stage`: only this slice of its work.
    pub shard: Shard,
    /// Both models' training config (the loss is set per model; `steps` still overrides),
    /// instead of the preset's.
    pub train_config: Option<PathBuf>,
    /// Training seeds per model (runs `gn`, `gn-seed1`, ...).
    pub seeds: usize,
    /// One more GN-Net run on correspondences from the renderer's exact truth (`gn-truth`).
    pub truth_run: bool,
    /// The pose-loss model too (`pose`, `pose-seed1`, ...: `--loss pose`, every seed).
    pub pose_run: bool,
}

/// One training run of the pipeline.
struct RunPlan {
    /// The run folder's name (`gn`, `gn-seed1`, `contrastive`, `gn-truth`).
    name: String,
    loss: relockit_train::config::LossMode,
    seed_offset: u64,
    labels: stages::Labels,
    stage: Stage,
}

/// The runs: every seed of both models (and of the pose-loss model), then GN-Net on exact-truth
/// labels.
fn run_plans(opts: &Options) -> Vec<RunPlan> {
    use relockit_train::config::LossMode;
    let mut v = Vec::new();
    let mut models = vec![
        (LossMode::Both, "gn", Stage::TrainGn),
        (
            LossMode::Contrastive,
            "contrastive",
            Stage::TrainContrastive,
        ),
    ];
    if opts.pose_run {
        models.push((LossMode::Pose, "pose", Stage::TrainPose));
    }
    for (loss, base, stage) in models {
        for seed in 0..opts.seeds.max(1) {
            v.push(RunPlan {
                name: if seed == 0 {
                    base.to_owned()
                } else {
                    format!("{base}-seed{seed}")
                },
                loss,
                seed_offset: seed as u64,
                labels: stages::Labels::Lidar,
                stage,
            });
        }
    }
    if opts.truth_run {
        v.push(RunPlan {
            name: "gn-truth".into(),
            loss: LossMode::Both,
            seed_offset: 0,
            labels: stages::Labels::Truth,
            stage: Stage::TrainGn,
        });
    }
    v
}

/// `runs/PRESET`, or `runs/<stem>` for a scene file.
pub fn default_out(target: &str) -> PathBuf {
    let stem = std::path::Path::new(target)
        .file_stem()
        .map_or_else(|| target.to_owned(), |s| s.to_string_lossy().into_owned());
    PathBuf::from("runs").join(stem)
}

pub fn reproduce(opts: &Options) -> Result<()> {
    let (p, scene) = resolve(&opts.preset)?;
    if p.name != opts.preset {
        eprintln!(
            "scene file {}: {}",
            scene.display(),
            match &opts.train_config {
                Some(f) => format!("trained with {}", f.display()),
                None => format!(
                    "trained with the {} preset's settings (the nearest image width)",
                    p.name
                ),
            }
        );
    }
    std::fs::create_dir_all(&opts.out).with_context(|| opts.out.display().to_string())?;
    let bench = opts.out.join("benchmark");
    let only = opts.stage;
    if opts.shard != Shard::ALL && !only.is_some_and(Stage::shards) {
        bail!("--shard splits one stage: give --stage generate, align or evaluate");
    }
    let mut stages = match only {
        None => Stages::open(opts.out.join("stages.json"))?,
        Some(stage) => {
            let jobs = opts.out.join("jobs");
            std::fs::create_dir_all(&jobs).with_context(|| jobs.display().to_string())?;
            let name = if opts.shard == Shard::ALL {
                stage.name().to_owned()
            } else {
                format!("{}-{}", stage.name(), opts.shard.folder())
            };
            Stages::open(jobs.join(format!("{name}.json")))?
        }
    };
    let want = |s: Stage| only.is_none_or(|o| o == s);
    let last = |s: Stage| only == Some(s);

    if want(Stage::Generate) {
        stages.run("generate", || {
            generate_stage(&scene, &bench, opts.shard, opts.progress)
        })?;
    }
    if last(Stage::Generate) {
        return Ok(());
    }
    if !relockit_core::dataset::Layout::new(&bench)
        .manifest()
        .is_file()
    {
        bail!(
            "{} holds no benchmark yet: run `relockit reproduce {} --out {}` without --stage, or its generate stage first (--stage generate)",
            bench.display(),
            opts.preset,
            opts.out.display()
        );
    }
    let ds = Dataset::open(&bench).with_context(|| format!("opening {}", bench.display()))?;
    let pairs = crate::align::all_alignment_pairs(&ds);
    if want(Stage::Align) {
        // The lidar labels of every sequence pair, and the exact-truth labels for the truth run.
        let mut all: Vec<(stages::Labels, String, String)> = pairs
            .iter()
            .map(|(r, q)| (stages::Labels::Lidar, r.clone(), q.clone()))
            .collect();
        if opts.truth_run {
            all.extend(
                pairs
                    .iter()
                    .map(|(r, q)| (stages::Labels::Truth, r.clone(), q.clone())),
            );
        }
        let mine = &all[opts.shard.range(all.len())];
        stages.run("align", || align_stage(&bench, mine))?;
    }
    if last(Stage::Align) {
        return Ok(());
    }

    let mut runs = Vec::new();
    let stop_subset = select::select_subset(&bench, opts.select_pairs)?.0;
    for plan in run_plans(opts) {
        let mut cfg = match &opts.train_config {
            Some(file) => crate::train::resolve_config(
                "default",
                Some(file),
                Some(plan.loss),
                opts.steps,
                None,
            )?,
            None => {
                let mut cfg = crate::train::resolve_config(
                    p.train_preset,
                    None,
                    Some(plan.loss),
                    opts.steps.or((p.steps > 0).then_some(p.steps)),
                    None,
                )?;
                if let Some(c) = p.crop {
                    cfg.data.crop = c;
                }
                if let Some(every) = p.checkpoint_every {
                    cfg.run.checkpoint_every = every;
                }
                cfg
            }
        };
        cfg.run.seed += plan.seed_offset;
        cfg.validate()
            .map_err(|m| anyhow!("training config of preset {}: {m}", opts.preset))?;
        let run = bench.join("training").join(&plan.name);
        if want(plan.stage) {
            let stop = stages::StopRule {
                patience: p.patience,
                subset: stop_subset,
            };
            let label = format!("train-{}", plan.name);
            stages.run(&label, || {
                train_stage(
                    &bench,
                    &run,
                    plan.labels,
                    cfg,
                    &opts.device,
                    opts.progress,
                    Some(stop),
                )
            })?;
        }
        runs.push((plan.stage, run));
    }
    if only.is_some_and(|s| {
        matches!(
            s,
            Stage::TrainGn | Stage::TrainContrastive | Stage::TrainPose
        )
    }) {
        return Ok(());
    }
    let runs: Vec<PathBuf> = runs.into_iter().map(|(_, r)| r).collect();

    let selection = if want(Stage::Select) {
        stages.run("select", || {
            select_stage(&bench, &runs, opts.select_pairs, &opts.device)
        })?
    } else {
        // A job of the evaluation alone takes the choice the select job wrote.
        select::read_selection(&bench)?
    };
    if last(Stage::Select) {
        return Ok(());
    }
    let specs = method_specs(&runs, &selection)?;
    let summary = stages.run("evaluate", || {
        evaluate_stage(&bench, &specs, opts.shard, &opts.device)
    })?;
    if last(Stage::Evaluate) {
        return Ok(());
    }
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
