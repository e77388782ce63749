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

pub(super) fn align_stage(bench: &Path, pairs: &[(String, String)]) -> Result<((), String)> {
    let root = bench.join("alignment");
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
    crate::align::align(
        bench,
        &todo,
        None,
        &relockit_align::config::AlignConfig::default(),
        Some(&root),
        None,
    )?;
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

pub(super) fn train_stage(
    bench: &Path,
    run: &Path,
    cfg: relockit_train::TrainConfig,
    device: &str,
    progress: bool,
) -> Result<((), String)> {
    let steps = cfg.run.steps;
    let resume = !relockit_train::checkpoint::list(run).is_empty();
    crate::train::train(bench, None, Some(run), cfg, resume, device, true, progress)?;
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
    Ok((
        (),
        format!(
            "{steps} steps; best step {} (validation |mu - u_b| {:.3} px)",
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
