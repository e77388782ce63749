//! `relockit train` and `relockit features` end to end on a tiny generated and aligned benchmark:
//! the loss falls on the real data path, a killed run resumes to the same weights, and bad input
//! (another config, corrupt weights, correspondences outside the image, an empty split) fails
//! with an error naming what to fix.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

/// A tiny benchmark with a train, a val and a test route, two weathers, aligned with `--all`.
fn fixture() -> &'static Path {
    static DIR: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    &DIR.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tempdir");
        let body = common::tiny_scene("weathers = [\"clear_noon\", \"soft_rain_noon\"]", 48, 40, 2, 6.0);
        let body = format!(
            "{body}\n[[routes]]\nname = \"t\"\nsplit = \"train\"\nwaypoints = [[0, 0], [0, 1]]\nstart_m = 12.0\nlength_m = 20.0\n\
             \n[[routes]]\nname = \"v\"\nsplit = \"val\"\nwaypoints = [[2, 0], [2, 1]]\nstart_m = 12.0\nlength_m = 10.0\n"
        );
        let scene = common::write_scene(dir.path(), &body);
        let bench = dir.path().join("bench");
        common::assert_ok(&common::generate(&scene, &bench, &[]));
        let out = common::relockit()
            .arg("align-sequences")
            .arg(&bench)
            .arg("--all")
            .output()
            .expect("align");
        common::assert_ok(&out);
        (dir, bench)
    })
    .1
}

/// A small model and short schedule for the tests.
const SMALL: &str = r#"
[model]
widths = [8, 16, 16]
feature_dim = 8

[loss]
gn_start_radius = [2.0, 2.0, 2.0]

[data]
batch_pairs = 2
positives = 128
negatives = 128
val_pairs = 4

[optim]
lr = 3e-3
warmup_steps = 0
schedule = "constant"

[run]
steps = 8
checkpoint_every = 2
"#;

fn write_config(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("config");
    p
}

fn train(bench: &Path, out: &Path, config: &Path, extra: &[&str]) -> Output {
    common::relockit()
        .arg("train")
        .arg(bench)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(config)
        .arg("--no-progress")
        .args(extra)
        .output()
        .expect("train")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Total loss per step from `metrics.csv`.
fn losses(run: &Path) -> Vec<f64> {
    relockit_core::outputs::training::read_metrics_before(run, usize::MAX)
        .expect("metrics.csv")
        .iter()
        .map(|r| r.total)
        .collect()
}

#[test]
fn a_few_steps_reduce_the_loss_and_features_are_written() {
    let bench = fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = write_config(dir.path(), "small.toml", SMALL);
    let run = dir.path().join("run");
    let out = train(bench, &run, &cfg, &["--steps", "40"]);
    common::assert_ok(&out);
    let l = losses(&run);
    assert_eq!(l.len(), 40);
    let first: f64 = l[..5].iter().sum::<f64>() / 5.0;
    let last: f64 = l[35..].iter().sum::<f64>() / 5.0;
    assert!(
        last < 0.8 * first,
        "loss did not fall: first 5 steps {first:.4}, last 5 {last:.4}"
    );
    // Validation rows at every checkpoint, a best checkpoint, a valid recording.
    let val = std::fs::read_to_string(run.join("validation.csv")).expect("validation.csv");
    assert_eq!(val.lines().count(), 1 + 20);
    assert!(run.join("best/model.bpk").is_file());
    common::rrd_verify(&run.join("recording.rrd"));

    // Defect 10 of the reliability round: weights damaged in place after they were written
    // (400 bytes set to 0xFF) are refused by their checksum, not loaded.
    let damaged = dir.path().join("damaged");
    copy_tree(&run.join("best"), &damaged);
    let mut bytes = std::fs::read(damaged.join("model.bpk")).expect("read");
    let (at, n) = (bytes.len() / 2, 400.min(bytes.len() / 4));
    for b in &mut bytes[at..at + n] {
        *b = 0xFF;
    }
    std::fs::write(damaged.join("model.bpk"), bytes).expect("write");
    let out = common::relockit()
        .arg("features")
        .arg(&damaged)
        .arg(bench.join("sequences/v__clear_noon/front/rgb/000000.png"))
        .arg("--out")
        .arg(dir.path().join("damaged-features"))
        .output()
        .expect("features");
    let e = stderr(&out);
    assert!(
        !out.status.success() && e.contains("checksum") && e.contains("model.bpk"),
        "{e}"
    );

    // `features` on a benchmark image: numpy-shaped pyramid and a PCA picture.
    let img = bench.join("sequences/v__clear_noon/front/rgb/000000.png");
    let fdir = dir.path().join("features");
    let out = common::relockit()
        .arg("features")
        .arg(run.join("best"))
        .arg(&img)
        .arg("--out")
        .arg(&fdir)
        .output()
        .expect("features");
    common::assert_ok(&out);
    for (l, (h, w)) in [(40, 48), (20, 24), (10, 12)].iter().enumerate() {
        let (shape, values) =
            relockit_core::npy::read_npy_f32_array(&fdir.join(format!("level_{l}.npy")))
                .expect("npy");
        assert_eq!(shape, vec![*h, *w, 8]);
        assert!(values.iter().all(|v| v.is_finite()));
    }
    let pca = image::open(fdir.join("pca.png")).expect("pca.png");
    assert_eq!((pca.width(), pca.height()), (96, 40));

    // Every level's feature scale is stored with the checkpoint, and the tracker tracks every
    // level the network was trained on (3; DSO's rule gives 1 level for 48x40 images) with each
    // level's own thresholds, which the evaluation records with its rows.
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.join("best/feature_stats.json")).expect("feature_stats"),
    )
    .expect("json");
    let scales: Vec<f64> = stats["levels"]
        .as_array()
        .expect("levels")
        .iter()
        .map(|l| l["scale"].as_f64().expect("scale"))
        .collect();
    assert_eq!(scales.len(), 3, "{stats}");
    assert!(scales.iter().all(|s| *s > 0.0), "{scales:?}");
    let eval = dir.path().join("eval");
    let o = common::relockit()
        .arg("evaluate")
        .arg(bench)
        .args(["--split", "val", "--limit", "3", "--out"])
        .arg(&eval)
        .arg("--method")
        .arg(format!("features:{}", run.join("best").display()))
        .output()
        .expect("evaluate");
    common::assert_ok(&o);
    let s = relockit_core::outputs::evaluation::read_summary(&eval).expect("summary");
    assert_eq!(s.levels_tracked.get("features-run"), Some(&3), "{s:?}");
    let inputs = relockit_core::outputs::evaluation::read_inputs(&eval, "features-run")
        .expect("inputs.json");
    let gray = relockit_track::direct::TrackConfig::default().gray_thresholds();
    assert_eq!(inputs.thresholds.len(), 3);
    for ((huber, cutoff), scale) in inputs.thresholds.iter().zip(&scales) {
        assert!((huber - gray.huber * scale).abs() < 1e-9 * huber.max(1.0));
        assert!((cutoff - gray.cutoff * scale).abs() < 1e-9 * cutoff.max(1.0));
    }
}

/// Early stopping in the real trainer, with a scripted score per checkpoint: the run stops once
/// `patience` checkpoints in a row have not beaten the best, `early_stop.json` says where and
/// why, its weights at that step are an uninterrupted run's, and running it again trains nothing
/// (the earlier checkpoints are scored again, as a resumed run's).
#[test]
fn early_stopping_ends_a_run_after_patience_checkpoints_without_a_better_score() {
    use relockit_train::training::{EarlyStop, TrainOptions};
    let bench = fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = relockit_train::TrainConfig::from_toml(SMALL, "small").expect("config");
    cfg.run.steps = 12;
    let scores = [
        (2, 0.1),
        (4, 0.3),
        (6, 0.2),
        (8, 0.25),
        (10, 0.9),
        (12, 0.9),
    ];
    let calls = std::sync::Mutex::new(Vec::new());
    let score = |step: usize, ck: &Path| -> relockit_train::Result<f64> {
        assert!(
            ck.join("model.bpk").is_file(),
            "{} is no checkpoint",
            ck.display()
        );
        calls.lock().expect("lock").push(step);
        Ok(scores
            .iter()
            .find(|s| s.0 == step)
            .expect("a checkpoint step")
            .1)
    };
    let say = |m: &str| eprintln!("{m}");
    fn options<'a>(
        bench: &Path,
        out: &Path,
        config: &relockit_train::TrainConfig,
        say: &'a dyn Fn(&str),
        early_stop: Option<EarlyStop<'a>>,
    ) -> TrainOptions<'a> {
        TrainOptions {
            benchmark: bench.to_path_buf(),
            alignment: bench.join("alignment"),
            out: out.to_path_buf(),
            config: config.clone(),
            resume: true,
            device: relockit_train::device("cpu").expect("cpu"),
            record: false,
            progress: false,
            say,
            early_stop,
        }
    }
    let opts = |out: &Path, early| options(bench, out, &cfg, &say, early);
    let early = || EarlyStop {
        patience: 2,
        score: &score,
    };
    let run = dir.path().join("stopped");
    let s = relockit_train::training::train(&opts(&run, Some(early()))).expect("train");
    // The best score is step 4's; steps 6 and 8 did not beat it.
    assert_eq!(s.steps, 8);
    assert_eq!(*calls.lock().expect("lock"), vec![2, 4, 6, 8]);
    let record: relockit_train::training::EarlyStopRecord =
        serde_json::from_slice(&std::fs::read(run.join("early_stop.json")).expect("read"))
            .expect("early_stop.json");
    assert_eq!(record.stopped_at, Some(8));
    assert_eq!(record.best_step, Some(4));
    assert_eq!(record.scores.len(), 4);
    let steps: Vec<usize> = relockit_train::checkpoint::list(&run)
        .into_iter()
        .map(|c| c.0)
        .collect();
    assert_eq!(steps, vec![2, 4, 6, 8]);
    assert_eq!(losses(&run).len(), 8);
    // The same steps of a run without early stopping give the same weights.
    let whole = dir.path().join("whole");
    let w = relockit_train::training::train(&opts(&whole, None)).expect("train");
    assert_eq!(w.steps, 12);
    // Compared as weights: the .bpk files also hold random parameter ids.
    let dev = relockit_train::device("cpu").expect("cpu");
    let weights = |r: &Path| {
        relockit_train::checkpoint::weights(&relockit_train::checkpoint::step_dir(r, 8), &dev)
            .expect("weights")
    };
    assert!(
        weights(&run) == weights(&whole),
        "the stopped run's weights differ"
    );
    assert_eq!(losses(&run), losses(&whole)[..8]);
    // Again: the earlier checkpoints are scored again, and nothing more is trained.
    calls.lock().expect("lock").clear();
    let again = relockit_train::training::train(&opts(&run, Some(early()))).expect("train");
    assert_eq!(again.steps, 8);
    assert_eq!(*calls.lock().expect("lock"), vec![2, 4, 6, 8]);
    assert_eq!(relockit_train::checkpoint::list(&run).len(), 4);
}

#[test]
fn resume_after_a_kill_gives_the_weights_of_an_uninterrupted_run() {
    let bench = fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = write_config(dir.path(), "small.toml", SMALL);
    let whole = dir.path().join("whole");
    common::assert_ok(&train(bench, &whole, &cfg, &["--no-recording"]));

    // Kill a second run once its step-4 checkpoint exists.
    let cut = dir.path().join("cut");
    let mut child = common::relockit()
        .arg("train")
        .arg(bench)
        .arg("--out")
        .arg(&cut)
        .arg("--config")
        .arg(&cfg)
        .args(["--no-progress", "--no-recording"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("spawn");
    let ck4 = cut.join("checkpoints/step-000004/state.json");
    let t0 = std::time::Instant::now();
    while !ck4.exists() && t0.elapsed().as_secs() < 300 {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    child.kill().expect("kill");
    let _ = child.wait();
    assert!(ck4.exists(), "no step-4 checkpoint");
    // Whatever the run got past step 4 before the kill is removed, as if it had died right there.
    for (step, p) in relockit_train::checkpoint::list(&cut) {
        if step > 4 {
            std::fs::remove_dir_all(p).expect("rm");
        }
    }
    // Without --resume the folder is refused; with it the run continues from step 4.
    let refused = train(bench, &cut, &cfg, &["--no-recording"]);
    assert!(!refused.status.success());
    assert!(
        stderr(&refused).contains("--resume"),
        "{}",
        stderr(&refused)
    );
    let resumed = train(bench, &cut, &cfg, &["--no-recording", "--resume"]);
    common::assert_ok(&resumed);
    assert!(
        stderr(&resumed).contains("resuming from step 4"),
        "{}",
        stderr(&resumed)
    );
    // Compared as weights: the .bpk files also hold random parameter ids.
    let dev = burn::tensor::Device::flex();
    let weights = |run: &Path| {
        relockit_train::checkpoint::weights(&run.join("checkpoints/step-000008"), &dev)
            .expect("weights")
    };
    let (a, b) = (weights(&whole), weights(&cut));
    assert!(a.len() > 1000);
    assert!(
        a == b,
        "the resumed run's weights differ from the uninterrupted run's"
    );
    assert_eq!(losses(&whole), losses(&cut));

    // Resuming with another config is refused, naming the run's config.json.
    let other = write_config(
        dir.path(),
        "other.toml",
        &SMALL.replace("feature_dim = 8", "feature_dim = 4"),
    );
    let out = train(bench, &cut, &other, &["--no-recording", "--resume"]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("config.json") && stderr(&out).contains("another training config"),
        "{}",
        stderr(&out)
    );

    // A checkpoint whose weights are of another model, or truncated, is named.
    let small = dir.path().join("small4");
    common::assert_ok(&train(
        bench,
        &small,
        &other,
        &["--no-recording", "--steps", "2"],
    ));
    let victim = cut.join("checkpoints/step-000002");
    // The other model's weights with their own checksums: a whole checkpoint of another model.
    for f in ["model.bpk", relockit_train::checkpoint::CHECKSUMS] {
        std::fs::copy(
            small.join("checkpoints/step-000002").join(f),
            victim.join(f),
        )
        .expect("copy");
    }
    let feat = |ck: &Path| {
        common::relockit()
            .arg("features")
            .arg(ck)
            .arg(bench.join("sequences/v__clear_noon/front/rgb/000000.png"))
            .arg("--out")
            .arg(dir.path().join("f"))
            .output()
            .expect("features")
    };
    let out = feat(&victim);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("model.bpk") && stderr(&out).contains("do not fit"),
        "{}",
        stderr(&out)
    );
    let bytes = std::fs::read(cut.join("checkpoints/step-000006/model.bpk")).expect("read");
    std::fs::write(
        cut.join("checkpoints/step-000006/model.bpk"),
        &bytes[..bytes.len() / 2],
    )
    .expect("truncate");
    let out = feat(&cut.join("checkpoints/step-000006"));
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("step-000006/model.bpk"),
        "{}",
        stderr(&out)
    );
    // Not a checkpoint folder at all.
    let out = feat(dir.path());
    assert!(stderr(&out).contains("config.json"), "{}", stderr(&out));
}

/// Copies the alignment folder of the fixture into `to`.
fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).expect("mkdir");
    for e in std::fs::read_dir(from).expect("read_dir") {
        let e = e.expect("entry");
        let p = to.join(e.file_name());
        if e.path().is_dir() {
            copy_tree(&e.path(), &p);
        } else {
            std::fs::copy(e.path(), p).expect("copy");
        }
    }
}

#[test]
fn bad_data_is_named() {
    let bench = fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let cfg = write_config(dir.path(), "small.toml", SMALL);

    // Correspondences outside the image.
    let align = dir.path().join("alignment");
    copy_tree(&bench.join("alignment"), &align);
    let vdir = std::fs::read_dir(&align)
        .expect("read_dir")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("v__"))
        })
        .expect("val alignment");
    // Every correspondence's query pixel moved out of the image (the files' shapes kept, so the
    // alignment itself is complete).
    for row in relockit_core::outputs::alignment::read_index(&vdir).expect("index") {
        let file = row.path_in(&vdir).expect("inside");
        let rows: Vec<[f32; 4]> = relockit_core::npy::read_npy_f32::<4>(&file)
            .expect("read")
            .into_iter()
            .map(|r| [r[0], r[1], 300.0, r[3]])
            .collect();
        relockit_core::npy::write_npy_f32(&file, &rows).expect("write");
    }
    let out = train(
        bench,
        &dir.path().join("r1"),
        &cfg,
        &[
            "--no-recording",
            "--alignment",
            align.to_str().expect("utf-8 path"),
        ],
    );
    assert!(!out.status.success());
    let e = stderr(&out);
    assert!(
        e.contains("outside the 48x40 images") && e.contains(".npy"),
        "{e}"
    );

    // An alignment folder with nothing in it (each missing sequence pair named), and a split the
    // benchmark lacks.
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).expect("mkdir");
    let out = common::relockit()
        .args(["train", "--no-progress", "--config"])
        .arg(&cfg)
        .arg(bench)
        .arg("--alignment")
        .arg(&empty)
        .arg("--out")
        .arg(dir.path().join("r2"))
        .output()
        .expect("train");
    let e = stderr(&out);
    assert!(
        !out.status.success()
            && e.contains("t__clear_noon__t__soft_rain_noon is missing")
            && e.contains("align-sequences"),
        "{e}"
    );
    let nosplit = write_config(
        dir.path(),
        "nosplit.toml",
        &format!("{SMALL}val_split = \"validation\"\n"),
    );
    let out = train(bench, &dir.path().join("r3"), &nosplit, &[]);
    let e = stderr(&out);
    assert!(
        !out.status.success() && e.contains("no split 'validation'"),
        "{e}"
    );
    // Defect 9 of the reliability round: an alignment with a sequence pair's index removed is
    // refused with the pair named, not trained on in part.
    let partial = dir.path().join("partial");
    copy_tree(&bench.join("alignment"), &partial);
    let tdir = std::fs::read_dir(&partial)
        .expect("read_dir")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("t__"))
        })
        .expect("train alignment");
    std::fs::remove_file(relockit_core::outputs::alignment::index_path(&tdir))
        .expect("remove index.csv");
    let out = train(
        bench,
        &dir.path().join("r5"),
        &cfg,
        &[
            "--no-recording",
            "--alignment",
            partial.to_str().expect("utf-8 path"),
        ],
    );
    let e = stderr(&out);
    let name = tdir
        .file_name()
        .expect("name")
        .to_string_lossy()
        .to_string();
    assert!(
        !out.status.success() && e.contains("is incomplete") && e.contains(&name),
        "{e}"
    );
    // A typo in the config file.
    let typo = write_config(dir.path(), "typo.toml", "[model]\nwidth = [8]\n");
    let out = train(bench, &dir.path().join("r4"), &typo, &[]);
    let e = stderr(&out);
    assert!(
        !out.status.success() && e.contains("typo.toml") && e.contains("width"),
        "{e}"
    );
}

/// A sequence pair the alignment refuses entirely (here: every frame pair above a sigma limit no
/// alignment can meet) is a complete alignment with no correspondence; training runs on what
/// aligned (the routes' own intra-sequence pairs) and says how many inter pairs it has.
#[test]
fn a_sequence_pair_refused_entirely_is_trained_around() {
    let bench = fixture();
    let dir = tempfile::tempdir().expect("tempdir");
    let strict = write_config(
        dir.path(),
        "strict.toml",
        "[refine]\nmax_sigma_m = 0.000001\n",
    );
    let align = dir.path().join("alignment");
    let out = common::relockit()
        .arg("align-sequences")
        .arg(bench)
        .args(["--all", "--config"])
        .arg(&strict)
        .arg("--out")
        .arg(&align)
        .output()
        .expect("align");
    common::assert_ok(&out);
    let rows = relockit_core::outputs::alignment::read_poses(
        &align.join("t__clear_noon__t__soft_rain_noon"),
    )
    .expect("poses.csv");
    assert!(
        !rows.is_empty()
            && rows.iter().all(
                |r| r.path == relockit_core::outputs::alignment::AlignPath::Failed
                    && r.refused_as_uncertain()
            ),
        "every camera pair refused for its sigma"
    );
    let cfg = write_config(dir.path(), "small.toml", SMALL);
    let out = train(
        bench,
        &dir.path().join("run"),
        &cfg,
        &[
            "--no-recording",
            "--alignment",
            align.to_str().expect("utf-8 path"),
        ],
    );
    let e = format!("{}{}", String::from_utf8_lossy(&out.stdout), stderr(&out));
    assert!(out.status.success(), "{e}");
    assert!(e.contains("(0 inter, "), "{e}");
    assert!(!losses(&dir.path().join("run")).is_empty(), "it trained");
}
