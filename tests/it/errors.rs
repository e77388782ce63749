//! Failures are clear and leave the output consistent: a dying Mitsuba worker, a missing scene file,
//! a scene file with a typo.

use crate::common;

use std::os::unix::fs::PermissionsExt;

#[test]
fn worker_crash_is_a_clear_error_and_writes_no_image() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(
        dir.path(),
        &common::tiny_scene("weathers = [\"clear_noon\"]", 32, 32, 2, 1.0),
    );
    // A stand-in interpreter that starts like the worker, then dies when asked to load the scene.
    let fake = dir.path().join("fake-python");
    std::fs::write(
        &fake,
        "#!/bin/sh\necho '{\"ok\": true, \"ready\": true, \"mitsuba\": \"3.9.1\", \"drjit\": \"1.5.0\", \"variant\": \"scalar_rgb\"}'\nread line\necho 'segfault in the renderer' >&2\nexit 139\n",
    )
    .expect("write");
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    let out_dir = dir.path().join("out");
    let out = common::relockit()
        .arg("generate-benchmark")
        .arg(&scene)
        .arg("--out")
        .arg(&out_dir)
        .arg("--no-progress")
        .env("RELOCKIT_PYTHON", &fake)
        .env("RELOCKIT_MITSUBA_VARIANT", "scalar_rgb")
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("worker died while loading the scene"), "{err}");
    assert!(err.contains("re-run the same command"), "{err}");
    assert!(
        err.contains("segfault in the renderer"),
        "the worker log tail is shown: {err}"
    );
    let rgb = common::dataset_files(&out_dir)
        .keys()
        .filter(|k| k.contains("/rgb/"))
        .count();
    assert_eq!(rgb, 0);
}

#[test]
fn missing_and_mistyped_scene_files_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = common::relockit()
        .args(["generate-benchmark", "/no/such/scene.toml", "--out"])
        .arg(dir.path().join("o"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/scene.toml"));

    let body = common::tiny_scene("weathers = [\"clear_noon\"]", 32, 32, 2, 1.0)
        .replace("spp = 2", "sp = 2");
    let scene = common::write_scene(dir.path(), &body);
    let out = common::generate(&scene, &dir.path().join("o"), &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("scene.toml") && err.contains("unknown field `sp`"),
        "{err}"
    );
    assert!(
        !dir.path().join("o").join("benchmark.json").exists(),
        "nothing written for a bad scene"
    );
}
