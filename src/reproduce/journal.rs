//! `OUT/stages.json`: per stage, seconds (summed over runs), runs, done and a note; and, for a job
//! that runs one stage (`reproduce --stage`, e.g. under Slurm), `OUT/jobs/<job>.json`, the same
//! record with the host and the scheduler's job id, one file per job so that jobs running side by
//! side never write the same file.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) struct StageRecord {
    /// Wall-clock seconds, summed over every run of the stage.
    pub(super) seconds: f64,
    pub(super) runs: usize,
    pub(super) done: bool,
    pub(super) note: String,
    /// The machine of the last run.
    #[serde(default)]
    pub(super) host: String,
    /// The Slurm job of the last run (`JOBID` or `ARRAYJOBID_TASK`), when it ran under Slurm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(super) slurm_job: Option<String>,
}

/// The Slurm job this process runs in, if any.
fn slurm_job() -> Option<String> {
    let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    match (var("SLURM_ARRAY_JOB_ID"), var("SLURM_ARRAY_TASK_ID")) {
        (Some(j), Some(t)) => Some(format!("{j}_{t}")),
        _ => var("SLURM_JOB_ID"),
    }
}

/// `OUT/stages.json`: the stages' timings and state, rewritten (atomically) at every change.
pub(super) struct Stages {
    pub(super) path: PathBuf,
    pub(super) stages: BTreeMap<String, StageRecord>,
}

impl Stages {
    pub(super) fn open(path: PathBuf) -> Result<Stages> {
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

    pub(super) fn save(&self) -> Result<()> {
        relockit_core::atomic::write_bytes(
            &self.path,
            serde_json::to_string_pretty(&self.stages)?.as_bytes(),
        )?;
        Ok(())
    }

    /// Runs one stage, timing it; its record says `done` only when it returned Ok.
    pub(super) fn run<T>(
        &mut self,
        name: &str,
        f: impl FnOnce() -> Result<(T, String)>,
    ) -> Result<T> {
        eprintln!("== {name}");
        let rec = self.stages.entry(name.to_string()).or_default();
        rec.runs += 1;
        rec.done = false;
        rec.host = relockit_core::atomic::hostname()
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_else(|| "unknown".into());
        rec.slurm_job = slurm_job();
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
