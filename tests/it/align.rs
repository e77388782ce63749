//! `align-sequences` end to end on a tiny generated benchmark: the lidar ground truth agrees with
//! the renderer's exact truth to a bound, correspondences are valid `.npy`, and bad inputs (a
//! corrupt scan, a short odometry, sequences on different routes) fail clearly.

use crate::common;

use relockit_core::dataset::Dataset;
use relockit_core::npy::read_npy_f32;
use relockit_core::outputs::alignment;

fn scene() -> String {
    let body = common::tiny_scene("weathers = [\"clear_noon\", \"wet_noon\"]", 48, 40, 2, 24.0);
    // A second route elsewhere in the town, for the no-shared-route error; it runs along the
    // town's edge (buildings on one side only), and `--all` aligns it too.
    format!(
        "{body}\n[[routes]]\nname = \"other\"\nsplit = \"train\"\nwaypoints = [[0, 0], [0, 1]]\nstart_m = 10.0\nlength_m = 12.0\n"
    )
}

fn align(bench: &std::path::Path, args: &[&str]) -> std::process::Output {
    common::relockit()
        .arg("align-sequences")
        .arg(bench)
        .args(args)
        .output()
        .expect("run")
}

/// `--export-windows`: every window has both clouds (readable PLY, the counts relockit.json
/// states), the exact truth from the renderer's poses of its frames, and relockit's error as
/// computed from its pose against that truth.
fn check_exported_windows(bench: &std::path::Path, dir: &std::path::Path) {
    use relockit_core::pose::{from_3x4_row_major, to_row_major, translation_error};
    let ds = Dataset::open(bench).expect("open");
    let (rp, qp) = (
        ds.poses("r__clear_noon").expect("poses"),
        ds.poses("r__wet_noon").expect("poses"),
    );
    let mut n = 0;
    for w in std::fs::read_dir(dir).expect("windows folder") {
        let w = w.expect("entry").path();
        n += 1;
        let j: serde_json::Value =
            serde_json::from_slice(&std::fs::read(w.join("relockit.json")).expect("relockit.json"))
                .expect("json");
        let count = |f: &str| {
            relockit_core::pointcloud::read_ply_cloud(&w.join(f))
                .expect("ply")
                .len()
        };
        assert_eq!(
            count("reference.ply") as u64,
            j["reference_points"].as_u64().expect("n")
        );
        assert_eq!(
            count("query.ply") as u64,
            j["query_points"].as_u64().expect("n")
        );
        let m: Vec<f64> = std::fs::read_to_string(w.join("truth.txt"))
            .expect("truth.txt")
            .split_whitespace()
            .map(|v| v.parse().expect("number"))
            .collect();
        let (rf, qf) = (
            j["ref_frame"].as_u64().expect("frame") as usize,
            j["query_frame"].as_u64().expect("frame") as usize,
        );
        let truth = rp[rf].pose.inverse() * qp[qf].pose;
        let h = to_row_major(&truth);
        assert!(
            (0..16).all(|i| (m[i] - h[i]).abs() < 1e-9),
            "{}",
            w.display()
        );
        let p: Vec<f64> = j["pose"]
            .as_array()
            .expect("aligned")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect();
        // The top three rows of the 4x4.
        let est = from_3x4_row_major(p[..12].try_into().expect("16 numbers")).expect("a pose");
        let te = j["translation_error_m"].as_f64().expect("error");
        assert!(
            (translation_error(&est, &truth) - te).abs() < 1e-6,
            "{}",
            w.display()
        );
    }
    assert!(n >= 2, "{n} windows exported");
}

#[test]
fn lidar_alignment_agrees_with_the_exact_truth() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &scene());
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let windows = dir.path().join("windows");
    let out = align(
        &bench,
        &[
            "--reference",
            "r__clear_noon",
            "--query",
            "r__wet_noon",
            "--export-windows",
            windows.to_str().expect("utf-8"),
        ],
    );
    common::assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    let adir = bench.join("alignment/r__clear_noon__r__wet_noon");
    check_exported_windows(&bench, &windows.join("r__clear_noon__r__wet_noon"));
    let errors = alignment::read_errors(&adir).expect("errors.json");
    assert_eq!(
        errors.aligned, errors.pairs,
        "every pair aligned: {errors:?}"
    );
    let t_med = errors.translation_m.median;
    let t_max = errors.translation_m.max;
    let r_max = errors.rotation_deg.max;
    // Measured here: median 0.002 m, max 0.006 m, rotation max 0.054 deg with the 3D lidar's
    // refinement (the windows alone, stretched by the odometry's ~1 % scale drift: median 0.15 m,
    // max 0.34 m, rotation max 0.4 deg); a broken alignment is off by metres.
    assert!(
        t_med < 0.01 && t_max < 0.03 && r_max < 0.2,
        "alignment error {errors:?}"
    );

    // Correspondences: numpy-readable (N, 4) float32, inside both images.
    let index = alignment::verify(&adir).expect("a complete alignment folder");
    for row in &index {
        let rows = read_npy_f32::<4>(&row.path_in(&adir).expect("inside")).expect("npy");
        assert!(
            rows.iter()
                .all(|r| r.iter().all(|v| *v >= -0.5 && *v < 48.0)),
            "{}",
            row.file
        );
    }
    let has = |k| index.iter().any(|r| r.kind == k);
    assert!(has(alignment::PairKind::Intra) && has(alignment::PairKind::Inter));
    common::rrd_verify(&adir.join("recording.rrd"));

    // `--all --shard I/N`, as the tasks of a batch scheduler's array run it: each shard aligns its
    // slice of the sequence pairs (here one of the two routes' each) into the shared folder, and a
    // pair aligned in a shard comes out as the same pair aligned alone.
    let sout = dir.path().join("alignment-shards");
    let sarg = sout.to_str().expect("utf-8 path");
    let folders = || -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(&sout)
            .expect("shard output")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    };
    common::assert_ok(&align(&bench, &["--all", "--shard", "1/2", "--out", sarg]));
    assert_eq!(folders().len(), 1, "{:?}", folders());
    common::assert_ok(&align(&bench, &["--all", "--shard", "0/2", "--out", sarg]));
    assert_eq!(
        folders(),
        [
            "other__clear_noon__other__wet_noon",
            "r__clear_noon__r__wet_noon"
        ]
    );
    // The street along the town's edge (buildings on one side, a 12 m drive, far shorter than
    // the 60 m window) aligns as well as the inner one.
    let edge = alignment::read_errors(&sout.join("other__clear_noon__other__wet_noon"))
        .expect("errors.json of the edge street");
    assert!(
        edge.aligned == edge.pairs
            && edge.translation_m.median < 0.01
            && edge.translation_m.max < 0.03
            && edge.rotation_deg.max < 0.2,
        "edge street: {edge:?}"
    );
    // The same pairs, paths and iterations; the poses agree to rounding (parallel sums in the
    // registration are not bit-reproducible between runs: measured here 56 of 68 rows differ,
    // in the last digits).
    let shard_rows =
        alignment::read_poses(&sout.join("r__clear_noon__r__wet_noon")).expect("shard poses");
    let alone_rows = alignment::read_poses(&adir).expect("poses");
    assert_eq!(shard_rows.len(), alone_rows.len());
    for (a, b) in shard_rows.iter().zip(&alone_rows) {
        let same = (
            a.ref_frame,
            &a.ref_camera,
            a.query_frame,
            a.path,
            a.iterations,
        ) == (
            b.ref_frame,
            &b.ref_camera,
            b.query_frame,
            b.path,
            b.iterations,
        );
        let off = match (a.pose().expect("pose"), b.pose().expect("pose")) {
            (Some(x), Some(y)) => (x.translation.vector - y.translation.vector).norm(),
            (None, None) => 0.0,
            _ => f64::INFINITY,
        };
        assert!(
            same && off < 1e-9,
            "a pair aligned in a shard differs from the same pair aligned alone ({off} m):\n{a:?}\n{b:?}"
        );
    }
    // `--all` alone: both sequence pairs, as many at once as there are cores, each the same as
    // in its shard (the pairs do not share anything).
    let pout = dir.path().join("alignment-all");
    let all = align(
        &bench,
        &["--all", "--out", pout.to_str().expect("utf-8 path")],
    );
    common::assert_ok(&all);
    let printed = String::from_utf8_lossy(&all.stdout);
    assert!(printed.contains("2 sequence pairs aligned in"), "{printed}");
    for pair in folders() {
        let a = alignment::read_poses(&pout.join(&pair)).expect("poses of --all");
        let b = alignment::read_poses(&sout.join(&pair)).expect("poses of the shard");
        let key = |r: &alignment::PoseRow| (r.ref_frame, r.query_frame, r.path, r.iterations);
        assert_eq!(
            a.iter().map(key).collect::<Vec<_>>(),
            b.iter().map(key).collect::<Vec<_>>(),
            "{pair}: --all and its shard differ"
        );
    }
    let lone = align(
        &bench,
        &[
            "--reference",
            "r__clear_noon",
            "--query",
            "r__wet_noon",
            "--shard",
            "0/2",
        ],
    );
    let e = String::from_utf8_lossy(&lone.stderr);
    assert!(!lone.status.success() && e.contains("--all"), "{e}");

    // The same pair accumulated along lidar odometry (from the 3D scans) instead of the drifting
    // odometry file. Measured here: median 0.10 m (0.15 m along the odometry file), but max
    // 1.13 m: this drive starts at full speed and the odometry stalls for its first scans (as
    // KISS-ICP does), which distorts the clouds of the first pairs; on the smoke scene's longer
    // drives it is more accurate throughout (median 0.03 m against 0.17 m, max 0.11 m, README).
    // Accumulation and registration only here (`--config` with the refinement off: the
    // paper's procedure, along the lidar odometry).
    let lout = dir.path().join("alignment-lidar");
    let paper = dir.path().join("paper.toml");
    std::fs::write(&paper, "[refine]\nenabled = false\n").expect("write config");
    let out = align(
        &bench,
        &[
            "--reference",
            "r__clear_noon",
            "--query",
            "r__wet_noon",
            "--odometry",
            "lidar",
            "--config",
            paper.to_str().expect("utf-8 path"),
            "--out",
            lout.to_str().expect("utf-8 path"),
        ],
    );
    common::assert_ok(&out);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("lidar odometry over"), "{stderr}");
    let used: serde_json::Value = serde_json::from_slice(
        &std::fs::read(lout.join("r__clear_noon__r__wet_noon/config.json")).expect("config.json"),
    )
    .expect("json");
    assert_eq!(used["config"]["refine"]["enabled"], false, "{used}");
    // A typo in the settings file is named with its file and key, before any work.
    std::fs::write(&paper, "[refine]\nspan = 1.0\n").expect("write config");
    let typo = align(
        &bench,
        &["--all", "--config", paper.to_str().expect("utf-8 path")],
    );
    let e = String::from_utf8_lossy(&typo.stderr);
    assert!(
        !typo.status.success() && e.contains("paper.toml") && e.contains("span"),
        "{e}"
    );
    let lerr =
        alignment::read_errors(&lout.join("r__clear_noon__r__wet_noon")).expect("errors.json");
    let l_med = lerr.translation_m.median;
    let l_max = lerr.translation_m.max;
    assert!(
        lerr.aligned == errors.aligned && l_med < 0.2 && l_max < 1.5,
        "alignment along lidar odometry: {lerr:?}"
    );
    let bad = align(
        &bench,
        &[
            "--reference",
            "r__clear_noon",
            "--query",
            "r__wet_noon",
            "--odometry",
            "gps",
        ],
    );
    assert!(
        !bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--odometry"),
        "an unknown odometry source is refused"
    );

    // The same two sequences in the generic format (scans, timestamps, odometry, extrinsic), as a
    // user's own drives would come: aligned from a rough first guess.
    let ds = Dataset::open(&bench).expect("dataset");
    for seq in ["r__clear_noon", "r__wet_noon"] {
        common::export_generic(&ds, seq, "pushbroom", &dir.path().join("generic").join(seq));
    }
    let gt_r = ds.poses("r__clear_noon").expect("gt");
    let gt_q = ds.poses("r__wet_noon").expect("gt");
    let t0 = gt_r[0].pose.inverse() * gt_q[0].pose;
    let init = common::rough_init(&t0);
    let gout = dir.path().join("generic_out");
    let out = common::relockit()
        .arg("align-sequences")
        .arg("--reference-dir")
        .arg(dir.path().join("generic/r__clear_noon"))
        .arg("--query-dir")
        .arg(dir.path().join("generic/r__wet_noon"))
        .args(["--init", &init, "--step-m", "4"])
        .arg("--out")
        .arg(&gout)
        .output()
        .expect("run");
    common::assert_ok(&out);
    let csv = alignment::read_generic_poses(&gout).expect("poses.csv");
    let (mut ok, mut rows) = (0, 0);
    for row in &csv {
        rows += 1;
        let Some(pose) = row.pose().expect("a valid pose") else {
            continue;
        };
        let (rf, qf) = (row.ref_frame, row.query_frame);
        let gt = gt_r[rf].pose.inverse() * gt_q[qf].pose;
        let err = (pose.translation.vector - gt.translation.vector).norm();
        assert!(err < 0.6, "generic pair {rf}/{qf}: {err} m off");
        ok += 1;
    }
    assert!(
        rows >= 3 && ok == rows,
        "{ok} of {rows} generic pairs aligned:\n{csv:?}"
    );

    // Sequences that do not share a route: a clear error, nothing aligned.
    let out = align(
        &bench,
        &["--reference", "r__clear_noon", "--query", "other__wet_noon"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("do not share a route"), "{err}");

    // A corrupt scan is named (the finished pair removed first: a re-run resumes it unread).
    let done = bench.join("alignment/r__clear_noon__r__wet_noon");
    std::fs::remove_dir_all(&done).expect("remove the finished pair");
    let scan = ds.layout.lidar_scan("r__wet_noon", "pushbroom", 3);
    let bytes = std::fs::read(&scan).expect("scan");
    std::fs::write(&scan, &bytes[..bytes.len() / 2]).expect("truncate");
    let out = align(
        &bench,
        &["--reference", "r__clear_noon", "--query", "r__wet_noon"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("000003.ply") && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&scan, &bytes).expect("restore");

    // An odometry shorter than the scans.
    let odom = ds.layout.odometry("r__wet_noon");
    let text = std::fs::read_to_string(&odom).expect("odometry");
    let short: Vec<&str> = text.lines().take(text.lines().count() / 2).collect();
    std::fs::write(&odom, short.join("\n")).expect("write");
    let out = align(
        &bench,
        &["--reference", "r__clear_noon", "--query", "r__wet_noon"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("odometry.txt") && err.contains("shorter than the scans"),
        "{err}"
    );
}

/// A one-sided street (the town's edge: buildings on one side only) of identical buildings with
/// lamps at a fixed spacing and nothing else along it, where the alignment cost along the street
/// has minima one spacing apart: every pair is aligned right or refused (as ambiguous, or
/// unconstrained), never accepted far off. Lidar only, so it is quick.
#[test]
fn a_periodic_one_sided_street_never_gives_an_accepted_pair_far_off() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = r#"name = "periodic"
seed = 5
weathers = ["clear_noon", "wet_noon"]

[town]
blocks = [2, 1]
block_size_m = [44.0, 44.0]
building_depth_m = [8.0, 8.0]
building_width_m = [12.0, 12.0]
building_height_m = [10.0, 10.0]
lights_per_100m = 10.0
trees_per_100m = 0.0
parked_cars_per_100m = 0.0
clutter_per_100m = 0.0
facade_textures = 1
texture_px_per_m = 4.0

[render]
width = 32
height = 32
spp = 1

[[routes]]
name = "edge"
split = "test"
waypoints = [[0, 0], [0, 1]]
start_m = 8.0
length_m = 28.0
"#;
    let scene = common::write_scene(dir.path(), body);
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &["--lidar-only"]));
    common::assert_ok(&align(&bench, &["--all"]));
    let rows = alignment::read_poses(&bench.join("alignment/edge__clear_noon__edge__wet_noon"))
        .expect("poses");
    assert!(!rows.is_empty());
    let mut accepted = 0;
    for r in &rows {
        if r.path == alignment::AlignPath::Failed {
            continue;
        }
        let Some(err) = r.translation_error_m else {
            continue;
        };
        accepted += 1;
        assert!(
            err <= 0.1,
            "frames {} / {}: accepted {err:.3} m off ({})",
            r.ref_frame,
            r.query_frame,
            r.reason
        );
        // No accepted pair's written sigma is above `[refine] max_sigma_m` (0.025 m).
        let sigma = r.sigma_translation_m.expect("an accepted pair's sigma");
        assert!(
            sigma <= 0.025,
            "frames {} / {}: accepted at sigma {sigma:.3} m",
            r.ref_frame,
            r.query_frame
        );
    }
    eprintln!(
        "{accepted} of {} camera pairs accepted, none over 0.1 m",
        rows.len()
    );

    // A sigma limit at the median of these sigmas refuses the pairs above it, each saying its
    // sigma and why it had been accepted, and keeps the others as they were.
    let mut sigmas: Vec<f64> = rows.iter().filter_map(|r| r.sigma_translation_m).collect();
    sigmas.sort_by(f64::total_cmp);
    let limit = sigmas[sigmas.len() / 2];
    let config = dir.path().join("limit.toml");
    std::fs::write(&config, format!("[refine]\nmax_sigma_m = {limit}\n")).expect("write");
    let out = dir.path().join("limited");
    common::assert_ok(&align(
        &bench,
        &[
            "--all",
            "--config",
            config.to_str().expect("utf-8 path"),
            "--out",
            out.to_str().expect("utf-8 path"),
        ],
    ));
    let pair = out.join("edge__clear_noon__edge__wet_noon");
    let limited = alignment::read_poses(&pair).expect("poses");
    let mut refused = 0;
    for (before, after) in rows.iter().zip(&limited) {
        if after.refused_as_uncertain() {
            assert_ne!(
                before.path,
                alignment::AlignPath::Failed,
                "{}",
                after.reason
            );
            refused += 1;
            assert!(
                after.reason.contains("; it was") && after.pose().expect("pose").is_none(),
                "{}",
                after.reason
            );
        } else if after.path != alignment::AlignPath::Failed {
            let sigma = after.sigma_translation_m.expect("sigma");
            assert!(
                sigma <= limit * (1.0 + 1e-9),
                "accepted at {sigma} > {limit}"
            );
            let moved = (after.tx.zip(before.tx)).map(|(a, b)| (a - b).abs());
            assert!(
                moved.is_some_and(|m| m < 1e-9),
                "an accepted pose moved: {moved:?}"
            );
        }
    }
    assert!(
        refused > 0 && refused < limited.len(),
        "{refused} of {} refused at {limit} m",
        limited.len()
    );
    common::rrd_verify(&pair.join("recording.rrd"));
}
