//! `align-sequences --export-windows DIR`: every window's two accumulated clouds, the exact truth
//! and relockit's result, so that another tool (`bench/open3d_align.py --windows`, the paper's
//! Open3D procedure) registers the very same inputs.
//!
//! ```text
//! DIR/window_NNNN/reference.ply   the reference window, in its frame's vehicle coordinates
//!                 query.ply       the query window, in its frame's vehicle coordinates
//!                 truth.txt       refvehicle_from_queryvehicle, 4x4 (when the benchmark has truth)
//!                 relockit.json   frames, path, reason, seconds (in all and per stage), pose and its error
//! ```

use std::path::Path;

use nalgebra::{Isometry3, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::pointcloud::{PointCloud, write_ply_cloud};
use relockit_core::pose::{Pose, rotation_error_deg, to_row_major, translation_error};
use relockit_core::pose_io::StampedPose;
use serde::Serialize;

use crate::Result;
use crate::register::FrameResult;

/// The exact vehicle poses of both sequences, when the benchmark has them.
pub struct Truth(Option<(Vec<StampedPose>, Vec<StampedPose>)>);

impl Truth {
    pub fn of(ds: &Dataset, reference: &str, query: &str) -> Truth {
        Truth(ds.poses(reference).ok().zip(ds.poses(query).ok()))
    }

    /// `refvehicle_from_queryvehicle` at reference frame `rf` and query frame `qf`.
    pub fn at(&self, rf: usize, qf: usize) -> Option<Pose> {
        let (r, q) = self.0.as_ref()?;
        Some(r.get(rf)?.pose.inverse() * q.get(qf)?.pose)
    }
}

/// Writes `pts` as a PLY cloud (binary, atomically).
pub fn write_cloud(path: &Path, pts: &[Vector3<f64>]) -> Result<()> {
    let mut c = PointCloud::default();
    for p in pts {
        c.push([p.x as f32, p.y as f32, p.z as f32], 1.0, 0);
    }
    Ok(write_ply_cloud(path, &c)?)
}

/// Writes `t` as four rows of four numbers (numpy's `loadtxt`), atomically.
pub fn write_matrix(path: &Path, t: &Isometry3<f64>) -> Result<()> {
    let m = to_row_major(t);
    let rows: Vec<String> = m
        .chunks(4)
        .map(|r| {
            r.iter()
                .map(|v| format!("{v:.12}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    relockit_core::atomic::write_bytes(path, format!("{}\n", rows.join("\n")).as_bytes())?;
    Ok(())
}

#[derive(Serialize)]
struct WindowResult<'a> {
    ref_frame: usize,
    query_frame: usize,
    path: &'a str,
    reason: &'a str,
    /// Registration time of this window (accumulation excluded), seconds.
    seconds: f64,
    /// `seconds` per stage.
    stage_seconds: StageSeconds,
    reference_points: usize,
    query_points: usize,
    /// `refvehicle_from_queryvehicle`, row-major 4x4, when aligned.
    pose: Option<Vec<f64>>,
    translation_error_m: Option<f64>,
    rotation_error_deg: Option<f64>,
}

/// Writes window `k`'s two clouds and its truth to `dir/window_NNNN/`; its result follows with
/// `export_result` once the sequence-level solution is known.
pub fn export_clouds(
    dir: &Path,
    k: usize,
    reference: &[Vector3<f64>],
    query: &[Vector3<f64>],
    truth: Option<Pose>,
) -> Result<()> {
    let w = window_dir(dir, k);
    std::fs::create_dir_all(&w).map_err(|e| relockit_core::Error::io(&w, e))?;
    write_cloud(&w.join("reference.ply"), reference)?;
    write_cloud(&w.join("query.ply"), query)?;
    if let Some(t) = &truth {
        write_matrix(&w.join("truth.txt"), t)?;
    }
    Ok(())
}

fn window_dir(dir: &Path, k: usize) -> std::path::PathBuf {
    dir.join(format!("window_{k:04}"))
}

/// Where a window's registration time went, seconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StageSeconds {
    /// The window registration (ICP from the chained guess, else global registration + ICP).
    pub window: f64,
    /// The 3D-lidar refinement: local maps, their ICP, the uniqueness test.
    pub refine: crate::refine::RefineSeconds,
    /// The recording and the progress line.
    pub log: f64,
}

/// What `export_result` needs of a window beyond its result: registration seconds (in all and
/// per stage) and the two clouds' sizes.
#[derive(Clone, Copy, Debug)]
pub struct Exported {
    pub seconds: f64,
    pub stages: StageSeconds,
    pub reference_points: usize,
    pub query_points: usize,
}

/// Writes window `k`'s `relockit.json`: relockit's final result for it (a bridged pair's pose is
/// the sequence-level solution's).
pub fn export_result(
    dir: &Path,
    k: usize,
    truth: Option<Pose>,
    r: &FrameResult,
    x: Exported,
) -> Result<()> {
    let pose = r.solution.pose;
    let error = pose
        .zip(truth)
        .map(|(p, t)| (translation_error(&p, &t), rotation_error_deg(&p, &t)));
    let json = WindowResult {
        ref_frame: r.ref_frame,
        query_frame: r.query_frame,
        path: r.solution.path.name(),
        reason: &r.solution.reason,
        seconds: x.seconds,
        stage_seconds: x.stages,
        reference_points: x.reference_points,
        query_points: x.query_points,
        pose: pose.map(|p| to_row_major(&p).to_vec()),
        translation_error_m: error.map(|e| e.0),
        rotation_error_deg: error.map(|e| e.1),
    };
    let text = serde_json::to_string_pretty(&json).expect("serialisable");
    relockit_core::atomic::write_bytes(&window_dir(dir, k).join("relockit.json"), text.as_bytes())?;
    Ok(())
}
