//! Lidar accumulation along odometry: every scan of a sequence placed with the sequence's own
//! (drifting) odometry, never the ground truth, and the scans within a window of travel around a
//! frame gathered in that frame's vehicle coordinates.

use std::path::Path;

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::{StampedPose, read_tum};

use crate::grid::voxel_downsample;
use crate::{AlignError, Result};

/// All scans of one lidar of a sequence, placed with odometry.
#[derive(Default)]
pub struct SequenceScans {
    pub sequence: String,
    /// `odom_from_vehicle` per frame.
    pub frame_odom: Vec<Isometry3<f64>>,
    /// Odometry distance travelled at each frame, metres.
    pub frame_distance: Vec<f64>,
    /// Odometry distance at each scan.
    pub scan_distance: Vec<f64>,
    /// Each scan's points in the odometry frame.
    pub scans: Vec<Vec<Vector3<f64>>>,
}

/// The pose between two odometry poses: linear in translation, spherical in rotation.
pub(crate) fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a.rotation.slerp(&b.rotation, s);
    Isometry3::from_parts(Translation3::from(t), r)
}

pub(crate) fn read_timestamps(path: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| AlignError::Input(format!("{}: {e}", path.display())))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = l.split_whitespace().collect();
        let t = f
            .get(1)
            .and_then(|s| s.parse::<f64>().ok())
            .filter(|t| t.is_finite());
        let index = f.first().and_then(|s| s.parse::<usize>().ok());
        match (f.len(), index, t) {
            (2, Some(k), Some(t)) => {
                // The index names the scan (`scans/<index>.ply`): the lines must list the scans
                // in order, 0, 1, 2, ..., at increasing times.
                if k != out.len() {
                    return Err(AlignError::Input(format!(
                        "{} line {}: scan index {k}, expected {} (the lines list scans 0, 1, 2, ... in order)",
                        path.display(),
                        i + 1,
                        out.len()
                    )));
                }
                if let Some(prev) = out.last()
                    && t <= *prev
                {
                    return Err(AlignError::Input(format!(
                        "{} line {}: timestamp {t} s is not after the previous scan's ({prev} s): timestamps must increase",
                        path.display(),
                        i + 1
                    )));
                }
                out.push(t);
            }
            _ => {
                return Err(AlignError::Input(format!(
                    "{} line {}: expected 'index timestamp_s' (a scan number from 0 and seconds)",
                    path.display(),
                    i + 1
                )));
            }
        }
    }
    Ok(out)
}

/// Checks that `seq` is a sequence of the benchmark and returns the rig's lidar `lidar`.
pub fn sequence_lidar<'a>(
    ds: &'a Dataset,
    seq: &str,
    lidar: &str,
) -> Result<&'a relockit_core::dataset::LidarInfo> {
    if ds.manifest.sequence(seq).is_none() {
        return Err(AlignError::Input(format!(
            "{}: no sequence {seq:?}",
            ds.layout.manifest().display()
        )));
    }
    ds.manifest
        .lidars
        .iter()
        .find(|l| l.name == lidar)
        .ok_or_else(|| {
            AlignError::Input(format!(
                "{}: no lidar {lidar:?} in the rig",
                ds.layout.manifest().display()
            ))
        })
}

/// Replaces a sequence's odometry (given at its frames' timestamps) by another at the same times.
pub type OdometrySource<'a> = &'a dyn Fn(&[StampedPose]) -> Result<Vec<StampedPose>>;

/// Loads every scan of `lidar` in `seq` of a relockit benchmark and places it with the sequence's
/// odometry (`odometry.txt`, or what `odometry` makes of its frame times).
pub fn load_scans(
    ds: &Dataset,
    seq: &str,
    lidar: &str,
    odometry: Option<OdometrySource>,
) -> Result<SequenceScans> {
    let lidar_info = sequence_lidar(ds, seq, lidar)?;
    let odom_path = ds.layout.odometry(seq);
    let mut odom = read_tum(&odom_path)?;
    if let Some(o) = odometry {
        // The same frames (timestamps), other poses (e.g. lidar odometry resampled at them).
        odom = o(&odom)?;
    }
    let times = read_timestamps(&ds.layout.lidar_timestamps(seq, lidar))?;
    place_scans(
        seq,
        &odom_path,
        &odom,
        &times,
        &lidar_info.vehicle_from_lidar,
        &|k| ds.layout.lidar_scan(seq, lidar, k),
    )
}

/// Loads a sequence given in the generic format (see README): `DIR/scans/NNNNNN.ply` (lidar frame),
/// `DIR/timestamps.txt` (`index timestamp_s`), `DIR/odometry.txt` (TUM `odom_from_vehicle`, any
/// timestamps covering the scans) and `DIR/vehicle_from_lidar.txt` (`tx ty tz qx qy qz qw`).
pub fn load_generic(dir: &Path) -> Result<SequenceScans> {
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let vehicle_from_lidar = read_extrinsics(&dir.join("vehicle_from_lidar.txt"))?;
    let odom_path = dir.join("odometry.txt");
    let odom = read_tum(&odom_path)?;
    let times = read_timestamps(&dir.join("timestamps.txt"))?;
    place_scans(
        &name,
        &odom_path,
        &odom,
        &times,
        &vehicle_from_lidar,
        &|k| dir.join("scans").join(format!("{k:06}.ply")),
    )
}

/// Reads a `vehicle_from_lidar.txt`: `tx ty tz qx qy qz qw` (`#` comments allowed).
pub(crate) fn read_extrinsics(extr: &Path) -> Result<Isometry3<f64>> {
    let text = std::fs::read_to_string(extr)
        .map_err(|e| AlignError::Input(format!("{}: {e}", extr.display())))?;
    let v: Vec<f64> = text
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .flat_map(str::split_whitespace)
        .map(str::parse)
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| AlignError::Input(format!("{}: {e}", extr.display())))?;
    if v.len() != 7 || v.iter().any(|x| !x.is_finite()) {
        return Err(AlignError::Input(format!(
            "{}: expected 'tx ty tz qx qy qz qw'",
            extr.display()
        )));
    }
    let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
    if q.norm() < 1e-9 {
        return Err(AlignError::Input(format!(
            "{}: zero quaternion",
            extr.display()
        )));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        nalgebra::UnitQuaternion::from_quaternion(q),
    ))
}

/// Places scans (taken at `times`) with odometry interpolated at their timestamps.
fn place_scans(
    seq: &str,
    odom_path: &Path,
    odom: &[StampedPose],
    times: &[f64],
    vehicle_from_lidar: &Isometry3<f64>,
    scan_path: &dyn Fn(usize) -> std::path::PathBuf,
) -> Result<SequenceScans> {
    if odom.len() < 2 {
        return Err(AlignError::Input(format!(
            "{}: fewer than two odometry poses",
            odom_path.display()
        )));
    }
    if odom.windows(2).any(|w| w[1].timestamp <= w[0].timestamp) {
        return Err(AlignError::Input(format!(
            "{}: timestamps must increase",
            odom_path.display()
        )));
    }
    let (first, last_t) = (odom[0].timestamp, odom[odom.len() - 1].timestamp);
    if let Some(t) = times
        .iter()
        .find(|t| **t < first - 1e-6 || **t > last_t + 1e-6)
    {
        return Err(AlignError::Input(format!(
            "{}: {} odometry poses cover {first:.2}..{last_t:.2} s, but a scan is at {t:.2} s: the odometry is shorter than the scans",
            odom_path.display(),
            odom.len()
        )));
    }
    let frame_odom: Vec<Isometry3<f64>> = odom.iter().map(|s| s.pose).collect();
    let mut frame_distance = vec![0.0];
    for w in frame_odom.windows(2) {
        let d = frame_distance[frame_distance.len() - 1]
            + (w[1].translation.vector - w[0].translation.vector).norm();
        frame_distance.push(d);
    }
    let mut scans = Vec::with_capacity(times.len());
    let mut scan_distance = Vec::with_capacity(times.len());
    let mut total = 0;
    for (k, &t) in times.iter().enumerate() {
        let f = odom
            .partition_point(|s| s.timestamp <= t)
            .clamp(1, odom.len() - 1)
            - 1;
        let span = odom[f + 1].timestamp - odom[f].timestamp;
        let s = ((t - odom[f].timestamp) / span).clamp(0.0, 1.0);
        let odom_from_lidar =
            interpolate(&frame_odom[f], &frame_odom[f + 1], s) * vehicle_from_lidar;
        let cloud = read_ply_cloud(&scan_path(k))?;
        total += cloud.len();
        scans.push(
            cloud
                .points
                .iter()
                .map(|p| {
                    (odom_from_lidar
                        * Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])))
                    .coords
                })
                .collect(),
        );
        scan_distance.push(frame_distance[f] * (1.0 - s) + frame_distance[f + 1] * s);
    }
    if total == 0 {
        return Err(AlignError::Input(format!(
            "{seq}: no lidar points in any scan"
        )));
    }
    Ok(SequenceScans {
        sequence: seq.to_string(),
        frame_odom,
        frame_distance,
        scan_distance,
        scans,
    })
}

impl SequenceScans {
    /// The scans within `window_m / 2` of travel of `frame`, in that frame's vehicle coordinates,
    /// de-duplicated on a `voxel_m` grid.
    pub fn accumulate(&self, frame: usize, window_m: f64, voxel_m: f64) -> Vec<Vector3<f64>> {
        let frame = frame.min(self.frame_odom.len() - 1);
        let centre = self.frame_distance[frame];
        let vehicle_from_odom = self.frame_odom[frame].inverse();
        let mut pts = Vec::new();
        for (scan, d) in self.scans.iter().zip(&self.scan_distance) {
            if (d - centre).abs() <= window_m / 2.0 {
                pts.extend(
                    scan.iter()
                        .map(|p| (vehicle_from_odom * Point3::from(*p)).coords),
                );
            }
        }
        voxel_downsample(&pts, voxel_m)
    }
}

#[cfg(test)]
mod timestamp_tests {
    /// Defect 7 of the reliability round: the index column of `timestamps.txt` is the scan it
    /// names, so lines out of order, repeated times and impossible indices are refused with the
    /// line number instead of aligning the wrong scans.
    #[test]
    fn timestamps_must_list_scans_in_order_at_increasing_times() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("timestamps.txt");
        let read = |text: &str| {
            std::fs::write(&p, text).expect("write");
            super::read_timestamps(&p)
        };
        assert_eq!(
            read("0 0.0\n1 0.1\n2 0.2\n").expect("in order"),
            vec![0.0, 0.1, 0.2]
        );
        for (text, needle) in [
            ("1 0.1\n0 0.0\n", "line 1: scan index 1, expected 0"),
            ("0 0.0\n1 0.0\n", "line 2: timestamp 0 s is not after"),
            ("-1 0.0\n", "line 1: expected 'index timestamp_s'"),
            (
                "0 0.0\n99999999999 0.1\n",
                "line 2: scan index 99999999999, expected 1",
            ),
        ] {
            let e = read(text).expect_err(text).to_string();
            assert!(
                e.contains(needle) && e.contains("timestamps.txt"),
                "{text:?}: {e}"
            );
        }
    }
}
