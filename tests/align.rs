//! `align-sequences` end to end on a tiny generated benchmark: the lidar ground truth agrees with
//! the renderer's exact truth to a bound, correspondences are valid `.npy`, and bad inputs (a
//! corrupt scan, a short odometry, sequences on different routes) fail clearly.

mod common;

use relockit_core::dataset::Dataset;
use relockit_core::npy::read_npy_f32;

fn scene() -> String {
    let body = common::tiny_scene("weathers = [\"clear_noon\", \"wet_noon\"]", 48, 40, 2, 24.0);
    // A second route elsewhere in the town, for the no-shared-route error.
    format!(
        "{body}\n[[routes]]\nname = \"other\"\nsplit = \"train\"\nwaypoints = [[0, 0], [0, 1]]\nstart_m = 10.0\nlength_m = 3.0\n"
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

#[test]
fn lidar_alignment_agrees_with_the_exact_truth() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &scene());
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let out = align(
        &bench,
        &["--reference", "r__clear_noon", "--query", "r__wet_noon"],
    );
    common::assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    let adir = bench.join("alignment/r__clear_noon__r__wet_noon");
    let errors: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(adir.join("errors.json")).expect("errors.json"),
    )
    .expect("json");
    let aligned = errors["aligned"].as_u64().expect("aligned");
    assert_eq!(
        aligned,
        errors["pairs"].as_u64().expect("pairs"),
        "every pair aligned: {errors}"
    );
    let t_med = errors["translation_m"]["median"].as_f64().expect("median");
    let t_max = errors["translation_m"]["max"].as_f64().expect("max");
    let r_max = errors["rotation_deg"]["max"].as_f64().expect("max");
    // Measured here: median 0.15 m, max 0.34 m, rotation max 0.4 deg (the odometry's ~1 % scale
    // drift stretches each accumulated cloud); a broken alignment is off by metres.
    assert!(
        t_med < 0.3 && t_max < 0.6 && r_max < 1.0,
        "alignment error {errors}"
    );

    // Correspondences: numpy-readable (N, 4) float32, inside both images.
    let index = std::fs::read_to_string(adir.join("correspondences/index.csv")).expect("index");
    let mut files = 0;
    for line in index.lines().skip(1) {
        let file = line.split(',').next().expect("file");
        let rows = read_npy_f32::<4>(&adir.join(file)).expect("npy");
        assert!(
            rows.iter()
                .all(|r| r.iter().all(|v| *v >= -0.5 && *v < 48.0)),
            "{file}"
        );
        files += 1;
    }
    assert!(files > 0 && index.contains(",intra,") && index.contains(",inter,"));
    common::rrd_verify(&adir.join("recording.rrd"));

    // Sequences that do not share a route: a clear error, nothing aligned.
    let out = align(
        &bench,
        &["--reference", "r__clear_noon", "--query", "other__wet_noon"],
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("do not share a route"), "{err}");

    // A corrupt scan is named.
    let ds = Dataset::open(&bench).expect("dataset");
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
