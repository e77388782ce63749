//! Tests of the alignment outputs: round trips, column checks, damaged files.

use super::*;
use crate::outputs::table::check_columns;

fn pair(camera: &str) -> Pair {
    Pair {
        ref_sequence: "a".into(),
        ref_frame: 3,
        ref_camera: camera.into(),
        query_sequence: "b".into(),
        query_frame: 4,
        query_camera: camera.into(),
        refcam_from_querycam: None,
    }
}

fn solution(pose: Option<Pose>) -> Solution {
    Solution {
        path: if pose.is_some() {
            AlignPath::Chained
        } else {
            AlignPath::Failed
        },
        fitness: 0.75,
        inlier_rmse_m: 0.05,
        iterations: 12,
        pose,
        sigma: pose.map(|_| (0.01, 0.1)),
        reason: if pose.is_some() {
            String::new()
        } else {
            "fitness 0.20 < 0.5, then global: could not align".into()
        },
    }
}

#[test]
fn round_trips_and_columns() {
    let dir = tempfile::tempdir().expect("tmp");
    let pose =
        crate::pose::from_translation_ypr(nalgebra::Vector3::new(1.0, -2.0, 0.5), 0.3, 0.02, -0.01);
    let rows = vec![
        PoseRow::new(&pair("front"), &solution(Some(pose)), Some((0.1, 0.5))),
        PoseRow::new(&pair("left"), &solution(None), None),
    ];
    check_columns(&rows[0]).expect("poses columns");
    write_poses(dir.path(), &rows).expect("write");
    let back = read_poses(dir.path()).expect("read");
    assert_eq!(
        back[1].reason, rows[1].reason,
        "a reason with commas survives"
    );
    assert!(back[1].pose().expect("pose").is_none());
    let p = back[0].pose().expect("valid").expect("some");
    assert!(crate::pose::translation_error(&p, &pose) < 1e-12);

    let g = vec![GenericPoseRow::new(0, 5, &solution(Some(pose)))];
    check_columns(&g[0]).expect("generic columns");
    let gdir = dir.path().join("generic");
    write_generic_poses(&gdir, &g).expect("write");
    assert_eq!(read_generic_poses(&gdir).expect("read"), g);

    let idx = vec![CorrespondenceRow {
        file: "correspondences/inter/3_front__4_front.npy".into(),
        kind: PairKind::Inter,
        ref_sequence: "a".into(),
        ref_frame: 3,
        ref_camera: "front".into(),
        query_sequence: "b".into(),
        query_frame: 4,
        query_camera: "front".into(),
        count: 2,
    }];
    check_columns(&idx[0]).expect("index columns");
    write_index(dir.path(), &idx).expect("write");
    assert_eq!(read_index(dir.path()).expect("read"), idx);

    let e = ErrorReport::of(
        3,
        &[(0.1, 1.0), (0.3, 0.5)],
        &[Some((0.1, 0.1)), Some((0.1, 1.0))],
    );
    assert_eq!(e.translation_within_2_sigma, Some(0.5));
    assert_eq!(e.rotation_within_2_sigma, Some(0.5));
    write_errors(dir.path(), &e).expect("write");
    assert_eq!(read_errors(dir.path()).expect("read"), e);
    assert_eq!(e.translation_m.max, 0.3);
}

#[test]
fn bad_rows_are_named() {
    let dir = tempfile::tempdir().expect("tmp");
    let index = index_path(dir.path());
    std::fs::create_dir_all(index.parent().expect("parent")).expect("mkdir");
    let header = CorrespondenceRow::COLUMNS.join(",");
    std::fs::write(
        &index,
        format!(
            "{header}\nx.npy,inter,a,1,front,b,2,front,10\ny.npy,inter,a,1,front,b,2,front,ten\n"
        ),
    )
    .expect("write");
    let e = read_index(dir.path()).expect_err("bad count").to_string();
    assert!(
        e.contains("index.csv") && e.contains("line 3") && e.contains("count"),
        "{e}"
    );

    std::fs::write(
        &index,
        format!("{header}\n../../x.npy,intra,a,1,front,a,2,front,10\n"),
    )
    .expect("write");
    let e = read_index(dir.path()).expect_err("escape").to_string();
    assert!(e.contains("leaves the alignment folder"), "{e}");

    std::fs::write(&index, "file,kind,count\nx.npy,inter,3\n").expect("write");
    let e = read_index(dir.path()).expect_err("old header").to_string();
    assert!(e.contains("expected"), "{e}");

    // A half-written pose (one number of twelve) in a failed row.
    let mut row = PoseRow::new(&pair("front"), &solution(None), None);
    row.r00 = Some(1.0);
    write_poses(dir.path(), &[row]).expect("write");
    let e = read_poses(dir.path())
        .expect_err("partial pose")
        .to_string();
    assert!(e.contains("poses.csv") && e.contains("pose columns"), "{e}");
}

#[test]
fn verify_checks_counts() {
    let dir = tempfile::tempdir().expect("tmp");
    let d = dir.path();
    for f in ["config.json", "recording.rrd"] {
        std::fs::write(d.join(f), "{}").expect("write");
    }
    write_poses(d, &[]).expect("poses");
    write_errors(d, &ErrorReport::default()).expect("errors");
    let row = CorrespondenceRow {
        file: "correspondences/inter/a.npy".into(),
        kind: PairKind::Inter,
        ref_sequence: "a".into(),
        ref_frame: 0,
        ref_camera: "front".into(),
        query_sequence: "b".into(),
        query_frame: 0,
        query_camera: "front".into(),
        count: 2,
    };
    write_index(d, std::slice::from_ref(&row)).expect("index");
    crate::npy::write_npy_f32(&d.join(&row.file), &[[0.0f32; 4]; 2]).expect("npy");
    assert_eq!(verify(d).expect("complete").len(), 1);
    crate::npy::write_npy_f32(&d.join(&row.file), &[[0.0f32; 4]; 3]).expect("npy");
    let e = verify(d).expect_err("count").to_string();
    assert!(e.contains("a.npy") && e.contains("(2, 4)"), "{e}");
}
