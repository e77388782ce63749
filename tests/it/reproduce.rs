//! `relockit reproduce smoke`: the whole pipeline on the smoke preset (real Mitsuba, real ICP, real
//! training, real tracking), killed during alignment and resumed, then with damaged intermediate
//! files that must be named and redone; the report is checked for sanity (every method tracked
//! every pair, monotone curves, an alignment row per sequence pair).

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use crate::common::{assert_ok, relockit};

/// `relockit reproduce smoke` into `out`, 20 training steps per model, 40 selection pairs.
fn reproduce(out: &Path) -> std::process::Command {
    let mut c = relockit();
    c.args([
        "reproduce",
        "smoke",
        "--steps",
        "20",
        // Fewer validation pairs for the checkpoint choice than the preset's 200: the test checks
        // the stage, not the choice.
        "--select-pairs",
        "40",
        "--no-progress",
        "--out",
    ])
    .arg(out);
    c
}

fn start(out: &Path, log: &Path) -> Child {
    reproduce(out)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(log).expect("log file"))
        .spawn()
        .expect("start relockit reproduce")
}

fn run(out: &Path) -> std::process::Output {
    reproduce(out).output().expect("run relockit reproduce")
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).expect("read json")).expect("parse json")
}

/// The first complete alignment folder (its recording is its last file).
fn first_alignment(bench: &Path) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(bench.join("alignment"))
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join("recording.rrd").is_file())
        .collect();
    dirs.sort();
    dirs.into_iter().next()
}

fn check_report(out: &Path) {
    let report = out.join("report");
    for f in [
        "README.md",
        "report.json",
        "cumulative.png",
        "cumulative.svg",
        "configs/scene.toml",
        "configs/alignment.json",
        "configs/training-gn.json",
        "configs/training-gn-seed1.json",
        "configs/training-gn-truth.json",
        "configs/training-contrastive.json",
        "configs/training-contrastive-seed1.json",
        "configs/training-pose.json",
        "configs/training-pose-seed1.json",
        "configs/evaluation.json",
    ] {
        assert!(report.join(f).is_file(), "report file {f} missing");
    }
    let r = json(&report.join("report.json"));
    let pairs = r["tracking"]["pairs"].as_u64().expect("pairs") as usize;
    assert!(pairs > 100, "smoke test split has {pairs} pairs");
    let scores = r["tracking"]["scores"].as_object().expect("scores");
    let mut methods: Vec<&str> = scores.keys().map(String::as_str).collect();
    methods.sort();
    assert_eq!(
        methods,
        [
            "features-contrastive",
            "features-contrastive-seed1",
            "features-gn",
            "features-gn-seed1",
            "features-gn-truth",
            "features-pose",
            "features-pose-seed1",
            "gray",
            "identity",
            "indirect",
            "xfeat"
        ]
    );
    let test_dir = out.join("benchmark/evaluation/test");
    let rows_of = |m: &str| {
        relockit_core::outputs::evaluation::read_results(&test_dir, m)
            .expect("results")
            .0
    };
    // Every direct method of the evaluation tracked the same reference points, pair by pair.
    let gray = rows_of("gray");
    for m in [
        "features-gn",
        "features-contrastive",
        "features-pose",
        "features-gn-truth",
    ] {
        let rows = rows_of(m);
        assert_eq!(rows.len(), gray.len());
        for (a, b) in gray.iter().zip(&rows) {
            assert_eq!(a.index, b.index);
            if a.iterations > 0 && b.iterations > 0 {
                assert!(!a.point_set.is_empty(), "{a:?}");
                assert_eq!(
                    a.point_set, b.point_set,
                    "pair {}: {m} tracked other points",
                    a.index
                );
            }
        }
    }
    // The identity row's error is its start distance.
    for r in rows_of("identity") {
        assert!(
            (r.translation_error_m - r.start_distance_m).abs() < 1e-9,
            "{r:?}"
        );
    }
    // Every statistic of the report: distance bins, comparisons, start distances.
    let t = &r["tracking"];
    let bins = t["by_distance"]["gray"].as_object().expect("distance bins");
    let in_bins: u64 = bins
        .values()
        .map(|s| s["pairs"].as_u64().expect("pairs"))
        .sum();
    assert_eq!(in_bins, pairs as u64, "distance bins cover all pairs");
    // Every pair of the eleven methods.
    assert_eq!(t["comparisons"].as_array().expect("comparisons").len(), 55);
    assert!(t["start_distance"]["median"].as_f64().expect("median") > 0.0);
    for (m, by) in scores {
        let all = &by["all"];
        assert_eq!(
            all["pairs"].as_u64(),
            Some(pairs as u64),
            "{m} tracked every pair"
        );
        let under: Vec<f64> = all["under"]
            .as_array()
            .expect("under")
            .iter()
            .map(|v| v.as_f64().expect("fraction"))
            .collect();
        assert!(
            under.windows(2).all(|w| w[0] <= w[1]) && under.iter().all(|u| (0.0..=1.0).contains(u)),
            "{m}: cumulative fractions {under:?} not monotone in [0, 1]"
        );
        let auc = all["auc"].as_f64().expect("auc");
        assert!((0.0..=1.0).contains(&auc), "{m}: AUC {auc}");
        // Per weather pair rows add up to all pairs.
        let sum: u64 = by
            .as_object()
            .expect("weather pairs")
            .iter()
            .filter(|(w, _)| *w != "all")
            .map(|(_, s)| s["pairs"].as_u64().expect("pairs"))
            .sum();
        assert_eq!(sum, pairs as u64, "{m}: weather pairs cover all pairs");
        let results = out
            .join("benchmark/evaluation/test")
            .join(m)
            .join("results.csv");
        let (rows, bad) = relockit_core::outputs::evaluation::read_results(
            &out.join("benchmark/evaluation/test"),
            m,
        )
        .expect("results.csv");
        assert!(bad.is_empty(), "{bad:?}");
        assert_eq!(rows.len(), pairs, "{}", results.display());
    }
    let chosen = r["checkpoint_selection"]["chosen"]
        .as_object()
        .expect("chosen checkpoints");
    assert_eq!(chosen.len(), 7, "every run: {chosen:?}");
    for (m, step) in chosen {
        assert_eq!(
            step.as_u64(),
            Some(20),
            "{m}: the only checkpoint of 20 steps"
        );
    }
    let align = r["alignment"].as_array().expect("alignment rows");
    assert_eq!(align.len(), 6, "3 routes x 2 query weathers");
    for a in align {
        // Measured on smoke: every camera pair aligned, medians 0.002-0.003 m (the refinement
        // with the spinning lidar); the bar is 98 % and 0.02 m.
        let (n, aligned) = (
            a["camera_pairs"].as_u64().expect("pairs"),
            a["aligned"].as_u64().expect("aligned"),
        );
        assert!(100 * aligned >= 98 * n, "{a}");
        let t = a["translation_median_m"].as_f64().expect("median");
        assert!(t < 0.02, "lidar alignment median error {t} m: {a}");
        assert!(a["translation_within_2_sigma"].is_f64(), "{a}");
    }
    let train = r["training"].as_array().expect("training rows");
    assert_eq!(train.len(), 7);
    for t in train {
        assert_eq!(t["steps"].as_u64(), Some(20), "{t}");
        assert!(t["stopped_at"].is_null(), "smoke trains every step: {t}");
        assert!(t["train_pairs"].as_u64().is_some_and(|n| n > 0), "{t}");
    }
    // Two seeds per model (seed 0 and 1), the truth run on exact-truth labels.
    let row = |name: &str| {
        train
            .iter()
            .find(|t| t["run"] == name)
            .unwrap_or_else(|| panic!("no training row {name}"))
    };
    assert_eq!(row("gn")["seed"].as_u64(), Some(0));
    assert_eq!(row("gn-seed1")["seed"].as_u64(), Some(1));
    assert_eq!(row("contrastive-seed1")["seed"].as_u64(), Some(1));
    assert_eq!(row("pose-seed1")["seed"].as_u64(), Some(1));
    assert_eq!(row("gn")["labels"], "lidar");
    assert_eq!(row("gn-truth")["labels"], "exact truth");
    // The seeds start from different weights: different test results.
    assert_ne!(
        scores["features-gn"]["all"]["auc"], scores["features-gn-seed1"]["all"]["auc"],
        "two seeds gave the same AUC"
    );
    // The exact-truth labels are the renderer's poses: an alignment folder of their own.
    assert!(out.join("benchmark/alignment-truth").is_dir());
    for (name, s) in r["stages"].as_object().expect("stages") {
        assert_eq!(s["done"].as_bool(), Some(true), "stage {name}");
        assert!(
            s["seconds"].as_f64().expect("seconds") > 0.0,
            "stage {name}"
        );
    }
    let md = std::fs::read_to_string(report.join("README.md")).expect("README");
    for needle in [
        "| features-gn | all |",
        "| gray | all |",
        "Alignment accuracy",
        "| train-gn |",
        "| train-gn-truth |",
        "| train-contrastive-seed1 |",
        "## Training seeds",
        "## The paper's three claims",
        "| GN-Net above gray direct tracking | features-gn-seed1 | gray |",
        "| the GN loss above contrastive-only | features-gn | features-contrastive |",
        "| GN-Net above the indirect methods | features-gn | xfeat |",
        "| (beyond the paper) the pose loss above GN-Net | features-pose-seed1 | features-gn-seed1 |",
        "| (beyond the paper) the pose loss above XFeat | features-pose | xfeat |",
        "| train-pose-seed1 |",
        "| gn | 2 | gn ",
        "| pose | 2 | pose ",
        "| gn-truth | 1 |",
        "chosen on the validation split",
        "By start distance",
        "AUC differences",
        "Start distances",
        "| identity | all |",
    ] {
        assert!(md.contains(needle), "report README lacks {needle:?}:\n{md}");
    }
}

#[test]
fn reproduce_smoke_resumes_and_redoes_damaged_files() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let out = tmp.path().join("smoke");
    let bench = out.join("benchmark");

    // Killed during the alignment stage, after its first sequence pair.
    let log = tmp.path().join("first.log");
    let mut child = start(&out, &log);
    let t0 = Instant::now();
    while first_alignment(&bench).is_none() {
        if let Some(status) = child.try_wait().expect("wait") {
            panic!(
                "reproduce ended ({status}) before it was killed:\n{}",
                std::fs::read_to_string(&log).unwrap_or_default()
            );
        }
        assert!(
            t0.elapsed() < Duration::from_secs(1800),
            "no alignment after 30 min"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    child.kill().expect("kill");
    child.wait().expect("wait");
    let stages = json(&out.join("stages.json"));
    assert_eq!(stages["generate"]["done"].as_bool(), Some(true));
    assert_eq!(stages["align"]["done"].as_bool(), Some(false));
    assert!(stages.get("train-gn").is_none(), "{stages}");

    // Re-run: continues with the rest of the alignment and everything after it.
    let o = run(&out);
    assert_ok(&o);
    let stages = json(&out.join("stages.json"));
    assert_eq!(stages["align"]["runs"].as_u64(), Some(2));
    // (The lidar labels' part of the note; the exact-truth labels are aligned after them.)
    let note = stages["align"]["note"].as_str().expect("note");
    let note = note.split(';').next().unwrap_or(note);
    assert!(note.contains("reused"), "{note}");
    assert!(
        !note.contains(" 0 reused"),
        "the finished pair is reused: {note}"
    );
    assert!(
        stages["generate"]["note"]
            .as_str()
            .expect("note")
            .contains(" 0 rendered"),
        "nothing rendered again: {stages}"
    );
    check_report(&out);

    // Damage: a correspondence file, the GN model's best weights, an evaluation row, an image.
    let adir = first_alignment(&bench).expect("alignment");
    let index = relockit_core::outputs::alignment::read_index(&adir).expect("index");
    let npy = index[0].path_in(&adir).expect("inside");
    let bytes = std::fs::read(&npy).expect("npy");
    std::fs::write(&npy, &bytes[..bytes.len() / 2]).expect("truncate npy");
    let model = bench.join("training/gn/best/model.bpk");
    let bytes = std::fs::read(&model).expect("model");
    std::fs::write(&model, &bytes[..bytes.len() / 3]).expect("truncate model");
    let results = bench.join("evaluation/test/gray/results.csv");
    let text = std::fs::read_to_string(&results).expect("results");
    std::fs::write(&results, &text[..text.len() - 30]).expect("cut results");
    let ds = relockit_core::dataset::Dataset::open(&bench).expect("open");
    let seq = &ds.manifest.sequences[0].name;
    let image = ds.layout.rgb(seq, "front", 3);
    std::fs::write(&image, b"\x89PNG\r\n\x1a\n not really").expect("corrupt png");

    let o = run(&out);
    assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    for (what, needle) in [
        ("the corrupt image", image.display().to_string()),
        ("the truncated correspondences", npy.display().to_string()),
        ("the truncated best model", model.display().to_string()),
        ("the cut results", results.display().to_string()),
    ] {
        assert!(err.contains(&needle), "{what} ({needle}) not named:\n{err}");
    }
    let stages = json(&out.join("stages.json"));
    let gen_note = stages["generate"]["note"].as_str().expect("note");
    assert!(gen_note.contains(" 1 rendered"), "{gen_note}");
    let align_note = stages["align"]["note"].as_str().expect("note");
    assert!(align_note.contains("1 of them redone"), "{align_note}");
    assert!(
        ds.rgb(seq, "front", 3).is_ok(),
        "the image was rendered again"
    );
    assert!(relockit_core::npy::read_npy_f32_array(&npy).is_ok());
    check_report(&out);
    check_layouts_in_the_viewer(&bench);
}

/// Every stage's recording opens in the real viewer with its layout, each visible view filled.
fn check_layouts_in_the_viewer(bench: &Path) {
    let ds = relockit_core::dataset::Dataset::open(bench).expect("open");
    let seqs = &ds.manifest.sequences;
    let cams: Vec<String> = ds
        .manifest
        .rig
        .0
        .cameras
        .iter()
        .map(|c| c.name.clone())
        .collect();
    common::check_in_viewer(
        &bench.join("recording.rrd"),
        &relockit_gen::recording::viewer_layout(seqs, &seqs[0].name, &cams),
        "benchmark",
        relockit_core::viz::FRAME_TIMELINE,
    );
    let adir = first_alignment(bench).expect("alignment");
    let folder = adir
        .file_name()
        .expect("name")
        .to_string_lossy()
        .into_owned();
    let (reference, query) = seqs
        .iter()
        .flat_map(|a| seqs.iter().map(move |b| (a, b)))
        .find(|(a, b)| format!("{}__{}", a.name, b.name) == folder)
        .expect("the alignment folder names two sequences");
    let contents = relockit_align::recording::Contents {
        truth: true,
        images: true,
    };
    common::check_in_viewer(
        &adir.join("recording.rrd"),
        &relockit_align::recording::viewer_layout(&reference.name, &query.name, contents),
        "alignment",
        relockit_core::viz::FRAME_TIMELINE,
    );
    common::check_in_viewer(
        &bench.join("training/gn/recording.rrd"),
        &relockit_train::recording::viewer_layout(),
        "training",
        relockit_train::recording::STEP_TIMELINE,
    );
    // The evaluation's, in the order `reproduce` evaluates its methods (its run was resumed: the
    // recording still holds every method's errors and one pair per direct method).
    let methods: Vec<relockit_track::recording::RecordedMethod> = [
        "identity",
        "indirect",
        "xfeat",
        "gray",
        "features-gn",
        "features-gn-seed1",
        "features-contrastive",
        "features-contrastive-seed1",
        "features-pose",
        "features-pose-seed1",
        "features-gn-truth",
    ]
    .iter()
    .map(|m| {
        assert!(
            bench
                .join("evaluation/test")
                .join(m)
                .join("results.csv")
                .is_file(),
            "no results of {m}"
        );
        relockit_track::recording::RecordedMethod {
            name: (*m).to_owned(),
            direct: !matches!(*m, "identity" | "indirect" | "xfeat"),
        }
    })
    .collect();
    common::check_in_viewer(
        &bench.join("evaluation/test/recording.rrd"),
        &relockit_track::recording::viewer_layout(&methods),
        "evaluation",
        relockit_track::recording::PAIR_TIMELINE,
    );
}
