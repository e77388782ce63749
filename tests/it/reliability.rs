//! Nothing silently wrong, nothing written outside the output folder: each test reproduces a
//! defect a hostile but realistic user found (names that escape `--out`, a worker that hangs, a
//! scene file replaced by its resolved copy, concurrent shards, a damaged image counted as done, a
//! full disk under the Rerun recording, scene values that exhaust memory or time).

use crate::common;

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::time::{Duration, Instant};

fn tiny() -> String {
    common::tiny_scene("weathers = [\"clear_noon\"]", 32, 24, 1, 1.0)
}

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// A stand-in interpreter for the worker (a shell script).
fn fake_python(dir: &Path, body: &str) -> std::path::PathBuf {
    let fake = dir.join("fake-python");
    std::fs::write(&fake, format!("#!/bin/sh\n{body}\n")).expect("write");
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    fake
}

#[test]
fn names_that_would_escape_or_split_a_csv_field_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (from, to, needle) in [
        (
            "name = \"r\"",
            "name = \"../../escape_route\"",
            "route name \"../../escape_route\"",
        ),
        ("name = \"r\"", "name = \"ea,st\"", "route name \"ea,st\""),
        (
            "name = \"front\"",
            "name = \"fr/ont\"",
            "rig camera name \"fr/ont\"",
        ),
    ] {
        let sub = dir.path().join(format!("s{}", needle.len()));
        let scene = common::write_scene(&sub, &tiny().replacen(from, to, 1));
        let out = sub.join("out");
        let o = common::generate(&scene, &out, &[]);
        let err = stderr(&o);
        assert!(
            !o.status.success() && err.contains(needle) && err.contains("scene.toml"),
            "{err}"
        );
        assert!(!out.exists(), "nothing written for a refused scene");
        assert!(!dir.path().join("escape_route").exists() && !sub.join("escape_route").exists());
    }
}

#[test]
fn scene_values_that_size_memory_or_time_have_limits() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (from, to, needle) in [
        (
            "seed = 3",
            "seed = 3\nfps = 1e9",
            "fps = 1000000000 must be in (0, 1000]",
        ),
        (
            "blocks = [2, 1]",
            "blocks = [100000, 100000]",
            "town.blocks = [100000, 100000]",
        ),
        ("spp = 1", "spp = 4294967295", "render.spp = 4294967295"),
        (
            "weathers = [\"clear_noon\"]",
            "weathers = [\"clear_noon\", \"clear_noon\"]",
            "weather \"clear_noon\" is listed twice",
        ),
    ] {
        let sub = dir.path().join(format!("s{}", needle.len()));
        let scene = common::write_scene(&sub, &tiny().replacen(from, to, 1));
        let t = Instant::now();
        let o = common::generate(&scene, &sub.join("out"), &[]);
        let err = stderr(&o);
        assert!(
            !o.status.success() && err.contains(needle),
            "{needle}: {err}"
        );
        assert!(
            !err.contains("panicked") && !err.contains("memory allocation"),
            "{err}"
        );
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "refused before any work"
        );
    }
}

#[test]
fn the_scene_file_and_foreign_folders_are_never_written_over() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = format!("# my notes about this scene\n{}", tiny());
    let scene = common::write_scene(dir.path(), &body);
    // `--out` the scene file's own folder: its scene.toml would be replaced by the resolved copy.
    let o = common::generate(&scene, dir.path(), &[]);
    let err = stderr(&o);
    assert!(
        !o.status.success() && err.contains("would replace the scene file"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_to_string(&scene).expect("scene"),
        body,
        "untouched"
    );
    // A folder that is not empty and not a benchmark (a project folder, a typo in --out).
    let proj = dir.path().join("proj");
    std::fs::create_dir_all(&proj).expect("mkdir");
    std::fs::write(proj.join("notes.txt"), "mine").expect("write");
    let o = common::generate(&scene, &proj, &[]);
    let err = stderr(&o);
    assert!(
        !o.status.success()
            && err.contains("is not a relockit benchmark")
            && err.contains("notes.txt"),
        "{err}"
    );
    let names: Vec<_> = std::fs::read_dir(&proj).expect("ls").flatten().collect();
    assert_eq!(names.len(), 1, "nothing written into it");
}

#[test]
fn a_worker_that_hangs_is_stopped_with_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &tiny());
    for (body, what) in [
        // Silent from the start.
        ("sleep 600", "while starting"),
        // Ready, then silent when asked to load the scene.
        (
            "echo '{\"ok\": true, \"ready\": true, \"mitsuba\": \"3.9.1\", \"drjit\": \"1.5.0\", \"variant\": \"scalar_rgb\"}'\nread line\nsleep 600",
            "while loading the scene",
        ),
    ] {
        let fake = fake_python(dir.path(), body);
        let t = Instant::now();
        let o = common::relockit()
            .arg("generate-benchmark")
            .arg(&scene)
            .arg("--out")
            .arg(dir.path().join("out"))
            .arg("--no-progress")
            .env("RELOCKIT_PYTHON", &fake)
            .env("RELOCKIT_MITSUBA_VARIANT", "scalar_rgb")
            // Start-up 300 s and scene load 900 s by default: 3 s and 9 s here.
            .env("RELOCKIT_WORKER_TIMEOUT_SCALE", "0.01")
            .output()
            .expect("run");
        let err = stderr(&o);
        assert!(
            !o.status.success() && err.contains("gave no answer within") && err.contains(what),
            "{err}"
        );
        assert!(t.elapsed() < Duration::from_secs(120), "{:?}", t.elapsed());
    }
}

#[test]
fn shards_side_by_side_make_one_dataset_and_a_duplicate_run_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = common::tiny_scene("weathers = [\"clear_noon\"]", 32, 24, 1, 3.0);
    let scene = common::write_scene(dir.path(), &body);
    let one = dir.path().join("one");
    common::assert_ok(&common::generate(&scene, &one, &[]));

    // Both shards at the same time, into one folder.
    let two = dir.path().join("two");
    let spawn = |shard: &str| {
        common::relockit()
            .arg("generate-benchmark")
            .arg(&scene)
            .arg("--out")
            .arg(&two)
            .args(["--no-progress", "--shard", shard])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("spawn")
    };
    let (a, b) = (spawn("0/2"), spawn("1/2"));
    for c in [a, b] {
        common::assert_ok(&c.wait_with_output().expect("wait"));
    }
    common::assert_same_tree(&one, &two);

    // The same shard twice at the same time: the second is refused, naming the first.
    let three = dir.path().join("three");
    let first = common::relockit()
        .arg("generate-benchmark")
        .arg(&scene)
        .arg("--out")
        .arg(&three)
        .arg("--no-progress")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let lock = three.join("logs/shard-0-of-1.lock");
    let t = Instant::now();
    while std::fs::read_to_string(&lock).map_or(true, |s| !s.contains("pid")) {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "the first run never started"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = common::generate(&scene, &three, &[]);
    let mut first = first;
    let first_status = first.wait().expect("wait");
    let err = stderr(&o);
    assert!(
        !o.status.success()
            && err.contains("is being generated by another relockit")
            && err.contains(&format!("pid {}", first.id())),
        "{err}"
    );
    assert!(first_status.success());
    common::assert_same_tree(&one, &three);
}

#[test]
fn a_damaged_image_is_rendered_again_and_a_full_disk_is_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &tiny());
    let out = dir.path().join("out");
    common::assert_ok(&common::generate(&scene, &out, &[]));
    let before = common::dataset_files(&out);
    let (name, bytes) = before
        .iter()
        .find(|(k, _)| k.contains("/rgb/"))
        .expect("an image");
    let png = out.join(name);
    std::fs::write(&png, &bytes[..bytes.len() / 2]).expect("truncate");
    let scan = before
        .keys()
        .find(|k| k.ends_with(".ply") && k.contains("/lidar/"))
        .expect("a scan");
    let ply = out.join(scan);
    let ply_bytes = std::fs::read(&ply).expect("ply");
    std::fs::write(&ply, &ply_bytes[..ply_bytes.len() / 2]).expect("truncate");
    let o = common::generate(&scene, &out, &[]);
    common::assert_ok(&o);
    assert!(
        stderr(&o).contains("damaged image, rendering it again"),
        "{}",
        stderr(&o)
    );
    assert_eq!(common::dataset_files(&out), before, "redone byte for byte");

    // The Rerun recording on a full disk: `/dev/full` under its temporary name.
    std::fs::remove_file(out.join("recording.rrd")).expect("rm");
    let partial = out.join("recording.rrd.partial");
    std::os::unix::fs::symlink("/dev/full", &partial).expect("symlink");
    let t = Instant::now();
    let o = common::generate(&scene, &out, &[]);
    let err = stderr(&o);
    assert!(
        !o.status.success()
            && err.contains("recording.rrd.partial")
            && err.contains("No space left on device"),
        "{err}"
    );
    assert!(t.elapsed() < Duration::from_secs(300), "{:?}", t.elapsed());
    assert!(!out.join("recording.rrd").exists());
    let _ = std::fs::remove_file(&partial);
}

#[test]
fn a_manifest_naming_paths_outside_the_benchmark_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &tiny());
    let bench = dir.path().join("b");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let manifest = bench.join("benchmark.json");
    let text = std::fs::read_to_string(&manifest).expect("manifest");
    std::fs::write(
        &manifest,
        text.replace("\"r__clear_noon\"", "\"../../../x\""),
    )
    .expect("write");
    let o = common::relockit()
        .arg("align-sequences")
        .arg(&bench)
        .args(["--reference", "../../../x", "--query", "../../../x"])
        .output()
        .expect("run");
    let err = stderr(&o);
    assert!(
        !o.status.success()
            && err.contains("benchmark.json")
            && err.contains("sequence name \"../../../x\""),
        "{err}"
    );
    assert!(!dir.path().join("x").exists() && !bench.join("alignment").exists());
}

/// Defect 1: `evaluate` and `align-sequences --reference-dir/--query-dir` refuse an `--out` that
/// holds someone else's files, before anything is read, and leave those files as they were.
#[test]
fn evaluate_and_align_sequences_never_write_into_a_foreign_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let u = dir.path().join("u");
    std::fs::create_dir_all(&u).expect("mkdir");
    std::fs::write(u.join("config.json"), "notes").expect("write");
    std::fs::write(u.join("summary.md"), "s").expect("write");
    let runs = [
        common::relockit()
            .arg("evaluate")
            .arg(dir.path().join("bench"))
            .args(["--limit", "3", "--out"])
            .arg(&u)
            .output()
            .expect("evaluate"),
        common::relockit()
            .arg("align-sequences")
            .arg("--reference-dir")
            .arg(dir.path().join("a"))
            .arg("--query-dir")
            .arg(dir.path().join("b"))
            .arg("--out")
            .arg(&u)
            .output()
            .expect("align-sequences"),
    ];
    for o in runs {
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains("not empty") && e.contains("summary.md"),
            "{e}"
        );
        assert_eq!(
            std::fs::read_to_string(u.join("config.json")).expect("read"),
            "notes"
        );
        assert_eq!(
            std::fs::read_to_string(u.join("summary.md")).expect("read"),
            "s"
        );
    }
}

/// Defect 2: `--split` is a name, never a path or a CSV field: refused before the benchmark is
/// read, nothing written.
#[test]
fn a_split_that_is_not_a_name_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let escape = dir.path().join("ESCAPE");
    let bench = dir.path().join("b/c/bench");
    for split in [format!("../../..{}", escape.display()), "te,st".to_string()] {
        let o = common::relockit()
            .arg("evaluate")
            .arg(&bench)
            .arg("--split")
            .arg(&split)
            .args(["--limit", "3"])
            .output()
            .expect("evaluate");
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains("--split"), "{split}: {e}");
        assert!(!bench.join("evaluation").exists() && !escape.exists());
    }
}

/// Defect 3: a path that goes into a Slurm job script cannot inject a shell line (a newline is
/// refused), and every path written or printed is quoted: the printed `sbatch` lines, pasted into
/// a shell, run nothing but `sbatch`.
#[test]
fn slurm_scripts_cannot_be_injected_through_paths() {
    let dir = tempfile::tempdir().expect("tempdir");
    let t = dir.path();
    let inj = t.join("INJ");
    let nl = format!("{}/nl\ntouch {}\n#", t.display(), inj.display());
    let o = common::relockit()
        .current_dir(common::repo())
        .args(["slurm", "paper", "--dry-run", "--out", &nl])
        .output()
        .expect("slurm");
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("--out") && e.contains("control"),
        "{e}"
    );
    assert!(!inj.exists());

    let odd = t.join("o ut$(touch INJ2)");
    let o = common::relockit()
        .current_dir(common::repo())
        .args(["slurm", "paper", "--dry-run", "--out"])
        .arg(&odd)
        .output()
        .expect("slurm");
    common::assert_ok(&o);
    let printed = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        printed.contains(&format!("#SBATCH --output=\"{}/slurm/logs/", odd.display())),
        "{printed}"
    );
    assert!(
        printed.contains("#SBATCH --array"),
        "the header is whole: {printed}"
    );
    // A stand-in `sbatch` that records its last argument.
    let bin = t.join("bin");
    std::fs::create_dir_all(&bin).expect("mkdir");
    let log = t.join("sbatch.log");
    let fake = bin.join("sbatch");
    std::fs::write(
        &fake,
        format!(
            "#!/bin/sh\nfor a; do last=$a; done\nprintf '%s\\n' \"$last\" >> '{}'\necho 1\n",
            log.display()
        ),
    )
    .expect("write");
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let lines: Vec<&str> = printed
        .lines()
        .filter(|l| l.contains("=$(sbatch "))
        .collect();
    assert!(lines.len() >= 5, "{printed}");
    for line in &lines {
        let o = std::process::Command::new("sh")
            .arg("-c")
            .arg(line)
            .current_dir(t)
            .env("PATH", format!("{}:/usr/bin:/bin", bin.display()))
            .output()
            .expect("sh");
        assert!(o.status.success(), "{line}: {}", stderr(&o));
    }
    assert!(
        !t.join("INJ2").exists(),
        "a printed line ran the path's command"
    );
    let submitted = std::fs::read_to_string(&log).expect("sbatch log");
    for s in submitted.lines() {
        assert!(
            s.starts_with(&odd.display().to_string()) && s.ends_with(".sh"),
            "{s}"
        );
    }
}

/// Defect 4: a route or weather name holding the separator of sequence names (`ROUTE__WEATHER`)
/// is refused: route `east` in weather `wet__wet` and route `east__wet` in weather `wet` would
/// both be `east__wet__wet`.
#[test]
fn names_that_could_make_two_drives_one_sequence_are_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (from, to, needle) in [
        (
            "name = \"r\"",
            "name = \"east__wet\"",
            "route name \"east__wet\" holds \"__\"",
        ),
        (
            "weathers = [\"clear_noon\"]",
            "weathers = [\"wet__wet\"]",
            "weather name \"wet__wet\" holds \"__\"",
        ),
    ] {
        let sub = dir.path().join(format!("s{}", needle.len()));
        let scene = common::write_scene(&sub, &tiny().replacen(from, to, 1));
        let o = common::generate(&scene, &sub.join("out"), &[]);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(needle), "{e}");
        assert!(!sub.join("out").exists());
    }
}

/// Defect 6: two different scenes started at the same moment into one empty folder: exactly one
/// claims it, the other is refused (before the claim was atomic both could pass the check and
/// write a folder of mixed images). Raced four times, lidar only to keep it short.
#[test]
fn two_runs_started_together_cannot_both_claim_a_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = common::write_scene(&dir.path().join("a"), &tiny());
    let b = common::write_scene(
        &dir.path().join("b"),
        &tiny().replacen("seed = 3", "seed = 4", 1),
    );
    for round in 0..4 {
        let out = dir.path().join(format!("out{round}"));
        // Different shards, so that the shard lock does not serialise them (as in the report).
        let start = |scene: &Path, shard: &str| {
            common::relockit()
                .arg("generate-benchmark")
                .arg(scene)
                .arg("--out")
                .arg(&out)
                .args(["--lidar-only", "--no-progress", "--shard", shard])
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .expect("spawn")
        };
        let (pa, pb) = (start(&a, "0/2"), start(&b, "1/2"));
        let (oa, ob) = (
            pa.wait_with_output().expect("wait"),
            pb.wait_with_output().expect("wait"),
        );
        let ok = [oa.status.success(), ob.status.success()];
        assert_eq!(
            ok.iter().filter(|&&x| x).count(),
            1,
            "round {round}: exactly one run claims the folder\n{}\n{}",
            stderr(&oa),
            stderr(&ob)
        );
        let loser = if ok[0] { &ob } else { &oa };
        let e = stderr(loser);
        assert!(e.contains("different dataset"), "{e}");
    }
}

/// Defect 12 and the 1x1 image: `keypoints` refuses an image past the size limits from its
/// header (the reader `features` and the tracker share), before anything is allocated for its
/// pixels, with the limit in the message.
#[test]
fn images_past_the_size_limits_are_refused_from_their_header() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (w, h) in [(100_000u32, 1u32), (32, 300_000), (1, 1), (12_000, 12_000)] {
        let p = dir.path().join(format!("{w}x{h}.png"));
        let f = std::io::BufWriter::new(std::fs::File::create(&p).expect("create"));
        let enc = image::codecs::png::PngEncoder::new_with_quality(
            f,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::NoFilter,
        );
        let pixels = vec![0u8; 3 * w as usize * h as usize];
        image::ImageEncoder::write_image(enc, &pixels, w, h, image::ExtendedColorType::Rgb8)
            .expect("encode");
        let o = common::relockit()
            .arg("keypoints")
            .arg(&p)
            .arg("--out")
            .arg(dir.path().join("out"))
            .output()
            .expect("keypoints");
        let e = stderr(&o);
        assert!(
            !o.status.success() && e.contains(&format!("image is {w}x{h}")),
            "{w}x{h}: {e}"
        );
        assert!(
            !e.contains("memory allocation") && !e.contains("panicked"),
            "{e}"
        );
        assert!(!dir.path().join("out").exists(), "nothing written");
    }
}

/// Small gaps: `--every 0` and `--limit 0` are refused instead of silently becoming something
/// else, and a method's level that does not fit is named with its flag.
#[test]
fn zero_strides_and_oversized_levels_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    for (args, needle) in [
        (vec!["--every", "0"], "--every"),
        (vec!["--limit", "0"], "--limit"),
        (vec!["--method", "gray@99999999999999999999"], "--method"),
    ] {
        let o = common::relockit()
            .arg("evaluate")
            .arg(dir.path().join("bench"))
            .args(&args)
            .output()
            .expect("evaluate");
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(needle), "{args:?}: {e}");
    }
}
