//! `generate-benchmark` end to end with the real Mitsuba worker: same seed = identical files;
//! a killed run resumed = an uninterrupted run; shards merge into the same dataset; the recording
//! passes `rerun rrd verify`; every weather preset renders and changes appearance only.

use crate::common;

use std::time::{Duration, Instant};

use relockit_core::dataset::Dataset;

fn scene_body() -> String {
    common::tiny_scene(
        "weathers = [\"clear_noon\", \"soft_rain_noon\"]",
        48,
        40,
        4,
        4.0,
    )
}

#[test]
fn runs_are_reproducible_resumable_and_shardable() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &scene_body());
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let out = common::generate(&scene, &a, &[]);
    common::assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("rerun ") && stdout.contains("recording.rrd"),
        "{stdout}"
    );
    common::assert_ok(&common::generate(&scene, &b, &[]));
    common::assert_same_tree(&a, &b);

    let ds = Dataset::open(&a).expect("dataset");
    let n_images: usize = ds
        .manifest
        .sequences
        .iter()
        .map(|s| s.num_frames)
        .sum::<usize>()
        * 2;
    assert!(n_images >= 16, "{n_images} images");
    assert_eq!(ds.manifest.sequences.len(), 2);
    for s in &ds.manifest.sequences {
        assert_eq!(ds.poses(&s.name).expect("poses").len(), s.num_frames);
    }
    common::rrd_verify(&a.join("recording.rrd"));

    // Kill a run mid-way (SIGKILL, no chance to clean up), then resume it.
    let c = dir.path().join("c");
    let mut child = common::relockit()
        .arg("generate-benchmark")
        .arg(&scene)
        .arg("--out")
        .arg(&c)
        .arg("--no-progress")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let start = Instant::now();
    let rgb_count = |root: &std::path::Path| walk_count(&root.join("sequences"), "rgb");
    while rgb_count(&c) < n_images / 3 && start.elapsed() < Duration::from_secs(300) {
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().expect("kill");
    child.wait().expect("wait");
    let done_before = rgb_count(&c);
    assert!(
        done_before < n_images,
        "the run finished before it could be killed ({done_before} images)"
    );
    let out = common::generate(&scene, &c, &[]);
    common::assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("already there"), "{stdout}");
    common::assert_same_tree(&a, &c);

    // Two shards into one folder form the same dataset.
    let d = dir.path().join("d");
    common::assert_ok(&common::generate(&scene, &d, &["--shard", "1/2"]));
    common::assert_ok(&common::generate(&scene, &d, &["--shard", "0/2"]));
    common::assert_same_tree(&a, &d);
    common::rrd_verify(&d.join("recording-shard-0-of-2.rrd"));
    common::rrd_verify(&d.join("recording-shard-1-of-2.rrd"));

    // A folder holding another dataset is refused, and nothing in it is touched.
    let other = common::write_scene(
        &dir.path().join("other"),
        &scene_body().replace("seed = 3", "seed = 4"),
    );
    let before = common::dataset_files(&a);
    let out = common::generate(&other, &a, &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("holds a different dataset"), "{err}");
    assert!(
        before == common::dataset_files(&a),
        "a refused run changed files"
    );
}

fn walk_count(dir: &std::path::Path, leaf: &str) -> usize {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut n = 0;
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            if p.file_name().is_some_and(|f| f == leaf) {
                n += std::fs::read_dir(&p)
                    .map(|r| {
                        r.flatten()
                            .filter(|f| f.path().extension().is_some_and(|x| x == "png"))
                            .count()
                    })
                    .unwrap_or(0);
            } else {
                n += walk_count(&p, leaf);
            }
        }
    }
    n
}

fn mean_and_std(img: &image::RgbImage) -> (f64, f64) {
    let v: Vec<f64> = img
        .pixels()
        .map(|p| p.0.iter().map(|c| f64::from(*c)).sum::<f64>() / 3.0)
        .collect();
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let s = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
    (m, s)
}

#[test]
fn every_weather_preset_renders() {
    let names = [
        "clear_noon",
        "wet_noon",
        "soft_rain_noon",
        "wet_cloudy_sunset",
        "fog",
        "snow",
        "night",
    ];
    let list = names.map(|n| format!("\"{n}\"")).join(", ");
    let body = common::tiny_scene(&format!("weathers = [{list}]"), 40, 32, 4, 0.5);
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &body);
    let out = dir.path().join("w");
    common::assert_ok(&common::generate(&scene, &out, &[]));
    let ds = Dataset::open(&out).expect("dataset");
    assert_eq!(ds.manifest.weathers.len(), names.len());
    let stats = |w: &str| {
        let seq = ds
            .manifest
            .sequences
            .iter()
            .find(|s| s.weather == w)
            .expect("sequence");
        mean_and_std(&ds.rgb(&seq.name, "front", 0).expect("rgb"))
    };
    let clear = stats("clear_noon");
    let night = stats("night");
    let fog = stats("fog");
    assert!(
        clear.1 > 5.0,
        "clear noon image has no structure: {clear:?}"
    );
    // Converged (256 spp, no denoising) this night is 0.57 of noon's mean; at 4 spp undenoised it
    // read 0.46 (noise lowers the mean of sRGB-encoded pixels), denoised 0.59.
    assert!(
        night.0 < 0.7 * clear.0,
        "night {night:?} not darker than noon {clear:?}"
    );
    assert!(
        fog.1 < clear.1,
        "fog {fog:?} has more contrast than clear {clear:?}"
    );
    for w in names {
        let (m, s) = stats(w);
        assert!(s > 0.5 && m > 1.0, "{w}: flat image (mean {m}, std {s})");
    }
}

/// Denoising (at both of the qualities asked for) brings the scene-spp images closer to a high-spp
/// reference of the same views, in PSNR and SSIM, and the bench names a missing camera and an
/// unknown quality.
#[test]
fn denoising_moves_images_toward_the_reference() {
    let body = common::tiny_scene("weathers = [\"clear_noon\"]", 48, 32, 4, 0.5);
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &body);
    let out = dir.path().join("bench");
    let run = common::relockit()
        .args(["bench", "render"])
        .arg(&scene)
        .args(["--quality", "fast,high", "--reference-spp", "256", "--out"])
        .arg(&out)
        .output()
        .expect("run relockit");
    common::assert_ok(&run);
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("render-bench.json")).expect("render-bench.json"),
    )
    .expect("json");
    let mean = |k: usize, key: &str| {
        let v: Vec<f64> = report["modes"][k][key]
            .as_array()
            .expect("figure list")
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect();
        assert_eq!(v.len(), 2, "both cameras of the rig at frame 0");
        v.iter().sum::<f64>() / v.len() as f64
    };
    // Relockit's setting before denoising (Russian roulette from depth 5), the scene's plain,
    // fast, high, the reference.
    assert_eq!(report["modes"].as_array().map(Vec::len), Some(5));
    let plain = mean(1, "psnr_db");
    let plain_ssim = mean(1, "ssim");
    assert!(
        plain_ssim > 0.0 && plain_ssim < 1.0,
        "plain SSIM {plain_ssim}"
    );
    for (k, quality) in [(2, "fast"), (3, "high")] {
        assert_eq!(report["modes"][k]["denoise"], quality);
        let denoised = mean(k, "psnr_db");
        assert!(
            denoised > plain + 3.0,
            "denoised ({quality}) {denoised:.2} dB is not clearly above plain {plain:.2} dB"
        );
        let ssim = mean(k, "ssim");
        assert!(
            ssim > plain_ssim && ssim <= 1.0,
            "denoised ({quality}) SSIM {ssim:.4} not above plain {plain_ssim:.4}"
        );
        assert!(report["modes"][k]["seconds"].as_f64().expect("seconds") > 0.0);
    }
    assert!(
        report["modes"][4]["psnr_db"]
            .as_array()
            .expect("list")
            .is_empty()
    );
    assert!(out.join("compare.png").is_file());
    // Refused with the name and what there is: a camera the rig lacks, an unknown quality.
    for (args, named) in [
        (["--cameras", "rear"], ["no camera 'rear'", "front"]),
        (["--quality", "best"], ["'best' for '--quality", "fast"]),
    ] {
        let bad = common::relockit()
            .args(["bench", "render"])
            .arg(&scene)
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run relockit");
        assert!(!bad.status.success());
        let err = String::from_utf8_lossy(&bad.stderr);
        assert!(named.iter().all(|n| err.contains(n)), "{err}");
    }
}
