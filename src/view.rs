//! `relockit view`: every Rerun recording under a relockit output folder, in one viewer.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

/// The `.rrd` files under `dir` (sorted; half-written `.rrd.partial` files are not recordings).
pub fn recordings(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.filter_map(|e| e.ok()) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rrd") {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// The rerun SDK version relockit links (its recordings need a viewer of the same version).
pub const RERUN_VERSION: &str = "0.36.3";

/// The venv `scripts/test.sh` and `relockit view` install the rerun CLI into.
fn rerun_venv() -> PathBuf {
    relockit_gen::render::pyenv::cache_dir().join(format!("rerun-sdk-{RERUN_VERSION}"))
}

/// The viewer: `RELOCKIT_RERUN`, else a `rerun` binary on the PATH, else the one in relockit's
/// cache.
fn rerun_on_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("RELOCKIT_RERUN") {
        return Some(PathBuf::from(p));
    }
    let on_path = std::env::var_os("PATH").and_then(|path| {
        std::env::split_paths(&path)
            .map(|d| d.join("rerun"))
            .find(|p| p.is_file())
    });
    on_path.or_else(|| Some(rerun_venv().join("bin/rerun")).filter(|p| p.is_file()))
}

/// The viewer, installed into relockit's cache (a venv with `rerun-sdk` of the linked version,
/// from PyPI) when there is none: system Pythons refuse a bare `pip install` (PEP 668).
fn rerun_cli() -> Result<PathBuf> {
    if let Some(p) = rerun_on_path() {
        return Ok(p);
    }
    let venv = rerun_venv();
    eprintln!(
        "no `rerun` viewer found: installing rerun-sdk=={RERUN_VERSION} (the version relockit writes) into {} (set RELOCKIT_RERUN to use another)",
        venv.display()
    );
    let _ = std::fs::remove_dir_all(&venv);
    let run = |cmd: &Path, args: &[&str]| -> Result<()> {
        let status = std::process::Command::new(cmd)
            .args(args)
            .status()
            .map_err(|e| anyhow::anyhow!("running {}: {e}", cmd.display()))?;
        if !status.success() {
            let _ = std::fs::remove_dir_all(&venv);
            bail!(
                "`{} {}` failed ({status}): install python3 with venv, or the viewer by hand (pip install rerun-sdk=={RERUN_VERSION}) and set RELOCKIT_RERUN",
                cmd.display(),
                args.join(" ")
            );
        }
        Ok(())
    };
    let venv_s = venv.display().to_string();
    run(Path::new("python3"), &["-m", "venv", &venv_s])?;
    run(
        &venv.join("bin/pip"),
        &[
            "install",
            "--quiet",
            "--disable-pip-version-check",
            &format!("rerun-sdk=={RERUN_VERSION}"),
        ],
    )?;
    let bin = venv.join("bin/rerun");
    if !bin.is_file() {
        bail!("{} is missing after the install", bin.display());
    }
    Ok(bin)
}

/// The screenshot name of `file` under `dir`: its relative path with `/` as `__`, `.png`.
pub fn screenshot_name(dir: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(dir).unwrap_or(file);
    let parts: Vec<String> = rel
        .with_extension("")
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    format!("{}.png", parts.join("__"))
}

/// Writes a screenshot of every recording under `dir`, in its layout, to `out`.
pub fn screenshots(dir: &Path, out: &Path) -> Result<()> {
    if !dir.exists() {
        bail!("{}: no such folder", dir.display());
    }
    let files = recordings(dir);
    if files.is_empty() {
        bail!("{}: no .rrd recordings", dir.display());
    }
    let bin = rerun_cli()?;
    for f in &files {
        let png = out.join(screenshot_name(dir, f));
        let t0 = std::time::Instant::now();
        relockit_core::viewer::screenshot(&bin, std::slice::from_ref(f), &png)?;
        eprintln!(
            "{} -> {} ({:.1} s)",
            f.display(),
            png.display(),
            t0.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

/// Opens the recordings in the viewer, or prints the command that would.
pub fn view(dir: &Path, print_only: bool) -> Result<()> {
    if !dir.exists() {
        bail!("{}: no such folder", dir.display());
    }
    let files = recordings(dir);
    if files.is_empty() {
        bail!(
            "{}: no .rrd recordings (generate-benchmark, align-sequences, train and evaluate write them)",
            dir.display()
        );
    }
    let args: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    if print_only {
        println!("rerun {}", args.join(" "));
        return Ok(());
    }
    let bin = rerun_cli()?;
    eprintln!("opening {} recording(s) in {}", files.len(), bin.display());
    let status = std::process::Command::new(bin).args(&args).status()?;
    if !status.success() {
        bail!("the viewer exited with {status}");
    }
    Ok(())
}
