//! `OUT/report/`: README.md with every table, report.json, the plots and the resolved configs.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow};
use relockit_core::dataset::Dataset;
use relockit_track::evaluate::Summary;
use serde::Serialize;

use super::Options;
use super::journal::StageRecord;
use super::select::Selection;

/// `57 %`, or `-` when unknown.
fn percent(f: Option<f64>) -> String {
    f.map_or_else(|| "-".into(), |f| format!("{:.0} %", 100.0 * f))
}

/// One alignment's row of the accuracy table.
#[derive(Serialize)]
pub(super) struct AlignRow {
    pub(super) reference: String,
    pub(super) query: String,
    pub(super) camera_pairs: usize,
    pub(super) aligned: usize,
    pub(super) translation_median_m: f64,
    translation_p95_m: f64,
    pub(super) translation_max_m: f64,
    pub(super) rotation_median_deg: f64,
    rotation_p95_deg: f64,
    pub(super) rotation_max_deg: f64,
    /// Fraction of the aligned pairs whose error is within 2 of their sigmas (null without).
    translation_within_2_sigma: Option<f64>,
    rotation_within_2_sigma: Option<f64>,
    /// Aligned pairs the sequence-level solution bridged from their neighbours.
    bridged: usize,
    /// Camera pairs refused as ambiguous along the street (a second minimum of the alignment
    /// cost, `relockit_align::ambiguity`).
    pub(super) ambiguous: usize,
    /// Camera pairs refused because their sigma was above `[refine] max_sigma_m`.
    pub(super) uncertain: usize,
}

pub(super) fn align_row(bench: &Path, r: &str, q: &str) -> Result<AlignRow> {
    let dir = bench.join("alignment").join(format!("{r}__{q}"));
    let e = relockit_core::outputs::alignment::read_errors(&dir)?;
    let rows = relockit_core::outputs::alignment::read_poses(&dir)?;
    let ambiguous = rows.iter().filter(|p| p.refused_as_ambiguous()).count();
    let uncertain = rows.iter().filter(|p| p.refused_as_uncertain()).count();
    // Nothing aligned: no statistics (NaN, null in report.json), not zeros.
    let stat = |v: f64| if e.aligned == 0 { f64::NAN } else { v };
    Ok(AlignRow {
        reference: r.into(),
        query: q.into(),
        camera_pairs: e.pairs,
        aligned: e.aligned,
        translation_median_m: stat(e.translation_m.median),
        translation_p95_m: stat(e.translation_m.p95),
        translation_max_m: stat(e.translation_m.max),
        rotation_median_deg: stat(e.rotation_deg.median),
        rotation_p95_deg: stat(e.rotation_deg.p95),
        rotation_max_deg: stat(e.rotation_deg.max),
        translation_within_2_sigma: e.translation_within_2_sigma,
        rotation_within_2_sigma: e.rotation_within_2_sigma,
        bridged: e.bridged,
        ambiguous,
        uncertain,
    })
}

/// One training run's row: steps, best checkpoint, loss at the start and the end.
#[derive(Serialize)]
pub(super) struct TrainRow {
    pub(super) run: String,
    pub(super) steps: usize,
    pub(super) best_step: usize,
    pub(super) best_val_metric_px: f64,
    pub(super) first_loss: f64,
    pub(super) last_loss: f64,
    pub(super) seconds: f64,
    /// The run's training seed (`run.seed` of its config).
    pub(super) seed: Option<u64>,
    /// Where its correspondences came from: `lidar` or `exact truth` (`alignment-truth/`).
    pub(super) labels: &'static str,
    /// Training pairs (inter- and intra-sequence) it drew from.
    pub(super) train_pairs: Option<usize>,
    /// The step early stopping ended it at (none: it ran all its steps).
    pub(super) stopped_at: Option<usize>,
}

pub(super) fn train_row(run: &Path) -> Result<TrainRow> {
    let best = relockit_train::checkpoint::read_state(&relockit_train::checkpoint::best_dir(run))?;
    let last = relockit_train::checkpoint::list(run)
        .last()
        .map(|(_, d)| relockit_train::checkpoint::read_state(d))
        .transpose()?
        .ok_or_else(|| anyhow!("{}: no checkpoint", run.display()))?;
    let losses: Vec<f64> = relockit_core::outputs::training::read_metrics_before(run, usize::MAX)?
        .iter()
        .map(|r| r.total)
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let k = losses.len().clamp(1, 10);
    let json = |f: &str| -> Option<serde_json::Value> {
        serde_json::from_slice(&std::fs::read(run.join(f)).ok()?).ok()
    };
    let name = run
        .file_name()
        .map_or(String::new(), |n| n.to_string_lossy().to_string());
    Ok(TrainRow {
        seed: json("config.json").and_then(|c| c["config"]["run"]["seed"].as_u64()),
        labels: if name.ends_with("-truth") {
            "exact truth"
        } else {
            "lidar"
        },
        train_pairs: json("summary.json")
            .and_then(|c| c["train_pairs"].as_u64())
            .map(|n| n as usize),
        stopped_at: json("early_stop.json")
            .and_then(|c| c["stopped_at"].as_u64())
            .map(|n| n as usize),
        run: name,
        steps: last.step,
        best_step: best.step,
        best_val_metric_px: best.val_metric.unwrap_or(f64::NAN),
        first_loss: mean(&losses[..k.min(losses.len())]),
        last_loss: mean(&losses[losses.len().saturating_sub(k)..]),
        seconds: last.elapsed_s,
    })
}

/// `a - b` of the test AUC with its bootstrap interval, from the summary's comparisons (which
/// hold each two methods once, in name order).
fn difference(summary: &Summary, a: &str, b: &str) -> Option<[(f64, f64, f64); 2]> {
    summary.comparisons.iter().find_map(|c| {
        if c.a == a && c.b == b {
            Some([
                (c.difference, c.low, c.high),
                (c.strict_difference, c.strict_low, c.strict_high),
            ])
        } else if c.a == b && c.b == a {
            Some([
                (-c.difference, -c.high, -c.low),
                (-c.strict_difference, -c.strict_high, -c.strict_low),
            ])
        } else {
            None
        }
    })
}

/// The paper's three claims, per training seed: GN-Net against gray direct tracking, against the
/// contrastive-only ablation of the same seed, and against each indirect baseline, as test AUC
/// differences with their 95 % intervals and what the interval says.
pub(super) fn claims_table(rows: &[TrainRow], summary: &Summary) -> String {
    let mut md = format!(
        "\n## The paper's three claims (test AUC differences, 95 % moving-block bootstrap intervals)\n\n`above` / `below`: the whole interval is on that side of zero; `not separated`: it holds zero. The headline convention scores a failed track at the pose it started from (identity), as DSO keeps its predicted pose when tracking fails; the last three columns score it at an infinite error instead.{}\n\n| claim | a | b | AUC a - b | 95 % interval | a against b | failed = inf: a - b | 95 % interval | a against b |\n| --- | --- | --- | ---: | --- | --- | ---: | --- | --- |\n",
        if summary.levels_tracked.is_empty() {
            String::new()
        } else {
            format!(
                " Pyramid levels tracked: {}.",
                summary
                    .levels_tracked
                    .iter()
                    .map(|(m, l)| format!("{m} {l}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    let claim_row = |md: &mut String, claim: &str, a: &str, b: &str| {
        let Some([(d, lo, hi), (sd, slo, shi)]) = difference(summary, a, b) else {
            return;
        };
        let _ = writeln!(
            md,
            "| {claim} | {a} | {b} | {d:+.3} | [{lo:+.3}, {hi:+.3}] | {} | {sd:+.3} | [{slo:+.3}, {shi:+.3}] | {} |",
            verdict(lo, hi),
            verdict(slo, shi)
        );
    };
    // The runs of one model, every seed (`gn`, `gn-seed1`, ...).
    let runs_of = |model: &str| -> Vec<String> {
        rows.iter()
            .filter(|t| model_of(&t.run) == model)
            .map(|t| t.run.clone())
            .collect()
    };
    for gn in runs_of("gn") {
        let suffix = gn.strip_prefix("gn").unwrap_or("");
        let a = format!("features-{gn}");
        let mut claims = vec![
            ("GN-Net above gray direct tracking", "gray".to_owned()),
            (
                "the GN loss above contrastive-only",
                format!("features-contrastive{suffix}"),
            ),
        ];
        for b in ["indirect", "xfeat"] {
            claims.push(("GN-Net above the indirect methods", b.to_owned()));
        }
        for (claim, b) in claims {
            claim_row(&mut md, claim, &a, &b);
        }
    }
    // Beyond the paper: the pose-level loss (features trained through the tracker's steps)
    // against GN-Net of the same seed and against the best indirect baseline.
    for pose in runs_of("pose") {
        let suffix = pose.strip_prefix("pose").unwrap_or("");
        let a = format!("features-{pose}");
        claim_row(
            &mut md,
            "(beyond the paper) the pose loss above GN-Net",
            &a,
            &format!("features-gn{suffix}"),
        );
        claim_row(
            &mut md,
            "(beyond the paper) the pose loss above XFeat",
            &a,
            "xfeat",
        );
    }
    // What the lidar labels' error costs: the same run (seed 0) on exact-truth labels.
    claim_row(
        &mut md,
        "(labels) exact-truth labels above the lidar labels",
        "features-gn-truth",
        "features-gn",
    );
    md
}

/// What a difference's 95 % interval says: `above` or `below` zero, or `not separated`.
fn verdict(lo: f64, hi: f64) -> &'static str {
    if lo > 0.0 {
        "above"
    } else if hi < 0.0 {
        "below"
    } else {
        "not separated"
    }
}

/// The model a run trains: its name without the `-seedN` suffix (`gn-seed1` -> `gn`).
fn model_of(run: &str) -> &str {
    match run.rsplit_once("-seed") {
        Some((m, n)) if n.parse::<usize>().is_ok() => m,
        _ => run,
    }
}

/// Per model (the seeds of one loss and labels), the test AUC of every seed, their mean and
/// spread (largest minus smallest).
pub(super) fn seeds_table(rows: &[TrainRow], summary: &Summary) -> String {
    let mut models: BTreeMap<&str, Vec<(&str, f64)>> = BTreeMap::new();
    for t in rows {
        let auc = summary.auc(&format!("features-{}", t.run));
        models
            .entry(model_of(&t.run))
            .or_default()
            .push((&t.run, auc));
    }
    let mut md = String::from(
        "\n## Training seeds (test AUC 0..1 m of each run's chosen checkpoint)\n\nThe same model trained from different seeds (`run.seed`); the spread is the largest minus the smallest AUC. `gn-truth` is GN-Net trained on correspondences from the renderer's exact truth instead of the lidar alignment.\n\n| model | runs | AUC per run | mean AUC | spread |\n| --- | ---: | --- | ---: | ---: |\n",
    );
    for (model, runs) in &models {
        let aucs: Vec<f64> = runs.iter().map(|r| r.1).collect();
        let mean = aucs.iter().sum::<f64>() / aucs.len().max(1) as f64;
        let (lo, hi) = aucs
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &a| {
                (l.min(a), h.max(a))
            });
        let each = runs
            .iter()
            .map(|(r, a)| format!("{r} {a:.3}"))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            md,
            "| {model} | {} | {each} | {mean:.3} | {:.3} |",
            runs.len(),
            hi - lo
        );
    }
    md
}

/// The records of the cluster jobs (`OUT/jobs/<job>.json`, one stage each), by job name.
fn read_jobs(dir: &Path) -> Result<BTreeMap<String, StageRecord>> {
    let mut jobs = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(jobs);
    };
    for path in entries.filter_map(|e| e.ok().map(|e| e.path())) {
        let Some(name) = path
            .file_stem()
            .filter(|_| path.extension().is_some_and(|e| e == "json"))
        else {
            continue;
        };
        // An unreadable record is named by the journal's reader and left out.
        if let Some(r) = super::journal::Stages::open(path.clone())?
            .stages
            .into_values()
            .next()
        {
            jobs.insert(name.to_string_lossy().into_owned(), r);
        }
    }
    Ok(jobs)
}

/// `1970-01-01` style date of now (UTC).
pub(super) fn utc_date() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    // Civil-from-days (proleptic Gregorian calendar).
    let z = secs.div_euclid(86_400) + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}

pub(super) fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let mem = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemTotal"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or("?".into(), |kb| format!("{:.0} GiB", kb / 1024.0 / 1024.0));
    format!(
        "{} threads ({cpu}), {mem} memory",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    )
}

pub(super) fn copy(from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| from.display().to_string())?;
    relockit_core::atomic::write_bytes(to, &bytes)?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
pub(super) fn write_report(
    opts: &Options,
    scene: &Path,
    bench: &Path,
    pairs: &[(String, String)],
    runs: &[PathBuf],
    summary: &Summary,
    selection: &Selection,
    stages: &BTreeMap<String, StageRecord>,
) -> Result<PathBuf> {
    let dir = opts.out.join("report");
    let configs = dir.join("configs");
    std::fs::create_dir_all(&configs)?;
    let eval = bench.join("evaluation").join("test");
    for f in [
        "cumulative.png",
        "cumulative.svg",
        "summary.md",
        "summary.json",
    ] {
        copy(&eval.join(f), &dir.join(f))?;
    }
    copy(&bench.join("scene.toml"), &configs.join("scene.toml"))?;
    copy(&eval.join("config.json"), &configs.join("evaluation.json"))?;
    for run in runs {
        let name = run
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().to_string());
        copy(
            &run.join("config.json"),
            &configs.join(format!("training-{name}.json")),
        )?;
    }
    if let Some((r, q)) = pairs.first() {
        copy(
            &bench
                .join("alignment")
                .join(format!("{r}__{q}"))
                .join("config.json"),
            &configs.join("alignment.json"),
        )?;
    }
    let ds = Dataset::open(bench)?;
    let renderer = &ds.manifest.renderer;
    let versions = serde_json::json!({
        "relockit": relockit_core::TOOL_VERSION,
        "mitsuba": renderer.version,
        "drjit": renderer.drjit_version,
        "mitsuba_variant": renderer.variant,
        "burn": "0.22.1",
        "rerun_sdk": "0.36.3",
    });
    let align_rows: Vec<AlignRow> = pairs
        .iter()
        .map(|(r, q)| align_row(bench, r, q))
        .collect::<Result<_>>()?;
    let train_rows: Vec<TrainRow> = runs.iter().map(|r| train_row(r)).collect::<Result<_>>()?;

    let scene_hash = format!(
        "{:016x}",
        relockit_core::hash::fnv1a_parts(&[
            &std::fs::read(scene).with_context(|| scene.display().to_string())?
        ])
    );
    let mut md = format!(
        "# relockit reproduce {} — report\n\nWritten {} by relockit {} on {}.\nScene `{}` (FNV-1a {}); benchmark `{}`.\n\n",
        opts.preset,
        utc_date(),
        relockit_core::TOOL_VERSION,
        machine(),
        scene.display(),
        scene_hash,
        bench.display()
    );
    let _ = writeln!(
        md,
        "## Relocalization tracking (test split, {} pairs, from identity)\n\nEvery direct method tracks the same reference points (DSO's selector on the reference gray image) with DSO's coarse tracker, gray on DSO's pyramid levels for the image size and each feature method on every level its network was trained on; `identity` is the start itself. The reference points take the renderer's exact depth (the benchmark's oracle-depth condition; DSO tracks its window's points with estimated depth), which flatters every direct method alike. A failed track scores the pose it started from (DSO keeps its predicted pose when tracking fails); the tables give the AUC with failed pairs at an infinite error beside it. AUC is the area under the cumulative translation-error curve on 0..1 m. Made by `relockit reproduce {}` (the same tables: `{}`).\n",
        summary.pairs,
        opts.preset,
        eval.join("summary.md").display()
    );
    md.push_str(&relockit_track::evaluate::markdown(summary));
    md.push_str("\n![cumulative translation error](cumulative.png)\n\n");
    let _ = writeln!(
        md,
        "## Checkpoints, chosen on the validation split\n\nEvery saved checkpoint tracked the same {} validation pairs (every {}-th); the highest AUC was evaluated on the test split. The trainer's one-step metric (validation |mu - u_b| after one Gauss-Newton step) is shown beside it.\n\n| run | step | validation AUC | one-step metric [px] | chosen |\n| --- | ---: | ---: | ---: | --- |",
        selection.pairs, selection.every
    );
    for (run, cands) in &selection.runs {
        for c in cands {
            let chosen = selection.chosen.get(run) == Some(&c.step);
            let _ = writeln!(
                md,
                "| {run} | {} | {:.3} | {:.3} | {} |",
                c.step,
                c.val_auc,
                c.one_step_px,
                if chosen { "yes" } else { "" }
            );
        }
    }
    md.push('\n');
    md.push_str(
        "## Alignment accuracy (lidar ground truth against the renderer's exact truth)\n\n",
    );
    md.push_str("Per sequence pair: camera pairs, aligned (of them bridged: pinned by the sequence-level solution from their neighbours), the error of the aligned `refcam_from_querycam`, and the calibration of the per-pair sigmas in `poses.csv` (the share of aligned pairs whose error is within 2 sigma; a registered pair's sigma is its ICP covariance, which counts every correspondence as independent, times `[refine] sigma_correlation_factor`, plus the floor `sigma_floor_m` (at least `sigma_floor_rmse_fraction` of the RMSE) / `sigma_floor_deg`; a bridged pair's is the pose graph's marginal). Refused: a pair whose alignment cost has a second minimum along the street (ambiguous), or whose sigma is above `[refine] max_sigma_m`.\n\n");
    md.push_str("| reference | query | camera pairs | aligned | bridged | refused as ambiguous | refused: sigma above limit | t median [m] | t p95 [m] | t max [m] | r median [deg] | r p95 [deg] | r max [deg] | t within 2 sigma | r within 2 sigma |\n");
    md.push_str(
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for a in &align_rows {
        if a.aligned == 0 {
            // No error statistics without an aligned pair (not zeros).
            let _ = writeln!(
                md,
                "| {} | {} | {} | 0 | 0 | {} | {} | - | - | - | - | - | - | - | - |",
                a.reference, a.query, a.camera_pairs, a.ambiguous, a.uncertain
            );
            continue;
        }
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} |",
            a.reference,
            a.query,
            a.camera_pairs,
            a.aligned,
            a.bridged,
            a.ambiguous,
            a.uncertain,
            a.translation_median_m,
            a.translation_p95_m,
            a.translation_max_m,
            a.rotation_median_deg,
            a.rotation_p95_deg,
            a.rotation_max_deg,
            percent(a.translation_within_2_sigma),
            percent(a.rotation_within_2_sigma)
        );
    }
    let left_out: Vec<String> = align_rows
        .iter()
        .filter(|a| a.aligned == 0)
        .map(|a| format!("{} -> {}", a.query, a.reference))
        .collect();
    if !left_out.is_empty() {
        let _ = writeln!(
            md,
            "
Sequence pairs the alignment refused entirely (no camera pair aligned; their reasons are in `alignment/<reference>__<query>/poses.csv`), left out of training: {}. Training and evaluation ran on what aligned (the evaluation's truth is the renderer's).",
            left_out.join(", ")
        );
    }
    md.push_str(&claims_table(&train_rows, summary));
    md.push_str(&seeds_table(&train_rows, summary));
    md.push_str("\n## Training (`best/`: the lowest one-step metric, a diagnostic)\n\n");
    md.push_str("| run | seed | labels | training pairs | steps | stopped early | best step | validation abs(mu - u_b) [px] | loss, first 10 steps | loss, last 10 steps | training time [s] |\n");
    md.push_str("| --- | ---: | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: |\n");
    let or_dash = |v: Option<String>| v.unwrap_or_else(|| "-".into());
    for t in &train_rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.0} |",
            t.run,
            or_dash(t.seed.map(|s| s.to_string())),
            t.labels,
            or_dash(t.train_pairs.map(|n| n.to_string())),
            t.steps,
            or_dash(t.stopped_at.map(|s| format!("at {s}"))),
            t.best_step,
            t.best_val_metric_px,
            t.first_loss,
            t.last_loss,
            t.seconds
        );
    }
    md.push_str("\n## Timings (wall clock, summed over resumed runs)\n\n| stage | seconds | runs | note |\n| --- | ---: | ---: | --- |\n");
    for (name, s) in stages {
        let _ = writeln!(
            md,
            "| {name} | {:.0} | {} | {} |",
            s.seconds,
            s.runs,
            s.note.replace('|', "\\|")
        );
    }
    let jobs = read_jobs(&opts.out.join("jobs"))?;
    if !jobs.is_empty() {
        md.push_str("\n## Cluster jobs (`reproduce --stage`, one record per job in `jobs/`)\n\n| job | host | Slurm job | seconds | runs | done | note |\n| --- | --- | --- | ---: | ---: | --- | --- |\n");
        for (name, s) in &jobs {
            let _ = writeln!(
                md,
                "| {name} | {} | {} | {:.0} | {} | {} | {} |",
                s.host,
                s.slurm_job.as_deref().unwrap_or("-"),
                s.seconds,
                s.runs,
                if s.done { "yes" } else { "no" },
                s.note.replace('|', "\\|")
            );
        }
    }
    let _ = writeln!(
        md,
        "\n## Versions and configs\n\n```json\n{}\n```\n\nThe resolved scene, alignment, training and evaluation configs are in `configs/`.",
        serde_json::to_string_pretty(&versions)?
    );
    relockit_core::atomic::write_bytes(&dir.join("README.md"), md.as_bytes())?;
    let json = serde_json::json!({
        "preset": opts.preset,
        "scene": {"file": scene.display().to_string(), "fnv1a": scene_hash},
        "date": utc_date(),
        "machine": machine(),
        "versions": versions,
        "tracking": summary,
        "checkpoint_selection": selection,
        "alignment": align_rows,
        "training": train_rows,
        "stages": stages,
        "jobs": jobs,
    });
    relockit_core::atomic::write_bytes(
        &dir.join("report.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(dir)
}
