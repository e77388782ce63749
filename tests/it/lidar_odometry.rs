//! Lidar odometry (KISS-ICP style) on a generated drive of a few hundred metres with exact ground
//! truth: the drift stays within a bound, a scan with almost no points does not make it diverge,
//! and `relockit lidar-odometry` writes a TUM trajectory with one pose per scan.

use crate::common;

use nalgebra::{Isometry3, Vector3};
use relockit_align::odometry::{LidarOdometry, OdometryConfig, drift};
use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::read_tum;

/// A loop around a block of a small town (~300 m), lidar only (`--max-images 0`).
const SCENE: &str = r#"name = "drive"
seed = 5
weathers = ["clear_noon"]

[town]
blocks = [3, 2]
block_size_m = [50.0, 50.0]

[render]
width = 32
height = 32
spp = 1

[motion]
max_frames = 2000

[[routes]]
name = "loop"
split = "test"
waypoints = [[0, 0], [3, 0], [3, 2], [0, 2]]
"#;

fn scans(ds: &Dataset, seq: &str) -> Vec<Vec<Vector3<f64>>> {
    let n = std::fs::read_dir(ds.layout.lidar_dir(seq, "spinning"))
        .expect("ls")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".ply"))
        .count();
    (0..n)
        .map(|k| {
            read_ply_cloud(&ds.layout.lidar_scan(seq, "spinning", k))
                .expect("scan")
                .points
                .iter()
                .map(|p| Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
                .collect()
        })
        .collect()
}

fn run(scans: &[Vec<Vector3<f64>>], vehicle_from_lidar: &Isometry3<f64>) -> Vec<Isometry3<f64>> {
    let mut odo = LidarOdometry::new(OdometryConfig::default());
    for s in scans {
        odo.register(s, None);
    }
    odo.poses()
        .iter()
        .map(|p| vehicle_from_lidar * p * vehicle_from_lidar.inverse())
        .collect()
}

#[test]
fn lidar_odometry_drift_stays_bounded_on_a_generated_drive() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), SCENE);
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &["--max-images", "0"]));
    let ds = Dataset::open(&bench).expect("dataset");
    let seq = ds.manifest.sequences[0].name.clone();
    let lidar = relockit_align::accumulate::sequence_lidar(&ds, &seq, "spinning")
        .expect("spinning lidar")
        .vehicle_from_lidar;
    let truth: Vec<Isometry3<f64>> = read_tum(&ds.layout.lidar_gt_poses(&seq, "spinning"))
        .expect("truth")
        .into_iter()
        .map(|s| s.pose)
        .collect();
    let mut all = scans(&ds, &seq);
    assert_eq!(all.len(), truth.len());

    let est = run(&all, &lidar);
    let d = drift(&est, &truth, 10).expect("drift");
    eprintln!("drift {d:?}");
    assert!(
        d.trajectory_m > 200.0,
        "a drive of a few hundred metres: {d:?}"
    );
    assert!(
        d.translation_percent < DRIFT_BOUND_PERCENT,
        "drift {:.2} % over {:.0} m",
        d.translation_percent,
        d.trajectory_m
    );

    // A scan with almost no points (an occluded or dropped sweep) keeps the motion model's
    // prediction instead of diverging.
    let k = all.len() / 3;
    all[k].truncate(5);
    let est2 = run(&all, &lidar);
    let d2 = drift(&est2, &truth, 10).expect("drift");
    eprintln!("with a 5-point scan: {d2:?}");
    assert!(
        d2.translation_percent < DRIFT_BOUND_PERCENT,
        "drift {:.2} % after a 5-point scan",
        d2.translation_percent
    );
    let jump = (est2[k].translation.vector - est2[k - 1].translation.vector).norm();
    let true_jump = (truth[k].translation.vector - truth[k - 1].translation.vector).norm();
    assert!(
        (jump - true_jump).abs() < 0.5,
        "step at the empty scan {jump} m vs {true_jump} m"
    );

    // The CLI: a TUM line per scan and the drift printed.
    let out = common::relockit()
        .arg("lidar-odometry")
        .arg(&bench)
        .args(["--sequence", &seq, "--no-progress"])
        .output()
        .expect("run");
    common::assert_ok(&out);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("ms per scan") && stdout.contains("drift"),
        "{stdout}"
    );
    let traj = read_tum(&bench.join("lidar_odometry").join(format!("{seq}.txt"))).expect("tum");
    assert_eq!(traj.len(), truth.len());

    // A sequence that does not exist and a 2D lidar are refused with a message.
    for (args, needle) in [
        (vec!["--sequence", "nope"], "no sequence"),
        (
            vec!["--sequence", seq.as_str(), "--lidar", "pushbroom"],
            "3D scans",
        ),
    ] {
        let out = common::relockit()
            .arg("lidar-odometry")
            .arg(&bench)
            .args(&args)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(needle), "{err}");
    }
}

/// The drift bound of the test, percent of distance travelled (measured on this drive: 1.95 %,
/// against 2.14 % for the PyPI kiss-icp 1.3.0 on the same scans with the same settings).
const DRIFT_BOUND_PERCENT: f64 = 3.0;
