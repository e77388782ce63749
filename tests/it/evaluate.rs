//! `relockit evaluate` end to end on a tiny generated benchmark: every pair gets a row, the
//! summary's fractions grow with the threshold, plots and the recording are written, a re-run
//! resumes, a pair with a corrupt reference depth is an error naming it (never a score) while the
//! rest goes on, and a checkpoint that does not load is a clear error.

use crate::common;

use std::path::Path;

fn evaluate(bench: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    common::relockit()
        .arg("evaluate")
        .arg(bench)
        .args(["--split", "test", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .expect("evaluate")
}

#[test]
fn evaluation_scores_every_pair_and_resumes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = common::tiny_scene(
        "weathers = [\"clear_noon\", \"wet_cloudy_sunset\"]",
        64,
        48,
        2,
        4.0,
    );
    let scene = common::write_scene(dir.path(), &body);
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let pairs = std::fs::read_to_string(bench.join("pairs/test.csv")).expect("pairs");
    let n = pairs.lines().count() - 1;
    assert!(n >= 4, "{n} pairs");

    // Corrupt the reference depth of the first pair: that pair fails, the others are tracked.
    let first: Vec<&str> = pairs.lines().nth(1).expect("row").split(',').collect();
    let depth = bench
        .join("sequences")
        .join(first[0])
        .join(first[2])
        .join("depth")
        .join(format!(
            "{:06}.png",
            first[1].parse::<usize>().expect("frame")
        ));
    let original_depth = std::fs::read(&depth).expect("depth");
    std::fs::write(&depth, b"not a png").expect("corrupt");

    let out = dir.path().join("eval");
    let o = evaluate(&bench, &out, &[]);
    // An input that cannot be read is an error, never a score: the other pairs are tracked and
    // written, the broken one is named and left out of the summary.
    assert!(!o.status.success(), "a corrupt depth map must fail the run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("1 pairs of gray could not be read") && err.contains("depth"),
        "{err}"
    );
    let (rows, bad) =
        relockit_core::outputs::evaluation::read_results(&out, "gray").expect("results");
    assert!(bad.is_empty(), "{bad:?}");
    assert_eq!(rows.len(), n, "a row per pair");
    assert!(
        rows.iter()
            .any(|r| r.unreadable() && r.index == 0 && r.reason.contains("depth")),
        "{rows:?}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).expect("summary"))
            .expect("json");
    let all = &summary["scores"]["gray"]["all"];
    assert_eq!(
        all["pairs"].as_u64(),
        Some(n as u64 - 1),
        "the unreadable pair is not scored"
    );
    let under: Vec<f64> = all["under"]
        .as_array()
        .expect("under")
        .iter()
        .map(|v| v.as_f64().expect("f64"))
        .collect();
    assert!(
        under.windows(2).all(|w| w[1] >= w[0]),
        "fractions must grow with the threshold: {under:?}"
    );
    let strict: Vec<f64> = all["strict_under"]
        .as_array()
        .expect("strict_under")
        .iter()
        .map(|v| v.as_f64().expect("f64"))
        .collect();
    assert!(
        strict.iter().zip(&under).all(|(s, u)| s <= u),
        "failed = inf is never above failed = start: {strict:?} {under:?}"
    );
    for f in [
        "summary.md",
        "cumulative.png",
        "cumulative.svg",
        "config.json",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let svg = std::fs::read_to_string(out.join("cumulative.svg")).expect("svg");
    assert!(svg.contains("translation error"));
    assert!(
        svg.contains("clear_noon -&gt; wet_cloudy_sunset")
            || svg.contains("clear_noon -> wet_cloudy_sunset")
    );
    common::rrd_verify(&out.join("recording.rrd"));

    // A re-run keeps the pairs already scored, and tries again the one whose input was broken.
    let o = evaluate(&bench, &out, &[]);
    assert!(!o.status.success(), "still broken");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(&format!("{} of {n} pairs already done", n - 1))
            && err.contains("1 pairs whose inputs could not be read"),
        "{err}"
    );
    // The resumed run's recording still holds the error of every pair, and the query view a
    // pair (here only pairs of the earlier run could be drawn).
    let logged = relockit_core::viewer::entity_rows(&out.join("recording.rrd")).expect("rrd");
    let (rows, _) = relockit_core::outputs::evaluation::read_results(&out, "gray").expect("rows");
    let finite = rows
        .iter()
        .filter(|r| r.translation_error_m.is_finite())
        .count();
    assert!(finite >= 2, "{rows:?}");
    assert_eq!(
        logged.get("/eval/gray/translation_error_m").copied(),
        Some(finite + 1),
        "one row per finite error, one for the series style: {logged:?}"
    );
    assert_eq!(
        logged.get("/eval/gray/query").copied(),
        Some(1),
        "{logged:?}"
    );
    // Once the input is fixed, that pair is tracked for real.
    std::fs::write(&depth, &original_depth).expect("restore");
    common::assert_ok(&evaluate(&bench, &out, &[]));
    let (rows, _) = relockit_core::outputs::evaluation::read_results(&out, "gray").expect("rows");
    let first_row = rows.iter().find(|r| r.index == 0).expect("row 0");
    assert!(first_row.iterations > 0, "{first_row:?}");

    // Another tracker config: the rows made with the old one are not reused.
    let cfg = dir.path().join("track.toml");
    std::fs::write(&cfg, "max_levels = 1\naffine = false\n").expect("config");
    let o = evaluate(&bench, &out, &["--config", cfg.to_str().expect("utf-8")]);
    common::assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("made with other inputs (tracker config)") && !err.contains("already done"),
        "{err}"
    );
    let inputs = relockit_core::outputs::evaluation::read_inputs(&out, "gray").expect("inputs");
    assert_eq!(inputs.config["max_levels"], 1);
    // A typo in the tracker config is named with its file and key.
    std::fs::write(&cfg, "max_level = 1\n").expect("config");
    let o = evaluate(&bench, &out, &["--config", cfg.to_str().expect("utf-8")]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("track.toml") && err.contains("max_level"),
        "{err}"
    );

    // The statistics of the report: identity (no tracking) ends where it started, distance bins
    // hold every pair, every two methods are compared with a bootstrap interval.
    let e3 = dir.path().join("e3");
    common::assert_ok(&evaluate(
        &bench,
        &e3,
        &["--method", "gray", "--method", "identity"],
    ));
    let (rows, _) =
        relockit_core::outputs::evaluation::read_results(&e3, "identity").expect("rows");
    assert_eq!(rows.len(), n);
    for r in &rows {
        assert!(r.converged && r.start_distance_m > 0.0, "{r:?}");
        assert!(
            (r.translation_error_m - r.start_distance_m).abs() < 1e-9,
            "{r:?}"
        );
    }
    let s = relockit_core::outputs::evaluation::read_summary(&e3).expect("summary");
    assert_eq!(s.comparisons.len(), 1);
    let c = &s.comparisons[0];
    assert_eq!((c.a.as_str(), c.b.as_str()), ("gray", "identity"));
    assert!(c.low <= c.difference && c.difference <= c.high, "{c:?}");
    let in_bins: usize = s.by_distance["identity"].values().map(|b| b.pairs).sum();
    assert_eq!(in_bins, n);
    assert_eq!(s.start_distance.bins.values().sum::<usize>(), n);
    let md = std::fs::read_to_string(e3.join("summary.md")).expect("md");
    assert!(
        md.contains("AUC differences") && md.contains("| gray | identity |"),
        "{md}"
    );

    // A checkpoint that does not load.
    let o = evaluate(
        &bench,
        &dir.path().join("e2"),
        &["--method", "features:/nonexistent/best"],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/nonexistent/best") && err.contains("config.json"),
        "{err}"
    );
}

#[test]
fn view_lists_every_recording_of_a_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    for f in [
        "recording.rrd",
        "alignment/a__b/recording.rrd",
        "training/gn/recording.rrd.partial",
    ] {
        let p = dir.path().join(f);
        std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
        std::fs::write(&p, b"x").expect("write");
    }
    let out = common::relockit()
        .arg("view")
        .arg(dir.path())
        .arg("--print")
        .output()
        .expect("view");
    common::assert_ok(&out);
    let line = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(line.starts_with("rerun "), "{line}");
    assert!(
        line.contains("alignment/a__b/recording.rrd") && line.contains("/recording.rrd"),
        "{line}"
    );
    assert!(!line.contains(".partial"), "{line}");
    let empty = tempfile::tempdir().expect("tempdir");
    let out = common::relockit()
        .arg("view")
        .arg(empty.path())
        .output()
        .expect("view");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no .rrd recordings"));
}

/// `evaluate --shard I/N` tracks a slice into `OUT/shards/I-of-N/`; an evaluation without it takes
/// the shards' rows and tracks nothing again, and its rows are those of a one-process evaluation.
#[test]
fn shards_merge_into_the_one_process_rows() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = common::tiny_scene(
        "weathers = [\"clear_noon\", \"wet_cloudy_sunset\"]",
        48,
        36,
        2,
        4.0,
    );
    let scene = common::write_scene(dir.path(), &body);
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let methods = ["--method", "gray", "--method", "identity"];
    let one = dir.path().join("one");
    common::assert_ok(&evaluate(&bench, &one, &methods));
    let split = dir.path().join("split");
    // The second shard first: the merge must not depend on the order shards finish in.
    for shard in ["1/2", "0/2"] {
        let mut args = methods.to_vec();
        args.extend(["--shard", shard]);
        common::assert_ok(&evaluate(&bench, &split, &args));
    }
    assert!(
        !split.join("gray/results.csv").exists(),
        "a shard writes only its own folder"
    );
    let o = evaluate(&bench, &split, &methods);
    common::assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("rows taken from the shards"), "{err}");
    let untimed = |out: &Path, m: &str| -> Vec<String> {
        let (rows, bad) = relockit_core::outputs::evaluation::read_results(out, m).expect("rows");
        assert!(bad.is_empty(), "{bad:?}");
        rows.into_iter()
            .map(|mut r| {
                r.ms = 0.0;
                format!("{r:?}")
            })
            .collect()
    };
    for m in ["gray", "identity"] {
        let (a, b) = (untimed(&one, m), untimed(&split, m));
        assert!(a.len() >= 4, "{m}: {} rows", a.len());
        assert_eq!(a, b, "{m}: the merged rows differ from one process's");
        assert!(
            err.contains(&format!("{m}: {0} of {0} pairs already done", a.len())),
            "{m}: every pair came from the shards: {err}"
        );
        let (first, _) =
            relockit_core::outputs::evaluation::read_results(&split.join("shards/0-of-2"), m)
                .expect("shard rows");
        assert_eq!(first.len(), a.len() / 2, "{m}: shard 0 of 2");
    }
    let s1: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(one.join("summary.json")).expect("summary"))
            .expect("json");
    let s2: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(split.join("summary.json")).expect("summary"),
    )
    .expect("json");
    assert_eq!(
        s1["scores"]["gray"]["all"]["auc"],
        s2["scores"]["gray"]["all"]["auc"]
    );
    assert_eq!(s1["pairs"], s2["pairs"]);
}
