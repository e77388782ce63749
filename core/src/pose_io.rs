//! Trajectory files: TUM (`timestamp tx ty tz qx qy qz qw`) and KITTI (12 numbers, the top three rows
//! of the 4x4 matrix, row-major), as the TUM RGB-D and KITTI evaluation scripts read them.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::pose::{Pose, is_finite};
use crate::{Error, Result, atomic};

/// One timestamped pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StampedPose {
    pub timestamp: f64,
    pub pose: Pose,
}

/// Formats a trajectory in TUM format (with a comment header line).
pub fn format_tum(poses: &[StampedPose]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for p in poses {
        let t = p.pose.translation.vector;
        let q = p.pose.rotation.coords;
        let _ = writeln!(
            s,
            "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            p.timestamp, t.x, t.y, t.z, q.x, q.y, q.z, q.w
        );
    }
    s
}

/// Writes a TUM trajectory atomically.
pub fn write_tum(path: &Path, poses: &[StampedPose]) -> Result<()> {
    atomic::write_bytes(path, format_tum(poses).as_bytes())
}

fn parse_numbers(path: &Path, lineno: usize, line: &str, n: usize) -> Result<Vec<f64>> {
    let nums: std::result::Result<Vec<f64>, _> =
        line.split_whitespace().map(str::parse::<f64>).collect();
    let nums = nums.map_err(|e| Error::format(path, format!("line {lineno}: {e}: {line:?}")))?;
    if nums.len() != n {
        return Err(Error::format(
            path,
            format!("line {lineno}: expected {n} numbers, found {}", nums.len()),
        ));
    }
    if nums.iter().any(|v| !v.is_finite()) {
        return Err(Error::format(
            path,
            format!("line {lineno}: a number is not finite: {line:?}"),
        ));
    }
    Ok(nums)
}

fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// Reads a TUM trajectory; rejects malformed lines, non-finite numbers and zero quaternions.
pub fn read_tum(path: &Path) -> Result<Vec<StampedPose>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (lineno, line) in content_lines(&text) {
        let v = parse_numbers(path, lineno, line, 8)?;
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 1e-9 {
            return Err(Error::format(
                path,
                format!("line {lineno}: zero quaternion"),
            ));
        }
        out.push(StampedPose {
            timestamp: v[0],
            pose: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
        });
    }
    Ok(out)
}

/// Writes a KITTI trajectory (no timestamps) atomically.
pub fn write_kitti(path: &Path, poses: &[Pose]) -> Result<()> {
    let mut s = String::new();
    for p in poses {
        let row: Vec<String> = crate::pose::to_3x4_row_major(p)
            .iter()
            .map(|v| format!("{v:.9e}"))
            .collect();
        let _ = writeln!(s, "{}", row.join(" "));
    }
    atomic::write_bytes(path, s.as_bytes())
}

/// Reads a KITTI trajectory; the rotation part is re-orthonormalised.
pub fn read_kitti(path: &Path) -> Result<Vec<Pose>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (lineno, line) in content_lines(&text) {
        let v = parse_numbers(path, lineno, line, 12)?;
        let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        let rot = Rotation3::from_matrix(&r);
        let pose = Isometry3::from_parts(
            Translation3::from(Vector3::new(v[3], v[7], v[11])),
            UnitQuaternion::from_rotation_matrix(&rot),
        );
        if !is_finite(&pose) {
            return Err(Error::format(
                path,
                format!("line {lineno}: degenerate rotation"),
            ));
        }
        out.push(pose);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::{from_translation_ypr, rotation_error_deg, translation_error};

    fn trajectory() -> Vec<StampedPose> {
        (0..5)
            .map(|i| StampedPose {
                timestamp: i as f64 * 0.1,
                pose: from_translation_ypr(
                    Vector3::new(i as f64, 0.5, 0.1),
                    0.2 * i as f64,
                    0.01,
                    -0.02,
                ),
            })
            .collect()
    }

    #[test]
    fn tum_and_kitti_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let traj = trajectory();
        let tum = dir.path().join("poses.txt");
        write_tum(&tum, &traj).expect("write");
        let back = read_tum(&tum).expect("read");
        assert_eq!(back.len(), traj.len());
        for (a, b) in traj.iter().zip(&back) {
            assert!((a.timestamp - b.timestamp).abs() < 1e-6);
            assert!(translation_error(&a.pose, &b.pose) < 1e-8);
            assert!(rotation_error_deg(&a.pose, &b.pose) < 1e-6);
        }
        let kitti = dir.path().join("poses.kitti");
        let poses: Vec<Pose> = traj.iter().map(|p| p.pose).collect();
        write_kitti(&kitti, &poses).expect("write");
        let back = read_kitti(&kitti).expect("read");
        for (a, b) in poses.iter().zip(&back) {
            assert!(translation_error(a, b) < 1e-8 && rotation_error_deg(a, b) < 1e-6);
        }
    }

    #[test]
    fn bad_lines_name_file_and_line() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("bad.txt");
        std::fs::write(&p, "0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n").expect("write");
        let e = read_tum(&p).expect_err("nan").to_string();
        assert!(e.contains("bad.txt") && e.contains("line 2"), "{e}");
        std::fs::write(&p, "0 0 0 0 0 0 1\n").expect("write");
        let e = read_tum(&p).expect_err("short").to_string();
        assert!(e.contains("expected 8 numbers"), "{e}");
        std::fs::write(&p, "0 0 0 0 0 0 0 0\n").expect("write");
        assert!(
            read_tum(&p)
                .expect_err("zero q")
                .to_string()
                .contains("zero quaternion")
        );
    }
}
