//! The relocalization-tracking benchmark: every pair of a split is tracked by every method from
//! identity, and scored by the translation error of `refcam_from_querycam` against the truth.
//!
//! ```text
//! OUT/<method>/results.csv     one row per pair (failed pairs: converged = false, the start's errors)
//! OUT/summary.json             per method and weather pair: fractions under 0.05/0.1/0.25/0.5/1 m, AUC
//! OUT/summary.md               the same as a Markdown table
//! OUT/cumulative.{png,svg}     cumulative translation error, a panel per weather pair, a curve per method
//! OUT/recording.rrd            per pair, the query image with the reference points before/after
//! ```
//!
//! AUC is the area under the cumulative curve on 0..1 m divided by 1 m: the mean over pairs of
//! `1 - min(error, 1 m)`. A failed track scores the pose it started from (DSO's convention; the
//! summary also holds every score with failed = infinite error, `relockit_core::outputs::
//! evaluation`). Resumable: pairs already in a method's `results.csv` are not tracked again.
//!
//! This file runs the evaluation (methods, resume, shards, the recording); one pair's preparation
//! and tracking is `evaluate/pair.rs`, the per-image feature cache `evaluate/cache.rs`, the scores
//! and the Markdown tables `evaluate/summary.rs`.

mod cache;
mod pair;
mod summary;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::pairs::{Pair, read_pairs};
use relockit_core::pose::Pose;
pub use relockit_core::shard::Shard;
use serde::Serialize;

use crate::direct::{Mode, TrackConfig, TrackResult};
use crate::indirect::{KeypointSet, Matching};
use crate::planes::Planes;
use crate::{Result, TrackError};
use cache::{FeatureCache, image_keys};
use pair::{
    PairFeatures, PairKeypoints, Prepared, pair_features, pair_keypoints, prepare, run_pair,
};
pub use pair::{SinglePair, track_pair};
pub use summary::{markdown, summarize};

use relockit_core::outputs::evaluation as outputs;
pub use relockit_core::outputs::evaluation::{
    ResultRow as PairResult, Score, Summary, THRESHOLDS_M, score,
};

/// A feature network as the evaluation sees it: an RGB image to a pyramid, fine to coarse.
pub type FeatureFn<'a> = dyn Fn(&image::RgbImage) -> Result<Vec<Planes>> + Sync + 'a;

/// A learned keypoint detector as the evaluation sees it: an RGB image to keypoints and
/// descriptors (XFeat, `relockit_train::xfeat`).
pub type KeypointFn<'a> = dyn Fn(&image::RgbImage) -> Result<KeypointSet> + Sync + 'a;

/// One method to evaluate.
pub enum MethodKind<'a> {
    Gray,
    Features(Box<FeatureFn<'a>>),
    /// ORB + P3P RANSAC + LM (`orb.rs`, `indirect.rs`).
    Indirect,
    /// A learned detector's keypoints with the same P3P RANSAC + LM (`indirect.rs`), matched as
    /// `matching` says.
    Keypoints(Box<KeypointFn<'a>>, Matching),
    /// No tracking: the start (identity) is the answer, so its error is the start distance.
    Identity,
}

pub struct Method<'a> {
    /// Folder and curve name (`gray`, `features-gn`, ...).
    pub name: String,
    pub kind: MethodKind<'a>,
    /// The identity of a feature network (its weights' fingerprint): results made with another
    /// network are not reused.
    pub model: Option<String>,
    /// This method's `TrackConfig::max_levels` (else the shared config's).
    pub max_levels: Option<usize>,
    /// A feature model's feature-to-gray spread ratio per level, fine to coarse, on its training
    /// split (its checkpoint's `feature_stats.json`; empty when unknown): scales gray's thresholds
    /// into its feature units.
    pub feature_scales: Vec<f64>,
}

impl Method<'_> {
    /// The tracker config of this method: the shared one with its own overrides.
    pub fn config(&self, shared: &TrackConfig) -> TrackConfig {
        let mut c = shared.clone();
        if let Some(l) = self.max_levels {
            c.max_levels = l;
        }
        c
    }

    /// The tracking mode and thresholds of this method; an error for a feature method whose
    /// thresholds are neither configured nor known from its checkpoint.
    pub fn mode(&self, cfg: &TrackConfig) -> Result<Mode> {
        match self.kind {
            MethodKind::Features(_) => cfg
                .feature_thresholds(&self.feature_scales)
                .map(Mode::Features)
                .ok_or_else(|| {
                    TrackError::Features(format!(
                        "{}: the checkpoint has no feature_stats.json (the feature scale its thresholds come from); train it again with this version, or set huber_features and cutoff_features in the tracker config",
                        self.name
                    ))
                }),
            _ => Ok(Mode::Gray),
        }
    }
}

/// The pairs of a split with their truth (from `ground_truth/<split>.csv` when withheld).
pub fn load_pairs(ds: &Dataset, split: &str) -> Result<Vec<Pair>> {
    let path = ds.layout.pairs(split);
    let mut pairs = read_pairs(&path, &ds.manifest, &ds.layout)?;
    if pairs.iter().any(|p| p.refcam_from_querycam.is_none()) {
        let gt = ds.layout.withheld_truth(split);
        pairs = read_pairs(&gt, &ds.manifest, &ds.layout).map_err(|e| {
            TrackError::Pairs(format!(
                "{e} (the split's truth is withheld; it is needed to score)"
            ))
        })?;
    }
    if pairs.is_empty() {
        return Err(TrackError::Pairs(format!("{}: no pairs", path.display())));
    }
    Ok(pairs)
}

/// Which pairs of a split to evaluate: every `every`-th (1: all), then at most `limit`. A result's
/// `index` is its position in this subset; its id columns name the pair.
///
/// `shard` (not [`Shard::ALL`]) tracks only that slice of the subset's pairs, for batch
/// schedulers: its rows go to `OUT/shards/I-of-N/<method>/` with the inputs the whole evaluation
/// would record, and an evaluation of the whole subset into `OUT` takes every shard's rows made
/// with its own inputs before it tracks what is left ([`merge_shards`]).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Subset {
    pub every: usize,
    pub limit: Option<usize>,
    pub shard: Shard,
}

impl Subset {
    pub const ALL: Subset = Subset {
        every: 1,
        limit: None,
        shard: Shard::ALL,
    };
}

/// The folder of a shard's part of the evaluation into `out`.
pub fn shard_dir(out: &Path, shard: Shard) -> PathBuf {
    out.join("shards").join(shard.folder())
}

/// Adds to `done` the rows of `method` from every shard folder under `out/shards/` whose
/// `inputs.json` equals `inputs` (folders in name order; a pair already in `done`, or in an
/// earlier folder, keeps its row), so the merge does not depend on the order the shards finished.
/// Returns how many rows were taken.
fn merge_shards(
    out: &Path,
    method: &str,
    inputs: &outputs::Inputs,
    done: &mut BTreeMap<usize, PairResult>,
    say: &dyn Fn(&str),
) -> Result<usize> {
    let root = out.join("shards");
    let Ok(entries) = std::fs::read_dir(&root) else {
        return Ok(0);
    };
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    let mut taken = 0;
    for dir in dirs {
        if !outputs::results_path(&dir, method).is_file() {
            continue;
        }
        let Some(theirs) = outputs::read_inputs(&dir, method) else {
            continue;
        };
        let changed = theirs.differences(inputs);
        if !changed.is_empty() {
            say(&format!(
                "{}: made with other inputs ({}): not merged",
                outputs::results_path(&dir, method).display(),
                changed.join(", ")
            ));
            continue;
        }
        let (rows, bad) = outputs::read_results(&dir, method)?;
        if !bad.is_empty() {
            say(&format!(
                "warning: {}: {} rows could not be read; their pairs are tracked again",
                outputs::results_path(&dir, method).display(),
                bad.len()
            ));
        }
        for r in rows {
            if let std::collections::btree_map::Entry::Vacant(v) = done.entry(r.index) {
                v.insert(r);
                taken += 1;
            }
        }
    }
    Ok(taken)
}

/// Evaluates `methods` on `split`; `say` gets progress lines.
pub fn evaluate(
    ds: &Dataset,
    split: &str,
    methods: &[Method],
    cfg: &TrackConfig,
    out: &Path,
    subset: Subset,
    say: &dyn Fn(&str),
) -> Result<Summary> {
    let mut pairs: Vec<Pair> = load_pairs(ds, split)?
        .into_iter()
        .step_by(subset.every.max(1))
        .collect();
    if let Some(n) = subset.limit {
        pairs.truncate(n);
    }
    // A shard tracks its slice of the pairs into its own folder; the whole evaluation merges the
    // shards' rows first.
    let sharded = subset.shard != Shard::ALL;
    let range = subset.shard.range(pairs.len());
    let root = out;
    let part = shard_dir(root, subset.shard);
    let out = if sharded { part.as_path() } else { root };
    std::fs::create_dir_all(out).map_err(|e| relockit_core::Error::io(out, e))?;
    let benchmark_fingerprint = format!(
        "{:016x}",
        relockit_core::hash::fnv1a_parts(&[
            &std::fs::read(ds.layout.manifest())
                .map_err(|e| relockit_core::Error::io(ds.layout.manifest(), e))?,
            &std::fs::read(ds.layout.pairs(split)).unwrap_or_default(),
            &std::fs::read(ds.layout.withheld_truth(split)).unwrap_or_default(),
        ])
    );
    let mut all: BTreeMap<String, Vec<PairResult>> = BTreeMap::new();
    let recorded: Vec<crate::recording::RecordedMethod> = methods
        .iter()
        .map(|m| crate::recording::RecordedMethod {
            name: m.name.clone(),
            direct: matches!(m.kind, MethodKind::Gray | MethodKind::Features(_)),
        })
        .collect();
    let mut rec = crate::recording::EvalRecorder::new(out, &recorded)?;
    for m in methods {
        let mcfg = m.config(cfg);
        let cfg = &mcfg;
        // A feature method without thresholds fails here, before any pair.
        let mode = m.mode(cfg)?;
        let inputs = outputs::Inputs {
            tool_version: relockit_core::TOOL_VERSION.to_string(),
            benchmark: benchmark_fingerprint.clone(),
            split: split.to_string(),
            every: subset.every.max(1),
            limit: subset.limit,
            config: serde_json::to_value(cfg)
                .map_err(|e| TrackError::Pairs(format!("tracker config: {e}")))?,
            model: m.model.clone(),
            thresholds: match &mode {
                Mode::Features(t) => t.iter().map(|t| (t.huber, t.cutoff)).collect(),
                Mode::Gray => Vec::new(),
            },
        };
        let results_file = outputs::results_path(out, &m.name);
        if results_file.exists() {
            let changed = match outputs::read_inputs(out, &m.name) {
                None => vec!["unknown (no inputs.json)"],
                Some(before) => before.differences(&inputs),
            };
            if !changed.is_empty() {
                say(&format!(
                    "{}: made with other inputs ({}): tracking its pairs again",
                    results_file.display(),
                    changed.join(", ")
                ));
                std::fs::remove_file(&results_file)
                    .map_err(|e| relockit_core::Error::io(&results_file, e))?;
            }
        }
        outputs::write_inputs(out, &m.name, &inputs)?;
        let (rows, bad) = outputs::read_results(out, &m.name)?;
        if !bad.is_empty() {
            say(&format!(
                "warning: {}: {} rows could not be read (cut off or edited; first: line {}: {}); their pairs are tracked again",
                outputs::results_path(out, &m.name).display(),
                bad.len(),
                bad[0].0,
                bad[0].1
            ));
        }
        let mut done: BTreeMap<usize, PairResult> =
            rows.into_iter().map(|r| (r.index, r)).collect();
        if sharded {
            done.retain(|i, _| range.contains(i));
        } else {
            let merged = merge_shards(root, &m.name, &inputs, &mut done, say)?;
            if merged > 0 {
                say(&format!(
                    "{}: {merged} rows taken from the shards in {}",
                    m.name,
                    root.join("shards").display()
                ));
                write_results(out, &m.name, &done)?;
            }
        }
        // A row counts only for the pair it names (the split or the subset may have changed), and
        // a pair whose inputs could not be read is tried again: its files may have been fixed.
        let before = done.len();
        done.retain(|i, r| pairs.get(*i).is_some_and(|p| r.is_of(p)));
        let broken = done.values().filter(|r| r.unreadable()).count();
        done.retain(|_, r| !r.unreadable());
        if broken > 0 || done.len() + broken < before {
            say(&format!(
                "{}: {broken} pairs whose inputs could not be read and {} rows of other pairs are tracked again",
                m.name,
                before - done.len() - broken
            ));
        }
        if !done.is_empty() {
            say(&format!(
                "{}: {} of {} pairs already done, resuming",
                m.name,
                done.len(),
                range.len()
            ));
        }
        let todo: Vec<usize> = range.clone().filter(|i| !done.contains_key(i)).collect();
        let progress = relockit_core::progress::Progress::new(
            range.len(),
            done.len(),
            true,
            &format!("tracked ({})", m.name),
            "pairs",
        );
        // The recording starts empty on every run: a resumed run logs the errors of the pairs
        // done before, and a direct method tracks the last of them once more (it is
        // deterministic) so its query view shows a pair even when nothing is left to do.
        for r in done.values() {
            rec.log_error(&m.name, r.index, r.translation_error_m)?;
        }
        if let Some(&i) = done.keys().next_back()
            && matches!(m.kind, MethodKind::Gray | MethodKind::Features(_))
        {
            let feats = pair_features(ds, &pairs[i], &m.kind, &mut FeatureCache::new(&[]), 0);
            let prep = prepare(ds, &pairs[i], &m.kind, cfg, feats, None);
            if let ((_, Some((t, truth))), Ok(Prepared::Direct { reference, .. })) =
                (run_pair(ds, &pairs[i], i, &prep, &mode, cfg), &prep)
            {
                rec.log_pair(ds, &m.name, &pairs[i], i, reference, &t, &truth)?;
            }
        }
        let started = Instant::now();
        let mut tracking_s = 0.0;
        let keys: Vec<_> = todo.iter().map(|&i| image_keys(&pairs[i])).collect();
        let mut cache = FeatureCache::<Vec<Planes>>::new(match m.kind {
            MethodKind::Features(_) => &keys,
            _ => &[],
        });
        let mut kcache = FeatureCache::<KeypointSet>::new(match m.kind {
            MethodKind::Keypoints(..) => &keys,
            _ => &[],
        });
        for (c, chunk) in todo.chunks(CHUNK).enumerate() {
            // Each image's features once (`FeatureCache`), the chunk's new images in parallel
            // (one network call per thread); then tracking runs pairs in parallel.
            let chunk_keys = || chunk.iter().map(|&i| image_keys(&pairs[i]));
            match &m.kind {
                MethodKind::Features(f) => cache.prefetch(ds, chunk_keys(), f.as_ref()),
                MethodKind::Keypoints(f, _) => kcache.prefetch(ds, chunk_keys(), f.as_ref()),
                _ => {}
            }
            // The cache in the pairs' order (it keeps what later pairs need), then the rest of
            // each pair's preparation (images, depth, DSO's points, pyramids) in parallel.
            let features: Vec<(Option<PairFeatures>, Option<PairKeypoints>)> = chunk
                .iter()
                .enumerate()
                .map(|(k, &i)| {
                    let at = c * CHUNK + k;
                    (
                        pair_features(ds, &pairs[i], &m.kind, &mut cache, at),
                        pair_keypoints(ds, &pairs[i], &m.kind, &mut kcache, at),
                    )
                })
                .collect();
            let prepared: Vec<(usize, Result<Prepared>)> = chunk
                .par_iter()
                .zip(features)
                .map(|(&i, (feats, kps))| (i, prepare(ds, &pairs[i], &m.kind, cfg, feats, kps)))
                .collect();
            let results: Vec<(PairResult, Option<(TrackResult, Pose)>)> = prepared
                .par_iter()
                .map(|(i, prep)| run_pair(ds, &pairs[*i], *i, prep, &mode, cfg))
                .collect();
            for ((r, tracked), (_, prep)) in results.into_iter().zip(&prepared) {
                if let (Some((t, truth)), Ok(Prepared::Direct { reference, .. })) = (&tracked, prep)
                {
                    rec.log_pair(ds, &m.name, &pairs[r.index], r.index, reference, t, truth)?;
                }
                rec.log_error(&m.name, r.index, r.translation_error_m)?;
                tracking_s += r.ms / 1e3;
                done.insert(r.index, r);
                progress.inc();
            }
            write_results(out, &m.name, &done)?;
        }
        progress.finish();
        if !todo.is_empty() {
            let (network_s, computed, reused) = (
                cache.network_s + kcache.network_s,
                cache.computed + kcache.computed,
                cache.reused + kcache.reused,
            );
            let network = if computed > 0 {
                format!(
                    "network {network_s:.1} s for {computed} images ({:.3} s each, {reused} reuses), ",
                    network_s / computed as f64,
                )
            } else {
                String::new()
            };
            say(&format!(
                "{}: {} pairs in {:.1} s: {network}tracking {:.1} s (summed over pairs, {:.1} ms each)",
                m.name,
                todo.len(),
                started.elapsed().as_secs_f64(),
                tracking_s,
                tracking_s * 1e3 / todo.len() as f64
            ));
        }
        write_results(out, &m.name, &done)?;
        all.insert(m.name.clone(), done.into_values().collect());
    }
    let summary = summarize(split, &pairs[range], &all);
    outputs::write_summary(out, &summary)?;
    let unreadable: Vec<(&String, usize, &PairResult)> = all
        .iter()
        .filter_map(|(m, rows)| {
            let bad: Vec<&PairResult> = rows.iter().filter(|r| r.unreadable()).collect();
            bad.first().map(|first| (m, bad.len(), *first))
        })
        .collect();
    relockit_core::atomic::write_bytes(&out.join("summary.md"), markdown(&summary).as_bytes())?;
    crate::plot::cumulative(&all, &out.join("cumulative"))?;
    rec.log_curves(&out.join("cumulative.png"))?;
    rec.finish()?;
    if let Some((m, n, first)) = unreadable.first() {
        return Err(TrackError::Pairs(format!(
            "{n} pairs of {m} could not be read{} and are not scored (first: pair {}, {}): fix or regenerate those files and run again (the other pairs are kept)",
            if unreadable.len() > 1 {
                format!(" ({} methods have such pairs)", unreadable.len())
            } else {
                String::new()
            },
            first.index,
            first.reason
        )));
    }
    Ok(summary)
}

/// Pairs prepared (network calls, one at a time) before they are tracked in parallel; results are
/// written after each chunk.
const CHUNK: usize = 32;

fn write_results(out: &Path, method: &str, done: &BTreeMap<usize, PairResult>) -> Result<()> {
    let rows: Vec<PairResult> = done.values().cloned().collect();
    Ok(outputs::write_results(out, method, &rows)?)
}
