//! The checkpoint of each model, chosen by validation tracking (the paper: "the best epoch is
//! selected using the relocalization tracking performance on the validation set"): every saved
//! checkpoint tracks the same fixed, spread subset of validation pairs, and the one with the
//! highest AUC is evaluated on the test split. The trainer's one-step metric (|mu - u_b| after one
//! Gauss-Newton step) is kept beside it as a diagnostic.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use relockit_core::dataset::Dataset;
use relockit_track::evaluate::Subset;
use serde::{Deserialize, Serialize};

/// One checkpoint's validation figures.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Candidate {
    pub(super) step: usize,
    /// Validation tracking AUC on the selection subset.
    pub(super) val_auc: f64,
    /// The trainer's validation |mu - u_b| after one GN step, px.
    pub(super) one_step_px: f64,
}

/// Per run (`gn`, `contrastive`): the candidates and the chosen checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub(super) struct Selection {
    pub(super) pairs: usize,
    pub(super) every: usize,
    pub(super) runs: BTreeMap<String, Vec<Candidate>>,
    pub(super) chosen: BTreeMap<String, usize>,
}

impl Selection {
    /// The chosen checkpoint folder of `run`.
    pub(super) fn checkpoint(&self, run: &Path) -> Option<PathBuf> {
        let name = run.file_name()?.to_string_lossy().to_string();
        let step = self.chosen.get(&name)?;
        Some(relockit_train::checkpoint::step_dir(run, *step))
    }
}

/// The validation pairs that score checkpoints: about `pairs` of them, spread over the split
/// (every k-th), and how many that is.
pub(crate) fn select_subset(bench: &Path, pairs: usize) -> Result<(Subset, usize)> {
    let ds = Dataset::open(bench)?;
    let n = relockit_track::evaluate::load_pairs(&ds, "val")?.len();
    let subset = Subset {
        every: n.div_ceil(pairs.max(1)).max(1),
        ..Subset::ALL
    };
    Ok((subset, n.div_ceil(subset.every)))
}

/// The validation tracking AUC of `run`'s checkpoint at `step` (folder `dir`) on `subset`, into
/// `evaluation/val-select/<run>-step-N/`: a second call (early stopping during training, then
/// the select stage) reads the rows the first one tracked.
pub(crate) fn checkpoint_auc(
    bench: &Path,
    run: &str,
    step: usize,
    dir: &Path,
    subset: Subset,
    device: &str,
) -> Result<f64> {
    let out = bench
        .join("evaluation")
        .join("val-select")
        .join(format!("{run}-step-{step:06}"));
    let spec = format!("features:{}", dir.display());
    let s = crate::track::evaluate(bench, "val", &[spec], None, Some(&out), subset, device)?;
    Ok(s.scores
        .values()
        .next()
        .and_then(|by| by.get("all"))
        .map_or(f64::NAN, |x| x.auc))
}

/// Tracks about `pairs` spread validation pairs with every checkpoint of every run (never the
/// test split) and keeps each run's best.
pub(super) fn select_stage(
    bench: &Path,
    runs: &[PathBuf],
    pairs: usize,
    device: &str,
) -> Result<(Selection, String)> {
    let (subset, count) = select_subset(bench, pairs)?;
    let mut sel = Selection {
        pairs: count,
        every: subset.every,
        runs: BTreeMap::new(),
        chosen: BTreeMap::new(),
    };
    for run in runs {
        let name = run
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().to_string());
        let mut cands = Vec::new();
        for (step, dir) in relockit_train::checkpoint::list(run) {
            let auc = checkpoint_auc(bench, &name, step, &dir, subset, device)?;
            let st = relockit_train::checkpoint::read_state(&dir)?;
            cands.push(Candidate {
                step,
                val_auc: auc,
                one_step_px: st.val_metric.unwrap_or(f64::NAN),
            });
        }
        let Some(best) = cands
            .iter()
            .filter(|c| c.val_auc.is_finite())
            .max_by(|a, b| a.val_auc.total_cmp(&b.val_auc).then(b.step.cmp(&a.step)))
        else {
            bail!(
                "{}: no checkpoint could be evaluated on the validation split",
                run.display()
            );
        };
        sel.chosen.insert(name.clone(), best.step);
        sel.runs.insert(name, cands);
    }
    let note = sel
        .chosen
        .iter()
        .map(|(r, s)| {
            let auc = sel.runs[r]
                .iter()
                .find(|c| c.step == *s)
                .map_or(f64::NAN, |c| c.val_auc);
            format!("{r} step {s} (val AUC {auc:.3})")
        })
        .collect::<Vec<_>>()
        .join(", ");
    let note = format!("{} validation pairs; {note}", sel.pairs);
    relockit_core::atomic::write_bytes(
        &selection_file(bench),
        serde_json::to_string_pretty(&sel)?.as_bytes(),
    )?;
    Ok((sel, note))
}

/// Where the select stage writes its choice.
fn selection_file(bench: &Path) -> PathBuf {
    bench
        .join("evaluation")
        .join("val-select")
        .join("selection.json")
}

/// The choice of the select stage, for a job that runs the evaluation alone.
pub(super) fn read_selection(bench: &Path) -> Result<Selection> {
    let path = selection_file(bench);
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "{}: no checkpoint choice; run the select stage first (reproduce --stage select)",
            path.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| format!("{}: unreadable", path.display()))
}
