//! `relockit bench render SCENE`: what denoising buys. A few views of the scene are rendered at its
//! spp without and with denoising and at a high spp (the reference), each through the benchmark's
//! own post-processing to the stored 8-bit image; printed: PSNR against the reference per mode and
//! images per minute (Mitsuba's time per request: render, depth pass, denoising; for the two
//! scene-spp modes the first render after each scene load, which compiles the kernels, is not
//! timed). `compare.png`
//! shows every view plain | denoised | reference.

use std::path::Path;

use image::RgbImage;
use serde::Serialize;

use crate::config::load_scene;
use crate::pipeline::{build_manifest, extra_textures, image_seed, read_f32, write_static};
use crate::plan::build_plan;
use crate::render::pyenv;
use crate::render::scene::{mitsuba_to_world, scene_dict};
use crate::render::worker::{RenderRequest, Timeouts, Worker};
use crate::{GenError, Result};
use relockit_core::dataset::Layout;

/// One way of rendering, over all the views.
#[derive(Clone, Debug, Serialize)]
pub struct ModeFigures {
    pub mode: String,
    pub spp: u32,
    pub denoise: bool,
    /// Per view, dB against the reference (absent for the reference itself).
    pub psnr_db: Vec<f64>,
    pub images_per_min: f64,
}

#[derive(Clone, Debug, Serialize)]
pub struct RenderBench {
    pub scene: String,
    pub sequences: Vec<String>,
    pub frames: Vec<usize>,
    pub cameras: Vec<String>,
    pub width: u32,
    pub height: u32,
    pub modes: Vec<ModeFigures>,
}

/// PSNR of `a` against `reference` over all channels, dB (8-bit peak).
pub fn psnr(a: &RgbImage, reference: &RgbImage) -> f64 {
    let (sum, n) =
        a.as_raw()
            .iter()
            .zip(reference.as_raw())
            .fold((0.0f64, 0usize), |(s, n), (&x, &y)| {
                let d = f64::from(x) - f64::from(y);
                (s + d * d, n + 1)
            });
    let mse = sum / n.max(1) as f64;
    if mse == 0.0 {
        f64::INFINITY
    } else {
        10.0 * (255.0f64 * 255.0 / mse).log10()
    }
}

/// Renders frames `frames` of `cameras` (none: all) of `sequences` (none: the first) of `scene_path`
/// in the three modes; the static scene files and the images go to `out`
/// (`mode-<k>/<sequence>_<camera>_<frame>.png`, and `compare.png`).
pub fn bench_render(
    scene_path: &Path,
    sequences: &[String],
    cameras: &[String],
    frames: &[usize],
    reference_spp: u32,
    out: &Path,
    say: &dyn Fn(&str),
) -> Result<RenderBench> {
    let scene = load_scene(scene_path)?;
    let plan = build_plan(&scene, &extra_textures(&scene)?)?;
    let known = |what: &str, names: Vec<&str>| {
        format!(
            "{}: no {what} (it has: {})",
            scene_path.display(),
            names.join(", ")
        )
    };
    let seqs: Vec<usize> = if sequences.is_empty() {
        vec![0]
    } else {
        sequences
            .iter()
            .map(|name| {
                plan.sequences
                    .iter()
                    .position(|s| &s.info.name == name)
                    .ok_or_else(|| {
                        GenError::Other(known(
                            &format!("sequence '{name}'"),
                            plan.sequences
                                .iter()
                                .map(|s| s.info.name.as_str())
                                .collect(),
                        ))
                    })
            })
            .collect::<Result<_>>()?
    };
    let cams: Vec<usize> = if cameras.is_empty() {
        (0..plan.rig.cameras.len()).collect()
    } else {
        cameras
            .iter()
            .map(|name| {
                plan.rig
                    .cameras
                    .iter()
                    .position(|c| &c.name == name)
                    .ok_or_else(|| {
                        GenError::Other(known(
                            &format!("camera '{name}'"),
                            plan.rig.cameras.iter().map(|c| c.name.as_str()).collect(),
                        ))
                    })
            })
            .collect::<Result<_>>()?
    };
    for &q in &seqs {
        let s = &plan.sequences[q];
        if let Some(f) = frames.iter().find(|&&f| f >= s.info.num_frames) {
            return Err(GenError::Other(format!(
                "frame {f} is beyond sequence {} ({} frames)",
                s.info.name, s.info.num_frames
            )));
        }
    }
    let layout = Layout::new(out);
    std::fs::create_dir_all(out).map_err(|e| relockit_core::Error::io(out, e))?;
    let setup = pyenv::setup(say)?;
    let mut worker = Worker::start(&setup, &out.join("worker.log"), Timeouts::from_env())?;
    let r = &scene.config.render;
    worker.set_image_size(r.width, r.height, reference_spp.max(r.spp));
    let manifest = build_manifest(&scene, &plan, &worker.info, Default::default());
    write_static(&layout, &scene, &plan, &manifest)?;
    let abs = |p: std::path::PathBuf| {
        std::path::absolute(&p).map_err(|e| relockit_core::Error::io(&p, e))
    };
    let modes = [
        (format!("{} spp", r.spp), r.spp, false),
        (format!("{} spp, denoised", r.spp), r.spp, true),
        (
            format!("{reference_spp} spp (reference)"),
            reference_spp,
            false,
        ),
    ];
    let mut views: Vec<(usize, usize, usize)> = Vec::new();
    for &q in &seqs {
        for &f in frames {
            views.extend(cams.iter().map(|&c| (q, f, c)));
        }
    }
    let mut images: Vec<Vec<RgbImage>> = Vec::new();
    let mut rates = Vec::new();
    for (k, (name, spp, denoise)) in modes.iter().enumerate() {
        say(&format!("rendering {} views at {name}", views.len()));
        let dir = out.join(format!("mode-{k}"));
        std::fs::create_dir_all(&dir).map_err(|e| relockit_core::Error::io(&dir, e))?;
        let mut seconds = 0.0;
        let mut imgs = Vec::new();
        let mut loaded = None;
        let mut warm_up = false;
        for &(seq, frame, cam) in &views {
            let s = &plan.sequences[seq];
            if loaded != Some(seq) {
                let dict = scene_dict(
                    &plan.town,
                    &abs(layout.meshes_dir())?,
                    &abs(layout.textures_dir())?,
                    &s.info.weather,
                    &s.weather,
                    r,
                );
                worker.load(
                    &dict,
                    &format!("loading the scene for weather {}", s.info.weather),
                )?;
                loaded = Some(seq);
                warm_up = k < 2;
            }
            let c = &plan.rig.cameras[cam];
            // The reference gets its own noise; the two scene-spp modes share theirs.
            let salt = if k == 2 { "reference" } else { "mitsuba" };
            let req = RenderRequest {
                to_world: mitsuba_to_world(&(s.poses[frame] * c.vehicle_from_cam)),
                spp: *spp,
                seed: (image_seed(&scene, &plan, seq, cam, frame, salt) & 0x7fff_ffff) as u32,
                max_depth_m: r.max_depth_m,
                denoise: *denoise,
                rgb_out: abs(dir.join("rgb.f32"))?,
                depth_out: abs(dir.join("depth.f32"))?,
            };
            let what = format!(
                "rendering {} {} frame {frame} at {name}",
                s.info.name, c.name
            );
            if warm_up {
                // The first render after a scene load compiles Mitsuba's kernels: not timed.
                worker.send_render(&req, &what)?;
                worker.recv_render(&what)?;
                warm_up = false;
            }
            worker.send_render(&req, &what)?;
            seconds += worker.recv_render(&what)?;
            let n = (c.intrinsics.width * c.intrinsics.height) as usize;
            let rgb = read_f32(&req.rgb_out, 3 * n)?;
            let depth = read_f32(&req.depth_out, n)?;
            let img = crate::postprocess::finish_image(
                &rgb,
                &depth,
                &c.intrinsics,
                &s.weather,
                image_seed(&scene, &plan, seq, cam, frame, "post"),
            );
            relockit_core::image_io::write_rgb_png(
                &dir.join(format!("{}_{}_{frame:06}.png", s.info.name, c.name)),
                &img,
            )?;
            imgs.push(img);
        }
        let _ = std::fs::remove_file(dir.join("rgb.f32"));
        let _ = std::fs::remove_file(dir.join("depth.f32"));
        rates.push(60.0 * views.len() as f64 / seconds.max(1e-9));
        images.push(imgs);
    }
    let reference = &images[2];
    // compare.png: a row per view, plain | denoised | reference.
    if let Some(first) = reference.first() {
        let (w, h) = first.dimensions();
        let mut sheet = RgbImage::new(3 * w, h * views.len() as u32);
        for (v, _) in views.iter().enumerate() {
            for (k, imgs) in images.iter().enumerate() {
                image::imageops::replace(
                    &mut sheet,
                    &imgs[v],
                    i64::from(k as u32 * w),
                    i64::from(v as u32 * h),
                );
            }
        }
        relockit_core::image_io::write_rgb_png(&out.join("compare.png"), &sheet)?;
    }
    let figures = modes
        .iter()
        .enumerate()
        .map(|(k, (name, spp, denoise))| ModeFigures {
            mode: name.clone(),
            spp: *spp,
            denoise: *denoise,
            psnr_db: if k == 2 {
                Vec::new()
            } else {
                images[k]
                    .iter()
                    .zip(reference)
                    .map(|(a, b)| psnr(a, b))
                    .collect()
            },
            images_per_min: rates[k],
        })
        .collect();
    let report = RenderBench {
        scene: scene.config.name.clone(),
        sequences: seqs
            .iter()
            .map(|&q| plan.sequences[q].info.name.clone())
            .collect(),
        frames: frames.to_vec(),
        cameras: cams
            .iter()
            .map(|&c| plan.rig.cameras[c].name.clone())
            .collect(),
        width: r.width,
        height: r.height,
        modes: figures,
    };
    relockit_core::atomic::write_bytes(
        &out.join("render-bench.json"),
        serde_json::to_string_pretty(&report)
            .map_err(|e| GenError::Other(e.to_string()))?
            .as_bytes(),
    )?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn psnr_of_known_errors() {
        let a = RgbImage::from_pixel(4, 4, image::Rgb([100, 100, 100]));
        assert!(psnr(&a, &a).is_infinite());
        // Every value off by 1: MSE 1, PSNR = 20 log10(255).
        let b = RgbImage::from_pixel(4, 4, image::Rgb([101, 99, 101]));
        assert!((psnr(&a, &b) - 20.0 * 255f64.log10()).abs() < 1e-9);
    }
}
