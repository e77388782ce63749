//! `generate-benchmark`: plan, write the static parts of the dataset, render what is missing
//! through the Mitsuba worker, post-process and write images atomically, then the recording.
//!
//! Resumable: an image counts as done when its RGB and depth files decode at the camera's size
//! (they are written atomically, so a killed run leaves none half-written); a re-run renders only
//! the rest. Same scene
//! file + seed + Mitsuba variant = byte-identical files (the recording and `logs/` aside).
//! Sharding: `--shard i/N` renders the i-th contiguous slice of all (sequence, frame) items; shards
//! write the same static files and manifest, so shards written into one folder form one dataset.
//!
//! One frame's render and its files are `pipeline/frames.rs`.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

use relockit_core::dataset::{
    FORMAT_VERSION, Layout, Manifest, RendererInfo, RigInfo, SceneInfo, ToolInfo, WeatherInfo,
};
use relockit_core::depth::{DepthMap, write_depth_png};
use relockit_core::image_io::write_rgb_png;
use relockit_core::pose_io::{StampedPose, write_tum};
use relockit_core::{TOOL_VERSION, atomic, ply};

use crate::config::{LoadedScene, load_scene};
use crate::plan::{Plan, build_plan};
use crate::render::pyenv;
use crate::render::scene::{mitsuba_to_world, scene_dict, texture_file};
use crate::render::worker::{RenderRequest, Worker};
use crate::textures::{SurfaceKind, weather_changes, weather_variant};
use crate::{GenError, Result, stable_hash};

pub use relockit_core::shard::Shard;

mod frames;
use frames::Renderer;
pub(crate) use frames::read_f32;

/// Options of one run.
#[derive(Clone, Debug)]
pub struct GenerateOptions {
    pub shard: Shard,
    /// Stop after rendering this many images (for tests of interrupted runs and for timing).
    pub max_images: Option<usize>,
    /// Show a progress bar (when stderr is a terminal; plain lines otherwise).
    pub progress: bool,
    /// Lidar, odometry, poses and pairs only: no Mitsuba, no images or depth (the manifest's
    /// renderer is `none`), for measuring the alignment over many towns cheaply.
    pub lidar_only: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        GenerateOptions {
            shard: Shard::ALL,
            max_images: None,
            progress: true,
            lidar_only: false,
        }
    }
}

/// What a run did and how fast.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    pub out: PathBuf,
    pub recording: Option<PathBuf>,
    pub variant: String,
    pub variant_reason: String,
    pub images_in_shard: usize,
    pub images_rendered: usize,
    pub images_skipped: usize,
    /// Wall time of the render loop (scene loads excluded), seconds.
    pub render_loop_s: f64,
    /// Mitsuba's own time for the same images (RGB + depth pass), seconds.
    pub mitsuba_s: f64,
    pub scene_load_s: f64,
    pub total_s: f64,
    pub peak_rss_mib: f64,
    pub worker_peak_rss_mib: f64,
    pub lidar: crate::sensors::LidarStats,
}

impl Summary {
    /// Images per minute of the render loop.
    pub fn images_per_minute(&self) -> f64 {
        if self.render_loop_s > 0.0 {
            self.images_rendered as f64 * 60.0 / self.render_loop_s
        } else {
            0.0
        }
    }
    /// relockit's time beyond Mitsuba's, relative to Mitsuba's.
    pub fn overhead(&self) -> f64 {
        if self.mitsuba_s > 0.0 {
            (self.render_loop_s - self.mitsuba_s) / self.mitsuba_s
        } else {
            0.0
        }
    }
}

/// One image: sequence index, frame, camera index.
#[derive(Clone, Copy, Debug)]
struct Job {
    seq: usize,
    frame: usize,
    cam: usize,
}

/// Generates (or resumes) the benchmark of the scene file `scene_path` into `out`.
pub fn generate(
    scene_path: &Path,
    out: &Path,
    opts: &GenerateOptions,
    say: &dyn Fn(&str),
) -> Result<Summary> {
    let t_start = Instant::now();
    let scene = load_scene(scene_path)?;
    let plan = build_plan(&scene, &extra_textures(&scene)?)?;
    let layout = Layout::new(out);
    crate::out_folder::check_out_folder(&layout, scene_path)?;
    std::fs::create_dir_all(out).map_err(|e| relockit_core::Error::io(out, e))?;
    let _lock = crate::out_folder::lock_shard(&layout, opts.shard)?;
    atomic::remove_stray_temps(out);
    if opts.lidar_only {
        return generate_lidar_only(&scene, &plan, &layout, opts, say, t_start);
    }
    let setup = pyenv::setup(say)?;
    say(&format!(
        "Mitsuba variant {} ({})",
        setup.variant, setup.reason
    ));
    let logs = out.join("logs");
    let shard_name = format!("shard-{}-of-{}", opts.shard.index, opts.shard.count);
    let mut worker = Worker::start(
        &setup,
        &logs.join(format!("worker-{shard_name}.log")),
        crate::render::worker::Timeouts::from_env(),
    )?;
    let r = &scene.config.render;
    worker.set_image_size(r.width, r.height, r.spp);
    let (pairs, pair_stats) = crate::sensors::pairs_and_stats(&scene, &plan);
    let manifest = build_manifest(&scene, &plan, &worker.info, pair_stats);
    crate::out_folder::check_existing(&layout, &manifest)?;
    write_static(&layout, &scene, &plan, &manifest)?;
    crate::sensors::write_sensor_files(&layout, &scene, &plan, &pairs)?;

    // The shard's items and the images still missing.
    let items: Vec<(usize, usize)> = plan
        .sequences
        .iter()
        .enumerate()
        .flat_map(|(si, s)| (0..s.info.num_frames).map(move |f| (si, f)))
        .collect();
    let shard_items = &items[opts.shard.range(items.len())];
    let n_cams = plan.rig.cameras.len();
    // An image counts as done only when both files decode at the camera's size (a PNG cut off by
    // a full disk or a copy is rendered again, and named).
    let r = &scene.config.render;
    let candidates: Vec<Job> = shard_items
        .iter()
        .flat_map(|&(seq, frame)| (0..n_cams).map(move |cam| Job { seq, frame, cam }))
        .collect();
    let done: Vec<Option<String>> = {
        use rayon::prelude::*;
        candidates
            .par_iter()
            .map(|j| {
                let (s, c) = (
                    &plan.sequences[j.seq].info.name,
                    &plan.rig.cameras[j.cam].name,
                );
                let (rgb, depth) = (layout.rgb(s, c, j.frame), layout.depth(s, c, j.frame));
                if !(rgb.is_file() && depth.is_file()) {
                    return Some(String::new());
                }
                let size = Some((r.width, r.height));
                relockit_core::image_io::read_rgb_png(&rgb, size)
                    .err()
                    .or_else(|| {
                        relockit_core::depth::read_depth_png(&depth, r.depth_scale, size).err()
                    })
                    .map(|e| e.to_string())
            })
            .collect()
    };
    let mut jobs: Vec<Job> = Vec::new();
    let mut skipped = 0;
    for (job, problem) in candidates.into_iter().zip(done) {
        match problem {
            None => skipped += 1,
            Some(why) => {
                if !why.is_empty() {
                    say(&format!("damaged image, rendering it again: {why}"));
                }
                jobs.push(job);
            }
        }
    }
    // One scene load per weather: group the jobs by weather (stable, so still deterministic).
    let weather_index: BTreeMap<&str, usize> = scene
        .weathers
        .iter()
        .enumerate()
        .map(|(i, (n, _))| (n.as_str(), i))
        .collect();
    jobs.sort_by_key(|j| weather_index[plan.sequences[j.seq].info.weather.as_str()]);
    let stopped_early = opts.max_images.is_some_and(|m| m < jobs.len());
    if let Some(m) = opts.max_images {
        jobs.truncate(m);
    }
    let lidar = simulate_lidars_of_shard(&layout, &scene, &plan, shard_items, opts.progress, say)?;
    let images_in_shard = shard_items.len() * n_cams;
    say(&format!(
        "{} images in this shard: {} to render, {} already done",
        images_in_shard,
        jobs.len(),
        skipped
    ));

    // The worker's raw renders, in a folder of this process alone (shards may run side by side).
    let tmp_root = out.join(".tmp");
    crate::out_folder::remove_dead_render_folders(&tmp_root);
    let tmp_dir = tmp_root.join(crate::out_folder::process_tag());
    std::fs::create_dir_all(&tmp_dir).map_err(|e| relockit_core::Error::io(&tmp_dir, e))?;
    let progress =
        relockit_core::progress::Progress::new(jobs.len(), 0, opts.progress, "rendered", "images");
    let mut renderer = Renderer {
        worker: &mut worker,
        plan: &plan,
        scene: &scene,
        layout: &layout,
        tmp_dir: &tmp_dir,
        mitsuba_s: 0.0,
        load_s: 0.0,
        loop_s: 0.0,
    };
    renderer.render_all(&jobs, &progress)?;
    progress.finish();
    let (loop_s, mitsuba_s, load_s) = (renderer.loop_s, renderer.mitsuba_s, renderer.load_s);
    let worker_peak = worker_peak_rss(&mut worker);
    drop(worker);
    let _ = std::fs::remove_dir_all(&tmp_dir);
    let _ = std::fs::remove_dir(&tmp_root); // only when no other process renders here

    let recording_path = layout.recording(Some((opts.shard.index, opts.shard.count)));
    let recording = if !stopped_early {
        say("writing the Rerun recording");
        let rec_id = format!(
            "{}-{}-shard-{}-of-{}",
            scene.config.name, scene.config.seed, opts.shard.index, opts.shard.count
        );
        crate::recording::write_recording(&crate::recording::RecordingJob {
            layout: &layout,
            plan: &plan,
            depth_scale: manifest.depth_scale,
            fps: manifest.fps,
            frames: shard_items,
            image_every: scene.config.recording.image_every,
            recording_id: &rec_id,
            path: &recording_path,
            scene: Some(&scene),
        })?;
        Some(recording_path)
    } else {
        None
    };
    let summary = Summary {
        out: out.to_path_buf(),
        recording,
        variant: setup.variant.clone(),
        variant_reason: setup.reason.clone(),
        images_in_shard,
        images_rendered: jobs.len(),
        images_skipped: skipped,
        render_loop_s: loop_s,
        mitsuba_s,
        scene_load_s: load_s,
        total_s: t_start.elapsed().as_secs_f64(),
        peak_rss_mib: relockit_core::memory::peak_rss_mib().unwrap_or(0.0),
        worker_peak_rss_mib: worker_peak,
        lidar,
    };
    let timing = logs.join(format!(
        "timing-shard-{}-of-{}.json",
        opts.shard.index, opts.shard.count
    ));
    let text =
        serde_json::to_string_pretty(&summary).map_err(|e| GenError::Other(e.to_string()))?;
    atomic::write_bytes(&timing, text.as_bytes())?;
    Ok(summary)
}

/// [`generate`] without images: the static files, the manifest (renderer `none`), lidar,
/// odometry and pairs of the shard.
fn generate_lidar_only(
    scene: &LoadedScene,
    plan: &Plan,
    layout: &Layout,
    opts: &GenerateOptions,
    say: &dyn Fn(&str),
    t_start: Instant,
) -> Result<Summary> {
    let (pairs, pair_stats) = crate::sensors::pairs_and_stats(scene, plan);
    let info = crate::render::worker::WorkerInfo {
        mitsuba: String::new(),
        drjit: String::new(),
        variant: String::new(),
    };
    let mut manifest = build_manifest(scene, plan, &info, pair_stats);
    manifest.renderer.name = relockit_core::dataset::NO_RENDERER.into();
    crate::out_folder::check_existing(layout, &manifest)?;
    write_static(layout, scene, plan, &manifest)?;
    crate::sensors::write_sensor_files(layout, scene, plan, &pairs)?;
    let items: Vec<(usize, usize)> = plan
        .sequences
        .iter()
        .enumerate()
        .flat_map(|(si, s)| (0..s.info.num_frames).map(move |f| (si, f)))
        .collect();
    let shard_items = &items[opts.shard.range(items.len())];
    let lidar = simulate_lidars_of_shard(layout, scene, plan, shard_items, opts.progress, say)?;
    Ok(Summary {
        out: layout.root.clone(),
        recording: None,
        variant: String::new(),
        variant_reason: "lidar only: no images".into(),
        images_in_shard: 0,
        images_rendered: 0,
        images_skipped: 0,
        render_loop_s: 0.0,
        mitsuba_s: 0.0,
        scene_load_s: 0.0,
        total_s: t_start.elapsed().as_secs_f64(),
        peak_rss_mib: relockit_core::memory::peak_rss_mib().unwrap_or(0.0),
        worker_peak_rss_mib: 0.0,
        lidar,
    })
}

fn worker_peak_rss(worker: &mut Worker) -> f64 {
    worker
        .stats()
        .ok()
        .and_then(|v| v.get("max_rss_kib").and_then(serde_json::Value::as_f64))
        .map_or(0.0, |k| k / 1024.0)
}

/// The scene's extra facade textures (`town.extra_facade_textures`), decoded.
pub(crate) fn extra_textures(scene: &LoadedScene) -> Result<Vec<image::RgbImage>> {
    scene
        .extra_textures
        .iter()
        .map(|p| {
            image::open(p)
                .map(|i| i.to_rgb8())
                .map_err(|e| GenError::Other(format!("{}: {e}", p.display())))
        })
        .collect()
}

/// The manifest of the whole dataset (the same for every shard).
pub(crate) fn build_manifest(
    scene: &LoadedScene,
    plan: &Plan,
    info: &crate::render::worker::WorkerInfo,
    pairs: BTreeMap<String, relockit_core::dataset::PairStats>,
) -> Manifest {
    let cfg = &scene.config;
    let mut splits: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for s in &plan.sequences {
        splits
            .entry(s.info.split.clone())
            .or_default()
            .push(s.info.name.clone());
    }
    Manifest {
        format_version: FORMAT_VERSION,
        tool: ToolInfo {
            name: "relockit".into(),
            version: TOOL_VERSION.into(),
        },
        renderer: RendererInfo {
            name: "mitsuba".into(),
            version: info.mitsuba.clone(),
            drjit_version: info.drjit.clone(),
            variant: info.variant.clone(),
        },
        scene: SceneInfo {
            name: cfg.name.clone(),
            seed: cfg.seed,
            config: "scene.toml".into(),
            meshes: plan
                .town
                .groups
                .keys()
                .map(|g| (g.clone(), format!("scene/meshes/{g}.ply")))
                .collect(),
        },
        depth_scale: cfg.render.depth_scale,
        max_depth_m: cfg.render.max_depth_m,
        fps: cfg.fps,
        weathers: scene
            .weathers
            .iter()
            .map(|(n, w)| WeatherInfo {
                name: n.clone(),
                description: w.description.clone(),
            })
            .collect(),
        rig: RigInfo(plan.rig.clone()),
        sequences: plan.sequences.iter().map(|s| s.info.clone()).collect(),
        splits,
        lidars: crate::sensors::lidar_infos(scene),
        odometry: Some(crate::sensors::odometry_info(scene)),
        reference_weather: cfg.reference_weather().to_string(),
        pairs,
    }
}

/// Scene config, meshes, textures (with weather variants), poses and the manifest.
pub(crate) fn write_static(
    layout: &Layout,
    scene: &LoadedScene,
    plan: &Plan,
    manifest: &Manifest,
) -> Result<()> {
    let mut resolved = scene.config.clone();
    resolved.town.extra_facade_textures = (0..scene.extra_textures.len())
        .map(|k| PathBuf::from(format!("scene/textures/facade_extra_{k}.png")))
        .collect();
    atomic::write_bytes(&layout.scene_config(), resolved.to_toml()?.as_bytes())?;
    for (name, group) in &plan.town.groups {
        ply::write_ply_mesh(
            &layout.meshes_dir().join(format!("{name}.ply")),
            &group.mesh,
        )?;
    }
    let ground: BTreeSet<&str> = plan
        .town
        .groups
        .values()
        .filter(|g| g.material.kind == SurfaceKind::Ground)
        .filter_map(|g| g.material.texture.as_deref())
        .collect();
    for (name, img) in &plan.town.textures {
        relockit_core::image_io::write_rgb_png(
            &layout.textures_dir().join(format!("{name}.png")),
            img,
        )?;
        if !ground.contains(name.as_str()) {
            continue;
        }
        for (wname, weather) in &scene.weathers {
            if weather_changes(SurfaceKind::Ground, weather) {
                let seed = stable_hash(&[
                    &scene.config.seed.to_le_bytes(),
                    name.as_bytes(),
                    wname.as_bytes(),
                ]);
                let variant = weather_variant(img, weather, seed);
                write_rgb_png(
                    &layout.textures_dir().join(texture_file(name, wname, true)),
                    &variant,
                )?;
            }
        }
    }
    for seq in &plan.sequences {
        let stamped: Vec<StampedPose> = seq
            .poses
            .iter()
            .enumerate()
            .map(|(k, p)| StampedPose {
                timestamp: k as f64 / scene.config.fps,
                pose: *p,
            })
            .collect();
        write_tum(&layout.poses(&seq.info.name), &stamped)?;
    }
    manifest.write(&layout.manifest())?;
    Ok(())
}

/// The seed of one image's render (`salt` "mitsuba") or post-processing ("post").
pub(crate) fn image_seed(
    scene: &LoadedScene,
    plan: &Plan,
    seq: usize,
    cam: usize,
    frame: usize,
    salt: &str,
) -> u64 {
    stable_hash(&[
        &scene.config.seed.to_le_bytes(),
        plan.sequences[seq].info.name.as_bytes(),
        plan.rig.cameras[cam].name.as_bytes(),
        &frame.to_le_bytes(),
        salt.as_bytes(),
    ])
}

/// Lidar scans of the shard's frames, with a progress bar (a line per 10 % in logs).
fn simulate_lidars_of_shard(
    layout: &Layout,
    scene: &LoadedScene,
    plan: &Plan,
    items: &[(usize, usize)],
    progress: bool,
    say: &dyn Fn(&str),
) -> Result<crate::sensors::LidarStats> {
    let reflectivity = |group: &str| {
        plan.town.groups.get(group).map_or(0.5, |g| {
            let a = crate::town::material_albedo(&g.material, &plan.town);
            ((a[0] + a[1] + a[2]) / 3.0).clamp(0.02, 1.0) as f32
        })
    };
    let stats =
        crate::sensors::simulate_lidars(layout, scene, plan, items, &reflectivity, progress)?;
    if stats.scans > 0 {
        say(&format!(
            "lidar: {} scans, {} rays in {:.1} s ({:.2} M rays/s)",
            stats.scans,
            stats.rays,
            stats.seconds,
            stats.rays_per_second() / 1e6
        ));
    }
    Ok(stats)
}
