//! The evaluation's summary: scores per method, weather pair and start-distance bin, the
//! comparisons, and the Markdown tables of `summary.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use relockit_core::outputs::evaluation as outputs;
use relockit_core::pairs::Pair;

use super::{PairResult, Score, Summary, score};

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
