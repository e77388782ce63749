//! Where a command looks when it is given no folder: one rule for every command that reads a
//! benchmark (`align-sequences`, `lidar-odometry`, `train`, `track`, `evaluate`, `view`).
//!
//! 1. `./benchmark`, when it holds a benchmark (`generate-benchmark`'s default output);
//! 2. else the benchmark of the newest `reproduce` run under `./runs` (`runs/NAME/benchmark`, the
//!    run whose `stages.json` changed last), so the README's first command is followed by the
//!    others without a path;
//! 3. else an error that says what to give.
//!
//! The folder chosen by rule 2 is printed on stderr, so a log says which run was read.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::Result;

/// The folder `generate-benchmark` writes by default, and the first place looked at.
pub const BENCHMARK: &str = "benchmark";
/// Where `reproduce` writes its runs (`runs/PRESET`).
pub const RUNS: &str = "runs";

/// The benchmark's manifest (`benchmark.json`) in `dir`.
fn manifest(dir: &Path) -> PathBuf {
    relockit_core::dataset::Layout::new(dir).manifest()
}

fn is_benchmark(dir: &Path) -> bool {
    manifest(dir).is_file()
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// The newest `reproduce` run under `runs` that holds a benchmark: its folder.
fn newest_run(runs: &Path) -> Option<PathBuf> {
    let mut best: Option<(SystemTime, PathBuf)> = None;
    for entry in std::fs::read_dir(runs).ok()?.flatten() {
        let run = entry.path();
        if !is_benchmark(&run.join(BENCHMARK)) {
            continue;
        }
        let Some(t) = modified(&run.join("stages.json"))
            .or_else(|| modified(&manifest(&run.join(BENCHMARK))))
        else {
            continue;
        };
        // Ties (same mtime) go to the name that sorts last, so the choice does not depend on
        // the order the file system lists the folders in.
        if best
            .as_ref()
            .is_none_or(|(bt, bp)| t > *bt || (t == *bt && run > *bp))
        {
            best = Some((t, run));
        }
    }
    best.map(|(_, p)| p)
}

fn nothing_found(what: &str) -> anyhow::Error {
    anyhow::anyhow!(
        "no {what} given, and none found: ./{BENCHMARK} holds no benchmark and ./{RUNS} no \
         `reproduce` run; give the folder (e.g. runs/smoke/benchmark), or make one with \
         `relockit reproduce smoke` or `relockit generate-benchmark`"
    )
}

/// `given`, else `./benchmark` when it holds a benchmark, else the newest `reproduce` run under
/// `./runs` (relative to `cwd`): its benchmark (`whole_run` false) or the run folder itself.
fn resolve(cwd: &Path, given: Option<&Path>, whole_run: bool) -> Result<PathBuf> {
    if let Some(p) = given {
        return Ok(p.to_path_buf());
    }
    if is_benchmark(&cwd.join(BENCHMARK)) {
        return Ok(PathBuf::from(BENCHMARK));
    }
    let (what, found) = if whole_run {
        ("folder", "folder")
    } else {
        ("benchmark folder", "benchmark")
    };
    let run = newest_run(&cwd.join(RUNS)).ok_or_else(|| nothing_found(what))?;
    let mut rel = Path::new(RUNS).join(run.file_name().unwrap_or_default());
    if !whole_run {
        rel.push(BENCHMARK);
    }
    eprintln!(
        "{found}: {} (none given: the newest `reproduce` run under ./{RUNS})",
        rel.display()
    );
    Ok(rel)
}

/// The benchmark folder: `given`, or by the rule above (relative to `cwd`).
pub fn benchmark_in(cwd: &Path, given: Option<&Path>) -> Result<PathBuf> {
    resolve(cwd, given, false)
}

/// [`benchmark_in`] from the current directory.
pub fn benchmark(given: Option<&Path>) -> Result<PathBuf> {
    benchmark_in(&std::env::current_dir()?, given)
}

/// The folder whose recordings `view` opens: `given`, `./benchmark`, or the newest `reproduce`
/// run as a whole (`runs/NAME`: its benchmark, alignments, trainings and evaluation).
pub fn view_folder_in(cwd: &Path, given: Option<&Path>) -> Result<PathBuf> {
    resolve(cwd, given, true)
}

/// [`view_folder_in`] from the current directory.
pub fn view_folder(given: Option<&Path>) -> Result<PathBuf> {
    view_folder_in(&std::env::current_dir()?, given)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bench(dir: &Path) {
        std::fs::create_dir_all(dir).expect("mkdir");
        std::fs::write(dir.join("benchmark.json"), "{}").expect("write");
    }

    fn run(cwd: &Path, name: &str, age_s: u64) {
        let run = cwd.join(RUNS).join(name);
        bench(&run.join(BENCHMARK));
        let stages = run.join("stages.json");
        std::fs::write(&stages, "{}").expect("write");
        let t = SystemTime::now() - std::time::Duration::from_secs(age_s);
        std::fs::File::options()
            .write(true)
            .open(&stages)
            .and_then(|f| f.set_modified(t))
            .expect("set mtime");
    }

    #[test]
    fn a_given_folder_wins_then_benchmark_then_the_newest_run() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let cwd = tmp.path();
        let err = benchmark_in(cwd, None).expect_err("nothing there");
        let msg = format!("{err:#}");
        assert!(
            msg.contains("runs/smoke/benchmark") && msg.contains("reproduce smoke"),
            "{msg}"
        );

        run(cwd, "smoke", 300);
        run(cwd, "medium", 10);
        // A run folder without a benchmark (e.g. a killed first stage) is not a candidate.
        std::fs::create_dir_all(cwd.join(RUNS).join("zzz-empty")).expect("mkdir");
        assert_eq!(
            benchmark_in(cwd, None).expect("found"),
            Path::new("runs/medium/benchmark")
        );
        assert_eq!(
            view_folder_in(cwd, None).expect("found"),
            Path::new("runs/medium")
        );
        run(cwd, "smoke", 0);
        assert_eq!(
            benchmark_in(cwd, None).expect("found"),
            Path::new("runs/smoke/benchmark")
        );

        // A folder named benchmark that holds no benchmark does not shadow the runs.
        std::fs::create_dir_all(cwd.join(BENCHMARK)).expect("mkdir");
        assert_eq!(
            benchmark_in(cwd, None).expect("found"),
            Path::new("runs/smoke/benchmark")
        );
        bench(&cwd.join(BENCHMARK));
        assert_eq!(
            benchmark_in(cwd, None).expect("found"),
            Path::new("benchmark")
        );
        assert_eq!(
            view_folder_in(cwd, None).expect("found"),
            Path::new("benchmark")
        );

        let given = Path::new("elsewhere");
        assert_eq!(benchmark_in(cwd, Some(given)).expect("given"), given);
        assert_eq!(view_folder_in(cwd, Some(given)).expect("given"), given);
    }
}
