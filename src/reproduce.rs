//! `relockit reproduce <preset>`: the paper's experiment end to end, resumable, with a report.
//!
//! ```text
//! OUT/benchmark/                     generate-benchmark (the preset's scene)
//! OUT/benchmark/alignment/<r>__<q>/  align-sequences --all (lidar ground truth + correspondences)
//! OUT/benchmark/training/gn/         train --loss both        (GN-Net)
//! OUT/benchmark/training/contrastive train --loss contrastive (the ablation)
//! OUT/benchmark/evaluation/val-levels-L/  tune: gray and both models on the validation split,
//!                                    tracking on at most L pyramid levels (L = 1..4)
//! OUT/benchmark/evaluation/test/     evaluate: gray, indirect, both models (each with its L)
//! OUT/stages.json                    per stage: seconds (summed over runs), runs, done
//! OUT/report/                        README.md, report.json, cumulative plots, configs/
//! ```
//!
//! Every stage is checked before its output is reused: benchmark images and depth maps must
//! decode (a corrupt one is named, deleted and rendered again), an alignment's files and every
//! correspondence `.npy` must read with the counts of its index (else the pair is aligned again),
//! a training run resumes from its newest loadable checkpoint and its `best/` must load (else it is
//! rebuilt from the checkpoints), and an evaluation's rows must parse and have been made with the
//! checkpoint now in `best/` and the same pyramid depth (else they are tracked again).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use rayon::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_track::evaluate::{Subset, Summary, THRESHOLDS_M};
use serde::{Deserialize, Serialize};

/// What a preset runs.
struct Preset {
    scene: &'static str,
    train_preset: &'static str,
    steps: usize,
    /// Training crop (0: whole images).
    crop: Option<u32>,
}

fn preset(name: &str) -> Result<Preset> {
    Ok(match name {
        "smoke" => Preset {
            scene: "smoke.toml",
            train_preset: "default",
            steps: 300,
            crop: None,
        },
        "medium" => Preset {
            scene: "medium.toml",
            train_preset: "default",
            steps: 1000,
            crop: Some(128),
        },
        "paper" => Preset {
            scene: "paper.toml",
            train_preset: "paper",
            steps: 0,
            crop: None,
        },
        other => bail!("unknown preset {other:?}: use smoke, medium or paper"),
    })
}

/// The scene file of a preset: `scenes/NAME` under the working directory, else the repository's.
fn scene_file(name: &str) -> Result<PathBuf> {
    let candidates = [
        PathBuf::from("scenes").join(name),
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("scenes")
            .join(name),
    ];
    candidates
        .iter()
        .find(|p| p.is_file())
        .cloned()
        .ok_or_else(|| {
            anyhow!(
                "scene file scenes/{name} not found (looked in {} and {}): run from the repository root",
                candidates[0].display(),
                candidates[1].display()
            )
        })
}

pub struct Options {
    pub preset: String,
    pub out: PathBuf,
    pub steps: Option<usize>,
    pub device: String,
    pub progress: bool,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct StageRecord {
    /// Wall-clock seconds, summed over every run of the stage.
    seconds: f64,
    runs: usize,
    done: bool,
    note: String,
}

/// `OUT/stages.json`: the stages' timings and state, rewritten (atomically) at every change.
struct Stages {
    path: PathBuf,
    stages: BTreeMap<String, StageRecord>,
}

impl Stages {
    fn open(path: PathBuf) -> Result<Stages> {
        let stages = match std::fs::read_to_string(&path) {
            Ok(t) => serde_json::from_str(&t).unwrap_or_else(|e| {
                eprintln!(
                    "warning: {} is unreadable ({e}); stage timings start again",
                    path.display()
                );
                BTreeMap::new()
            }),
            Err(_) => BTreeMap::new(),
        };
        Ok(Stages { path, stages })
    }

    fn save(&self) -> Result<()> {
        relockit_core::atomic::write_bytes(
            &self.path,
            serde_json::to_string_pretty(&self.stages)?.as_bytes(),
        )?;
        Ok(())
    }

    /// Runs one stage, timing it; its record says `done` only when it returned Ok.
    fn run<T>(&mut self, name: &str, f: impl FnOnce() -> Result<(T, String)>) -> Result<T> {
        eprintln!("== {name}");
        let rec = self.stages.entry(name.to_string()).or_default();
        rec.runs += 1;
        rec.done = false;
        self.save()?;
        let t = Instant::now();
        let r = f();
        let rec = self.stages.entry(name.to_string()).or_default();
        rec.seconds += t.elapsed().as_secs_f64();
        let out = match r {
            Ok((v, note)) => {
                rec.done = true;
                rec.note = note;
                Ok(v)
            }
            Err(e) => {
                rec.note = format!("failed: {e:#}");
                Err(e)
            }
        };
        self.save()?;
        out.with_context(|| format!("stage {name}"))
    }
}

pub fn reproduce(opts: &Options) -> Result<()> {
    let p = preset(&opts.preset)?;
    let scene = scene_file(p.scene)?;
    std::fs::create_dir_all(&opts.out).with_context(|| opts.out.display().to_string())?;
    let bench = opts.out.join("benchmark");
    let mut stages = Stages::open(opts.out.join("stages.json"))?;

    stages.run("generate", || generate_stage(&scene, &bench, opts.progress))?;
    let ds = Dataset::open(&bench).with_context(|| format!("opening {}", bench.display()))?;
    let pairs = crate::all_alignment_pairs(&ds);
    stages.run("align", || align_stage(&bench, &pairs))?;

    let mut runs = Vec::new();
    for (loss, name) in [("both", "gn"), ("contrastive", "contrastive")] {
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

    let methods = method_specs(&runs)?;
    let tuning = stages.run("tune", || tune_stage(&bench, &methods, &opts.device))?;
    let summary = stages.run("evaluate", || {
        evaluate_stage(&bench, &methods, &tuning, &opts.device)
    })?;
    let so_far = stages.stages.clone();
    stages.run("report", || {
        write_report(
            opts, &scene, &bench, &pairs, &runs, &summary, &tuning, &so_far,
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

/// Benchmark images and depth maps that do not decode are named and deleted, then
/// `generate-benchmark` (resumable) renders whatever is missing.
fn generate_stage(scene: &Path, bench: &Path, progress: bool) -> Result<((), String)> {
    let mut removed = 0;
    if let Ok(ds) = Dataset::open(bench) {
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
        shard: relockit_gen::pipeline::Shard { index: 0, count: 1 },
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
fn alignment_problem(dir: &Path) -> Option<String> {
    for f in ["config.json", "poses.csv", "errors.json", "recording.rrd"] {
        if !dir.join(f).is_file() {
            return Some(format!("{} is missing", dir.join(f).display()));
        }
    }
    let index = dir.join("correspondences").join("index.csv");
    let text = match std::fs::read_to_string(&index) {
        Ok(t) => t,
        Err(e) => return Some(format!("{}: {e}", index.display())),
    };
    let rows: Vec<(PathBuf, usize)> = text
        .lines()
        .skip(1)
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                dir.join(f[0]),
                f.last().and_then(|c| c.parse().ok()).unwrap_or(usize::MAX),
            )
        })
        .collect();
    rows.par_iter().find_map_any(|(file, count)| {
        match relockit_core::npy::read_npy_f32_array(file) {
            Err(e) => Some(e.to_string()),
            Ok((shape, _)) if shape.len() != 2 || shape[1] != 4 || shape[0] != *count => {
                Some(format!(
                    "{}: shape {shape:?}, the index says ({count}, 4)",
                    file.display()
                ))
            }
            Ok(_) => None,
        }
    })
}

fn align_stage(bench: &Path, pairs: &[(String, String)]) -> Result<((), String)> {
    let root = bench.join("alignment");
    let (mut reused, mut redone) = (0, 0);
    for (r, q) in pairs {
        let dir = root.join(format!("{r}__{q}"));
        if dir.exists() {
            match alignment_problem(&dir) {
                None => {
                    reused += 1;
                    continue;
                }
                Some(why) => {
                    eprintln!(
                        "alignment {r}__{q} is incomplete or corrupt, aligning it again: {why}"
                    );
                    std::fs::remove_dir_all(&dir).with_context(|| dir.display().to_string())?;
                    redone += 1;
                }
            }
        }
        crate::align(
            bench,
            &[(r.clone(), q.clone())],
            None,
            "aligned",
            "odometry",
            Some(&root),
        )?;
        if let Some(why) = alignment_problem(&dir) {
            bail!("alignment {r}__{q} wrote an unusable folder: {why}");
        }
    }
    Ok((
        (),
        format!(
            "{} sequence pairs: {reused} reused, {} aligned ({redone} of them redone)",
            pairs.len(),
            pairs.len() - reused
        ),
    ))
}

fn train_stage(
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

/// FNV-1a of a file (a checkpoint's identity: `.bpk` files hold random parameter ids, so a
/// retrained or repaired-from-another-step model gets another fingerprint).
fn fingerprint(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| path.display().to_string())?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    Ok(format!("{h:016x}"))
}

/// The pyramid depths tried on the validation split (`TrackConfig::max_levels`).
const LEVEL_CANDIDATES: [usize; 4] = [1, 2, 3, 4];
/// About this many validation pairs are used to choose them: enough to separate depths whose AUC
/// differs by a few hundredths, and 12 evaluations of them (3 methods x 4 depths) stay well under
/// the cost of the test evaluation.
const TUNE_PAIRS: usize = 200;

/// A method of the evaluation: its name, its spec without levels, and what its results depend on.
struct MethodSpec {
    name: String,
    spec: String,
    /// The checkpoint's fingerprint (feature methods).
    model: Option<String>,
}

fn method_specs(runs: &[PathBuf]) -> Result<Vec<MethodSpec>> {
    let mut v = vec![MethodSpec {
        name: "gray".into(),
        spec: "gray".into(),
        model: None,
    }];
    for run in runs {
        let best = relockit_train::checkpoint::best_dir(run);
        v.push(MethodSpec {
            name: format!(
                "features-{}",
                run.file_name()
                    .map_or(String::new(), |n| n.to_string_lossy().to_string())
            ),
            spec: format!("features:{}", best.display()),
            model: Some(fingerprint(&best.join("model.bpk"))?),
        });
    }
    Ok(v)
}

/// Keeps `OUT/<method>/results.csv` only if it was made with the same inputs (`stamp`: the
/// checkpoint's fingerprint and the levels); else it is removed so that the pairs are tracked again.
fn check_stamp(out: &Path, method: &str, stamp: &str) -> Result<()> {
    let dir = out.join(method);
    let path = dir.join("inputs.txt");
    let before = std::fs::read_to_string(&path).ok();
    if before.as_deref().map(str::trim) == Some(stamp) {
        return Ok(());
    }
    let results = dir.join("results.csv");
    if results.exists() {
        eprintln!(
            "{}: made with other inputs ({} -> {stamp}): tracking its pairs again",
            results.display(),
            before.as_deref().map_or("unknown", str::trim)
        );
        std::fs::remove_file(&results).with_context(|| results.display().to_string())?;
    }
    std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
    relockit_core::atomic::write_bytes(&path, stamp.as_bytes())?;
    Ok(())
}

fn stamp(m: &MethodSpec, levels: usize) -> String {
    format!(
        "levels={levels} model={}",
        m.model.as_deref().unwrap_or("-")
    )
}

/// Validation AUC per method and pyramid depth, and the depth chosen per method.
#[derive(Clone, Debug, Serialize)]
struct Tuning {
    auc: BTreeMap<String, BTreeMap<usize, f64>>,
    chosen: BTreeMap<String, usize>,
}

/// Chooses each direct method's pyramid depth by its AUC on the validation split (never the test
/// split): coarse levels help where the images are large and sharp, and mislead on small noisy ones.
fn tune_stage(bench: &Path, methods: &[MethodSpec], device: &str) -> Result<(Tuning, String)> {
    let mut auc: BTreeMap<String, BTreeMap<usize, f64>> = BTreeMap::new();
    // A spread subset of about TUNE_PAIRS validation pairs: 4 depths x 3 methods stay affordable.
    let ds = Dataset::open(bench)?;
    let n = relockit_track::evaluate::load_pairs(&ds, "val")
        .map_err(|e| anyhow!(e))?
        .len();
    let subset = Subset {
        every: n.div_ceil(TUNE_PAIRS).max(1),
        limit: None,
    };
    for l in LEVEL_CANDIDATES {
        let out = bench.join("evaluation").join(format!("val-levels-{l}"));
        let mut specs = Vec::new();
        for m in methods {
            let inputs = format!("{} every={}", stamp(m, l), subset.every);
            check_stamp(&out, &m.name, &inputs)?;
            specs.push(format!("{}@{l}", m.spec));
        }
        let s = crate::track::evaluate(bench, "val", &specs, None, Some(&out), subset, device)?;
        for (m, by) in &s.scores {
            let a = by.get("all").map_or(f64::NAN, |x| x.auc);
            auc.entry(m.clone()).or_default().insert(l, a);
        }
    }
    let chosen: BTreeMap<String, usize> = auc
        .iter()
        .map(|(m, by)| {
            let best = by
                .iter()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map_or(LEVEL_CANDIDATES[0], |(l, _)| *l);
            (m.clone(), best)
        })
        .collect();
    let note = chosen
        .iter()
        .map(|(m, l)| format!("{m} {l} levels (val AUC {:.3})", auc[m][l]))
        .collect::<Vec<_>>()
        .join(", ");
    Ok((Tuning { auc, chosen }, note))
}

fn evaluate_stage(
    bench: &Path,
    methods: &[MethodSpec],
    tuning: &Tuning,
    device: &str,
) -> Result<(Summary, String)> {
    let out = bench.join("evaluation").join("test");
    let mut specs = vec!["indirect".to_string()];
    for m in methods {
        let l = tuning.chosen.get(&m.name).copied().unwrap_or(0);
        check_stamp(&out, &m.name, &stamp(m, l))?;
        specs.push(if l > 0 {
            format!("{}@{l}", m.spec)
        } else {
            m.spec.clone()
        });
    }
    let s = crate::track::evaluate(bench, "test", &specs, None, Some(&out), Subset::ALL, device)?;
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

/// One alignment's row of the accuracy table.
#[derive(Serialize)]
struct AlignRow {
    reference: String,
    query: String,
    camera_pairs: usize,
    aligned: usize,
    translation_median_m: f64,
    translation_p95_m: f64,
    translation_max_m: f64,
    rotation_median_deg: f64,
    rotation_p95_deg: f64,
    rotation_max_deg: f64,
}

fn align_row(bench: &Path, r: &str, q: &str) -> Result<AlignRow> {
    let p = bench
        .join("alignment")
        .join(format!("{r}__{q}"))
        .join("errors.json");
    let v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&p).with_context(|| p.display().to_string())?,
    )
    .with_context(|| p.display().to_string())?;
    let f = |a: &str, b: &str| v[a][b].as_f64().unwrap_or(f64::NAN);
    Ok(AlignRow {
        reference: r.into(),
        query: q.into(),
        camera_pairs: v["pairs"].as_u64().unwrap_or(0) as usize,
        aligned: v["aligned"].as_u64().unwrap_or(0) as usize,
        translation_median_m: f("translation_m", "median"),
        translation_p95_m: f("translation_m", "p95"),
        translation_max_m: f("translation_m", "max"),
        rotation_median_deg: f("rotation_deg", "median"),
        rotation_p95_deg: f("rotation_deg", "p95"),
        rotation_max_deg: f("rotation_deg", "max"),
    })
}

/// One training run's row: steps, best checkpoint, loss at the start and the end.
#[derive(Serialize)]
struct TrainRow {
    run: String,
    steps: usize,
    best_step: usize,
    best_val_metric_px: f64,
    first_loss: f64,
    last_loss: f64,
    seconds: f64,
}

fn train_row(run: &Path) -> Result<TrainRow> {
    let best = relockit_train::checkpoint::read_state(&relockit_train::checkpoint::best_dir(run))?;
    let last = relockit_train::checkpoint::list(run)
        .last()
        .map(|(_, d)| relockit_train::checkpoint::read_state(d))
        .transpose()?
        .ok_or_else(|| anyhow!("{}: no checkpoint", run.display()))?;
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap_or_default();
    let losses: Vec<f64> = metrics
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').nth(2)?.parse().ok())
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let k = losses.len().clamp(1, 10);
    Ok(TrainRow {
        run: run
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().to_string()),
        steps: last.step,
        best_step: best.step,
        best_val_metric_px: best.val_metric.unwrap_or(f64::NAN),
        first_loss: mean(&losses[..k.min(losses.len())]),
        last_loss: mean(&losses[losses.len().saturating_sub(k)..]),
        seconds: last.elapsed_s,
    })
}

/// `1970-01-01` style date of now (UTC).
fn utc_date() -> String {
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

fn machine() -> String {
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

fn copy(from: &Path, to: &Path) -> Result<()> {
    let bytes = std::fs::read(from).with_context(|| from.display().to_string())?;
    relockit_core::atomic::write_bytes(to, &bytes)?;
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn write_report(
    opts: &Options,
    scene: &Path,
    bench: &Path,
    pairs: &[(String, String)],
    runs: &[PathBuf],
    summary: &Summary,
    tuning: &Tuning,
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

    let mut md = format!(
        "# relockit reproduce {} — report\n\nWritten {} by relockit {} on {}.\nScene `{}`; benchmark `{}`.\n\n",
        opts.preset,
        utc_date(),
        relockit_core::TOOL_VERSION,
        machine(),
        scene.display(),
        bench.display()
    );
    let _ = writeln!(
        md,
        "## Relocalization tracking (test split, {} pairs, from identity)\n\nFraction of pairs whose translation error of `refcam_from_querycam` is under each threshold; failed pairs count as errors. AUC is the area under the cumulative curve on 0..1 m.\n",
        summary.pairs
    );
    md.push_str("| method | weathers | pairs | failed | < 0.1 m | < 0.25 m | < 0.5 m | AUC |\n");
    md.push_str("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    let at = |u: &[f64], t: f64| {
        THRESHOLDS_M
            .iter()
            .position(|x| (*x - t).abs() < 1e-9)
            .and_then(|i| u.get(i).copied())
            .unwrap_or(f64::NAN)
    };
    for (m, by) in &summary.scores {
        for (w, sc) in by {
            let _ = writeln!(
                md,
                "| {m} | {w} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                sc.pairs,
                sc.failed,
                at(&sc.under, 0.1),
                at(&sc.under, 0.25),
                at(&sc.under, 0.5),
                sc.auc
            );
        }
    }
    md.push_str("\n![cumulative translation error](cumulative.png)\n\n");
    md.push_str("## Tracker pyramid depth, chosen on the validation split\n\nValidation AUC of each direct method when tracking on at most L pyramid levels (the finest ones); the test split above uses the chosen L.\n\n| method |");
    for l in LEVEL_CANDIDATES {
        let _ = write!(md, " L = {l} |");
    }
    md.push_str(" chosen |\n| --- |");
    for _ in LEVEL_CANDIDATES {
        md.push_str(" ---: |");
    }
    md.push_str(" ---: |\n");
    for (m, by) in &tuning.auc {
        let _ = write!(md, "| {m} |");
        for l in LEVEL_CANDIDATES {
            let _ = write!(md, " {:.3} |", by.get(&l).copied().unwrap_or(f64::NAN));
        }
        let _ = writeln!(md, " {} |", tuning.chosen.get(m).copied().unwrap_or(0));
    }
    md.push('\n');
    md.push_str(
        "## Alignment accuracy (lidar ground truth against the renderer's exact truth)\n\n",
    );
    md.push_str("Per sequence pair: camera pairs, aligned, and the error of the aligned `refcam_from_querycam`.\n\n");
    md.push_str("| reference | query | camera pairs | aligned | t median [m] | t p95 [m] | t max [m] | r median [deg] | r p95 [deg] | r max [deg] |\n");
    md.push_str("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for a in &align_rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} | {:.3} |",
            a.reference,
            a.query,
            a.camera_pairs,
            a.aligned,
            a.translation_median_m,
            a.translation_p95_m,
            a.translation_max_m,
            a.rotation_median_deg,
            a.rotation_p95_deg,
            a.rotation_max_deg
        );
    }
    md.push_str("\n## Training (best checkpoint by the validation metric)\n\n");
    md.push_str("| run | steps | best step | validation abs(mu - u_b) [px] | loss, first 10 steps | loss, last 10 steps | training time [s] |\n");
    md.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for t in &train_rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.0} |",
            t.run, t.steps, t.best_step, t.best_val_metric_px, t.first_loss, t.last_loss, t.seconds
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
    let _ = writeln!(
        md,
        "\n## Versions and configs\n\n```json\n{}\n```\n\nThe resolved scene, alignment, training and evaluation configs are in `configs/`.",
        serde_json::to_string_pretty(&versions)?
    );
    relockit_core::atomic::write_bytes(&dir.join("README.md"), md.as_bytes())?;
    let json = serde_json::json!({
        "preset": opts.preset,
        "date": utc_date(),
        "machine": machine(),
        "versions": versions,
        "tracking": summary,
        "tracker_levels": tuning,
        "alignment": align_rows,
        "training": train_rows,
        "stages": stages,
    });
    relockit_core::atomic::write_bytes(
        &dir.join("report.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    Ok(dir)
}
