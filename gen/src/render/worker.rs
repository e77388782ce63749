//! The long-lived Mitsuba worker process: JSON lines over stdin/stdout (see `worker.py`).
//!
//! One worker serves a whole run: a scene is loaded once per weather and the sensor is moved for
//! every image. A worker that dies is reported with the tail of its log; the run can be resumed.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};

use serde_json::{Value, json};

use super::pyenv::{PythonSetup, cache_dir};
use crate::{GenError, Result};

const SCRIPT: &str = include_str!("worker.py");

/// Versions the worker reported when it started.
#[derive(Clone, Debug)]
pub struct WorkerInfo {
    pub mitsuba: String,
    pub drjit: String,
    pub variant: String,
}

/// A running worker.
pub struct Worker {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    log_path: PathBuf,
    pub info: WorkerInfo,
}

/// One image to render.
#[derive(Clone, Debug)]
pub struct RenderRequest {
    /// Mitsuba's sensor `to_world`, row-major 4x4 (see `scene::mitsuba_to_world`).
    pub to_world: [f64; 16],
    pub spp: u32,
    pub seed: u32,
    pub max_depth_m: f64,
    pub rgb_out: PathBuf,
    pub depth_out: PathBuf,
}

fn script_path() -> Result<PathBuf> {
    let hash = crate::stable_hash(&[SCRIPT.as_bytes()]);
    let path = cache_dir().join(format!("worker-{hash:016x}.py"));
    if !path.is_file() {
        relockit_core::atomic::write_bytes(&path, SCRIPT.as_bytes())
            .map_err(|e| GenError::Worker(e.to_string()))?;
    }
    Ok(path)
}

/// The last `n` lines of the worker log, for error messages.
fn log_tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

impl Worker {
    /// Starts the worker; its stderr goes to `log_path` (appended).
    pub fn start(setup: &PythonSetup, log_path: &Path) -> Result<Worker> {
        let script = script_path()?;
        relockit_core::atomic::create_parent(log_path)
            .map_err(|e| GenError::Worker(e.to_string()))?;
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log_path)
            .map_err(|e| GenError::Worker(format!("{}: {e}", log_path.display())))?;
        let mut cmd = Command::new(&setup.python);
        cmd.arg("-u").arg(&script).arg(&setup.variant);
        cmd.stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::from(log));
        for (k, v) in &setup.env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().map_err(|e| {
            GenError::Worker(format!("cannot start {}: {e}", setup.python.display()))
        })?;
        let (Some(stdin), Some(stdout)) = (child.stdin.take(), child.stdout.take()) else {
            return Err(GenError::Worker(
                "the worker's pipes could not be opened".into(),
            ));
        };
        let mut w = Worker {
            child,
            stdin,
            stdout: BufReader::new(stdout),
            log_path: log_path.to_path_buf(),
            info: WorkerInfo {
                mitsuba: String::new(),
                drjit: String::new(),
                variant: setup.variant.clone(),
            },
        };
        let ready = w.recv("starting")?;
        let s = |k: &str| {
            ready
                .get(k)
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_string()
        };
        w.info = WorkerInfo {
            mitsuba: s("mitsuba"),
            drjit: s("drjit"),
            variant: s("variant"),
        };
        Ok(w)
    }

    fn send(&mut self, msg: &Value, what: &str) -> Result<()> {
        let line = format!("{msg}\n");
        if self
            .stdin
            .write_all(line.as_bytes())
            .and_then(|_| self.stdin.flush())
            .is_err()
        {
            return Err(self.died(what));
        }
        Ok(())
    }

    fn died(&mut self, what: &str) -> GenError {
        let status = self
            .child
            .wait()
            .map(|s| s.to_string())
            .unwrap_or_else(|e| e.to_string());
        GenError::Worker(format!(
            "the Mitsuba worker died while {what} ({status}); re-run the same command to resume. Last lines of {}:\n{}",
            self.log_path.display(),
            log_tail(&self.log_path, 20)
        ))
    }

    /// Reads one reply; a reply with `ok: false` becomes an error.
    pub fn recv(&mut self, what: &str) -> Result<Value> {
        let mut line = String::new();
        match self.stdout.read_line(&mut line) {
            Ok(0) | Err(_) => return Err(self.died(what)),
            Ok(_) => {}
        }
        let v: Value = serde_json::from_str(line.trim()).map_err(|e| {
            GenError::Worker(format!(
                "unreadable reply from the worker while {what}: {e}: {line:?}"
            ))
        })?;
        if v.get("ok").and_then(Value::as_bool) != Some(true) {
            let err = v
                .get("error")
                .and_then(Value::as_str)
                .unwrap_or("unknown error");
            let trace = v.get("trace").and_then(Value::as_str).unwrap_or("");
            return Err(GenError::Worker(format!(
                "Mitsuba failed while {what}: {err}\n{trace}"
            )));
        }
        Ok(v)
    }

    /// Loads a scene (replacing the previous one) and waits until it is ready.
    pub fn load(&mut self, scene: &Value, what: &str) -> Result<f64> {
        self.send(&json!({"cmd": "load", "scene": scene}), what)?;
        let v = self.recv(what)?;
        Ok(v.get("load_s").and_then(Value::as_f64).unwrap_or(0.0))
    }

    /// Queues a render; its reply is read with [`Worker::recv_render`].
    pub fn send_render(&mut self, req: &RenderRequest, what: &str) -> Result<()> {
        let msg = json!({
            "cmd": "render",
            "to_world": req.to_world.to_vec(),
            "spp": req.spp,
            "seed": req.seed,
            "max_depth_m": req.max_depth_m,
            "rgb_out": req.rgb_out,
            "depth_out": req.depth_out,
        });
        self.send(&msg, what)
    }

    /// The worker's resource use (`max_rss_kib`).
    pub fn stats(&mut self) -> Result<Value> {
        self.send(&json!({"cmd": "stats"}), "reading its statistics")?;
        self.recv("reading its statistics")
    }

    /// Waits for the next render reply; returns Mitsuba's own render time in seconds.
    pub fn recv_render(&mut self, what: &str) -> Result<f64> {
        let v = self.recv(what)?;
        Ok(v.get("render_s").and_then(Value::as_f64).unwrap_or(0.0))
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.stdin.write_all(b"{\"cmd\": \"quit\"}\n");
        let _ = self.stdin.flush();
        // Give it a moment to exit cleanly, then make sure it is gone.
        for _ in 0..50 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
