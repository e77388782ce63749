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

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use relockit_core::dataset::Dataset;
use relockit_core::pairs::{Pair, read_pairs};
use relockit_core::pose::{Pose, rotation_error_deg, translation_error};
pub use relockit_core::shard::Shard;
use serde::Serialize;

use crate::direct::{Mode, Pyramid, Reference, TrackConfig, TrackResult, track};
use crate::indirect::{KeypointSet, Matching};
use crate::planes::Planes;
use crate::{Result, TrackError};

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

fn weather_pair(ds: &Dataset, p: &Pair) -> String {
    let w = |s: &str| {
        ds.manifest
            .sequence(s)
            .map_or_else(|| s.to_string(), |i| i.weather.clone())
    };
    format!("{} -> {}", w(&p.ref_sequence), w(&p.query_sequence))
}

/// Inputs of one pair, ready to track.
enum Prepared {
    Direct {
        reference: Reference,
        query: Pyramid,
    },
    Indirect {
        ref_rgb: image::RgbImage,
        depth: relockit_core::depth::DepthMap,
        ref_cam: relockit_core::camera::PinholeCamera,
        query_rgb: image::RgbImage,
        query_cam: relockit_core::camera::PinholeCamera,
    },
    Keypoints {
        reference: KeypointSet,
        depth: relockit_core::depth::DepthMap,
        ref_cam: relockit_core::camera::PinholeCamera,
        query: KeypointSet,
        query_cam: relockit_core::camera::PinholeCamera,
        matching: Matching,
    },
    Identity,
}

/// A pair's reference and query feature pyramids.
type PairFeatures = (Result<Vec<Planes>>, Result<Vec<Planes>>);

/// A pair's reference and query keypoints (a learned detector's).
type PairKeypoints = (Result<KeypointSet>, Result<KeypointSet>);

/// The reference and query image's values of `p` (pair number `position`) from `cache`, made by
/// `f` when missing.
fn pair_cached<T: Cached, F: Fn(&image::RgbImage) -> Result<T> + ?Sized>(
    ds: &Dataset,
    p: &Pair,
    f: &F,
    cache: &mut FeatureCache<T>,
    position: usize,
) -> (Result<T>, Result<T>) {
    let (ref_key, query_key) = image_keys(p);
    let r = cache.get(&ref_key, position, || {
        f(&ds.rgb(&p.ref_sequence, &p.ref_camera, p.ref_frame)?)
    });
    let q = cache.get(&query_key, position, || {
        f(&ds.rgb(&p.query_sequence, &p.query_camera, p.query_frame)?)
    });
    (r, q)
}

/// The keypoints of the pair at `position` from `cache` (detected when missing); `None` for a
/// method without a detector.
fn pair_keypoints(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cache: &mut FeatureCache<KeypointSet>,
    position: usize,
) -> Option<PairKeypoints> {
    let MethodKind::Keypoints(f, _) = kind else {
        return None;
    };
    Some(pair_cached(ds, p, f.as_ref(), cache, position))
}

/// The feature pyramids of the pair at `position` from `cache` (computed when missing); `None`
/// for a method without features.
fn pair_features(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cache: &mut FeatureCache<Vec<Planes>>,
    position: usize,
) -> Option<PairFeatures> {
    let MethodKind::Features(f) = kind else {
        return None;
    };
    Some(pair_cached(ds, p, f.as_ref(), cache, position))
}

/// A pair's inputs for its method (`features` from [`pair_features`] for a feature method,
/// `keypoints` from [`pair_keypoints`] for a detector).
fn prepare(
    ds: &Dataset,
    p: &Pair,
    kind: &MethodKind,
    cfg: &TrackConfig,
    features: Option<PairFeatures>,
    keypoints: Option<PairKeypoints>,
) -> Result<Prepared> {
    let rig = ds.manifest.rig();
    let no_camera = |c: &str| TrackError::Pairs(format!("no camera '{c}' in the rig"));
    let rc = rig
        .camera(&p.ref_camera)
        .ok_or_else(|| no_camera(&p.ref_camera))?;
    let qc = rig
        .camera(&p.query_camera)
        .ok_or_else(|| no_camera(&p.query_camera))?;
    if matches!(kind, MethodKind::Identity) {
        return Ok(Prepared::Identity);
    }
    let depth = || ds.depth(&p.ref_sequence, &p.ref_camera, p.ref_frame);
    if let MethodKind::Keypoints(_, matching) = kind {
        // The detector's keypoints come from the cache: the images themselves are not needed.
        let (r, q) = keypoints.ok_or_else(|| TrackError::Features("no keypoints".into()))?;
        let reference = r?;
        let depth = depth()?;
        return Ok(Prepared::Keypoints {
            reference,
            depth,
            ref_cam: rc.intrinsics,
            query: q?,
            query_cam: qc.intrinsics,
            matching: *matching,
        });
    }
    let rgb_r = ds.rgb(&p.ref_sequence, &p.ref_camera, p.ref_frame)?;
    let depth = depth()?;
    let rgb_q = || ds.rgb(&p.query_sequence, &p.query_camera, p.query_frame);
    if matches!(kind, MethodKind::Indirect) {
        return Ok(Prepared::Indirect {
            ref_rgb: rgb_r,
            depth,
            ref_cam: rc.intrinsics,
            query_rgb: rgb_q()?,
            query_cam: qc.intrinsics,
        });
    }
    // Every direct method tracks the points DSO's selector chooses on the reference gray image:
    // gray on DSO's levels for the image size, a feature method on every level its network
    // outputs (`TrackConfig::feature_levels`), the points of the coarser levels made from the
    // finest level's as DSO makes them.
    let (w, h) = (rc.intrinsics.width, rc.intrinsics.height);
    let features = match kind {
        MethodKind::Features(_) => {
            let (fr, fq) =
                features.ok_or_else(|| TrackError::Features("no feature pyramids".into()))?;
            Some((fr?, fq?))
        }
        _ => None,
    };
    let levels = match &features {
        Some((fr, _)) => cfg.feature_levels_for(fr.len(), w, h),
        None => cfg.levels_for(w, h),
    };
    let gray = Reference::new(
        Pyramid::gray(&rgb_r, &rc.intrinsics, levels)?,
        &depth,
        &cfg.points,
    )?;
    let (reference, query) = match features {
        Some((mut fr, mut fq)) => {
            fr.truncate(levels);
            fq.truncate(levels);
            (
                Reference::with_points_of(Pyramid::new(fr, &rc.intrinsics)?, &gray)?,
                Pyramid::new(fq, &qc.intrinsics)?,
            )
        }
        None => (
            gray,
            Pyramid::gray(
                &rgb_q()?,
                &qc.intrinsics,
                cfg.levels_for(qc.intrinsics.width, qc.intrinsics.height),
            )?,
        ),
    };
    Ok(Prepared::Direct { reference, query })
}

/// Tracks a prepared pair from identity.
fn run_prepared(prep: &Prepared, mode: &Mode, cfg: &TrackConfig) -> TrackResult {
    match prep {
        Prepared::Identity => TrackResult {
            refcam_from_querycam: Pose::identity(),
            affine: (0.0, 0.0),
            rms: f64::NAN,
            inliers: 0,
            points: 0,
            in_view: 0,
            iterations: Vec::new(),
            converged: true,
            reason: String::new(),
        },
        Prepared::Direct { reference, query } => {
            track(reference, query, mode, &Pose::identity(), cfg)
        }
        Prepared::Indirect {
            ref_rgb,
            depth,
            ref_cam,
            query_rgb,
            query_cam,
        } => crate::indirect::track_indirect(
            ref_rgb,
            depth,
            ref_cam,
            query_rgb,
            query_cam,
            &cfg.indirect,
        ),
        Prepared::Keypoints {
            reference,
            depth,
            ref_cam,
            query,
            query_cam,
            matching,
        } => crate::indirect::track_keypoints(
            reference,
            depth,
            ref_cam,
            query,
            query_cam,
            *matching,
            &cfg.indirect,
        ),
    }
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

/// Scores per method and weather pair, per start-distance bin, every two methods compared.
pub fn summarize(split: &str, pairs: &[Pair], all: &BTreeMap<String, Vec<PairResult>>) -> Summary {
    let mut scores = BTreeMap::new();
    let mut by_distance = BTreeMap::new();
    for (name, results) in all {
        let mut by: BTreeMap<String, Vec<&PairResult>> = BTreeMap::new();
        let mut bins: BTreeMap<String, Vec<&PairResult>> = BTreeMap::new();
        for r in results.iter().filter(|r| !r.unreadable()) {
            by.entry(r.weather_pair.clone()).or_default().push(r);
            by.entry("all".into()).or_default().push(r);
            if let Some(b) = outputs::distance_bin(r.start_distance_m) {
                bins.entry(b).or_default().push(r);
            }
        }
        scores.insert(
            name.clone(),
            by.into_iter().map(|(k, v)| (k, score(&v))).collect(),
        );
        by_distance.insert(
            name.clone(),
            bins.into_iter().map(|(k, v)| (k, score(&v))).collect(),
        );
    }
    let bootstrap = outputs::Bootstrap::default();
    let distances: Vec<f64> = pairs
        .iter()
        .filter_map(|p| p.refcam_from_querycam.map(|t| t.translation.vector.norm()))
        .collect();
    Summary {
        split: split.to_string(),
        pairs: pairs.len(),
        scores,
        by_distance,
        comparisons: outputs::compare(all, bootstrap),
        bootstrap,
        start_distance: outputs::DistanceSpread::of(&distances),
        levels_tracked: all
            .iter()
            .filter_map(|(m, rows)| Some((m.clone(), rows.iter().map(|r| r.levels).max()?)))
            .filter(|(_, l)| *l > 0)
            .collect(),
    }
}

/// Pairs prepared (network calls, one at a time) before they are tracked in parallel; results are
/// written after each chunk.
const CHUNK: usize = 32;

/// One image of the benchmark: sequence, camera, frame.
type ImageKey = (String, String, usize);

fn image_keys(p: &Pair) -> (ImageKey, ImageKey) {
    (
        (p.ref_sequence.clone(), p.ref_camera.clone(), p.ref_frame),
        (
            p.query_sequence.clone(),
            p.query_camera.clone(),
            p.query_frame,
        ),
    )
}

/// The feature pyramids of an evaluation's images, each computed once: an image is kept while a
/// later pair needs it, within `RELOCKIT_FEATURE_CACHE_MIB` (default 2048 MiB); over it, the
/// image needed farthest ahead is dropped (the order of the pairs is known, so this is the
/// fewest recomputations). A reference frame is shared by every query weather, a query frame by
/// every reference weather: the network runs once per image instead of twice per pair.
struct FeatureCache<T> {
    /// The positions (in the processing order) where each image is still needed.
    uses: HashMap<ImageKey, VecDeque<usize>>,
    held: HashMap<ImageKey, T>,
    /// Computed by [`FeatureCache::prefetch`], not yet asked for.
    pending: HashMap<ImageKey, Result<T>>,
    held_bytes: usize,
    cap_bytes: usize,
    network_s: f64,
    computed: usize,
    reused: usize,
}

/// What [`FeatureCache`] holds per image: a feature pyramid or a detector's keypoints.
trait Cached: Clone + Default + Send {
    fn bytes(&self) -> usize;
}

impl Cached for Vec<Planes> {
    fn bytes(&self) -> usize {
        self.iter().map(|p| p.data.len() * 4).sum()
    }
}

impl Cached for KeypointSet {
    fn bytes(&self) -> usize {
        let d = match &self.descriptors {
            crate::indirect::Descriptors::Binary(d) => d.len() * 32,
            crate::indirect::Descriptors::Unit { values, .. } => values.len() * 4,
        };
        self.keypoints.len() * std::mem::size_of::<crate::orb::Keypoint>() + d
    }
}

impl<T: Cached> FeatureCache<T> {
    /// `keys[k]`: the reference and query image of the k-th pair processed.
    fn new(keys: &[(ImageKey, ImageKey)]) -> FeatureCache<T> {
        let mut uses: HashMap<ImageKey, VecDeque<usize>> = HashMap::new();
        for (k, (r, q)) in keys.iter().enumerate() {
            uses.entry(r.clone()).or_default().push_back(k);
            uses.entry(q.clone()).or_default().push_back(k);
        }
        let cap_mib = std::env::var("RELOCKIT_FEATURE_CACHE_MIB")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            .unwrap_or(2048);
        FeatureCache {
            uses,
            held: HashMap::new(),
            pending: HashMap::new(),
            held_bytes: 0,
            cap_bytes: cap_mib << 20,
            network_s: 0.0,
            computed: 0,
            reused: 0,
        }
    }

    /// Computes, in parallel, the pyramids of the images of `keys` that the cache does not hold,
    /// for the next [`FeatureCache::get`] of each (an image that cannot be read or run becomes
    /// that pair's error there).
    fn prefetch<F: Fn(&image::RgbImage) -> Result<T> + Sync + ?Sized>(
        &mut self,
        ds: &Dataset,
        keys: impl Iterator<Item = (ImageKey, ImageKey)>,
        f: &F,
    ) {
        let mut missing: Vec<ImageKey> = keys
            .flat_map(|(r, q)| [r, q])
            .filter(|k| !self.held.contains_key(k) && !self.pending.contains_key(k))
            .collect();
        missing.sort();
        missing.dedup();
        let t0 = Instant::now();
        let fresh: Vec<(ImageKey, Result<T>)> = missing
            .into_par_iter()
            .map(|k| {
                let planes = ds
                    .rgb(&k.0, &k.1, k.2)
                    .map_err(TrackError::from)
                    .and_then(|rgb| f(&rgb));
                (k, planes)
            })
            .collect();
        self.network_s += t0.elapsed().as_secs_f64();
        self.pending.extend(fresh);
    }

    /// The pyramid of `key` for the pair at `position`: from the cache, else from `compute`.
    fn get(
        &mut self,
        key: &ImageKey,
        position: usize,
        compute: impl FnOnce() -> Result<T>,
    ) -> Result<T> {
        let needed_later = self.uses.get_mut(key).is_some_and(|q| {
            while q.front().is_some_and(|&u| u <= position) {
                q.pop_front();
            }
            !q.is_empty()
        });
        if let Some(planes) = self.held.get(key) {
            self.reused += 1;
            if needed_later {
                return Ok(planes.clone());
            }
            self.held_bytes -= planes.bytes();
            return Ok(self.held.remove(key).unwrap_or_default());
        }
        let planes = match self.pending.remove(key) {
            Some(prefetched) => prefetched?,
            None => {
                let t0 = Instant::now();
                let planes = compute()?;
                self.network_s += t0.elapsed().as_secs_f64();
                planes
            }
        };
        self.computed += 1;
        if needed_later {
            self.held_bytes += planes.bytes();
            self.held.insert(key.clone(), planes.clone());
            while self.held_bytes > self.cap_bytes {
                let next_use = |k: &ImageKey| {
                    self.uses
                        .get(k)
                        .and_then(|q| q.front().copied())
                        .unwrap_or(usize::MAX)
                };
                let Some(farthest) = self.held.keys().max_by_key(|k| next_use(k)).cloned() else {
                    break;
                };
                if let Some(p) = self.held.remove(&farthest) {
                    self.held_bytes -= p.bytes();
                }
            }
        }
        Ok(planes)
    }
}

fn run_pair(
    ds: &Dataset,
    p: &Pair,
    index: usize,
    prep: &Result<Prepared>,
    mode: &Mode,
    cfg: &TrackConfig,
) -> (PairResult, Option<(TrackResult, Pose)>) {
    let mut r = PairResult::untracked(index, p, weather_pair(ds, p));
    let (prep, truth) = match (prep, p.refcam_from_querycam) {
        (Ok(prep), Some(t)) => (prep, t),
        (Err(e), _) => {
            // Too few points to track is the method's failure (scored at its start, as DSO);
            // anything else is an input that could not be read, which has no score.
            r.reason = match e {
                TrackError::Points(_) => e.to_string(),
                _ => format!("{}{e}", outputs::UNREADABLE),
            };
            return (r, None);
        }
        (_, None) => {
            r.reason = "no ground truth".into();
            return (r, None);
        }
    };
    let t0 = Instant::now();
    let t = run_prepared(prep, mode, cfg);
    r.ms = t0.elapsed().as_secs_f64() * 1e3;
    r.converged = t.converged;
    r.inliers = t.inliers;
    r.in_view = t.in_view;
    r.points = t.points;
    r.iterations = t.iterations.iter().sum();
    if let Prepared::Direct { reference, .. } = prep {
        r.point_set = reference.points[0].fingerprint();
        r.levels = t.iterations.len();
    }
    r.reason.clone_from(&t.reason);
    // The pose the tracker returned: for a failed track, its start (`converged` says which, for
    // the convention failed = infinite error).
    r.translation_error_m = translation_error(&t.refcam_from_querycam, &truth);
    r.rotation_error_deg = rotation_error_deg(&t.refcam_from_querycam, &truth);
    (r, Some((t, truth)))
}

/// One pair tracked by one method, with its errors (for `relockit track`).
#[derive(Clone, Debug, Serialize)]
pub struct SinglePair {
    pub method: String,
    pub result: TrackResult,
    pub translation_error_m: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub ms: f64,
}

pub fn track_pair(
    ds: &Dataset,
    p: &Pair,
    method: &Method,
    cfg: &TrackConfig,
) -> Result<SinglePair> {
    let cfg = &method.config(cfg);
    let feats = pair_features(ds, p, &method.kind, &mut FeatureCache::new(&[]), 0);
    let kps = pair_keypoints(ds, p, &method.kind, &mut FeatureCache::new(&[]), 0);
    let prep = prepare(ds, p, &method.kind, cfg, feats, kps)?;
    let t0 = Instant::now();
    let result = run_prepared(&prep, &method.mode(cfg)?, cfg);
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let truth = p.refcam_from_querycam;
    Ok(SinglePair {
        method: method.name.clone(),
        translation_error_m: truth.map(|t| translation_error(&result.refcam_from_querycam, &t)),
        rotation_error_deg: truth.map(|t| rotation_error_deg(&result.refcam_from_querycam, &t)),
        result,
        ms,
    })
}

fn write_results(out: &Path, method: &str, done: &BTreeMap<usize, PairResult>) -> Result<()> {
    let rows: Vec<PairResult> = done.values().cloned().collect();
    Ok(outputs::write_results(out, method, &rows)?)
}

/// The summary as Markdown tables: per method and weather pair, per start-distance bin, the AUC
/// differences with their block-bootstrap intervals, the start distances.
pub fn markdown(s: &Summary) -> String {
    let mut t = format!(
        "Relocalization tracking on split `{}` ({} pairs); translation error of `refcam_from_querycam`. A failed track scores the pose it started from (DSO's convention: the start is identity); `AUC failed = inf` is the same AUC with failed pairs at an infinite error. closer / farther: the fraction of pairs that ended closer to / (converged) farther from the truth than their start.{}\n\n",
        s.split,
        s.pairs,
        if s.levels_tracked.is_empty() {
            String::new()
        } else {
            format!(
                " Pyramid levels tracked: {}.",
                s.levels_tracked
                    .iter()
                    .map(|(m, l)| format!("{m} {l}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    let table = |t: &mut String, key: &str, by: &BTreeMap<String, BTreeMap<String, Score>>| {
        let _ = writeln!(
            t,
            "| method | {key} | pairs | failed | < 0.05 m | < 0.1 m | < 0.25 m | < 0.5 m | < 1 m | AUC 0..1 m | AUC failed = inf | closer | farther | ms/pair |"
        );
        t.push_str("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
        for (m, by) in by {
            for (w, sc) in by {
                let _ = write!(t, "| {m} | {w} | {} | {} |", sc.pairs, sc.failed);
                for u in &sc.under {
                    let _ = write!(t, " {u:.3} |");
                }
                let _ = writeln!(
                    t,
                    " {:.3} | {:.3} | {:.3} | {:.3} | {:.1} |",
                    sc.auc, sc.strict_auc, sc.closer, sc.farther, sc.median_ms
                );
            }
        }
    };
    table(&mut t, "weathers", &s.scores);
    t.push_str("\nBy start distance (the distance of the identity start from the truth):\n\n");
    table(&mut t, "start distance", &s.by_distance);
    let b = &s.bootstrap;
    let _ = writeln!(
        t,
        "\nAUC differences (a - b) on the same pairs, 95 % moving-block bootstrap intervals (blocks of {} consecutive pairs, {} resamples, seed {}), failed = start pose and failed = inf:\n\n| a | b | AUC a - b | 95 % interval | failed = inf: a - b | 95 % interval |\n| --- | --- | ---: | --- | ---: | --- |",
        b.block, b.resamples, b.seed
    );
    for c in &s.comparisons {
        let _ = writeln!(
            t,
            "| {} | {} | {:+.3} | [{:+.3}, {:+.3}] | {:+.3} | [{:+.3}, {:+.3}] |",
            c.a, c.b, c.difference, c.low, c.high, c.strict_difference, c.strict_low, c.strict_high
        );
    }
    let d = &s.start_distance;
    let _ = writeln!(
        t,
        "\nStart distances: 5 % {:.2} m, 25 % {:.2} m, median {:.2} m, 75 % {:.2} m, 95 % {:.2} m, max {:.2} m; pairs per bin: {}.",
        d.p5,
        d.p25,
        d.median,
        d.p75,
        d.p95,
        d.max,
        d.bins
            .iter()
            .map(|(k, v)| format!("{k}: {v}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(frame: usize) -> ImageKey {
        ("seq".into(), "cam".into(), frame)
    }

    /// Runs the cache over pairs (ref frame, query frame) and returns how often each image was
    /// computed.
    fn computations(pairs: &[(usize, usize)], cap_mib: Option<usize>) -> BTreeMap<usize, usize> {
        let keys: Vec<_> = pairs.iter().map(|&(r, q)| (key(r), key(q))).collect();
        let mut cache = FeatureCache::new(&keys);
        if let Some(c) = cap_mib {
            cache.cap_bytes = c << 20;
        }
        let counts = std::cell::RefCell::new(BTreeMap::new());
        for (position, &(r, q)) in pairs.iter().enumerate() {
            for frame in [r, q] {
                let planes = cache
                    .get(&key(frame), position, || {
                        *counts.borrow_mut().entry(frame).or_insert(0) += 1;
                        // 1 MiB per image.
                        Ok(vec![Planes::new(
                            1,
                            512,
                            512,
                            vec![frame as f32; 512 * 512],
                        )])
                    })
                    .expect("computed");
                assert_eq!(
                    planes[0].data[0], frame as f32,
                    "the pyramid of its own image"
                );
            }
        }
        assert!(cache.held.is_empty(), "nothing is held after its last use");
        counts.into_inner()
    }

    #[test]
    fn each_image_goes_through_the_network_once() {
        // Two reference frames (0, 1), each with three query weathers (10.., 20.., 30..).
        let pairs = [
            (0, 10),
            (0, 20),
            (0, 30),
            (1, 11),
            (1, 21),
            (1, 31),
            (0, 11),
        ];
        let counts = computations(&pairs, None);
        assert!(counts.values().all(|&n| n == 1), "{counts:?}");
        assert_eq!(counts.len(), 8);
        // Room for one image: frames 0 and 11 are both needed again by the last pair, and the
        // farther-ahead one gives way for frame 1's three pairs; the last pair recomputes both.
        let counts = computations(&pairs, Some(1));
        assert_eq!(counts[&0], 2, "{counts:?}");
        assert_eq!(counts[&11], 2, "{counts:?}");
        assert_eq!(counts.values().sum::<usize>(), 10, "{counts:?}");
    }
}
