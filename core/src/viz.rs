//! Rerun logging helpers shared by all stages, so that every recording uses the same entity tree
//! and timelines and recordings of different stages line up when opened together.
//!
//! # Entity tree
//! ```text
//! world                                    ViewCoordinates RIGHT_HAND_Z_UP (static)
//! world/scene/<group>                      Mesh3D, world frame (static)
//! world/<seq>/trajectory                   LineStrips3D of the vehicle path, drawn 0.3 m up (static)
//! world/<seq>/vehicle                      Transform3D world_from_vehicle (per frame)
//! world/<seq>/vehicle/<cam>                Transform3D vehicle_from_cam (static) + Pinhole
//! world/<seq>/vehicle/<cam>/rgb            EncodedImage (PNG)
//! world/<seq>/vehicle/<cam>/depth          DepthImage (16-bit, meter = depth_scale)
//! world/<seq>/lidar/<lidar>                Points3D, one scan in the world frame (per scan time)
//! ```
//! # Timelines
//! `frame` (sequence index of the frame) and `time` (seconds since the sequence start).

use std::path::{Path, PathBuf};

use re_sdk::{RecordingStream, RecordingStreamBuilder};
use re_sdk_types::archetypes::{
    DepthImage, EncodedImage, LineStrips3D, Mesh3D, Pinhole, SeriesLines, SeriesPoints,
    Transform3D, ViewCoordinates,
};
use re_sdk_types::datatypes::{Quaternion, Rgba32};

use crate::ply::TriMesh;
use crate::pose::Pose;
use crate::{Error, PinholeCamera, Result};

/// The application id of relockit recordings; each stage adds its own suffix
/// (`relockit-benchmark`, ...), because the Rerun viewer keeps one layout per application id.
pub const APP_ID: &str = "relockit";
/// Timeline of frame indices.
pub const FRAME_TIMELINE: &str = "frame";
/// Timeline of seconds since the start of a sequence.
pub const TIME_TIMELINE: &str = "time";

pub fn scene_entity(group: &str) -> String {
    format!("world/scene/{group}")
}
pub fn trajectory_entity(seq: &str) -> String {
    format!("world/{seq}/trajectory")
}
pub fn vehicle_entity(seq: &str) -> String {
    format!("world/{seq}/vehicle")
}
pub fn camera_entity(seq: &str, cam: &str) -> String {
    format!("world/{seq}/vehicle/{cam}")
}
pub fn lidar_entity(seq: &str, lidar: &str) -> String {
    format!("world/{seq}/lidar/{lidar}")
}

fn rr_err(e: impl std::fmt::Display) -> Error {
    Error::Other(format!("rerun: {e}"))
}

/// How a recording opens in the viewer: its application id (the viewer keeps one layout per
/// application id, so recordings with different layouts need different ids) and its layout.
pub struct Look {
    pub app_id: String,
    pub blueprint: re_sdk::blueprint::Blueprint,
}

impl Look {
    /// Application id `relockit-<stage>`, the layout of `layout` on `timeline`.
    pub fn new(stage: &str, layout: &crate::viewer::Node, timeline: &str) -> Look {
        Look {
            app_id: format!("{APP_ID}-{stage}"),
            blueprint: layout.blueprint(timeline),
        }
    }
}

/// A recording that writes to `path` (no viewer needed); `recording_id` makes it reproducible.
/// The blueprint of `look` is stored first in the file, so the viewer opens with that layout.
///
/// The `log_time`/`log_tick` timelines are disabled so that only relockit's timelines appear.
pub fn create_recording(path: &Path, recording_id: &str, look: Look) -> Result<RecordingStream> {
    crate::atomic::create_parent(path)?;
    let Look { app_id, blueprint } = look;
    let app = re_sdk::ApplicationId::try_new(app_id.as_str())
        .map_err(|e| Error::Other(format!("application id {app_id:?}: {e}")))?;
    let rec = RecordingStreamBuilder::new(app)
        .recording_id(recording_id)
        .send_properties(false)
        .with_blueprint(blueprint)
        .save(path)
        .map_err(|e| {
            Error::Other(format!(
                "{}: cannot create the recording: {e}",
                path.display()
            ))
        })?;
    rec.set_log_time_enabled(false);
    rec.set_log_tick_enabled(false);
    rec.log_static("world", &ViewCoordinates::RIGHT_HAND_Z_UP())
        .map_err(rr_err)?;
    Ok(rec)
}

/// Sets the `frame` and `time` timelines for the next log calls.
pub fn set_frame(rec: &RecordingStream, frame: usize, time_s: f64) {
    rec.set_time_sequence(FRAME_TIMELINE, frame as i64);
    rec.set_duration_secs(TIME_TIMELINE, time_s);
}

fn transform(pose: &Pose) -> Transform3D {
    let t = pose.translation.vector;
    let q = pose.rotation.coords;
    Transform3D::from_translation_rotation(
        [t.x as f32, t.y as f32, t.z as f32],
        Quaternion::from([q.x as f32, q.y as f32, q.z as f32, q.w as f32]),
    )
}

/// The fixed look of the time series at `entity` (static): a line in `rgb`, 2 ui-points wide,
/// named `label` in the legend, and with `markers` also a marker at every value (for series with
/// few values, e.g. one per checkpoint, which a line alone would not show). The viewer checks
/// look for these colours.
pub fn style_series(
    rec: &RecordingStream,
    entity: &str,
    rgb: [u8; 3],
    label: &str,
    markers: bool,
) -> Result<()> {
    let color = Rgba32::from_rgb(rgb[0], rgb[1], rgb[2]);
    rec.log_static(
        entity,
        &SeriesLines::new()
            .with_colors([color])
            .with_names([label])
            .with_widths([2.0f32]),
    )
    .map_err(rr_err)?;
    if markers {
        rec.log_static(
            entity,
            &SeriesPoints::new()
                .with_colors([color])
                .with_names([label])
                .with_marker_sizes([4.0f32]),
        )
        .map_err(rr_err)?;
    }
    Ok(())
}

/// Logs `parent_from_child` at `entity` (time-varying).
pub fn log_pose(rec: &RecordingStream, entity: &str, parent_from_child: &Pose) -> Result<()> {
    rec.log(entity, &transform(parent_from_child))
        .map_err(rr_err)
}

/// Logs `parent_from_child` at `entity` once for all times.
pub fn log_pose_static(
    rec: &RecordingStream,
    entity: &str,
    parent_from_child: &Pose,
) -> Result<()> {
    rec.log_static(entity, &transform(parent_from_child))
        .map_err(rr_err)
}

/// Logs a pinhole camera (RDF, as relockit's camera frame) at `entity`.
///
/// Rerun puts pixel `(0, 0)` at the top-left *corner*, relockit at the top-left pixel's *centre*,
/// hence the half-pixel shift of the principal point.
pub fn log_pinhole_static(rec: &RecordingStream, entity: &str, cam: &PinholeCamera) -> Result<()> {
    let pinhole = Pinhole::from_focal_length_and_resolution(
        [cam.fx as f32, cam.fy as f32],
        [cam.width as f32, cam.height as f32],
    )
    .with_principal_point([(cam.cx + 0.5) as f32, (cam.cy + 0.5) as f32])
    .with_image_plane_distance(0.5);
    rec.log_static(entity, &pinhole).map_err(rr_err)
}

/// Logs a triangle mesh with one colour.
pub fn log_mesh_static(
    rec: &RecordingStream,
    entity: &str,
    mesh: &TriMesh,
    rgb: [u8; 3],
) -> Result<()> {
    let mut m = Mesh3D::new(mesh.positions.iter().copied())
        .with_triangle_indices(mesh.triangles.iter().copied())
        .with_albedo_factor(re_sdk_types::datatypes::Rgba32::from_rgb(
            rgb[0], rgb[1], rgb[2],
        ));
    if mesh.normals.len() == mesh.positions.len() {
        m = m.with_vertex_normals(mesh.normals.iter().copied());
    }
    rec.log_static(entity, &m).map_err(rr_err)
}

/// How far above the vehicle origin a trajectory is drawn, so that the road does not hide it.
pub const TRAJECTORY_LIFT_M: f64 = 0.3;

/// The radius a trajectory is drawn with, in the viewer's points at any zoom (wide enough to find
/// it between the buildings with the whole town in view).
pub const TRAJECTORY_RADIUS_PT: f32 = 3.0;

/// Logs the positions of `poses` as one line strip, [`TRAJECTORY_LIFT_M`] above them,
/// [`TRAJECTORY_RADIUS_PT`] in radius.
pub fn log_trajectory_static(
    rec: &RecordingStream,
    entity: &str,
    poses: &[Pose],
    rgb: [u8; 3],
) -> Result<()> {
    let strip: Vec<[f32; 3]> = poses
        .iter()
        .map(|p| {
            let t = p.translation.vector;
            [t.x as f32, t.y as f32, (t.z + TRAJECTORY_LIFT_M) as f32]
        })
        .collect();
    let lines = LineStrips3D::new([strip])
        .with_colors([re_sdk_types::datatypes::Rgba32::from_rgb(
            rgb[0], rgb[1], rgb[2],
        )])
        .with_radii([re_sdk_types::components::Radius::new_ui_points(
            TRAJECTORY_RADIUS_PT,
        )]);
    rec.log_static(entity, &lines).map_err(rr_err)
}

/// Logs points (world frame) coloured by intensity in `[0, 1]`.
pub fn log_points(
    rec: &RecordingStream,
    entity: &str,
    points: &[[f32; 3]],
    intensity: &[f32],
) -> Result<()> {
    let colours: Vec<re_sdk_types::datatypes::Rgba32> = intensity
        .iter()
        .map(|i| {
            let v = (i.clamp(0.0, 1.0).sqrt() * 255.0) as u8;
            re_sdk_types::datatypes::Rgba32::from_rgb(v, 255 - v / 2, 255 - v)
        })
        .collect();
    let pts = re_sdk_types::archetypes::Points3D::new(points.iter().copied())
        .with_colors(colours)
        .with_radii([0.03f32]);
    rec.log(entity, &pts).map_err(rr_err)
}

/// Logs an encoded (PNG) image.
pub fn log_encoded_image(rec: &RecordingStream, entity: &str, png: Vec<u8>) -> Result<()> {
    rec.log(entity, &EncodedImage::from_file_contents(png))
        .map_err(rr_err)
}

/// The depth range the colormap of depth images spans: a street seen from a car.
pub const STREET_DEPTH_RANGE_M: [f64; 2] = [0.5, 40.0];

/// Logs 16-bit depth values with their scale (`value = metres * scale`), coloured with Turbo over
/// [`STREET_DEPTH_RANGE_M`] (invalid pixels, 0, stay transparent).
pub fn log_depth(
    rec: &RecordingStream,
    entity: &str,
    values: &[u16],
    width: u32,
    height: u32,
    scale: f64,
) -> Result<()> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    let [near, far] = STREET_DEPTH_RANGE_M;
    let img = DepthImage::from_gray16(bytes, [width, height])
        .with_meter(scale as f32)
        .with_colormap(re_sdk_types::components::Colormap::Turbo)
        .with_depth_range(re_sdk_types::components::ValueRange::new(
            near * scale,
            far * scale,
        ));
    rec.log(entity, &img).map_err(rr_err)
}

/// How long closing a recording may take (`RELOCKIT_RECORDING_TIMEOUT_S`, default 600 s).
fn recording_timeout() -> std::time::Duration {
    let s = std::env::var("RELOCKIT_RECORDING_TIMEOUT_S")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .filter(|v| v.is_finite() && *v > 0.0)
        .unwrap_or(600.0);
    std::time::Duration::from_secs_f64(s)
}

/// Why writing `path` failed, in words: the operating system's own error when a one-byte append
/// fails too (a full disk says "No space left on device"), else the SDK's.
fn diagnose(path: &Path, sdk: &str) -> Error {
    use std::io::Write;
    let probe = std::fs::OpenOptions::new()
        .append(true)
        .open(path)
        .and_then(|mut f| f.write_all(b"\0").and_then(|()| f.sync_all()));
    match probe {
        Err(e) => Error::io(path, e),
        Ok(()) => Error::format(path, format!("writing the Rerun recording failed: {sdk}")),
    }
}

/// Flushes and closes the recording written to `path`. Never waits forever: the flush and the
/// close each have [`recording_timeout`], and an error of the SDK's writer thread (a full disk)
/// is reported naming the file.
pub fn finish(rec: RecordingStream, path: &Path) -> Result<()> {
    let timeout = recording_timeout();
    if let Err(e) = rec.flush_with_timeout(timeout) {
        let err = diagnose(path, &e.to_string());
        // Its writer thread may be stuck: do not wait for it in drop.
        std::mem::forget(rec);
        return Err(err);
    }
    // Dropping the stream writes the footer and joins the writer thread: bounded too.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        drop(rec);
        let _ = tx.send(());
    });
    if rx.recv_timeout(timeout).is_err() {
        return Err(diagnose(
            path,
            &format!("closing it took longer than {} s", timeout.as_secs()),
        ));
    }
    Ok(())
}

/// A recording written as `<path>.partial` and renamed to `path` by [`PartialRecording::finish`],
/// so a killed stage never leaves a truncated file under the real name; one dropped unfinished (a
/// stage that failed, a full disk) removes its `.partial` file (a killed process leaves it, and
/// the next run writes it anew).
pub struct PartialRecording {
    pub rec: RecordingStream,
    partial: PathBuf,
    path: PathBuf,
    finished: bool,
}

impl Drop for PartialRecording {
    fn drop(&mut self) {
        if !self.finished {
            drop(std::mem::replace(
                &mut self.rec,
                RecordingStream::disabled(),
            ));
            let _ = std::fs::remove_file(&self.partial);
        }
    }
}

impl PartialRecording {
    pub fn create(path: &Path, recording_id: &str, look: Look) -> Result<PartialRecording> {
        let mut name = path.as_os_str().to_owned();
        name.push(".partial");
        let partial = PathBuf::from(name);
        let rec = create_recording(&partial, recording_id, look)?;
        Ok(PartialRecording {
            rec,
            partial,
            path: path.to_path_buf(),
            finished: false,
        })
    }

    /// Flushes, closes and renames the recording; returns its final path (on an error the
    /// `.partial` file is removed).
    pub fn finish(mut self) -> Result<PathBuf> {
        let rec = std::mem::replace(&mut self.rec, RecordingStream::disabled());
        finish(rec, &self.partial)?;
        std::fs::rename(&self.partial, &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.finished = true;
        Ok(self.path.clone())
    }
}
