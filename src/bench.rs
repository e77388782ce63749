//! `relockit bench track`, `relockit bench align` and `relockit bench render` (`bench train` is in
//! `train.rs`).

use std::path::Path;

use anyhow::{Context, Result};

use crate::rayon_threads;

/// Direct tracking of a synthetic pair: time per pair and error, by mode and channels; with
/// `runs` > 1 every case is timed once per run and the median (range) of the runs' medians shown.
pub fn bench_track(
    size: u32,
    dims: &[usize],
    points: &[usize],
    repeats: usize,
    runs: usize,
) -> Result<()> {
    let runs = runs.max(1);
    println!(
        "direct tracking of a synthetic {size}x{size} pair (DSO's levels, known motion 0.14 m), {} threads, {runs} run(s) of {repeats} tracks per case:",
        rayon_threads()
    );
    let all: Vec<Vec<relockit_track::bench::TrackTiming>> = (0..runs)
        .map(|_| relockit_track::bench::run(size, dims, points, repeats))
        .collect();
    let range = if runs > 1 { "  runs' range [ms]" } else { "" };
    println!(
        "  mode      D  points  all levels  levels  iterations  ms (1 core)  fastest  ms/pair (all cores)  error [m]{range}"
    );
    for (k, t) in all[0].iter().enumerate() {
        let mut medians: Vec<f64> = all.iter().map(|r| r[k].ms_single).collect();
        medians.sort_by(f64::total_cmp);
        let mut parallel: Vec<f64> = all.iter().map(|r| r[k].ms_parallel).collect();
        parallel.sort_by(f64::total_cmp);
        let fastest = all
            .iter()
            .map(|r| r[k].ms_single_min)
            .fold(f64::INFINITY, f64::min);
        let spread = if runs > 1 {
            format!("  {:.2}-{:.2}", medians[0], medians[runs - 1])
        } else {
            String::new()
        };
        println!(
            "  {:<8} {:>2}  {:>6}  {:>10}  {:>6}  {:>10}  {:>11.2}  {:>7.2}  {:>19.2}  {:.5}{spread}",
            t.mode,
            t.channels,
            t.points,
            t.points_all_levels,
            t.levels,
            t.iterations,
            medians[runs / 2],
            fastest,
            parallel[runs / 2],
            t.translation_error_m
        );
    }
    Ok(())
}

/// Each alignment stage timed on a fixed synthetic street pair; the clouds go to `out`.
pub fn bench_align(out: &Path, trials: usize) -> Result<()> {
    let r = relockit_align::bench::bench_align(out, trials).context("bench align")?;
    println!(
        "relockit align on {} source / {} target points (median of {} trials, {} threads):",
        r.source_points,
        r.target_points,
        r.trials,
        rayon_threads()
    );
    println!(
        "  voxel downsample {:.3} s, normals {:.3} s, FPFH {:.3} s (each: target at 1 m)",
        r.downsample_s, r.normals_s, r.fpfh_s
    );
    println!(
        "  global registration (both clouds: features, matching, RANSAC) {:.3} s, ICP {:.3} s, global + ICP {:.3} s",
        r.global_s, r.icp_s, r.total_s
    );
    println!(
        "  trial 0: global error {:.3} m / {:.3} deg; after ICP {:.5} m / {:.4} deg (fitness {:.3})",
        r.global_translation_error_m,
        r.global_rotation_error_deg,
        r.translation_error_m,
        r.rotation_error_deg,
        r.icp_fitness
    );
    println!(
        "  right (< 0.1 m and 1 deg after ICP) in {} of {} trials",
        r.successes, r.trials
    );
    let report = out.join("relockit.json");
    std::fs::write(&report, serde_json::to_string_pretty(&r)?)
        .with_context(|| report.display().to_string())?;
    println!(
        "  clouds and truth in {}; compare: python bench/open3d_align.py {}",
        out.display(),
        out.display()
    );
    Ok(())
}

pub fn bench_render(
    scene: &Path,
    opts: relockit_gen::bench_render::RenderBenchOptions,
    qualities: &[String],
    out: &Path,
) -> Result<()> {
    use relockit_gen::config::DenoiseQuality;
    let say = |m: &str| eprintln!("{m}");
    let qualities = qualities
        .iter()
        .map(|q| {
            DenoiseQuality::from_name(q).ok_or_else(|| {
                let names: Vec<&str> = DenoiseQuality::ALL.iter().map(|q| q.name()).collect();
                anyhow::anyhow!(
                    "--quality {q}: not a denoiser quality ({})",
                    names.join(", ")
                )
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let opts = relockit_gen::bench_render::RenderBenchOptions { qualities, ..opts };
    let r = relockit_gen::bench_render::bench_render(scene, &opts, out, &say)
        .with_context(|| format!("bench render {}", scene.display()))?;
    println!(
        "{} views of {} ({}x{}; sequences {}; frames {:?}; cameras {}), PSNR of the stored 8-bit images against the reference:",
        r.sequences.len() * r.cameras.len() * r.frames.len(),
        r.scene,
        r.width,
        r.height,
        r.sequences.join(", "),
        r.frames,
        r.cameras.join(", ")
    );
    println!(
        "| mode | PSNR mean dB | min | max | SSIM mean | min | images/min | Mitsuba time / plain | whole image / plain |"
    );
    println!("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    let plain_s = r.modes.first().map_or(f64::NAN, |m| m.seconds);
    let plain_whole = r.modes.first().map_or(f64::NAN, |m| m.whole_image_seconds);
    for m in &r.modes {
        let stats = |p: &[f64]| {
            let mean = p.iter().sum::<f64>() / p.len() as f64;
            let min = p.iter().copied().fold(f64::INFINITY, f64::min);
            let max = p.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            (mean, min, max)
        };
        let ratio = m.seconds / plain_s;
        let whole = m.whole_image_seconds / plain_whole;
        if m.psnr_db.is_empty() {
            println!(
                "| {} | | | | | | {:.1} | {ratio:.2}x | {whole:.2}x |",
                m.mode, m.images_per_min
            );
        } else {
            let (mean, min, max) = stats(&m.psnr_db);
            let (smean, smin, _) = stats(&m.ssim);
            println!(
                "| {} | {mean:.2} | {min:.2} | {max:.2} | {smean:.4} | {smin:.4} | {:.1} | {ratio:.2}x | {whole:.2}x |",
                m.mode, m.images_per_min
            );
        }
    }
    println!("images and render-bench.json in {}", out.display());
    Ok(())
}
