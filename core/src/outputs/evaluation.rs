//! What `evaluate` writes, as typed files:
//!
//! ```text
//! OUT/<method>/results.csv    ResultRow per pair (failed pairs: converged = false, errors of the start)
//! OUT/<method>/inputs.json    Inputs: what the rows were made with (resume keeps them only if equal)
//! OUT/summary.json            Summary: per method and weather pair, Score
//! ```
//!
//! AUC is the area under the cumulative translation-error curve on 0..1 m divided by 1 m: the mean
//! over pairs of `1 - min(error, 1 m)`.
//!
//! Two conventions score a failed track (a pair whose tracker says it did not converge), and the
//! summary holds both:
//! - **failed = start pose** (the headline, DSO's): a tracker that gives up returns the pose it
//!   started from, as DSO's `trackNewCoarse` keeps the predicted pose when every try failed, so a
//!   failed pair scores its start's error (here the identity start: the start distance);
//! - **failed = infinite error** ([`Score::strict_auc`]): a failed pair scores 0, whatever the
//!   pose; a method's result then depends on how readily it declares failure.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::table::{BadLine, Row, read_csv_rows, read_json, write_csv, write_json};
use crate::Result;

/// The start of a row's `reason` when the pair's inputs could not be read.
pub const UNREADABLE: &str = "unreadable input: ";

/// Thresholds of the summary, metres.
pub const THRESHOLDS_M: [f64; 5] = [0.05, 0.1, 0.25, 0.5, 1.0];

/// One pair's outcome for one method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResultRow {
    /// Position of the pair in the evaluated subset of the split.
    pub index: usize,
    pub ref_sequence: String,
    pub ref_frame: usize,
    pub ref_camera: String,
    pub query_sequence: String,
    pub query_frame: usize,
    pub query_camera: String,
    /// `reference weather -> query weather`.
    pub weather_pair: String,
    /// The distance of the start (identity) from the truth: `|t|` of the true `refcam_from_querycam`.
    pub start_distance_m: f64,
    pub converged: bool,
    /// Errors of the `refcam_from_querycam` the method returned: for a failed pair the start
    /// (identity), so the start's errors (NaN without a truth).
    pub translation_error_m: f64,
    pub rotation_error_deg: f64,
    pub inliers: usize,
    pub in_view: usize,
    pub points: usize,
    pub iterations: usize,
    /// Pyramid levels tracked (direct methods; 0 for the others).
    pub levels: usize,
    pub ms: f64,
    /// The fingerprint of the reference points tracked (`RefPoints::fingerprint`, level 0):
    /// equal for every direct method of a pair; empty for the others.
    pub point_set: String,
    pub reason: String,
}

impl Row for ResultRow {
    const COLUMNS: &'static [&'static str] = &[
        "index",
        "ref_sequence",
        "ref_frame",
        "ref_camera",
        "query_sequence",
        "query_frame",
        "query_camera",
        "weather_pair",
        "start_distance_m",
        "converged",
        "translation_error_m",
        "rotation_error_deg",
        "inliers",
        "in_view",
        "points",
        "iterations",
        "levels",
        "ms",
        "point_set",
        "reason",
    ];
}

impl ResultRow {
    /// The row of pair `index` (`p`) before tracking: failed, the start's errors, no reason yet.
    pub fn untracked(index: usize, p: &crate::pairs::Pair, weather_pair: String) -> ResultRow {
        let start = crate::pose::Pose::identity();
        let (translation_error_m, rotation_error_deg) =
            p.refcam_from_querycam.map_or((f64::NAN, f64::NAN), |t| {
                (
                    crate::pose::translation_error(&start, &t),
                    crate::pose::rotation_error_deg(&start, &t),
                )
            });
        ResultRow {
            index,
            ref_sequence: p.ref_sequence.clone(),
            ref_frame: p.ref_frame,
            ref_camera: p.ref_camera.clone(),
            query_sequence: p.query_sequence.clone(),
            query_frame: p.query_frame,
            query_camera: p.query_camera.clone(),
            weather_pair,
            start_distance_m: p
                .refcam_from_querycam
                .map_or(f64::NAN, |t| t.translation.vector.norm()),
            converged: false,
            translation_error_m,
            rotation_error_deg,
            inliers: 0,
            in_view: 0,
            points: 0,
            iterations: 0,
            levels: 0,
            ms: 0.0,
            point_set: String::new(),
            reason: String::new(),
        }
    }

    /// This pair's share of the AUC, failed = start pose: `1 - min(error, 1 m)` (0 for a NaN
    /// error, a pair without truth).
    pub fn auc_term(&self) -> f64 {
        let e = self.translation_error_m;
        if e.is_nan() { 0.0 } else { 1.0 - e.min(1.0) }
    }

    /// The error under the convention failed = infinite error.
    pub fn strict_error_m(&self) -> f64 {
        if self.converged {
            self.translation_error_m
        } else {
            f64::INFINITY
        }
    }

    /// This pair's share of the AUC, failed = infinite error.
    pub fn strict_auc_term(&self) -> f64 {
        if self.converged { self.auc_term() } else { 0.0 }
    }

    /// Whether the pair's inputs could not be read (a missing or corrupt image or depth map, a
    /// file of the wrong size): no score, and it is tried again on resume.
    pub fn unreadable(&self) -> bool {
        !self.converged && self.reason.starts_with(UNREADABLE)
    }

    /// Whether this row is the one of pair `p` (the split or the subset may have changed).
    pub fn is_of(&self, p: &crate::pairs::Pair) -> bool {
        p.ref_sequence == self.ref_sequence
            && p.ref_frame == self.ref_frame
            && p.ref_camera == self.ref_camera
            && p.query_sequence == self.query_sequence
            && p.query_frame == self.query_frame
            && p.query_camera == self.query_camera
    }
}

/// Per method and weather pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub pairs: usize,
    pub failed: usize,
    /// Fraction of pairs under each of [`THRESHOLDS_M`] (failed = start pose).
    pub under: Vec<f64>,
    /// AUC 0..1 m, failed = start pose (the headline).
    pub auc: f64,
    /// The same under the convention failed = infinite error.
    #[serde(default)]
    pub strict_under: Vec<f64>,
    #[serde(default)]
    pub strict_auc: f64,
    pub median_ms: f64,
    /// Fraction of pairs that ended closer to the truth than their start, and (converged) farther.
    #[serde(default)]
    pub closer: f64,
    #[serde(default)]
    pub farther: f64,
}

impl Score {
    /// The fraction under `threshold_m`, one of [`THRESHOLDS_M`] (NaN for another).
    pub fn under_at(&self, threshold_m: f64) -> f64 {
        THRESHOLDS_M
            .iter()
            .position(|x| (*x - threshold_m).abs() < 1e-9)
            .and_then(|i| self.under.get(i).copied())
            .unwrap_or(f64::NAN)
    }
}

/// The scores of a list of results.
pub fn score(results: &[&ResultRow]) -> Score {
    let n = results.len().max(1) as f64;
    let under_by = |err: &dyn Fn(&ResultRow) -> f64| -> Vec<f64> {
        THRESHOLDS_M
            .iter()
            .map(|t| results.iter().filter(|r| err(r) <= *t).count() as f64 / n)
            .collect()
    };
    let mean = |f: &dyn Fn(&ResultRow) -> f64| results.iter().map(|r| f(r)).sum::<f64>() / n;
    let share = |f: &dyn Fn(&ResultRow) -> bool| results.iter().filter(|r| f(r)).count() as f64 / n;
    Score {
        pairs: results.len(),
        failed: results.iter().filter(|r| !r.converged).count(),
        under: under_by(&|r| r.translation_error_m),
        auc: mean(&ResultRow::auc_term),
        strict_under: under_by(&ResultRow::strict_error_m),
        strict_auc: mean(&ResultRow::strict_auc_term),
        median_ms: crate::stats::median(results.iter().map(|r| r.ms).collect()),
        closer: share(&|r| r.translation_error_m < r.start_distance_m),
        farther: share(&|r| r.converged && r.translation_error_m > r.start_distance_m),
    }
}

/// The start-distance bins of the summary, metres: `[lo, hi)`.
pub const DISTANCE_BINS_M: [(f64, f64); 4] =
    [(0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, f64::INFINITY)];

/// The name of the bin holding `d` (`"0-0.5 m"`, ..., `"> 2 m"`); `None` for NaN.
pub fn distance_bin(d: f64) -> Option<String> {
    DISTANCE_BINS_M
        .iter()
        .find(|(lo, hi)| d >= *lo && d < *hi)
        .map(|(lo, hi)| {
            if hi.is_finite() {
                format!("{lo}-{hi} m")
            } else {
                format!("> {lo} m")
            }
        })
}

/// The block bootstrap behind [`Comparison`]: moving blocks of `block` consecutive pairs (pairs
/// are in route order, so neighbours are correlated), `resamples` resamples, a fixed seed.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bootstrap {
    pub block: usize,
    pub resamples: usize,
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Bootstrap {
            block: 20,
            resamples: 2000,
            seed: 1,
        }
    }
}

/// AUC of `a` minus AUC of `b` on the same pairs, with its 95 % block-bootstrap interval, under
/// both failure conventions (the headline failed = start pose; `strict_*`: failed = infinite error).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    pub difference: f64,
    pub low: f64,
    pub high: f64,
    #[serde(default)]
    pub strict_difference: f64,
    #[serde(default)]
    pub strict_low: f64,
    #[serde(default)]
    pub strict_high: f64,
}

/// Compares every two methods (`a` before `b` in name order) on the pairs both have, by index.
pub fn compare(all: &BTreeMap<String, Vec<ResultRow>>, boot: Bootstrap) -> Vec<Comparison> {
    let names: Vec<&String> = all.keys().collect();
    let mut out = Vec::new();
    for (i, a) in names.iter().enumerate() {
        for b in &names[i + 1..] {
            let bmap: BTreeMap<usize, &ResultRow> = all[*b].iter().map(|r| (r.index, r)).collect();
            let mut both: Vec<(usize, &ResultRow, &ResultRow)> = all[*a]
                .iter()
                .filter_map(|r| bmap.get(&r.index).map(|q| (r.index, r, *q)))
                .filter(|(_, r, q)| !r.unreadable() && !q.unreadable())
                .collect();
            both.sort_by_key(|x| x.0);
            let interval = |term: fn(&ResultRow) -> f64| {
                let d: Vec<f64> = both.iter().map(|(_, r, q)| term(r) - term(q)).collect();
                let (lo, hi) =
                    crate::stats::block_bootstrap_mean(&d, boot.block, boot.resamples, boot.seed);
                (crate::stats::mean(&d), lo, hi)
            };
            let (difference, low, high) = interval(ResultRow::auc_term);
            let (strict_difference, strict_low, strict_high) = interval(ResultRow::strict_auc_term);
            out.push(Comparison {
                a: (*a).clone(),
                b: (*b).clone(),
                difference,
                low,
                high,
                strict_difference,
                strict_low,
                strict_high,
            });
        }
    }
    out
}

/// Quantiles of the start distances and the number of pairs per bin.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DistanceSpread {
    pub p5: f64,
    pub p25: f64,
    pub median: f64,
    pub p75: f64,
    pub p95: f64,
    pub max: f64,
    pub bins: BTreeMap<String, usize>,
}

impl DistanceSpread {
    pub fn of(distances: &[f64]) -> DistanceSpread {
        let s = crate::stats::sorted(distances.iter().copied().filter(|d| !d.is_nan()).collect());
        let q = |x| crate::stats::quantile_sorted(&s, x);
        let mut bins = BTreeMap::new();
        for d in &s {
            if let Some(b) = distance_bin(*d) {
                *bins.entry(b).or_insert(0) += 1;
            }
        }
        DistanceSpread {
            p5: q(0.05),
            p25: q(0.25),
            median: q(0.5),
            p75: q(0.75),
            p95: q(0.95),
            max: s.last().copied().unwrap_or(f64::NAN),
            bins,
        }
    }
}

/// What one run of the evaluation produced (`summary.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub split: String,
    pub pairs: usize,
    /// method -> weather pair (and "all") -> score.
    pub scores: BTreeMap<String, BTreeMap<String, Score>>,
    /// method -> start-distance bin ([`distance_bin`]) -> score.
    #[serde(default)]
    pub by_distance: BTreeMap<String, BTreeMap<String, Score>>,
    /// Every two methods' AUC difference with its block-bootstrap interval.
    #[serde(default)]
    pub comparisons: Vec<Comparison>,
    #[serde(default)]
    pub bootstrap: Bootstrap,
    /// How far the pairs start from the truth.
    #[serde(default)]
    pub start_distance: DistanceSpread,
    /// method -> the most pyramid levels it tracked on a pair (direct methods).
    #[serde(default)]
    pub levels_tracked: BTreeMap<String, usize>,
}

impl Summary {
    /// The AUC of `method` over all pairs (NaN when absent).
    pub fn auc(&self, method: &str) -> f64 {
        self.scores
            .get(method)
            .and_then(|by| by.get("all"))
            .map_or(f64::NAN, |s| s.auc)
    }
}

/// What a method's rows were made with. A resumed evaluation keeps earlier rows only when every
/// field is equal; otherwise they are tracked again.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Inputs {
    pub tool_version: String,
    /// The fingerprint of the benchmark's manifest and of the split's pairs file.
    pub benchmark: String,
    pub split: String,
    /// Every `every`-th pair, at most `limit`.
    pub every: usize,
    pub limit: Option<usize>,
    /// The method's own tracker config, resolved (JSON).
    pub config: serde_json::Value,
    /// The fingerprint of the feature network's weights (feature methods).
    pub model: Option<String>,
    /// The `(huber, cutoff)` thresholds tracked with per level, fine to coarse (feature methods:
    /// from the checkpoint's `feature_stats.json` unless configured; empty for the others).
    pub thresholds: Vec<(f64, f64)>,
}

impl Inputs {
    /// The names of the fields that differ from `other`, for the message.
    pub fn differences(&self, other: &Inputs) -> Vec<&'static str> {
        let mut d = Vec::new();
        if self.tool_version != other.tool_version {
            d.push("relockit version");
        }
        if self.benchmark != other.benchmark {
            d.push("benchmark");
        }
        if self.split != other.split || self.every != other.every || self.limit != other.limit {
            d.push("pairs");
        }
        if self.config != other.config {
            d.push("tracker config");
        }
        if self.model != other.model {
            d.push("model");
        }
        if self.thresholds != other.thresholds {
            d.push("feature thresholds (feature_stats.json)");
        }
        d
    }
}

pub fn inputs_path(out: &Path, method: &str) -> PathBuf {
    out.join(method).join("inputs.json")
}

pub fn write_inputs(out: &Path, method: &str, inputs: &Inputs) -> Result<()> {
    write_json(&inputs_path(out, method), inputs)
}

/// The inputs recorded beside a method's rows; `None` when absent or unreadable (an older run).
pub fn read_inputs(out: &Path, method: &str) -> Option<Inputs> {
    read_json(&inputs_path(out, method)).ok()
}

pub fn results_path(out: &Path, method: &str) -> PathBuf {
    out.join(method).join("results.csv")
}

pub fn summary_path(out: &Path) -> PathBuf {
    out.join("summary.json")
}

pub fn write_results(out: &Path, method: &str, rows: &[ResultRow]) -> Result<()> {
    write_csv(&results_path(out, method), rows)
}

/// The rows of an earlier run that parse, and the lines that do not (cut off by a kill or edited:
/// their pairs are tracked again). None when there is no file yet.
pub fn read_results(out: &Path, method: &str) -> Result<(Vec<ResultRow>, Vec<BadLine>)> {
    let path = results_path(out, method);
    if !path.exists() {
        return Ok((Vec::new(), Vec::new()));
    }
    read_csv_rows(&path)
}

pub fn write_summary(out: &Path, s: &Summary) -> Result<()> {
    write_json(&summary_path(out), s)
}

pub fn read_summary(out: &Path) -> Result<Summary> {
    read_json(&summary_path(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::outputs::table::check_columns;

    #[test]
    fn distance_bins_by_hand() {
        assert_eq!(distance_bin(0.0).as_deref(), Some("0-0.5 m"));
        assert_eq!(distance_bin(0.5).as_deref(), Some("0.5-1 m"));
        assert_eq!(distance_bin(1.99).as_deref(), Some("1-2 m"));
        assert_eq!(distance_bin(2.0).as_deref(), Some("> 2 m"));
        assert_eq!(distance_bin(f64::NAN), None);
    }

    /// Method a is 0.1 better than b on every pair: the difference and its whole interval are 0.1;
    /// a method against itself gives exactly zero.
    #[test]
    fn comparisons_by_hand() {
        let a: Vec<ResultRow> = (0..50)
            .map(|i| row(i, 0.1 + 0.01 * (i % 7) as f64, ""))
            .collect();
        let b: Vec<ResultRow> = a
            .iter()
            .map(|r| ResultRow {
                translation_error_m: r.translation_error_m + 0.1,
                ..r.clone()
            })
            .collect();
        let all: BTreeMap<String, Vec<ResultRow>> = [
            ("a".to_string(), a.clone()),
            ("b".to_string(), b),
            ("c".to_string(), a),
        ]
        .into();
        let c = compare(&all, Bootstrap::default());
        assert_eq!(c.len(), 3);
        let ab = &c[0];
        assert_eq!((ab.a.as_str(), ab.b.as_str()), ("a", "b"));
        for v in [ab.difference, ab.low, ab.high] {
            assert!((v - 0.1).abs() < 1e-9, "{ab:?}");
        }
        let ac = &c[1];
        assert_eq!((ac.difference, ac.low, ac.high), (0.0, 0.0, 0.0));
    }

    fn row(index: usize, error: f64, reason: &str) -> ResultRow {
        ResultRow {
            index,
            ref_sequence: "east__wet_noon".into(),
            ref_frame: 3,
            ref_camera: "front".into(),
            query_sequence: "east__fog".into(),
            query_frame: 4,
            query_camera: "front".into(),
            weather_pair: "wet_noon -> fog".into(),
            start_distance_m: 0.2,
            converged: error.is_finite(),
            translation_error_m: error,
            rotation_error_deg: error,
            inliers: 10,
            in_view: 12,
            points: 20,
            iterations: 7,
            levels: 3,
            ms: 1.5,
            point_set: "00ff".into(),
            reason: reason.into(),
        }
    }

    #[test]
    fn round_trip_with_infinite_errors_and_commas() {
        let dir = tempfile::tempdir().expect("tmp");
        let rows = vec![
            row(0, 0.05, ""),
            row(1, f64::INFINITY, "too few points, 3 < 10"),
        ];
        check_columns(&rows[0]).expect("columns");
        write_results(dir.path(), "gray", &rows).expect("write");
        let (back, bad) = read_results(dir.path(), "gray").expect("read");
        assert!(bad.is_empty(), "{bad:?}");
        assert_eq!(back, rows);
        // A row cut off by a kill is reported, not fatal.
        let p = results_path(dir.path(), "gray");
        let text = std::fs::read_to_string(&p).expect("read");
        std::fs::write(&p, &text[..text.len() - 20]).expect("cut");
        let (back, bad) = read_results(dir.path(), "gray").expect("read");
        assert_eq!(back.len(), 1);
        assert_eq!(bad.len(), 1);
        assert_eq!(bad[0].0, 3, "{bad:?}");
    }

    /// Failed = start pose scores a failed pair at its start (0.2 m: AUC term 0.8); failed =
    /// infinite error scores it 0, and a failed pair that happened to end near the truth 0 too.
    #[test]
    fn scores_by_hand() {
        let failed = |index, error| ResultRow {
            converged: false,
            ..row(index, error, "x")
        };
        let rows = [
            row(0, 0.05, ""),
            row(1, 0.3, ""),
            failed(2, 0.2),
            failed(3, 0.01),
        ];
        let refs: Vec<&ResultRow> = rows.iter().collect();
        let s = score(&refs);
        assert_eq!(s.pairs, 4);
        assert_eq!(s.failed, 2);
        assert!((s.auc - (0.95 + 0.7 + 0.8 + 0.99) / 4.0).abs() < 1e-12);
        assert!((s.strict_auc - (0.95 + 0.7) / 4.0).abs() < 1e-12);
        assert!((s.under_at(0.05) - 2.0 / 4.0).abs() < 1e-12);
        assert!((s.strict_under[0] - 1.0 / 4.0).abs() < 1e-12);
        assert!((s.under_at(0.5) - 4.0 / 4.0).abs() < 1e-12);
        assert!((s.strict_under[3] - 2.0 / 4.0).abs() < 1e-12);
        // Start 0.2 m away: 0.05 and 0.01 end closer, 0.3 farther (converged), the failed pair
        // at its start neither.
        assert!((s.closer - 2.0 / 4.0).abs() < 1e-12 && (s.farther - 1.0 / 4.0).abs() < 1e-12);
        let summary = Summary {
            split: "test".into(),
            pairs: 4,
            scores: [("gray".to_string(), [("all".to_string(), s)].into())].into(),
            by_distance: BTreeMap::new(),
            comparisons: Vec::new(),
            bootstrap: Bootstrap::default(),
            start_distance: DistanceSpread::of(&[0.2, 0.7, 1.5, 2.5, f64::NAN]),
            levels_tracked: [("gray".to_string(), 3)].into(),
        };
        assert_eq!(summary.start_distance.bins.len(), 4);
        assert_eq!(summary.start_distance.median, 1.5);
        let dir = tempfile::tempdir().expect("tmp");
        write_summary(dir.path(), &summary).expect("write");
        assert_eq!(read_summary(dir.path()).expect("read"), summary);
    }
}
