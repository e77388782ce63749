//! Helpers of the end-to-end tests: tiny scene files, running the real CLI (with the real Mitsuba
//! worker), and comparing output trees.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The repository root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A command running the `relockit` binary built for the tests.
/// Every file under `dir` (recursively) whose extension is `ext`, sorted.
pub fn files_with_extension(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d)
            .unwrap_or_else(|e| panic!("{}: {e}", d.display()))
            .flatten()
        {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == ext) {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

pub fn relockit() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_relockit"));
    c.current_dir(repo());
    c
}

/// Writes `scene.toml` with `body` into `dir`, next to a copy of the repository's weather presets.
pub fn write_scene(dir: &Path, body: &str) -> PathBuf {
    let wdir = dir.join("weather");
    std::fs::create_dir_all(&wdir).expect("mkdir weather");
    for entry in std::fs::read_dir(repo().join("scenes/weather")).expect("scenes/weather") {
        let entry = entry.expect("entry");
        std::fs::copy(entry.path(), wdir.join(entry.file_name())).expect("copy weather");
    }
    let path = dir.join("scene.toml");
    std::fs::write(&path, body).expect("write scene");
    path
}

/// A tiny town with one short route: a few images per weather and camera.
pub fn tiny_scene(extra_top: &str, width: u32, height: u32, spp: u32, length_m: f64) -> String {
    format!(
        r#"name = "tiny"
seed = 3
{extra_top}

[town]
blocks = [2, 1]
block_size_m = [44.0, 44.0]
building_depth_m = [6.0, 10.0]
facade_textures = 2
texture_px_per_m = 12.0

[render]
width = {width}
height = {height}
hfov_deg = 80.0
spp = {spp}

[[rig.cameras]]
name = "front"
position_m = [1.5, 0.0, 1.6]
pitch_deg = -5.0

[[rig.cameras]]
name = "left_up"
position_m = [0.5, 0.6, 1.7]
yaw_deg = 70.0
pitch_deg = 15.0
roll_deg = 10.0

[[routes]]
name = "r"
split = "test"
waypoints = [[1, 0], [1, 1]]
start_m = 12.0
length_m = {length_m}
"#
    )
}

/// Runs `relockit generate-benchmark SCENE --out OUT ARGS...` and returns its output.
pub fn generate(scene: &Path, out: &Path, args: &[&str]) -> Output {
    relockit()
        .arg("generate-benchmark")
        .arg(scene)
        .arg("--out")
        .arg(out)
        .arg("--no-progress")
        .args(args)
        .output()
        .expect("run relockit")
}

/// Panics with the command's output unless it succeeded.
pub fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "relockit failed ({}):\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Every file under `root` (relative path -> bytes), except `logs/` and Rerun recordings, which
/// hold timings and are not part of the byte-identical dataset.
pub fn dataset_files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).expect("read_dir") {
            let entry = entry.expect("entry");
            let p = entry.path();
            let rel = p
                .strip_prefix(root)
                .expect("prefix")
                .to_string_lossy()
                .into_owned();
            if p.is_dir() {
                if rel != "logs" {
                    walk(root, &p, out);
                }
            } else if !rel.ends_with(".rrd") {
                out.insert(rel, std::fs::read(&p).expect("read"));
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

/// Asserts two dataset trees hold the same files with the same bytes.
pub fn assert_same_tree(a: &Path, b: &Path) {
    let (fa, fb) = (dataset_files(a), dataset_files(b));
    let ka: Vec<_> = fa.keys().collect();
    let kb: Vec<_> = fb.keys().collect();
    assert_eq!(
        ka,
        kb,
        "different file lists in {} and {}",
        a.display(),
        b.display()
    );
    for (k, v) in &fa {
        assert!(
            v == &fb[k],
            "{k} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

/// The rerun CLI: `RELOCKIT_RERUN`, else `rerun` on the PATH.
pub fn rerun_cli() -> PathBuf {
    std::env::var_os("RELOCKIT_RERUN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("rerun"))
}

/// Runs `rerun rrd verify FILE` with its config folders in a temporary place.
pub fn rrd_verify(file: &Path) {
    let home = tempfile::tempdir().expect("tempdir");
    let out = Command::new(rerun_cli())
        .args(["rrd", "verify"])
        .arg(file)
        .env("XDG_CONFIG_HOME", home.path().join("config"))
        .env("XDG_DATA_HOME", home.path().join("data"))
        .env("XDG_CACHE_HOME", home.path().join("cache"))
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "cannot run the rerun CLI ({}): {e}; run scripts/test.sh, which installs rerun-sdk==0.36.3, or set RELOCKIT_RERUN",
                rerun_cli().display()
            )
        });
    assert!(
        out.status.success(),
        "rerun rrd verify {} failed:\n{}\n{}",
        file.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A parry3d ray caster over the scene meshes a benchmark exported (independent of Mitsuba).
pub fn scene_raycaster(ds: &relockit_core::dataset::Dataset) -> relockit_gen::raycast::Raycaster {
    let meshes: Vec<_> = ds
        .manifest
        .scene
        .meshes
        .values()
        .map(|rel| relockit_core::ply::read_ply_mesh(&ds.layout.root.join(rel)).expect("mesh"))
        .collect();
    relockit_gen::raycast::Raycaster::new(meshes.iter()).expect("bvh")
}

/// Writes sequence `seq` of a benchmark in the generic format (`scans/`, `timestamps.txt`,
/// `odometry.txt`, `vehicle_from_lidar.txt`) from its lidar `lidar`, as a user's own drive.
pub fn export_generic(ds: &relockit_core::dataset::Dataset, seq: &str, lidar: &str, g: &Path) {
    let info = relockit_align::accumulate::sequence_lidar(ds, seq, lidar).expect("lidar");
    std::fs::create_dir_all(g.join("scans")).expect("mkdir");
    for e in std::fs::read_dir(ds.layout.lidar_dir(seq, lidar))
        .expect("ls")
        .flatten()
    {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.ends_with(".ply") {
            std::fs::copy(e.path(), g.join("scans").join(&name)).expect("copy");
        }
    }
    std::fs::copy(
        ds.layout.lidar_timestamps(seq, lidar),
        g.join("timestamps.txt"),
    )
    .expect("copy");
    std::fs::copy(ds.layout.odometry(seq), g.join("odometry.txt")).expect("copy");
    let t = info.vehicle_from_lidar.translation.vector;
    let q = info.vehicle_from_lidar.rotation.coords;
    std::fs::write(
        g.join("vehicle_from_lidar.txt"),
        format!("{} {} {} {} {} {} {}\n", t.x, t.y, t.z, q.x, q.y, q.z, q.w),
    )
    .expect("write");
}

/// The `--init "tx ty tz yaw_deg"` of a rough first guess: `truth` moved by (0.3, -0.2) m and 2 deg.
pub fn rough_init(truth: &nalgebra::Isometry3<f64>) -> String {
    format!(
        "{} {} {} {}",
        truth.translation.x + 0.3,
        truth.translation.y - 0.2,
        truth.translation.z,
        truth.rotation.euler_angles().2.to_degrees() + 2.0
    )
}

/// Opens `rrd` in the real Rerun viewer headless (`relockit_core::viewer::screenshot_layouts`;
/// Mesa's software Vulkan renders, which `scripts/test.sh` installs) and checks every visible view
/// of `layout` in the screenshot, then the views of each hidden tab in the same layout with that
/// tab shown (sent to the viewer as a new blueprint): image views must show a picture, 3D views
/// and plots the colour of their data. With `RELOCKIT_SCREENSHOTS=DIR` the first screenshot is
/// also written, scaled to 960 px wide, to `DIR/view-<stage>.png` (the README's pictures).
pub fn check_in_viewer(
    rrd: &Path,
    layout: &relockit_core::viewer::Node,
    stage: &str,
    timeline: &str,
) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let png = tmp.path().join(format!("{stage}.png"));
    let variants: Vec<(relockit_core::viewer::Node, PathBuf)> = layout
        .tab_variants()
        .into_iter()
        .enumerate()
        .map(|(k, v)| (v, tmp.path().join(format!("{stage}-tab{}.png", k + 1))))
        .collect();
    let t0 = std::time::Instant::now();
    relockit_core::viewer::screenshot_layouts(&rerun_cli(), rrd, &png, timeline, &variants)
        .unwrap_or_else(|e| panic!("{stage}: {e}"));
    eprintln!(
        "{stage}: {} screenshots in {:.1} s",
        variants.len() + 1,
        t0.elapsed().as_secs_f64()
    );
    if let Some(dir) = std::env::var_os("RELOCKIT_SCREENSHOTS") {
        let dir = PathBuf::from(dir);
        std::fs::create_dir_all(&dir).expect("mkdir screenshots");
        let img = image::open(&png).expect("screenshot");
        let small = img.resize(960, 960, image::imageops::FilterType::Triangle);
        small
            .save(dir.join(format!("view-{stage}.png")))
            .expect("save screenshot");
    }
    let mut checks = Vec::new();
    for (shot, node, label) in std::iter::once((&png, layout, "layout".to_owned())).chain(
        variants
            .iter()
            .enumerate()
            .map(|(k, (v, p))| (p, v, format!("hidden tab {}", k + 1))),
    ) {
        for c in relockit_core::viewer::check_screenshot(shot, node).expect("check") {
            eprintln!(
                "{stage} ({label}): {}: {} ({})",
                c.name,
                if c.ok { "ok" } else { "EMPTY" },
                c.detail
            );
            checks.push((label.clone(), c));
        }
    }
    let failed: Vec<String> = checks
        .iter()
        .filter(|(_, c)| !c.ok)
        .map(|(l, c)| format!("  {l}: {}: {}", c.name, c.detail))
        .collect();
    let names: std::collections::BTreeSet<&str> =
        checks.iter().map(|(_, c)| c.name.as_str()).collect();
    let all: std::collections::BTreeSet<&str> =
        layout.all_views().iter().map(|v| v.name.as_str()).collect();
    assert!(
        failed.is_empty() && names == all,
        "{stage} ({}): views without their data in the viewer:\n{}\nviews never shown: {:?}",
        rrd.display(),
        failed.join("\n"),
        all.difference(&names).collect::<Vec<_>>()
    );
}
