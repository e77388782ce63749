//! The Rerun recording of a generated benchmark: scene meshes, trajectories, the rig's cameras as
//! pinholes on the vehicle, and the images and depth over time (entity tree in `relockit_core::viz`).
//! Written from the files on disk, so a resumed run records exactly what the dataset holds.

use std::path::Path;

use image::ImageFormat;
use relockit_core::dataset::{Layout, SequenceInfo};
use relockit_core::viewer::{Expect, Kind, Node, include};
use relockit_core::viz;

use crate::plan::Plan;
use crate::{GenError, Result};

fn colour_of(group: &crate::town::MeshGroup, plan: &Plan) -> [u8; 3] {
    crate::town::material_albedo(&group.material, &plan.town)
        .map(|v| (crate::postprocess::linear_to_srgb(v).clamp(0.0, 1.0) * 255.0) as u8)
}

/// The colour of the trajectories.
pub const TRAJECTORY_RGB: [u8; 3] = [230, 120, 20];

/// The viewer layout of a benchmark recording: the town in 3D (meshes, every trajectory, and the
/// rig, its camera frusta and lidar scans of `featured` at the selected frame) beside the cameras
/// of `featured` in tabs: their RGB images, their depth (Turbo colormap), and the first camera in
/// every weather of `featured`'s route. The timeline is `frame`.
pub fn viewer_layout(sequences: &[SequenceInfo], featured: &str, cameras: &[String]) -> Node {
    // The grass reaches 60 m beyond the streets: without it the viewer's first camera frames the
    // town itself, not a field with the town in the middle.
    let mut town = vec![
        "+ world/scene/**".to_owned(),
        "- world/scene/ground".to_owned(),
    ];
    town.extend(include(
        &sequences
            .iter()
            .map(|s| viz::trajectory_entity(&s.name))
            .collect::<Vec<_>>(),
        false,
    ));
    town.push(format!("+ world/{featured}/**"));
    // Depth under a pinhole would be drawn as a point cloud: the images show it.
    town.extend(
        cameras
            .iter()
            .map(|c| format!("- {}/depth", viz::camera_entity(featured, c))),
    );
    let columns = if cameras.len() > 4 { 3 } else { 2 };
    let images = |what: &str| -> Vec<Node> {
        cameras
            .iter()
            .map(|c| {
                Node::view(
                    &format!("{c} {what}"),
                    Kind::Spatial2D,
                    &viz::camera_entity(featured, c),
                    &[format!("+ $origin/{what}")],
                    Expect::Picture,
                )
            })
            .collect()
    };
    let route = sequences
        .iter()
        .find(|s| s.name == featured)
        .map(|s| s.route.clone());
    let weathers: Vec<Node> = match (route, cameras.first()) {
        (Some(route), Some(cam)) => sequences
            .iter()
            .filter(|s| s.route == route)
            .map(|s| {
                Node::view(
                    &s.weather,
                    Kind::Spatial2D,
                    &viz::camera_entity(&s.name, cam),
                    &["+ $origin/rgb".to_owned()],
                    Expect::Picture,
                )
            })
            .collect(),
        _ => Vec::new(),
    };
    let mut tabs = vec![
        Node::grid(columns, images("rgb")).named(&format!("{featured}: RGB")),
        Node::grid(columns, images("depth")).named(&format!("{featured}: depth")),
    ];
    if weathers.len() > 1 {
        let n = weathers.len() as u32;
        tabs.push(Node::grid(n.min(3), weathers).named(&format!(
            "{}, every weather",
            cameras.first().map(String::as_str).unwrap_or("")
        )));
    }
    Node::row(vec![
        (
            1.1,
            Node::view(
                "town",
                Kind::Spatial3D,
                "world",
                &town,
                Expect::Colour(TRAJECTORY_RGB, 0.0003),
            ),
        ),
        (1.0, Node::tabs(tabs)),
    ])
}

/// What to record and where.
pub struct RecordingJob<'a> {
    pub layout: &'a Layout,
    pub plan: &'a Plan,
    pub depth_scale: f64,
    pub fps: f64,
    /// `(sequence index, frame)` to record.
    pub frames: &'a [(usize, usize)],
    /// Log images of every n-th frame (0 = none).
    pub image_every: usize,
    pub recording_id: &'a str,
    pub path: &'a Path,
    /// The scene, for its lidars (None: no lidar in the recording).
    pub scene: Option<&'a crate::config::LoadedScene>,
}

/// The lidar scans taken during the recorded frames, in the world frame.
fn log_lidar(rec: &re_sdk::RecordingStream, job: &RecordingJob) -> Result<()> {
    let Some(scene) = job.scene else {
        return Ok(());
    };
    let frames: std::collections::BTreeSet<(usize, usize)> = job.frames.iter().copied().collect();
    for (si, seq) in job.plan.sequences.iter().enumerate() {
        for lidar in &scene.config.lidars {
            let vehicle_from_lidar = lidar.vehicle_from_lidar();
            for (k, &t) in crate::sensors::scan_times(seq, lidar, job.fps)
                .iter()
                .enumerate()
            {
                let frame =
                    ((t * job.fps + 1e-9).floor() as usize).min(seq.poses.len().saturating_sub(1));
                if !frames.contains(&(si, frame)) {
                    continue;
                }
                let path = job.layout.lidar_scan(&seq.info.name, &lidar.name, k);
                let cloud = relockit_core::pointcloud::read_ply_cloud(&path)?;
                let world_from_lidar = seq.pose_at(&scene.config.motion, t) * vehicle_from_lidar;
                let pts: Vec<[f32; 3]> = cloud
                    .points
                    .iter()
                    .map(|p| {
                        let w = world_from_lidar
                            * nalgebra::Point3::new(
                                f64::from(p[0]),
                                f64::from(p[1]),
                                f64::from(p[2]),
                            );
                        [w.x as f32, w.y as f32, w.z as f32]
                    })
                    .collect();
                viz::set_frame(rec, frame, t);
                viz::log_points(
                    rec,
                    &viz::lidar_entity(&seq.info.name, &lidar.name),
                    &pts,
                    &cloud.intensity,
                )?;
            }
        }
    }
    Ok(())
}

/// Writes the recording of `job.frames` to `job.path`.
pub fn write_recording(job: &RecordingJob) -> Result<()> {
    let RecordingJob {
        layout,
        plan,
        depth_scale,
        fps,
        frames,
        image_every,
        recording_id,
        path,
        scene: _,
    } = *job;
    // The featured sequence: the first one this recording (shard) has frames of.
    let infos: Vec<SequenceInfo> = plan.sequences.iter().map(|s| s.info.clone()).collect();
    let featured = frames
        .first()
        .map(|&(si, _)| infos[si].name.clone())
        .unwrap_or_default();
    let cameras: Vec<String> = plan.rig.cameras.iter().map(|c| c.name.clone()).collect();
    let look = viz::Look::new(
        "benchmark",
        &viewer_layout(&infos, &featured, &cameras),
        viz::FRAME_TIMELINE,
    );
    // Written beside the target and renamed when complete: a killed run leaves no broken recording.
    let part = viz::PartialRecording::create(path, recording_id, look)?;
    let rec = &part.rec;
    for (name, group) in &plan.town.groups {
        viz::log_mesh_static(
            rec,
            &viz::scene_entity(name),
            &group.mesh,
            colour_of(group, plan),
        )?;
    }
    for seq in &plan.sequences {
        let name = &seq.info.name;
        viz::log_trajectory_static(
            rec,
            &viz::trajectory_entity(name),
            &seq.poses,
            TRAJECTORY_RGB,
        )?;
        for cam in &plan.rig.cameras {
            let e = viz::camera_entity(name, &cam.name);
            viz::log_pose_static(rec, &e, &cam.vehicle_from_cam)?;
            viz::log_pinhole_static(rec, &e, &cam.intrinsics)?;
        }
    }
    log_lidar(rec, job)?;
    for &(si, frame) in frames {
        let seq = &plan.sequences[si];
        let name = &seq.info.name;
        viz::set_frame(rec, frame, frame as f64 / fps);
        viz::log_pose(rec, &viz::vehicle_entity(name), &seq.poses[frame])?;
        if image_every == 0 || frame % image_every != 0 {
            continue;
        }
        for cam in &plan.rig.cameras {
            let e = viz::camera_entity(name, &cam.name);
            let rgb_path = layout.rgb(name, &cam.name, frame);
            let png =
                std::fs::read(&rgb_path).map_err(|e| relockit_core::Error::io(&rgb_path, e))?;
            viz::log_encoded_image(rec, &format!("{e}/rgb"), png)?;
            let depth_path = layout.depth(name, &cam.name, frame);
            let bytes =
                std::fs::read(&depth_path).map_err(|e| relockit_core::Error::io(&depth_path, e))?;
            let img = image::load_from_memory_with_format(&bytes, ImageFormat::Png)
                .map_err(|err| GenError::Other(format!("{}: {err}", depth_path.display())))?;
            let depth = img.into_luma16();
            viz::log_depth(
                rec,
                &format!("{e}/depth"),
                depth.as_raw(),
                depth.width(),
                depth.height(),
                depth_scale,
            )?;
        }
    }
    part.finish()?;
    Ok(())
}
