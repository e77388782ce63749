//! Scene files: bad input fails with the file and the problem named; good input is deterministic.

use std::path::Path;

use relockit_gen::config::load_scene;
use relockit_gen::plan::build_plan;

const GOOD: &str = r#"
name = "t"
seed = 1
weathers = ["w"]
[weather_defs.w]
description = "inline"
[town]
blocks = [2, 1]
block_size_m = [44.0, 44.0]
building_depth_m = [6.0, 10.0]
facade_textures = 2
texture_px_per_m = 8.0
[[routes]]
name = "r"
split = "train"
waypoints = [[1, 0], [1, 1]]
"#;

fn write(dir: &Path, body: &str) -> std::path::PathBuf {
    let p = dir.join("scene.toml");
    std::fs::write(&p, body).expect("write");
    p
}

fn error_of(body: &str) -> String {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = write(dir.path(), body);
    match load_scene(&p) {
        Ok(_) => panic!("scene was accepted:\n{body}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn good_scene_loads_and_plans_deterministically() {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = write(dir.path(), GOOD);
    let scene = load_scene(&p).expect("load");
    let a = build_plan(&scene, &[]).expect("plan");
    let b = build_plan(&scene, &[]).expect("plan");
    assert_eq!(a.town.groups.len(), b.town.groups.len());
    for (name, g) in &a.town.groups {
        assert_eq!(
            g.mesh, b.town.groups[name].mesh,
            "mesh {name} differs between two builds"
        );
    }
    assert_eq!(a.town.textures, b.town.textures);
    assert_eq!(a.sequences[0].poses, b.sequences[0].poses);
    assert_eq!(a.rig.cameras.len(), 6, "the default rig has six cameras");
}

#[test]
fn unknown_key_names_file_and_key() {
    let e = error_of(&GOOD.replace("blocks = [2, 1]", "blocks = [2, 1]\nblcoks = [1, 1]"));
    assert!(e.contains("scene.toml") && e.contains("blcoks"), "{e}");
    let e = error_of(&GOOD.replace("seed = 1", "seed = 1\nsped = 3"));
    assert!(e.contains("sped"), "{e}");
}

#[test]
fn missing_texture_names_the_texture() {
    let e = error_of(&GOOD.replace(
        "facade_textures = 2",
        "facade_textures = 2\nextra_facade_textures = [\"brick_nope.png\"]",
    ));
    assert!(
        e.contains("scene.toml") && e.contains("brick_nope.png"),
        "{e}"
    );
}

#[test]
fn corrupt_texture_is_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    std::fs::write(dir.path().join("bad.png"), b"\x89PNG\r\n\x1a\nnot really").expect("write");
    let p = write(
        dir.path(),
        &GOOD.replace(
            "facade_textures = 2",
            "extra_facade_textures = [\"bad.png\"]",
        ),
    );
    let e = load_scene(&p).expect_err("corrupt png").to_string();
    assert!(e.contains("bad.png"), "{e}");
}

#[test]
fn invalid_values_are_explained() {
    let cases = [
        ("spp = 0", "[render]\nspp = 0", "render.spp"),
        ("rr_depth = 0", "[render]\nrr_depth = 0", "render.rr_depth"),
        (
            "unknown quality",
            "[render]\ndenoise_quality = \"best\"",
            "denoise_quality",
        ),
        ("negative width", "[render]\nwidth = -3", "width"),
        ("bad split", "", "split"),
        ("bad weather value", "", "wetness"),
        ("unknown weather", "", "unknown weather"),
        ("waypoints off-street", "", "not on one street"),
        ("nan fps", "", "fps"),
    ];
    for (what, extra, needle) in cases {
        let body = match what {
            "bad split" => GOOD.replace("split = \"train\"", "split = \"training\""),
            "bad weather value" => GOOD.replace(
                "description = \"inline\"",
                "description = \"inline\"\nwetness = 2.0",
            ),
            "unknown weather" => {
                GOOD.replace("weathers = [\"w\"]", "weathers = [\"w\", \"drizzle\"]")
            }
            "waypoints off-street" => GOOD.replace("[[1, 0], [1, 1]]", "[[0, 0], [1, 1]]"),
            "nan fps" => GOOD.replace("seed = 1", "seed = 1\nfps = nan"),
            _ => format!("{GOOD}\n{extra}"),
        };
        let e = error_of(&body);
        assert!(
            e.contains("scene.toml") && e.contains(needle),
            "{what}: {e}"
        );
    }
}

#[test]
fn missing_scene_file_is_named() {
    let e = load_scene(Path::new("/nonexistent/scene.toml"))
        .expect_err("missing")
        .to_string();
    assert!(e.contains("/nonexistent/scene.toml"), "{e}");
}

/// The smoke preset: sequences of one route in different weathers lie 0.5-2 m apart (nearest frames).
#[test]
fn smoke_preset_relocalization_distances() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/smoke.toml");
    let scene = load_scene(&p).expect("smoke");
    let plan = build_plan(&scene, &[]).expect("plan");
    let splits: std::collections::BTreeSet<_> = plan
        .sequences
        .iter()
        .map(|s| s.info.split.as_str())
        .collect();
    assert_eq!(splits.len(), 3, "train, val and test");
    let mut dists = Vec::new();
    for a in &plan.sequences {
        for b in plan
            .sequences
            .iter()
            .filter(|b| b.info.route == a.info.route && b.info.name != a.info.name)
        {
            for q in &b.poses {
                let d = a
                    .poses
                    .iter()
                    .map(|r| (r.translation.vector - q.translation.vector).norm())
                    .fold(f64::INFINITY, f64::min);
                dists.push(d);
            }
        }
    }
    dists.sort_by(f64::total_cmp);
    let median = dists[dists.len() / 2];
    assert!(
        (0.3..=2.0).contains(&median),
        "median nearest-frame distance {median:.2} m"
    );
    assert!(
        dists[dists.len() * 9 / 10] < 2.5,
        "90th percentile {:.2} m",
        dists[dists.len() * 9 / 10]
    );
}

#[test]
fn bad_sensor_settings_are_explained() {
    let lidar = "\n[[lidars]]\nname = \"l\"\nkind = \"spinning\"\nposition_m = [0.0, 0.0, 2.0]\nrate_hz = 10.0\nmax_range_m = -20.0\n";
    let e = error_of(&format!("{GOOD}{lidar}"));
    assert!(e.contains("scene.toml") && e.contains("max_range_m"), "{e}");
    let e = error_of(&format!("{GOOD}\n[odometry]\ntranslation_noise = -1.0\n"));
    assert!(e.contains("translation_noise"), "{e}");
    let e = error_of(&format!("{GOOD}\n[pairs]\nreference_weather = \"sunny\"\n"));
    assert!(e.contains("reference_weather"), "{e}");
    let e = error_of(&format!("{GOOD}{}", lidar.replace("spinning", "rotating")));
    assert!(e.contains("rotating"), "{e}");
}

/// Every numeric key of a scene file (taken from the resolved config, so a new key is covered
/// automatically) set to NaN, infinity, -1, 0 and 1e12: the scene is refused with a message naming
/// the key, or it plans in bounded time (town, trajectories, the lidars' beams and scan times)
/// without a panic. A case that hangs fails the test by its timeout; one that would abort on an
/// allocation aborts the test.
#[test]
fn every_numeric_scene_key_is_checked_or_bounded() {
    use relockit_core::config_file::{
        HOSTILE_NUMBERS, KeyStep, key_name, numeric_keys, with_number,
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let base = load_scene(&write(dir.path(), GOOD)).expect("the base scene loads");
    let doc = toml::Value::try_from(&base.config).expect("the config as TOML");
    let keys = numeric_keys(&doc);
    assert!(keys.len() > 80, "only {} numeric keys found", keys.len());
    let mut problems = Vec::new();
    for (k, path) in keys.iter().enumerate() {
        let name = key_name(path);
        let leaf = path
            .iter()
            .rev()
            .find_map(|s| match s {
                KeyStep::Key(k) => Some(k.clone()),
                KeyStep::Index(_) => None,
            })
            .unwrap_or_default();
        for v in HOSTILE_NUMBERS {
            let text = toml::to_string(&with_number(&doc, path, v)).expect("serialise");
            let case = dir.path().join(format!("case-{k}"));
            std::fs::create_dir_all(&case).expect("mkdir");
            let file = write(&case, &text);
            let (tx, rx) = std::sync::mpsc::channel();
            std::thread::spawn(move || {
                let outcome = std::panic::catch_unwind(|| match load_scene(&file) {
                    Err(e) => Err(e.to_string()),
                    Ok(scene) => {
                        let plan = build_plan(&scene, &[]).map_err(|e| e.to_string())?;
                        for l in &scene.config.lidars {
                            let _ = l.beam_directions();
                            for s in &plan.sequences {
                                let _ = relockit_gen::sensors::scan_times(s, l, scene.config.fps);
                            }
                        }
                        Ok(())
                    }
                });
                let _ = tx.send(outcome);
            });
            match rx.recv_timeout(std::time::Duration::from_secs(60)) {
                Err(_) => problems.push(format!("{name} = {v}: no answer in 60 s (a hang)")),
                Ok(Err(_)) => problems.push(format!("{name} = {v}: panicked")),
                Ok(Ok(Err(msg))) if !msg.contains(&leaf) => problems.push(format!(
                    "{name} = {v}: refused without naming {leaf}: {msg}"
                )),
                Ok(Ok(_)) => {}
            }
        }
    }
    assert!(
        problems.is_empty(),
        "{} of {} cases:\n{}",
        problems.len(),
        keys.len() * HOSTILE_NUMBERS.len(),
        problems.join("\n")
    );
}
