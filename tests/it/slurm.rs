//! `relockit reproduce SCENE.toml` on a scene file that is no preset, then `relockit slurm` on a
//! real one-node Slurm cluster (`scripts/slurm-local.sh`): the pipeline of the same scene as
//! chained jobs with several shards per stage must give the benchmark of the one-process
//! `reproduce` byte for byte and the same report tables, and the report names the jobs.
//! Where Slurm cannot be started (not root, no packages) the test says why and skips; with
//! `RELOCKIT_REQUIRE_SLURM=1` (CI) it fails instead.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::common::{assert_ok, relockit};

/// The smoke town at 64x64 pixels, 4 spp and two weathers: every stage has work, in minutes.
fn small_scene(dir: &Path) -> PathBuf {
    let smoke = std::fs::read_to_string(common::repo().join("scenes/smoke.toml")).expect("smoke");
    let body = smoke
        .replace(
            r#"weathers = ["wet_noon", "soft_rain_noon", "wet_cloudy_sunset"]"#,
            r#"weathers = ["wet_noon", "wet_cloudy_sunset"]"#,
        )
        .replace("width = 128", "width = 64")
        .replace("height = 128", "height = 64")
        .replace("spp = 8", "spp = 4");
    assert!(body.contains("width = 64") && body.contains("\"wet_cloudy_sunset\"]"));
    common::write_scene(dir, &body)
}

/// The local cluster; stopped (daemons by PID, state removed) when dropped.
struct Cluster {
    dir: PathBuf,
    conf: PathBuf,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash")
            .arg(common::repo().join("scripts/slurm-local.sh"))
            .arg("stop")
            .arg(&self.dir)
            .status();
    }
}

fn start_cluster(dir: &Path) -> Option<Cluster> {
    let o = Command::new("bash")
        .arg(common::repo().join("scripts/slurm-local.sh"))
        .arg("start")
        .arg(dir)
        .output()
        .expect("run scripts/slurm-local.sh");
    let why = String::from_utf8_lossy(&o.stderr).trim().to_owned();
    if o.status.code() == Some(77) {
        assert!(
            std::env::var_os("RELOCKIT_REQUIRE_SLURM").is_none(),
            "RELOCKIT_REQUIRE_SLURM is set but Slurm cannot be started: {why}"
        );
        eprintln!("SKIPPED: no local Slurm: {why}");
        return None;
    }
    assert!(o.status.success(), "scripts/slurm-local.sh start: {why}");
    Some(Cluster {
        dir: dir.to_path_buf(),
        conf: dir.join("slurm.conf"),
    })
}

/// The benchmark's generated files (what `generate-benchmark` writes), without the later stages'
/// folders and the per-shard timing files.
fn generated(bench: &Path) -> std::collections::BTreeMap<String, Vec<u8>> {
    let mut files = common::dataset_files(bench);
    files.retain(|k, _| {
        !["alignment/", "alignment-truth/", "training/", "evaluation/"]
            .iter()
            .any(|p| k.starts_with(p))
            && !k.starts_with("timing")
    });
    files
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(
        &std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
    )
    .expect("json")
}

/// The report's result tables: tracking, the checkpoint choice, alignment and training, without
/// the timings (`seconds`, `*_ms`).
fn tables(report: &serde_json::Value) -> serde_json::Value {
    fn untimed(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| k != "seconds" && !k.ends_with("_ms"));
                m.values_mut().for_each(untimed);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(untimed),
            _ => {}
        }
    }
    let mut t = serde_json::json!({
        "tracking": report["tracking"],
        "checkpoint_selection": report["checkpoint_selection"],
        "alignment": report["alignment"],
        "training": report["training"],
    });
    untimed(&mut t);
    t
}

/// Where two JSON values differ (numbers beyond a relative 1e-9), one line per place.
fn differences(a: &serde_json::Value, b: &serde_json::Value, at: &str, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            for k in x.keys().chain(y.keys().filter(|k| !x.contains_key(*k))) {
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => differences(u, v, &format!("{at}/{k}"), out),
                    (u, v) => out.push(format!("{at}/{k}: {u:?} vs {v:?}")),
                }
            }
        }
        (Value::Array(x), Value::Array(y)) if x.len() == y.len() => {
            for (k, (u, v)) in x.iter().zip(y).enumerate() {
                differences(u, v, &format!("{at}[{k}]"), out);
            }
        }
        (Value::Number(x), Value::Number(y)) => {
            let (x, y) = (
                x.as_f64().unwrap_or(f64::NAN),
                y.as_f64().unwrap_or(f64::NAN),
            );
            if (x - y).abs() > 1e-9 * x.abs().max(y.abs()).max(1e-12) {
                out.push(format!("{at}: {x} vs {y}"));
            }
        }
        _ if a != b => out.push(format!("{at}: {a} vs {b}")),
        _ => {}
    }
}

fn slurm_logs(out: &Path) -> String {
    let mut s = String::new();
    if let Ok(entries) = std::fs::read_dir(out.join("slurm/logs")) {
        let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
        paths.sort();
        for p in paths {
            let text = std::fs::read_to_string(&p).unwrap_or_default();
            let tail: Vec<&str> = text.lines().rev().take(15).collect();
            s += &format!("--- {}\n", p.display());
            for l in tail.iter().rev() {
                s += l;
                s.push('\n');
            }
        }
    }
    s
}

#[test]
fn slurm_jobs_give_the_one_process_result() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let scene = small_scene(tmp.path());
    let args = ["--steps", "12", "--select-pairs", "20"];

    let one = tmp.path().join("one");
    let t0 = Instant::now();
    assert_ok(
        &relockit()
            .arg("reproduce")
            .arg(&scene)
            .arg("--out")
            .arg(&one)
            .arg("--no-progress")
            .args(args)
            .output()
            .expect("reproduce"),
    );
    eprintln!("one-process reproduce: {:.0} s", t0.elapsed().as_secs_f64());
    // A scene file that is no preset runs end to end, and its report names it with its hash.
    let r = json(&one.join("report/report.json"));
    assert_eq!(
        r["scene"]["file"].as_str(),
        Some(scene.to_str().expect("utf-8"))
    );
    assert_eq!(
        r["scene"]["fnv1a"].as_str().map(str::len),
        Some(16),
        "{}",
        r["scene"]
    );

    let Some(cluster) = start_cluster(&tmp.path().join("cluster")) else {
        return;
    };

    let out = tmp.path().join("cluster-run");
    let t0 = Instant::now();
    let o = relockit()
        .arg("slurm")
        .arg(&scene)
        .arg("--out")
        .arg(&out)
        .args(["--shards", "3", "--cpus", "1"])
        .args(args)
        .env("SLURM_CONF", &cluster.conf)
        .output()
        .expect("relockit slurm");
    assert_ok(&o);
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(
        printed.contains("| generate | 3 |") && printed.contains("core-h"),
        "{printed}"
    );
    // Wait for the chain; a job that fails leaves its dependants pending forever, so stop when
    // nothing runs any more.
    let deadline = Instant::now() + Duration::from_secs(1800);
    loop {
        let q = Command::new("squeue")
            .args(["-h", "-o", "%i %j %T %r"])
            .env("SLURM_CONF", &cluster.conf)
            .output()
            .expect("squeue");
        let q = String::from_utf8_lossy(&q.stdout).into_owned();
        if q.trim().is_empty() {
            break;
        }
        assert!(
            !q.contains("DependencyNeverSatisfied"),
            "a job failed:\n{q}\n{}",
            slurm_logs(&out)
        );
        assert!(
            Instant::now() < deadline,
            "the jobs did not finish in 30 min:\n{q}\n{}",
            slurm_logs(&out)
        );
        std::thread::sleep(Duration::from_secs(2));
    }
    eprintln!("Slurm jobs: {:.0} s", t0.elapsed().as_secs_f64());
    let report = out.join("report/report.json");
    assert!(report.is_file(), "no report:\n{}", slurm_logs(&out));

    // The benchmark, byte for byte.
    let (a, b) = (
        generated(&one.join("benchmark")),
        generated(&out.join("benchmark")),
    );
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        b.keys().collect::<Vec<_>>(),
        "different benchmark files"
    );
    for (k, v) in &a {
        assert!(
            v == &b[k],
            "{k} differs between the one-process and the Slurm run"
        );
    }
    // The same tables.
    let mut diffs = Vec::new();
    differences(
        &tables(&json(&one.join("report/report.json"))),
        &tables(&json(&report)),
        "",
        &mut diffs,
    );
    assert!(
        diffs.is_empty(),
        "the report tables differ (one process, Slurm):\n{}",
        diffs.join("\n")
    );
    // Every job of the chain left its record, and the report lists them with their Slurm ids.
    let r = json(&report);
    let jobs = r["jobs"].as_object().expect("jobs");
    for name in [
        "generate-0-of-3",
        "generate-2-of-3",
        "generate",
        "align-0-of-3",
        "align-2-of-3",
        "train-gn",
        "train-contrastive",
        "train-pose",
        "select",
        "evaluate-1-of-3",
    ] {
        let j = jobs
            .get(name)
            .unwrap_or_else(|| panic!("no record of job {name}: {jobs:?}"));
        assert_eq!(j["done"], true, "{name}: {j}");
        assert!(
            j["slurm_job"].as_str().is_some_and(|s| !s.is_empty()),
            "{name}: {j}"
        );
    }
    let md = std::fs::read_to_string(out.join("report/README.md")).expect("README");
    assert!(md.contains("## Cluster jobs"), "{md}");
    // The evaluation was merged from its shards: each shard tracked a third of the pairs.
    let pairs = r["tracking"]["pairs"].as_u64().expect("pairs") as usize;
    let (rows, _) = relockit_core::outputs::evaluation::read_results(
        &out.join("benchmark/evaluation/test/shards/1-of-3"),
        "gray",
    )
    .expect("shard rows");
    assert!(
        rows.len() >= pairs / 3 && rows.len() <= pairs.div_ceil(3),
        "{} rows of {pairs}",
        rows.len()
    );
}

#[test]
fn the_paper_plan_is_printed_without_submitting() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = tmp.path().join("paper");
    let o = relockit()
        .current_dir(common::repo())
        .args([
            "slurm",
            "paper",
            "--shards",
            "64",
            "--gpu-partition",
            "gpu",
            "--dry-run",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("relockit slurm --dry-run");
    assert_ok(&o);
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("| generate | 64 | cpu | - | render"), "{s}");
    assert!(s.contains("| train-gn | 1 | gpu | align |"), "{s}");
    assert!(s.contains("#SBATCH --gres=gpu:1"), "{s}");
    assert!(
        s.contains("--dependency=afterok:$TRAIN_GN:$TRAIN_CONTRASTIVE"),
        "{s}"
    );
    assert!(s.contains("--shard \"$SLURM_ARRAY_TASK_ID/64\""), "{s}");
    assert!(!out.exists(), "a dry run writes nothing");
}
