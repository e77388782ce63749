//! The benchmark's sensors against known truth on a tiny generated scene: lidar points lie on the
//! surfaces they hit, accumulated scans reproduce the street, pairs project consistently with
//! the rendered depth, and bad pairs files are named.

use crate::common;

use nalgebra::{Point2, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::pairs::read_pairs;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::read_tum;

/// Two weathers (reference + query) on one route, noise-free lidars.
fn scene() -> String {
    let lidars = r#"
[[lidars]]
name = "broom"
kind = "pushbroom"
position_m = [1.9, 0.0, 1.4]
pitch_deg = -90.0
rate_hz = 50.0
max_range_m = 40.0
beams = 181

[[lidars]]
name = "spin"
kind = "spinning"
position_m = [0.0, 0.0, 1.9]
rate_hz = 10.0
max_range_m = 60.0
rings = 8
azimuth_steps = 180

[pairs]
withhold_test = true
"#;
    let body = common::tiny_scene("weathers = [\"clear_noon\", \"wet_noon\"]", 64, 48, 4, 6.0);
    format!("{body}\n{lidars}")
}

fn generate() -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let scene = common::write_scene(dir.path(), &scene());
    let out = dir.path().join("bench");
    common::assert_ok(&common::generate(&scene, &out, &[]));
    (dir, out)
}

#[test]
fn lidar_points_lie_on_the_surfaces_and_pairs_are_consistent() {
    let (_dir, out) = generate();
    let ds = Dataset::open(&out).expect("dataset");
    let caster = common::scene_raycaster(&ds);
    assert_eq!(ds.manifest.lidars.len(), 2);

    for seq in &ds.manifest.sequences {
        for lidar in &ds.manifest.lidars {
            let gt = read_tum(&ds.layout.lidar_gt_poses(&seq.name, &lidar.name)).expect("gt poses");
            assert!(gt.len() >= 2);
            let (mut n, mut worst) = (0usize, 0.0f64);
            let (mut left, mut right, mut ground) = (0, 0, 0);
            for (k, stamped) in gt.iter().enumerate() {
                let cloud =
                    read_ply_cloud(&ds.layout.lidar_scan(&seq.name, &lidar.name, k)).expect("scan");
                assert!(
                    !cloud.is_empty(),
                    "{} {} scan {k} is empty",
                    seq.name,
                    lidar.name
                );
                let world_from_lidar = stamped.pose * lidar.vehicle_from_lidar;
                for (p, i) in cloud.points.iter().zip(&cloud.intensity) {
                    let p_l = Vector3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2]));
                    assert!(p_l.norm() <= lidar.max_range_m + 1e-3);
                    assert!((0.0..=1.0).contains(i));
                    let w = world_from_lidar * nalgebra::Point3::from(p_l);
                    let d = caster.distance_to_surface(&w.coords);
                    worst = worst.max(d);
                    n += 1;
                    // Where the point is relative to the vehicle: the accumulated cloud must cover
                    // both street sides and the ground.
                    let v = stamped.pose.inverse() * w;
                    if v.z < 0.3 {
                        ground += 1;
                    } else if v.y > 3.0 {
                        left += 1;
                    } else if v.y < -3.0 {
                        right += 1;
                    }
                }
            }
            assert!(
                worst < 2e-3,
                "{} {}: a noise-free point lies {worst} m off the surface",
                seq.name,
                lidar.name
            );
            assert!(
                left > 50 && right > 50 && ground > 50,
                "{} {}: coverage left {left} right {right} ground {ground}",
                seq.name,
                lidar.name
            );
            eprintln!(
                "{} {}: {n} points, worst distance to the mesh {worst:.2e} m",
                seq.name, lidar.name
            );
        }
    }

    // Pairs: reference pixels projected with the reference depth and the ground-truth pose land on
    // the surface the query camera sees there.
    assert_eq!(ds.manifest.reference_weather, "clear_noon");
    let stats = &ds.manifest.pairs["test"];
    assert!(stats.withheld);
    // The withheld split carries no poses; its ground truth is a separate file.
    let public = read_pairs(&ds.layout.pairs("test"), &ds.manifest, &ds.layout).expect("pairs");
    assert!(public.iter().all(|p| p.refcam_from_querycam.is_none()));
    let pairs =
        read_pairs(&ds.layout.withheld_truth("test"), &ds.manifest, &ds.layout).expect("truth");
    assert_eq!(pairs.len(), stats.count);
    assert_eq!(public.len(), pairs.len());
    common::rrd_verify(&out.join("recording.rrd"));
    assert!(!pairs.is_empty());
    for pair in &pairs {
        let t = pair.refcam_from_querycam.expect("ground truth");
        let querycam_from_refcam = t.inverse();
        let k = ds
            .manifest
            .rig()
            .camera(&pair.ref_camera)
            .expect("cam")
            .intrinsics;
        let ref_depth = ds
            .depth(&pair.ref_sequence, &pair.ref_camera, pair.ref_frame)
            .expect("depth");
        let q_depth = ds
            .depth(&pair.query_sequence, &pair.query_camera, pair.query_frame)
            .expect("depth");
        let (mut tried, mut agree) = (0, 0);
        for v in (2..k.height - 2).step_by(3) {
            for u in (2..k.width - 2).step_by(3) {
                let z = f64::from(ref_depth.at(u, v));
                if z == 0.0 || z > 40.0 {
                    continue;
                }
                let p =
                    querycam_from_refcam * k.unproject(&Point2::new(f64::from(u), f64::from(v)), z);
                let Some(uv) = k.project(&p) else { continue };
                if uv.x < 1.0
                    || uv.y < 1.0
                    || uv.x > f64::from(k.width) - 2.0
                    || uv.y > f64::from(k.height) - 2.0
                {
                    continue;
                }
                // Bilinear query depth where its four neighbours lie on one smooth surface.
                let Some(zq) = relockit_align::correspondences::depth_at(&q_depth, &uv, 0.1) else {
                    continue;
                };
                tried += 1;
                if (zq - p.z).abs() < 0.01 + 0.01 * p.z {
                    agree += 1;
                }
            }
        }
        assert!(
            tried > 50,
            "{pair:?}: only {tried} points project into the query image"
        );
        let frac = f64::from(agree) / f64::from(tried);
        assert!(
            frac > 0.9,
            "{} {} -> {} {}: {agree}/{tried} consistent",
            pair.ref_sequence,
            pair.ref_frame,
            pair.query_sequence,
            pair.query_frame
        );
    }
    assert!(
        stats.median_distance_m > 0.1 && stats.median_distance_m < 3.0,
        "{stats:?}"
    );

    // Odometry exists for every frame, starts at identity and drifts away from the truth.
    for seq in &ds.manifest.sequences {
        let odom = read_tum(&ds.layout.odometry(&seq.name)).expect("odometry");
        assert_eq!(odom.len(), seq.num_frames);
        assert!(odom[0].pose.translation.vector.norm() < 1e-9);
    }

    // Bad pairs files: a missing frame, a non-orthonormal rotation.
    let text = std::fs::read_to_string(ds.layout.withheld_truth("test")).expect("read");
    let header = text.lines().next().expect("header");
    let row: Vec<String> = text
        .lines()
        .nth(1)
        .expect("row")
        .split(',')
        .map(str::to_string)
        .collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let bad = dir.path().join("bad.csv");
    let mut r = row.clone();
    r[4] = "9999".into();
    std::fs::write(&bad, format!("{header}\n{}\n", r.join(","))).expect("write");
    let e = read_pairs(&bad, &ds.manifest, &ds.layout)
        .expect_err("missing frame")
        .to_string();
    assert!(
        e.contains("bad.csv") && e.contains("line 2") && e.contains("frame 9999"),
        "{e}"
    );
    let mut r = row.clone();
    r[8] = "1.5".into();
    std::fs::write(&bad, format!("{header}\n{}\n", r.join(","))).expect("write");
    let e = read_pairs(&bad, &ds.manifest, &ds.layout)
        .expect_err("not orthonormal")
        .to_string();
    assert!(e.contains("not orthonormal"), "{e}");
    std::fs::write(&bad, "a,b\n").expect("write");
    assert!(
        read_pairs(&bad, &ds.manifest, &ds.layout)
            .expect_err("header")
            .to_string()
            .contains("header")
    );
}
