//! `relockit bench render SCENE`: what denoising buys. A few views of the scene are rendered at its
//! spp without and with denoising (at one or more denoiser qualities) and at a high spp (the
//! reference), each through the benchmark's own post-processing to the stored 8-bit image; printed:
//! PSNR and SSIM against the reference per mode and images per minute (Mitsuba's time per request:
//! render, depth pass, denoising; and the whole stored image: that, the post-processing and the
//! PNG). The modes take turns view by view, so the machine's load falls
//! on all of them alike; the first render of each mode after a scene load, which compiles the
//! kernels, is not timed. `compare.png` shows every view plain | denoised | reference.

use std::path::Path;

use image::RgbImage;
use serde::Serialize;

use crate::config::{DenoiseQuality, load_scene};
use crate::pipeline::{build_manifest, extra_textures, image_seed, read_f32, write_static};
use crate::plan::build_plan;
use crate::render::pyenv;
use crate::render::scene::{mitsuba_to_world, scene_dict};
use crate::render::worker::{RenderRequest, Timeouts, Worker};
use crate::{GenError, Result};
use relockit_core::dataset::Layout;

/// One way of rendering a view.
struct Mode {
    name: String,
    spp: u32,
    denoise: Option<DenoiseQuality>,
    /// Another path tracer than the scene's: (`max_depth`, `rr_depth`).
    path: Option<(u32, u32)>,
}

/// One way of rendering, over all the views.
#[derive(Clone, Debug, Serialize)]
pub struct ModeFigures {
    pub mode: String,
    pub spp: u32,
    /// The denoiser's quality, or none (plain).
    pub denoise: Option<String>,
    /// Per view, dB against the reference (absent for the reference itself).
    pub psnr_db: Vec<f64>,
    /// Per view, SSIM of the luma against the reference's ([`ssim`]).
    pub ssim: Vec<f64>,
    pub images_per_min: f64,
    /// Mitsuba's time over all views (render, depth pass, denoising).
    pub seconds: f64,
    /// The whole stored image over all views: Mitsuba's time, reading its output, relockit's
    /// post-processing and the PNG write.
    pub whole_image_seconds: f64,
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

/// SSIM of the luma of `a` against `reference` (`image-compare`'s mean SSIM over 8x8 windows,
/// K1 = 0.01, K2 = 0.03): 1 for equal images.
pub fn ssim(a: &RgbImage, reference: &RgbImage) -> f64 {
    image_compare::gray_similarity_structure(
        &image_compare::Algorithm::MSSIMSimple,
        &image::imageops::grayscale(a),
        &image::imageops::grayscale(reference),
    )
    .map(|s| s.score)
    .unwrap_or(f64::NAN)
}

/// What `relockit bench render` renders.
#[derive(Clone, Debug, Default)]
pub struct RenderBenchOptions {
    /// Sequences to take the views from (none: the scene's first).
    pub sequences: Vec<String>,
    /// Cameras (none: all).
    pub cameras: Vec<String>,
    pub frames: Vec<usize>,
    /// Denoiser qualities (none: the scene's `denoise_quality`).
    pub qualities: Vec<DenoiseQuality>,
    pub reference_spp: u32,
    /// The spp of the time base, relockit's setting before denoising (none: the scene's).
    pub before_spp: Option<u32>,
}

/// Renders the views `o` names of `scene_path`: relockit's setting before denoising (the time
/// base: `before_spp`, Russian roulette from depth 5, plain), the scene's setting plain and
/// denoised at each quality, and the reference; the static scene files and the images go to
/// `out` (`mode-<k>/<sequence>_<camera>_<frame>.png`, and `compare.png`).
pub fn bench_render(
    scene_path: &Path,
    o: &RenderBenchOptions,
    out: &Path,
    say: &dyn Fn(&str),
) -> Result<RenderBench> {
    let (sequences, cameras, frames, qualities, reference_spp) = (
        &o.sequences[..],
        &o.cameras[..],
        &o.frames[..],
        &o.qualities[..],
        o.reference_spp,
    );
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
    worker.set_image_size(
        r.width,
        r.height,
        reference_spp.max(r.spp).max(o.before_spp.unwrap_or(0)),
    );
    let manifest = build_manifest(&scene, &plan, &worker.info, Default::default());
    write_static(&layout, &scene, &plan, &manifest)?;
    let abs = |p: std::path::PathBuf| {
        std::path::absolute(&p).map_err(|e| relockit_core::Error::io(&p, e))
    };
    let qualities: Vec<DenoiseQuality> = if qualities.is_empty() {
        vec![r.denoise_quality]
    } else {
        qualities.to_vec()
    };
    let max_depth = r.max_bounces + 1;
    // The reference is last. The first is the base of the time ratios: relockit's setting before
    // denoising (Russian roulette from depth 5), shown on its own only when the scene differs.
    let before_spp = o.before_spp.unwrap_or(r.spp);
    let mut modes: Vec<Mode> = Vec::new();
    if r.rr_depth != 5 || before_spp != r.spp {
        modes.push(Mode {
            name: format!("{before_spp} spp, rr_depth 5 (before)"),
            spp: before_spp,
            denoise: None,
            path: Some((max_depth, 5)),
        });
    }
    modes.push(Mode {
        name: format!("{} spp, rr_depth {}", r.spp, r.rr_depth),
        spp: r.spp,
        denoise: None,
        path: None,
    });
    modes.extend(qualities.iter().map(|&q| Mode {
        name: format!(
            "{} spp, rr_depth {}, denoised ({})",
            r.spp,
            r.rr_depth,
            q.name()
        ),
        spp: r.spp,
        denoise: Some(q),
        path: None,
    }));
    // The reference without Russian roulette: the converged image without the roulette's noise.
    modes.push(Mode {
        name: format!("{reference_spp} spp (reference, no roulette)"),
        spp: reference_spp,
        denoise: None,
        path: Some((max_depth, max_depth)),
    });
    let n_modes = modes.len();
    let mut views: Vec<(usize, usize, usize)> = Vec::new();
    for &q in &seqs {
        for &f in frames {
            views.extend(cams.iter().map(|&c| (q, f, c)));
        }
    }
    for k in 0..n_modes {
        let dir = out.join(format!("mode-{k}"));
        std::fs::create_dir_all(&dir).map_err(|e| relockit_core::Error::io(&dir, e))?;
    }
    say(&format!(
        "rendering {} views in {n_modes} modes, interleaved view by view",
        views.len()
    ));
    let mut images: Vec<Vec<RgbImage>> = vec![Vec::new(); n_modes];
    let mut seconds = vec![0.0f64; n_modes];
    let mut whole = vec![0.0f64; n_modes];
    let mut loaded = None;
    for (v, &(seq, frame, cam)) in views.iter().enumerate() {
        let s = &plan.sequences[seq];
        let c = &plan.rig.cameras[cam];
        let request = |k: usize| -> Result<RenderRequest> {
            let dir = out.join(format!("mode-{k}"));
            // The reference gets its own noise; the scene-spp modes share theirs.
            let salt = if k + 1 == n_modes {
                "reference"
            } else {
                "mitsuba"
            };
            Ok(RenderRequest {
                to_world: mitsuba_to_world(&(s.poses[frame] * c.vehicle_from_cam)),
                spp: modes[k].spp,
                seed: (image_seed(&scene, &plan, seq, cam, frame, salt) & 0x7fff_ffff) as u32,
                max_depth_m: r.max_depth_m,
                denoise: modes[k].denoise,
                path: modes[k].path,
                rgb_out: abs(dir.join("rgb.f32"))?,
                depth_out: abs(dir.join("depth.f32"))?,
            })
        };
        let what = |k: usize| {
            format!(
                "rendering {} {} frame {frame} at {}",
                s.info.name, c.name, modes[k].name
            )
        };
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
            // The first render of each mode after a scene load compiles its kernels: not timed.
            for k in 0..n_modes - 1 {
                worker.send_render(&request(k)?, &what(k))?;
                worker.recv_render(&what(k))?;
            }
        }
        // Modes in turn, view by view (the starting mode rotates), so a slower or faster spell
        // of a busy machine falls on every mode alike.
        for i in 0..n_modes {
            let k = (v + i) % n_modes;
            let req = request(k)?;
            let t_image = std::time::Instant::now();
            worker.send_render(&req, &what(k))?;
            seconds[k] += worker.recv_render(&what(k))?;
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
                &out.join(format!("mode-{k}"))
                    .join(format!("{}_{}_{frame:06}.png", s.info.name, c.name)),
                &img,
            )?;
            whole[k] += t_image.elapsed().as_secs_f64();
            images[k].push(img);
        }
        say(&format!("view {} of {} done", v + 1, views.len()));
    }
    for k in 0..n_modes {
        let dir = out.join(format!("mode-{k}"));
        let _ = std::fs::remove_file(dir.join("rgb.f32"));
        let _ = std::fs::remove_file(dir.join("depth.f32"));
    }
    let rates: Vec<f64> = seconds
        .iter()
        .map(|&t| 60.0 * views.len() as f64 / t.max(1e-9))
        .collect();
    let reference = &images[n_modes - 1];
    // compare.png: a row per view, plain | denoised (each quality) | reference.
    if let Some(first) = reference.first() {
        let (w, h) = first.dimensions();
        let mut sheet = RgbImage::new(n_modes as u32 * w, h * views.len() as u32);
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
        .map(|(k, m)| {
            let against = |f: &dyn Fn(&RgbImage, &RgbImage) -> f64| -> Vec<f64> {
                if k + 1 == n_modes {
                    Vec::new()
                } else {
                    images[k]
                        .iter()
                        .zip(reference)
                        .map(|(a, b)| f(a, b))
                        .collect()
                }
            };
            ModeFigures {
                mode: m.name.clone(),
                spp: m.spp,
                denoise: m.denoise.map(|q| q.name().to_string()),
                psnr_db: against(&psnr),
                ssim: against(&ssim),
                images_per_min: rates[k],
                seconds: seconds[k],
                whole_image_seconds: whole[k],
            }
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
