//! The methods `reproduce` evaluates on the test split: no tracking (the start), the indirect
//! baselines (ORB and the learned XFeat keypoints, both with P3P RANSAC + LM), gray and each
//! model's checkpoint chosen on the validation split. What their results
//! depend on (checkpoint, pairs, config) is checked by `evaluate` itself (`inputs.json` beside
//! each method's rows).

use std::path::PathBuf;

use anyhow::{Result, anyhow};

use super::select::Selection;

/// The `--method` specs of the test evaluation.
pub(super) fn method_specs(runs: &[PathBuf], selection: &Selection) -> Result<Vec<String>> {
    let mut v: Vec<String> = ["identity", "indirect", "xfeat", "gray"]
        .map(String::from)
        .to_vec();
    for run in runs {
        let ck = selection
            .checkpoint(run)
            .ok_or_else(|| anyhow!("no checkpoint chosen for {}", run.display()))?;
        v.push(format!("features:{}", ck.display()));
    }
    Ok(v)
}
