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

/// The viewer: `RELOCKIT_RERUN`, else a `rerun` binary on the PATH.
fn rerun_on_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("RELOCKIT_RERUN") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join("rerun"))
        .find(|p| p.is_file())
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
    let Some(bin) = rerun_on_path() else {
        bail!(
            "no `rerun` on the PATH: pip install rerun-sdk==0.36.3 (the version relockit writes) or set RELOCKIT_RERUN"
        );
    };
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
    match rerun_on_path().filter(|_| !print_only) {
        Some(bin) => {
            eprintln!("opening {} recording(s) in {}", files.len(), bin.display());
            let status = std::process::Command::new(bin).args(&args).status()?;
            if !status.success() {
                bail!("the viewer exited with {status}");
            }
        }
        None => {
            if !print_only {
                eprintln!(
                    "no `rerun` on the PATH (pip install rerun-sdk==0.36.3, the version relockit writes); open them with:"
                );
            }
            println!("rerun {}", args.join(" "));
        }
    }
    Ok(())
}
