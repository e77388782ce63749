//! The stages of `reproduce`, each checking what an earlier run left before reusing it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use rayon::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::shard::Shard;
use relockit_track::evaluate::{Subset, Summary};

/// Benchmark images and depth maps that do not decode are named and deleted, then
/// `generate-benchmark` (resumable) renders whatever is missing. A shard (a cluster job) only
/// renders its slice; the whole stage, run after the shards, checks every file.
pub(super) fn generate_stage(
    scene: &Path,
    bench: &Path,
    shard: Shard,
    progress: bool,
) -> Result<((), String)> {
    let mut removed = 0;
    if shard == Shard::ALL
        && let Ok(ds) = Dataset::open(bench)
    {
        let mut files = Vec::new();
        for s in &ds.manifest.sequences {
            for c in &ds.manifest.rig().cameras {
                for f in 0..s.num_frames {
                    files.push((s.name.clone(), c.name.clone(), f));
                }
            }
        }
        let bad: Vec<(PathBuf, String)> = files
            .par_iter()
            .flat_map_iter(|(s, c, f)| {
                let mut v = Vec::new();
                let (rgb, depth) = (ds.layout.rgb(s, c, *f), ds.layout.depth(s, c, *f));
                if rgb.is_file()
                    && let Err(e) = ds.rgb(s, c, *f)
                {
                    v.push((rgb, e.to_string()));
                }
                if depth.is_file()
                    && let Err(e) = ds.depth(s, c, *f)
                {
                    v.push((depth, e.to_string()));
                }
                v
            })
            .collect();
        for (path, why) in &bad {
            eprintln!("corrupt benchmark file, rendering it again: {why}");
            std::fs::remove_file(path).with_context(|| path.display().to_string())?;
        }
        removed = bad.len();
    }
    let opts = relockit_gen::pipeline::GenerateOptions {
        shard,
        max_images: None,
        progress,
        lidar_only: false,
    };
    let say = |m: &str| eprintln!("{m}");
    let s = relockit_gen::pipeline::generate(scene, bench, &opts, &say)
        .with_context(|| format!("generating the benchmark of {}", scene.display()))?;
    Ok((
        (),
        format!(
            "{} images: {} rendered, {} reused, {removed} corrupt files redone; {}",
            s.images_in_shard, s.images_rendered, s.images_skipped, s.variant
        ),
    ))
}

/// Why an alignment folder cannot be reused, if it cannot.
pub(super) fn alignment_problem(dir: &Path) -> Option<String> {
    relockit_core::outputs::alignment::verify(dir)
        .err()
        .map(|e| e.to_string())
}

/// The labels an alignment folder's correspondences come from: the lidar alignment
/// (`alignment/`, the pipeline's ground truth) or the renderer's exact truth
/// (`alignment-truth/`, for the run that measures what the lidar labels' error costs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Labels {
    Lidar,
    Truth,
}

impl Labels {
    pub(super) fn root(self, bench: &Path) -> PathBuf {
        bench.join(match self {
            Labels::Lidar => "alignment",
            Labels::Truth => "alignment-truth",
        })
    }
}

/// Aligns the sequence pairs of `pairs` (each with its labels) that have no usable folder yet.
pub(super) fn align_stage(
    bench: &Path,
    pairs: &[(Labels, String, String)],
) -> Result<((), String)> {
    let mut notes = Vec::new();
    for labels in [Labels::Lidar, Labels::Truth] {
        let mine: Vec<(String, String)> = pairs
            .iter()
            .filter(|p| p.0 == labels)
            .map(|(_, r, q)| (r.clone(), q.clone()))
            .collect();
        if mine.is_empty() {
            continue;
        }
        let (_, note) = align_labels(bench, &mine, labels)?;
        notes.push(match labels {
            Labels::Lidar => note,
            Labels::Truth => format!("exact-truth labels: {note}"),
        });
    }
    Ok(((), notes.join("; ")))
}

fn align_labels(bench: &Path, pairs: &[(String, String)], labels: Labels) -> Result<((), String)> {
    let root = labels.root(bench);
    let mut cfg = relockit_align::config::AlignConfig::default();
    if labels == Labels::Truth {
        cfg.correspondences_from = relockit_align::config::CorrespondencesFrom::GroundTruth;
    }
    let (mut todo, mut redone) = (Vec::new(), 0);
    for (r, q) in pairs {
        let dir = root.join(format!("{r}__{q}"));
        if dir.exists() {
            match alignment_problem(&dir) {
                None => continue,
                Some(why) => {
                    eprintln!(
                        "alignment {r}__{q} is incomplete or corrupt, aligning it again: {why}"
                    );
                    std::fs::remove_dir_all(&dir).with_context(|| dir.display().to_string())?;
                    redone += 1;
                }
            }
        }
        todo.push((r.clone(), q.clone()));
    }
    // The sequence pairs are independent: `align` runs as many at once as there are cores.
    crate::align::align(bench, &todo, None, &cfg, Some(&root), None)?;
    for (r, q) in &todo {
        let dir = root.join(format!("{r}__{q}"));
        if let Some(why) = alignment_problem(&dir) {
            bail!("alignment {r}__{q} wrote an unusable folder: {why}");
        }
    }
    Ok((
        (),
        format!(
            "{} sequence pairs: {} reused, {} aligned ({redone} of them redone)",
            pairs.len(),
            pairs.len() - todo.len(),
            todo.len()
        ),
    ))
}

/// How a training run of `reproduce` stops early: after `patience` checkpoints without a better
/// validation tracking AUC on `subset` (the select stage's pairs, whose rows it then reuses).
pub(super) struct StopRule {
    pub(super) patience: usize,
    pub(super) subset: Subset,
}

pub(super) fn train_stage(
    bench: &Path,
    run: &Path,
    labels: Labels,
    cfg: relockit_train::TrainConfig,
    device: &str,
    progress: bool,
    stop: Option<StopRule>,
) -> Result<((), String)> {
    let steps = cfg.run.steps;
    let resume = !relockit_train::checkpoint::list(run).is_empty();
    let name = run
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().to_string());
    let score = |step: usize, dir: &Path| -> relockit_train::Result<f64> {
        let subset = stop.as_ref().map_or(Subset::ALL, |s| s.subset);
        super::select::checkpoint_auc(bench, &name, step, dir, subset, device)
            .map_err(|e| relockit_train::Error::Other(format!("validation tracking: {e:#}")))
    };
    let early =
        stop.as_ref()
            .filter(|s| s.patience > 0)
            .map(|s| relockit_train::training::EarlyStop {
                patience: s.patience,
                score: &score,
            });
    let alignment = labels.root(bench);
    let summary = crate::train::train(
        bench,
        Some(&alignment),
        Some(run),
        cfg,
        resume,
        device,
        true,
        progress,
        early,
    )?;
    let dev = relockit_train::device(device)?;
    let best = relockit_train::checkpoint::best_dir(run);
    if let Err(e) = relockit_train::checkpoint::load_any(&best, &dev) {
        eprintln!(
            "the best checkpoint does not load ({e}); choosing it again from the checkpoints"
        );
        let step = relockit_train::checkpoint::repair_best(run, &dev)?.ok_or_else(|| {
            anyhow!(
                "no checkpoint of {} loads: delete it and run again",
                run.display()
            )
        })?;
        eprintln!("best checkpoint: step {step}");
    }
    let st = relockit_train::checkpoint::read_state(&best)?;
    let stopped = match summary
        .early_stop
        .as_ref()
        .and_then(|r| r.stopped_at.map(|at| (at, r)))
    {
        Some((at, r)) => format!(
            "; stopped early at step {at} (best validation AUC at step {})",
            r.best_step.unwrap_or(0)
        ),
        None => String::new(),
    };
    Ok((
        (),
        format!(
            "{}: {} of {steps} steps{stopped}; best one-step step {} (validation |mu - u_b| {:.3} px)",
            name,
            summary.steps,
            st.step,
            st.val_metric.unwrap_or(f64::NAN)
        ),
    ))
}

/// The test evaluation of `specs`; a shard (a cluster job) tracks its slice of the pairs into
/// `evaluation/test/shards/I-of-N/`, and the whole stage takes the shards' rows first.
pub(super) fn evaluate_stage(
    bench: &Path,
    specs: &[String],
    shard: Shard,
    device: &str,
) -> Result<(Summary, String)> {
    let out = bench.join("evaluation").join("test");
    let subset = Subset {
        shard,
        ..Subset::ALL
    };
    let s = crate::track::evaluate(bench, "test", specs, None, Some(&out), subset, device)?;
    // Every method must have a row for every pair (failures included).
    for (m, by) in &s.scores {
        let n = by.get("all").map_or(0, |sc| sc.pairs);
        if n != s.pairs {
            bail!("{m}: {n} of {} pairs in its results", s.pairs);
        }
    }
    let note = s
        .scores
        .iter()
        .map(|(m, by)| format!("{m} AUC {:.3}", by.get("all").map_or(f64::NAN, |x| x.auc)))
        .collect::<Vec<_>>()
        .join(", ");
    let note = format!("{} test pairs; {note}", s.pairs);
    Ok((s, note))
}
