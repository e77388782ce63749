//! `relockit generate-benchmark`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use relockit_gen::pipeline::{GenerateOptions, Shard, generate};

/// Renders (or resumes) the benchmark of `scene` into `out` and prints what it did.
pub fn generate_benchmark(
    scene: &Path,
    out: &Path,
    shard: Shard,
    max_images: Option<usize>,
    progress: bool,
    lidar_only: bool,
) -> Result<()> {
    if !scene.is_file() {
        bail!(
            "scene file {} not found: give a scene file, or run from the repository root for the default scenes/smoke.toml",
            scene.display()
        );
    }
    let opts = GenerateOptions {
        shard,
        max_images,
        progress,
        lidar_only,
    };
    let say = |msg: &str| eprintln!("{msg}");
    let s = generate(scene, out, &opts, &say)
        .with_context(|| format!("generating the benchmark of {}", scene.display()))?;
    println!("benchmark written to {}", s.out.display());
    if lidar_only {
        println!(
            "  lidar only: {} scans, no images ({:.1} s)",
            s.lidar.scans, s.total_s
        );
        return Ok(());
    }
    println!(
        "  {} images in this shard: {} rendered now, {} already there",
        s.images_in_shard, s.images_rendered, s.images_skipped
    );
    if s.images_rendered > 0 {
        println!(
            "  {:.1} images/min; render loop {:.1} s, Mitsuba {:.1} s (relockit overhead {:.1} %), scene loads {:.1} s, total {:.1} s",
            s.images_per_minute(),
            s.render_loop_s,
            s.mitsuba_s,
            100.0 * s.overhead(),
            s.scene_load_s,
            s.total_s
        );
    }
    println!(
        "  peak memory: relockit {:.0} MiB, Mitsuba worker {:.0} MiB; variant {}",
        s.peak_rss_mib, s.worker_peak_rss_mib, s.variant
    );
    match &s.recording {
        Some(r) => println!(
            "look at it in the Rerun viewer:  rerun {}   (viewer: pip install rerun-sdk==0.36.3)",
            r.display()
        ),
        None => {
            println!("stopped early (--max-images): run the same command again to finish")
        }
    }
    Ok(())
}
