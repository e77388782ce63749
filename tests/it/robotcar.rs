//! `relockit import robotcar`: a generated drive written in Oxford RobotCar's documented layout
//! (2D LMS `.bin` scans, `vo/vo.csv` relative poses of the stereo camera, the SDK's extrinsics,
//! Bayer GBRG centre images) and imported back round-trips poses, points and images; damaged
//! inputs are named; the imported sequences align with `align-sequences`.

use crate::common;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::read_tum;

const T0_US: i64 = 1_418_381_798_000_000;

fn import(drive: &std::path::Path, out: &std::path::Path) -> std::process::Output {
    common::relockit()
        .args(["import", "robotcar"])
        .arg(drive)
        .arg("--out")
        .arg(out)
        .output()
        .expect("run")
}

/// A lidar scan in the odometry frame of its own file set (scan k placed with the odometry
/// interpolated at its time; the frames of both sides differ only by a constant).
fn placed(dir: &std::path::Path, k: usize) -> Vec<Vector3<f64>> {
    let odom = read_tum(&dir.join("odometry.txt")).expect("odometry");
    let times: Vec<f64> = std::fs::read_to_string(dir.join("timestamps.txt"))
        .expect("timestamps")
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().nth(1).expect("t").parse().expect("t"))
        .collect();
    let v: Vec<f64> = std::fs::read_to_string(dir.join("vehicle_from_lidar.txt"))
        .expect("extrinsic")
        .lines()
        .filter(|l| !l.starts_with('#'))
        .flat_map(|l| {
            l.split_whitespace()
                .map(|x| x.parse::<f64>().expect("num"))
                .collect::<Vec<_>>()
        })
        .collect();
    let vfl = Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[6], v[3], v[4], v[5])),
    );
    // The odometry pose at the scan's time (scans are at odometry frames here: nearest one).
    let t = times[k];
    let f = odom
        .iter()
        .position(|s| (s.timestamp - t).abs() < 1e-4)
        .expect("an odometry pose at the scan's time");
    let origin_inv = odom[0].pose.inverse();
    read_ply_cloud(&dir.join("scans").join(format!("{k:06}.ply")))
        .expect("scan")
        .points
        .iter()
        .map(|p| {
            (origin_inv
                * odom[f].pose
                * vfl
                * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
            .coords
        })
        .collect()
}

#[test]
fn robotcar_layout_round_trips_and_bad_files_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let body = common::tiny_scene("weathers = [\"clear_noon\", \"wet_noon\"]", 48, 40, 2, 24.0);
    let scene = common::write_scene(dir.path(), &body);
    let bench = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &bench, &[]));
    let ds = Dataset::open(&bench).expect("dataset");
    let vfl = relockit_align::accumulate::sequence_lidar(&ds, "r__clear_noon", "pushbroom")
        .expect("pushbroom")
        .vehicle_from_lidar;
    // A stereo camera 1.7 m forward, 1.2 m up, pitched 2 degrees: the VO reports its motion.
    let vfs = relockit_core::pose::from_translation_ypr(
        Vector3::new(1.7, 0.05, 1.2),
        0.01,
        2f64.to_radians(),
        -0.005,
    );
    for seq in ["r__clear_noon", "r__wet_noon"] {
        let generic = dir.path().join("generic").join(seq);
        common::export_generic(&ds, seq, "pushbroom", &generic);
        let poses = ds.poses(seq).expect("poses");
        let images: Vec<(f64, image::RgbImage)> = (0..poses.len())
            .map(|f| (poses[f].timestamp, ds.rgb(seq, "front", f).expect("rgb")))
            .collect();
        relockit_align::robotcar::export(
            &generic,
            &vfl,
            &vfs,
            &images,
            &dir.path().join("robotcar").join(seq),
            T0_US,
        )
        .expect("export");
    }
    let drive = dir.path().join("robotcar/r__clear_noon");
    assert!(drive.join("vo/vo.csv").is_file() && drive.join("lms_front.timestamps").is_file());

    let imported = dir.path().join("imported/r__clear_noon");
    let o = import(&drive, &imported);
    common::assert_ok(&o);
    eprintln!("{}", String::from_utf8_lossy(&o.stdout));

    // Poses: the imported odometry is the stereo camera's, = odom_from_vehicle * vehicle_from_stereo.
    let original = read_tum(&bench.join("sequences/r__clear_noon/odometry.txt")).expect("odom");
    let back = read_tum(&imported.join("odometry.txt")).expect("imported odometry");
    assert_eq!(back.len(), original.len());
    let o0 = (original[0].pose * vfs).inverse();
    let b0 = back[0].pose.inverse();
    for (a, b) in original.iter().zip(&back) {
        let want = o0 * a.pose * vfs;
        let got = b0 * b.pose;
        assert!(
            (want.translation.vector - got.translation.vector).norm() < 1e-5
                && want.rotation.angle_to(&got.rotation) < 1e-6,
            "pose at {}: {want} vs {got}",
            a.timestamp
        );
        assert!((a.timestamp - b.timestamp - original[0].timestamp).abs() < 1e-5);
    }
    // Points: each scan lands where the original put it (same odometry frame up to the origin).
    let generic = dir.path().join("generic/r__clear_noon");
    let n_scans = std::fs::read_dir(imported.join("scans"))
        .expect("ls")
        .count();
    assert!(n_scans > 3, "{n_scans} scans imported");
    let mut compared = 0;
    for k in 0..n_scans {
        let t = std::fs::read_to_string(imported.join("timestamps.txt")).expect("t");
        let tk: f64 = t
            .lines()
            .filter(|l| !l.starts_with('#'))
            .nth(k)
            .and_then(|l| l.split_whitespace().nth(1))
            .expect("t")
            .parse()
            .expect("t");
        // Only scans at an odometry frame can be placed without interpolation here.
        if !back.iter().any(|s| (s.timestamp - tk).abs() < 1e-4) {
            continue;
        }
        let a = placed(&imported, k);
        let ko = std::fs::read_to_string(generic.join("timestamps.txt"))
            .expect("t")
            .lines()
            .filter(|l| !l.starts_with('#'))
            .position(|l| {
                let t: f64 = l.split_whitespace().nth(1).expect("t").parse().expect("t");
                (t - original[0].timestamp - tk).abs() < 1e-4
            })
            .expect("the same scan in the original");
        let mut b = placed(&generic, ko);
        // The original's odometry origin is the vehicle; the imported one's is the stereo camera.
        for p in &mut b {
            *p = (vfs.inverse() * Point3::from(*p)).coords;
        }
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(&b) {
            assert!((p - q).norm() < 1e-3, "scan {k}: {p} vs {q}");
        }
        compared += 1;
    }
    assert!(compared >= 2, "{compared} scans compared");
    // Images: demosaiced back to within the bilinear interpolation's error.
    let img = image::open(imported.join("images/000000.png"))
        .expect("image")
        .to_rgb8();
    let orig = ds.rgb("r__clear_noon", "front", 0).expect("rgb");
    let mae: f64 = img
        .pixels()
        .zip(orig.pixels())
        .map(|(a, b)| {
            (0..3)
                .map(|c| (f64::from(a[c]) - f64::from(b[c])).abs())
                .sum::<f64>()
        })
        .sum::<f64>()
        / (3.0 * f64::from(img.width() * img.height()));
    assert!(mae < 20.0, "demosaiced image differs by {mae} on average");

    // The imported drives align with each other as any generic-format drives.
    let query = dir.path().join("imported/r__wet_noon");
    common::assert_ok(&import(&dir.path().join("robotcar/r__wet_noon"), &query));
    let gt_r = ds.poses("r__clear_noon").expect("gt");
    let gt_q = ds.poses("r__wet_noon").expect("gt");
    let t0 = (gt_r[0].pose * vfs).inverse() * (gt_q[0].pose * vfs);
    let init = common::rough_init(&t0);
    let aout = dir.path().join("imported-alignment");
    let o = common::relockit()
        .arg("align-sequences")
        .arg("--reference-dir")
        .arg(&imported)
        .arg("--query-dir")
        .arg(&query)
        .args(["--init", &init, "--step-m", "4", "--out"])
        .arg(&aout)
        .output()
        .expect("run");
    common::assert_ok(&o);
    let rows = relockit_core::outputs::alignment::read_generic_poses(&aout).expect("poses.csv");
    assert!(
        rows.len() > 1
            && rows
                .iter()
                .all(|r| r.path != relockit_core::outputs::alignment::AlignPath::Failed),
        "{rows:?}"
    );

    // Damaged inputs, each named: a truncated scan, a gap in the VO, a missing extrinsics file.
    let bin = std::fs::read_dir(drive.join("lms_front"))
        .expect("ls")
        .flatten()
        .map(|e| e.path())
        .min()
        .expect("a scan");
    let bytes = std::fs::read(&bin).expect("bin");
    std::fs::write(&bin, &bytes[..bytes.len() - 5]).expect("truncate");
    let o = import(&drive, &dir.path().join("bad1"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains(&*bin.to_string_lossy()) && err.contains("truncated"),
        "{err}"
    );
    std::fs::write(&bin, &bytes).expect("restore");

    let vo = drive.join("vo/vo.csv");
    let text = std::fs::read_to_string(&vo).expect("vo");
    let mut lines: Vec<&str> = text.lines().collect();
    lines.remove(3);
    std::fs::write(&vo, lines.join("\n")).expect("gap");
    let o = import(&drive, &dir.path().join("bad2"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("vo.csv")
            && err.contains("gap")
            && err.contains("line 4"),
        "{err}"
    );
    std::fs::write(&vo, &text).expect("restore");

    std::fs::remove_file(drive.join("extrinsics/stereo.txt")).expect("rm");
    let o = import(&drive, &dir.path().join("bad3"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("stereo.txt"), "{err}");
}
