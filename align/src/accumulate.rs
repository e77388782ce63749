//! Lidar accumulation along odometry: every scan of a sequence placed with the sequence's own
//! (drifting) odometry, never the ground truth, and the scans within a window of travel around a
//! frame gathered in that frame's vehicle coordinates.

use std::path::Path;

use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::read_ply_cloud;
use relockit_core::pose_io::read_tum;

use crate::grid::voxel_downsample;
use crate::{AlignError, Result};

/// All scans of one lidar of a sequence, placed with odometry.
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
fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a.rotation.slerp(&b.rotation, s);
    Isometry3::from_parts(Translation3::from(t), r)
}

fn read_timestamps(path: &Path) -> Result<Vec<f64>> {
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
        match (f.len(), t) {
            (2, Some(t)) => out.push(t),
            _ => {
                return Err(AlignError::Input(format!(
                    "{} line {}: expected 'index timestamp_s'",
                    path.display(),
                    i + 1
                )));
            }
        }
    }
    Ok(out)
}

/// Loads every scan of `lidar` in `seq` and places it with the sequence's odometry.
pub fn load_scans(ds: &Dataset, seq: &str, lidar: &str) -> Result<SequenceScans> {
    let info = ds.manifest.sequence(seq).ok_or_else(|| {
        AlignError::Input(format!(
            "{}: no sequence {seq:?}",
            ds.layout.manifest().display()
        ))
    })?;
    let lidar_info = ds
        .manifest
        .lidars
        .iter()
        .find(|l| l.name == lidar)
        .ok_or_else(|| {
            AlignError::Input(format!(
                "{}: no lidar {lidar:?} in the rig",
                ds.layout.manifest().display()
            ))
        })?;
    let odom_path = ds.layout.odometry(seq);
    let odom: Vec<Isometry3<f64>> = read_tum(&odom_path)?.into_iter().map(|s| s.pose).collect();
    if odom.len() < 2 {
        return Err(AlignError::Input(format!(
            "{}: fewer than two odometry poses",
            odom_path.display()
        )));
    }
    let fps = ds.manifest.fps;
    let times = read_timestamps(&ds.layout.lidar_timestamps(seq, lidar))?;
    let covered = (odom.len() - 1) as f64 / fps;
    if let Some(last) = times.last()
        && *last > covered + 1e-6
    {
        return Err(AlignError::Input(format!(
            "{}: {} odometry poses cover {covered:.2} s, but lidar {lidar} has scans until {last:.2} s ({} frames in the manifest): the odometry is shorter than the scans",
            odom_path.display(),
            odom.len(),
            info.num_frames
        )));
    }
    let mut frame_distance = vec![0.0];
    for w in odom.windows(2) {
        let d = frame_distance[frame_distance.len() - 1]
            + (w[1].translation.vector - w[0].translation.vector).norm();
        frame_distance.push(d);
    }
    let mut scans = Vec::with_capacity(times.len());
    let mut scan_distance = Vec::with_capacity(times.len());
    let mut total = 0;
    for (k, &t) in times.iter().enumerate() {
        let x = t * fps;
        let f = (x.floor() as usize).min(odom.len() - 2);
        let s = (x - f as f64).clamp(0.0, 1.0);
        let odom_from_lidar =
            interpolate(&odom[f], &odom[f + 1], s) * lidar_info.vehicle_from_lidar;
        let cloud = read_ply_cloud(&ds.layout.lidar_scan(seq, lidar, k))?;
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
            "{seq}: lidar {lidar} has no points in any scan"
        )));
    }
    Ok(SequenceScans {
        sequence: seq.to_string(),
        frame_odom: odom,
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
