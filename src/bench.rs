//! `relockit bench track` and `relockit bench align` (`bench train` is in `train.rs`).

use std::path::Path;

use anyhow::{Context, Result};

use crate::rayon_threads;

/// Direct tracking of a synthetic pair: time per pair and error, by mode and channels.
pub fn bench_track(size: u32, dims: &[usize], points: &[usize], repeats: usize) -> Result<()> {
    println!(
        "direct tracking of a synthetic {size}x{size} pair (DSO's levels, known motion 0.14 m), {} threads:",
        rayon_threads()
    );
    println!(
        "  mode      D  points  all levels  levels  iterations  ms (1 core)  fastest  ms/pair (all cores)  error [m]"
    );
    for t in relockit_track::bench::run(size, dims, points, repeats) {
        println!(
            "  {:<8} {:>2}  {:>6}  {:>10}  {:>6}  {:>10}  {:>11.2}  {:>7.2}  {:>19.2}  {:.5}",
            t.mode,
            t.channels,
            t.points,
            t.points_all_levels,
            t.levels,
            t.iterations,
            t.ms_single,
            t.ms_single_min,
            t.ms_parallel,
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
