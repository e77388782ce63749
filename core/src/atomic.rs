//! Atomic file writes: write to a temporary file in the same folder, then rename over the target.
//!
//! A process killed mid-write leaves at most a stray `.*.tmp-*` file, never a truncated target; the
//! rename is atomic on POSIX file systems. (No fsync: this protects against killed runs, not power loss.)

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::{Error, Result};

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// This machine's name as the kernel gives it, if it can be read.
pub fn hostname() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_owned())
}

/// This machine's name in letters and digits only (for temp files in folders shared between
/// machines).
pub fn host() -> String {
    hostname().map_or_else(
        || "host".into(),
        |h| h.chars().filter(|c| c.is_ascii_alphanumeric()).collect(),
    )
}

/// The temporary sibling that `path` is first written to: `.NAME.tmp-HOST-PID-N`.
fn temp_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.tmp-{}-{}-{n}", host(), std::process::id()))
}

/// Creates the parent folders of `path`.
pub fn create_parent(path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    Ok(())
}

/// Writes `bytes` to `path` atomically, creating parent folders.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    write_with(path, |w| w.write_all(bytes))
}

/// Writes through `fill` into a temporary file, then renames it to `path`.
pub fn write_with(
    path: &Path,
    fill: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<()> {
    create_parent(path)?;
    let tmp = temp_path(path);
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(file);
        fill(&mut w)?;
        w.flush()?;
        Ok(())
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Whether the temp file `name` (`.x.tmp-HOST-PID-N`) may belong to a live writer: written here by a
/// process that still runs, or written on another machine (of a shared folder) in the last hour.
fn maybe_in_use(name: &str, path: &Path) -> bool {
    let Some(rest) = name.rsplit(".tmp-").next() else {
        return true;
    };
    let parts: Vec<&str> = rest.split('-').collect();
    if parts.len() != 3 {
        return true;
    }
    if parts[0] == host() && Path::new("/proc/self").exists() {
        return Path::new(&format!("/proc/{}", parts[1])).exists();
    }
    std::fs::metadata(path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_none_or(|age| age.as_secs() < 3600)
}

/// Removes stray temporary files that killed runs left anywhere under `dir`.
pub fn remove_stray_temps(dir: &Path) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            let is_dir = entry.file_type().is_ok_and(|t| t.is_dir());
            if is_dir {
                remove_stray_temps(&entry.path());
            } else if name.starts_with('.')
                && name.contains(".tmp-")
                && !maybe_in_use(&name, &entry.path())
            {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_keeps_the_old_file_and_leaves_no_temp() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.txt");
        write_bytes(&path, b"old").expect("first write");
        let err = write_with(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("killed"))
        })
        .expect_err("must fail");
        assert!(err.to_string().contains("a.txt"), "{err}");
        assert_eq!(std::fs::read(&path).expect("read"), b"old");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("ls")
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }
}
