//! `relockit slurm PRESET|SCENE --out DIR`: the `reproduce` pipeline as Slurm jobs.
//!
//! ```text
//! generate  (array of N)   reproduce --stage generate --shard I/N   render a slice of the images
//! check                    reproduce --stage generate               decode every file, fill gaps
//! align     (array)        reproduce --stage align --shard I/N      sequence pairs
//! train-gn, train-contrastive (GPU partition when given)
//! select                   reproduce --stage select                 the checkpoints, on validation
//! evaluate  (array of N)   reproduce --stage evaluate --shard I/N   test pairs
//! report                   reproduce                                reuses everything, merges the
//!                                                                   evaluation's shards, reports
//! ```
//!
//! Each job is submitted with `sbatch --dependency=afterok:` on the jobs before it, and each is
//! `reproduce` itself, so after a failed or preempted job the same `relockit slurm` command submits
//! the chain again and every job resumes where it stopped (a finished one only checks its output).
//! The output folder is the one a one-machine `reproduce` would write.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result, anyhow, bail};

use crate::reproduce::Stage;

pub struct Options {
    pub target: String,
    pub out: PathBuf,
    pub partition: Option<String>,
    pub gpu_partition: Option<String>,
    pub shards: usize,
    pub cpus: usize,
    pub steps: Option<usize>,
    pub select_pairs: usize,
    pub train_config: Option<PathBuf>,
    /// Training seeds per model and the exact-truth-label run, as for `reproduce`.
    pub seeds: usize,
    pub truth_run: bool,
    /// The pose-loss model, as for `reproduce`.
    pub pose_run: bool,
    pub dry_run: bool,
}

/// One job of the chain.
struct Job {
    name: &'static str,
    /// What the job does, for the script's comment and the plan.
    what: String,
    stage: Option<Stage>,
    /// Array tasks (shards of the stage).
    tasks: usize,
    gpu: bool,
    /// The jobs (by position) that must have succeeded first.
    after: Vec<usize>,
    /// Estimated core-hours of the whole job (all tasks), when a measured rate gives one.
    core_hours: Option<f64>,
}

/// Measured rates that size a run. Render: 240-256 images/min on 2 cores at 256x256 and 8 spp
/// (`reproduce medium`, `docs/RESULTS.md`), i.e. 0.92 core-s per million samples. Alignment: 15
/// min on 2 cores for 8 sequence pairs of 150 query frames (same run): 1.5 core-s per query frame.
/// Evaluation: gray and indirect 16 s and 45 s for 2,268 pairs on 2 cores (0.054 core-s per pair
/// together); a feature method 97-106 s for the 2,400 medium test pairs on 2 cores at 256x256
/// (`relockit evaluate BENCH --split test --method features:...`, README; 0.09 core-s per pair,
/// scaled with the pixels). XFeat: 30.5 s for the smoke test split's 336 pairs on 2 cores
/// (`relockit evaluate BENCH --split test --method xfeat`; images upsampled to 640 px, so
/// independent of the benchmark's image size).
const RENDER_CORE_S_PER_MSAMPLE: f64 = 0.92;
const ALIGN_CORE_S_PER_QUERY_FRAME: f64 = 1.5;
const EVAL_CLASSIC_CORE_S_PER_PAIR: f64 = 0.054;
const EVAL_FEATURE_CORE_S_PER_PAIR_256: f64 = 0.09;
const EVAL_XFEAT_CORE_S_PER_PAIR: f64 = 0.18;

/// What the scene asks for: images, samples, sequence pairs, query frames, pairs per split.
struct Size {
    images: usize,
    msamples: f64,
    pixels: f64,
    sequence_pairs: usize,
    query_frames: usize,
    test_pairs: usize,
    val_pairs: usize,
}

fn size_of(scene: &Path) -> Result<Size> {
    let s = relockit_gen::config::load_scene(scene)
        .with_context(|| format!("reading {}", scene.display()))?;
    let plan = relockit_gen::plan::build_plan(&s, &[])
        .with_context(|| format!("planning {}", scene.display()))?;
    let cams = plan.rig.cameras.len();
    let frames: usize = plan.sequences.iter().map(|q| q.info.num_frames).sum();
    let r = &s.config.render;
    let pixels = f64::from(r.width) * f64::from(r.height);
    let reference = s.config.reference_weather();
    let infos: Vec<_> = plan.sequences.iter().map(|q| q.info.clone()).collect();
    let aligned = crate::align::alignment_pairs(&infos, reference);
    let frames_of = |name: &str| {
        infos
            .iter()
            .find(|i| i.name == name)
            .map_or(0, |i| i.num_frames)
    };
    let query_frames = aligned.iter().map(|(_, q)| frames_of(q)).sum();
    let pairs = relockit_gen::pairs::build_pairs(&plan, &s.config.pairs, reference);
    let count = |split: &str| pairs.get(split).map_or(0, Vec::len);
    Ok(Size {
        images: frames * cams,
        msamples: (frames * cams) as f64 * pixels * f64::from(r.spp) / 1e6,
        pixels,
        sequence_pairs: aligned.len(),
        query_frames,
        test_pairs: count("test"),
        val_pairs: count("val"),
    })
}

fn jobs(size: &Size, opts: &Options) -> Vec<Job> {
    let (shards, gpu, select_pairs) =
        (opts.shards, opts.gpu_partition.is_some(), opts.select_pairs);
    // Feature models: every seed of both (and of the pose-loss model), and GN-Net on exact-truth
    // labels.
    let models = (2 + usize::from(opts.pose_run)) * opts.seeds + usize::from(opts.truth_run);
    let label_sets = 1 + usize::from(opts.truth_run);
    let seeds = if opts.seeds == 1 {
        "one seed".to_owned()
    } else {
        format!("{} seeds", opts.seeds)
    };
    let align_tasks = shards.min(size.sequence_pairs).max(1);
    let eval_tasks = shards.min(size.test_pairs).max(1);
    let feature = EVAL_FEATURE_CORE_S_PER_PAIR_256 * size.pixels / 65_536.0;
    let hours = |core_s: f64| Some(core_s / 3600.0);
    let mut v = vec![
        Job {
            name: "generate",
            what: format!(
                "render {} images ({:.0} million samples) in {shards} slices",
                size.images, size.msamples
            ),
            stage: Some(Stage::Generate),
            tasks: shards,
            gpu: false,
            after: vec![],
            core_hours: hours(size.msamples * RENDER_CORE_S_PER_MSAMPLE),
        },
        Job {
            name: "check",
            what: "decode every image and depth map, render what is missing or corrupt".into(),
            stage: Some(Stage::Generate),
            tasks: 1,
            gpu: false,
            after: vec![0],
            core_hours: None,
        },
        Job {
            name: "align",
            what: format!(
                "lidar ground truth of {} sequence pairs ({} query frames){}",
                size.sequence_pairs,
                size.query_frames,
                if opts.truth_run {
                    ", again with exact-truth labels"
                } else {
                    ""
                }
            ),
            stage: Some(Stage::Align),
            tasks: align_tasks,
            gpu: false,
            after: vec![1],
            core_hours: hours(
                (label_sets * size.query_frames) as f64 * ALIGN_CORE_S_PER_QUERY_FRAME,
            ),
        },
        Job {
            name: "train-gn",
            what: format!(
                "train GN-Net (Gauss-Newton + contrastive loss), {seeds}{}",
                if opts.truth_run {
                    ", then on exact-truth labels"
                } else {
                    ""
                }
            ),
            stage: Some(Stage::TrainGn),
            tasks: 1,
            gpu,
            after: vec![2],
            core_hours: None,
        },
        Job {
            name: "train-contrastive",
            what: format!("train the contrastive-only ablation, {seeds}"),
            stage: Some(Stage::TrainContrastive),
            tasks: 1,
            gpu,
            after: vec![2],
            core_hours: None,
        },
    ];
    if opts.pose_run {
        v.push(Job {
            name: "train-pose",
            what: format!("train the pose-loss model (--loss pose), {seeds}"),
            stage: Some(Stage::TrainPose),
            tasks: 1,
            gpu,
            after: vec![2],
            core_hours: None,
        });
    }
    let select = v.len();
    v.extend([
        Job {
            name: "select",
            what: format!(
                "every checkpoint of the {models} runs on about {} of the {} validation pairs",
                select_pairs.min(size.val_pairs),
                size.val_pairs
            ),
            stage: Some(Stage::Select),
            tasks: 1,
            gpu,
            after: (3..select).collect(),
            core_hours: None,
        },
        Job {
            name: "evaluate",
            what: format!(
                "{} test pairs x {} methods in {eval_tasks} slices",
                size.test_pairs,
                4 + models
            ),
            stage: Some(Stage::Evaluate),
            tasks: eval_tasks,
            gpu,
            after: vec![select],
            core_hours: hours(
                size.test_pairs as f64
                    * (EVAL_CLASSIC_CORE_S_PER_PAIR
                        + EVAL_XFEAT_CORE_S_PER_PAIR
                        + models as f64 * feature),
            ),
        },
        Job {
            name: "report",
            what: "check and reuse every stage, merge the evaluation's slices, write the report"
                .into(),
            stage: None,
            tasks: 1,
            gpu: false,
            after: vec![select + 1],
            core_hours: None,
        },
    ]);
    v
}

fn quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "/._-:=@%+,".contains(c))
    {
        s.to_owned()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| p.display().to_string())
}

/// The job's script.
fn script(job: &Job, opts: &Options, target: &str, exe: &Path, out: &Path) -> String {
    let mut s = String::from("#!/bin/bash\n");
    let _ = writeln!(s, "#SBATCH --job-name=relockit-{}", job.name);
    let log = if job.tasks > 1 {
        "%x-%A_%a.log"
    } else {
        "%x-%j.log"
    };
    // sbatch reads a directive's value as one word, double quotes and all (no shell runs it).
    let _ = writeln!(
        s,
        "#SBATCH --output=\"{}\"",
        out.join("slurm").join("logs").join(log).display()
    );
    let _ = writeln!(s, "#SBATCH --cpus-per-task={}", opts.cpus);
    if job.tasks > 1 {
        let _ = writeln!(s, "#SBATCH --array=0-{}", job.tasks - 1);
    }
    let partition = if job.gpu {
        opts.gpu_partition.as_ref()
    } else {
        opts.partition.as_ref()
    };
    if let Some(p) = partition {
        let _ = writeln!(s, "#SBATCH --partition={p}");
    }
    if job.gpu {
        s.push_str("#SBATCH --gres=gpu:1\n");
    }
    let _ = writeln!(s, "# {}", job.what);
    s.push_str("set -euo pipefail\n");
    let mut cmd = vec![
        quote(&exe.display().to_string()),
        "reproduce".into(),
        quote(target),
        "--out".into(),
        quote(&out.display().to_string()),
        "--no-progress".into(),
        "--select-pairs".into(),
        opts.select_pairs.to_string(),
        "--device".into(),
        if job.gpu { "cuda" } else { "cpu" }.into(),
    ];
    if let Some(n) = opts.steps {
        cmd.extend(["--steps".into(), n.to_string()]);
    }
    cmd.extend(["--seeds".into(), opts.seeds.to_string()]);
    if !opts.truth_run {
        cmd.push("--no-truth-run".into());
    }
    if !opts.pose_run {
        cmd.push("--no-pose-run".into());
    }
    if let Some(f) = &opts.train_config {
        cmd.extend([
            "--train-config".into(),
            quote(
                &absolute(f)
                    .unwrap_or_else(|_| f.clone())
                    .display()
                    .to_string(),
            ),
        ]);
    }
    if let Some(stage) = job.stage {
        cmd.extend(["--stage".into(), stage.name().into()]);
        if job.tasks > 1 {
            cmd.extend([
                "--shard".into(),
                format!("\"$SLURM_ARRAY_TASK_ID/{}\"", job.tasks),
            ]);
        }
    }
    let _ = writeln!(s, "exec {}", cmd.join(" "));
    s
}

/// The plan as a table: job, tasks, what, estimated core-hours.
fn plan_table(jobs: &[Job]) -> String {
    let mut t = String::from(
        "| job | tasks | partition | after | what | estimated core-h |\n| --- | ---: | --- | --- | --- | ---: |\n",
    );
    let mut total = 0.0;
    for j in jobs {
        let after: Vec<&str> = j.after.iter().map(|&k| jobs[k].name).collect();
        total += j.core_hours.unwrap_or(0.0);
        let _ = writeln!(
            t,
            "| {} | {} | {} | {} | {} | {} |",
            j.name,
            j.tasks,
            if j.gpu { "gpu" } else { "cpu" },
            if after.is_empty() {
                "-".into()
            } else {
                after.join(", ")
            },
            j.what,
            j.core_hours.map_or("-".into(), |h| format!("{h:.1}"))
        );
    }
    let _ = writeln!(
        t,
        "\nabout {total:.0} core-hours on CPUs (render {RENDER_CORE_S_PER_MSAMPLE} core-s per million samples, alignment {ALIGN_CORE_S_PER_QUERY_FRAME} core-s per query frame, evaluation {EVAL_CLASSIC_CORE_S_PER_PAIR} core-s per pair, XFeat {EVAL_XFEAT_CORE_S_PER_PAIR}, each feature network {EVAL_FEATURE_CORE_S_PER_PAIR_256} at 256x256, scaled with the pixels; measured on medium and smoke, README and docs/RESULTS.md); training and the networks' time on a GPU are not estimated"
    );
    t
}

/// Refuses what cannot go into a job script safely: a control character (a newline would end the
/// `#SBATCH` header and start a shell line) or a double quote in a path, and a partition that is
/// not a plain name.
fn check_script_inputs(opts: &Options, exe: &Path) -> Result<()> {
    let mut paths: Vec<(&str, String)> = vec![
        ("--out", opts.out.display().to_string()),
        ("the relockit binary's path", exe.display().to_string()),
        ("the scene or preset", opts.target.clone()),
    ];
    if let Some(f) = &opts.train_config {
        paths.push(("--train-config", f.display().to_string()));
    }
    for (what, p) in paths {
        if let Some(c) = p.chars().find(|c| c.is_control() || *c == '"') {
            bail!(
                "{what} {p:?} holds {c:?}: a path that goes into a job script may hold no control characters or double quotes"
            );
        }
    }
    for (what, p) in [
        ("--partition", &opts.partition),
        ("--gpu-partition", &opts.gpu_partition),
    ] {
        if let Some(p) = p
            && (p.is_empty()
                || !p
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "_-.,".contains(c)))
        {
            bail!("{what} {p:?}: a partition name is letters, digits, '_', '-', '.' or ','");
        }
    }
    Ok(())
}

pub fn slurm(opts: &Options) -> Result<()> {
    if opts.shards == 0 {
        bail!("--shards must be at least 1");
    }
    let exe = std::env::current_exe().context("the path of this relockit binary")?;
    check_script_inputs(opts, &exe)?;
    let (_, scene) = crate::reproduce::resolve(&opts.target)?;
    // A scene file is passed on as an absolute path (the jobs may start elsewhere).
    let target = if Path::new(&opts.target).is_file() {
        absolute(Path::new(&opts.target))?.display().to_string()
    } else {
        opts.target.clone()
    };
    let size = size_of(&scene)?;
    let jobs = jobs(&size, opts);
    let out = absolute(&opts.out)?;
    let dir = out.join("slurm");
    print!("{}", plan_table(&jobs));
    let scripts: Vec<(PathBuf, String)> = jobs
        .iter()
        .map(|j| {
            (
                dir.join(format!("{}.sh", j.name)),
                script(j, opts, &target, &exe, &out),
            )
        })
        .collect();
    if opts.dry_run {
        for ((path, text), j) in scripts.iter().zip(&jobs) {
            println!("\n# {}\n{text}", path.display());
            let dep: Vec<String> = j
                .after
                .iter()
                .map(|&k| format!("${}", jobs[k].name.replace('-', "_").to_uppercase()))
                .collect();
            println!(
                "{}=$(sbatch --parsable{} {})",
                j.name.replace('-', "_").to_uppercase(),
                if dep.is_empty() {
                    String::new()
                } else {
                    format!(" --dependency=afterok:{}", dep.join(":"))
                },
                quote(&path.display().to_string())
            );
        }
        return Ok(());
    }
    std::fs::create_dir_all(dir.join("logs")).with_context(|| dir.display().to_string())?;
    let mut ids: Vec<String> = Vec::new();
    let mut submitted = String::new();
    for ((path, text), j) in scripts.iter().zip(&jobs) {
        relockit_core::atomic::write_bytes(path, text.as_bytes())?;
        let mut c = Command::new("sbatch");
        c.arg("--parsable");
        if !j.after.is_empty() {
            let dep: Vec<&str> = j.after.iter().map(|&k| ids[k].as_str()).collect();
            c.arg(format!("--dependency=afterok:{}", dep.join(":")));
        }
        let o = c.arg(path).output().map_err(|e| {
            anyhow!("cannot run sbatch ({e}): is Slurm installed and SLURM_CONF set?")
        })?;
        if !o.status.success() {
            bail!(
                "sbatch {} failed: {}",
                path.display(),
                String::from_utf8_lossy(&o.stderr).trim()
            );
        }
        let text = String::from_utf8_lossy(&o.stdout);
        let id = text
            .trim()
            .split(';')
            .next()
            .filter(|s| !s.is_empty())
            .ok_or_else(|| anyhow!("sbatch {} printed no job id", path.display()))?
            .to_owned();
        println!("submitted {} as job {id}", j.name);
        let _ = writeln!(submitted, "{} {id}", j.name);
        ids.push(id);
    }
    relockit_core::atomic::write_bytes(&dir.join("jobs.txt"), submitted.as_bytes())?;
    println!(
        "the report will be in {}; after a failed or preempted job, run this command again: every job resumes, the finished ones only check their outputs",
        out.join("report").display()
    );
    Ok(())
}
