//! The long-lived Mitsuba worker process: JSON lines over stdin/stdout (see `worker.py`).
//!
//! One worker serves a whole run: a scene is loaded once per weather and the sensor is moved for
//! every image. A worker that dies is reported with the tail of its log; the run can be resumed.
//!
//! No wait is unbounded: the worker's replies are read by a thread of their own, and each wait has
//! a timeout ([`Timeouts`]: start-up, scene load, and per image scaled by pixels x samples). A
//! worker that does not answer in time is killed and reported as such.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::Duration;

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

/// How long the worker may take to answer, seconds. Defaults are generous (a slow `scalar_rgb`
/// machine, a first Dr.Jit compilation); `RELOCKIT_WORKER_TIMEOUT_SCALE` multiplies them all.
#[derive(Clone, Copy, Debug)]
pub struct Timeouts {
    /// Until the worker has imported Mitsuba and said it is ready.
    pub start_s: f64,
    /// Loading one weather's scene.
    pub load_s: f64,
    /// One image: a base plus a cost per pixel-sample.
    pub image_base_s: f64,
    pub image_per_megasample_s: f64,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            start_s: 300.0,
            load_s: 900.0,
            image_base_s: 120.0,
            // Measured: ~0.5 s per megasample with llvm_ad_rgb on 2 cores; scalar_rgb is slower.
            image_per_megasample_s: 30.0,
        }
    }
}

impl Timeouts {
    /// The defaults times `RELOCKIT_WORKER_TIMEOUT_SCALE` (when set to a positive number).
    pub fn from_env() -> Timeouts {
        let scale = std::env::var("RELOCKIT_WORKER_TIMEOUT_SCALE")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|v| v.is_finite() && *v > 0.0)
            .unwrap_or(1.0);
        let d = Timeouts::default();
        Timeouts {
            start_s: d.start_s * scale,
            load_s: d.load_s * scale,
            image_base_s: d.image_base_s * scale,
            image_per_megasample_s: d.image_per_megasample_s * scale,
        }
    }

    /// The timeout of one `width` x `height` image at `spp` samples per pixel.
    pub fn image(&self, width: u32, height: u32, spp: u32) -> f64 {
        let megasamples = f64::from(width) * f64::from(height) * f64::from(spp) / 1e6;
        self.image_base_s + self.image_per_megasample_s * megasamples
    }
}

/// A running worker.
pub struct Worker {
    child: Child,
    stdin: ChildStdin,
    /// Lines of the worker's stdout, read by a thread (`Ok("")` at end of file).
    lines: Receiver<std::io::Result<String>>,
    log_path: PathBuf,
    timeouts: Timeouts,
    /// The wait for one image's reply (set by [`Worker::set_image_size`]).
    image_timeout_s: f64,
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
    /// Denoise the linear RGB at this quality (Open Image Denoise with albedo and normals,
    /// `[render] denoise` and `denoise_quality`); `None`: the raw path-traced image.
    pub denoise: Option<crate::config::DenoiseQuality>,
    /// Another path tracer than the scene's, for this image: (`max_depth`, `rr_depth`).
    pub path: Option<(u32, u32)>,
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
    pub fn start(setup: &PythonSetup, log_path: &Path, timeouts: Timeouts) -> Result<Worker> {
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
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            let mut r = BufReader::new(stdout);
            loop {
                let mut line = String::new();
                let res = r.read_line(&mut line).map(|_| line);
                let end = !matches!(&res, Ok(l) if !l.is_empty());
                if tx.send(res).is_err() || end {
                    return;
                }
            }
        });
        let mut w = Worker {
            child,
            stdin,
            lines,
            log_path: log_path.to_path_buf(),
            timeouts,
            image_timeout_s: timeouts.image(512, 512, 16),
            info: WorkerInfo {
                mitsuba: String::new(),
                drjit: String::new(),
                variant: setup.variant.clone(),
            },
        };
        let ready = w.recv_within("starting", timeouts.start_s)?;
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
        // Its stdout closed: it has exited or is exiting; wait a little, never forever.
        let mut status = None;
        for _ in 0..250 {
            if let Ok(Some(st)) = self.child.try_wait() {
                status = Some(st.to_string());
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let status = status.unwrap_or_else(|| {
            let _ = self.child.kill();
            let _ = self.child.wait();
            "closed its output but did not exit; stopped".into()
        });
        GenError::Worker(format!(
            "the Mitsuba worker died while {what} ({status}); re-run the same command to resume. Last lines of {}:\n{}",
            self.log_path.display(),
            log_tail(&self.log_path, 20)
        ))
    }

    /// Sets the per-image timeout for images of this size and sample count.
    pub fn set_image_size(&mut self, width: u32, height: u32, spp: u32) {
        self.image_timeout_s = self.timeouts.image(width, height, spp);
    }

    /// Kills a worker that did not answer in time and says so.
    fn timed_out(&mut self, what: &str, seconds: f64) -> GenError {
        let _ = self.child.kill();
        let _ = self.child.wait();
        GenError::Worker(format!(
            "the Mitsuba worker gave no answer within {seconds:.0} s while {what}, and was stopped \
             (set RELOCKIT_WORKER_TIMEOUT_SCALE to allow longer); re-run the same command to \
             resume. Last lines of {}:\n{}",
            self.log_path.display(),
            log_tail(&self.log_path, 20)
        ))
    }

    /// Reads one reply within `seconds`; a reply with `ok: false` becomes an error.
    fn recv_within(&mut self, what: &str, seconds: f64) -> Result<Value> {
        let line = match self
            .lines
            .recv_timeout(Duration::from_secs_f64(seconds.max(0.001)))
        {
            Ok(Ok(l)) if !l.is_empty() => l,
            Ok(_) | Err(RecvTimeoutError::Disconnected) => return Err(self.died(what)),
            Err(RecvTimeoutError::Timeout) => return Err(self.timed_out(what, seconds)),
        };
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
        let v = self.recv_within(what, self.timeouts.load_s)?;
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
            "denoise": req.denoise.map(|q| q.name()),
            "path": req.path.map(|(max_depth, rr_depth)| crate::render::scene::path_integrator(max_depth, rr_depth)),
            "rgb_out": req.rgb_out,
            "depth_out": req.depth_out,
        });
        self.send(&msg, what)
    }

    /// The worker's resource use (`max_rss_kib`).
    pub fn stats(&mut self) -> Result<Value> {
        self.send(&json!({"cmd": "stats"}), "reading its statistics")?;
        self.recv_within("reading its statistics", self.timeouts.start_s)
    }

    /// Waits for the next render reply; returns Mitsuba's own render time in seconds.
    pub fn recv_render(&mut self, what: &str) -> Result<f64> {
        let v = self.recv_within(what, self.image_timeout_s)?;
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
