//! `relockit`: one binary, one subcommand per job.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use relockit_gen::pipeline::{GenerateOptions, Shard, generate};

#[derive(Parser, Debug)]
#[command(
    name = "relockit",
    version,
    about = "Multi-weather relocalization research toolkit"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Render a multi-weather benchmark (RGB, exact depth, poses) from a scene file with Mitsuba 3.
    ///
    /// Re-running the same command resumes: only missing images are rendered.
    GenerateBenchmark {
        /// Scene file (TOML).
        #[arg(default_value = "scenes/smoke.toml")]
        scene: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "benchmark")]
        out: PathBuf,
        /// Render only slice I of N (e.g. 0/8); shards written into one folder form one dataset.
        #[arg(long, default_value = "0/1")]
        shard: Shard,
        /// Stop after rendering this many images (the rest is rendered by a later run).
        #[arg(long)]
        max_images: Option<usize>,
        /// No progress bar.
        #[arg(long)]
        no_progress: bool,
    },
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: &Cli) -> Result<()> {
    match &cli.command {
        Command::GenerateBenchmark {
            scene,
            out,
            shard,
            max_images,
            no_progress,
        } => {
            if !scene.is_file() {
                bail!(
                    "scene file {} not found: give a scene file, or run from the repository root for the default scenes/smoke.toml",
                    scene.display()
                );
            }
            let opts = GenerateOptions {
                shard: *shard,
                max_images: *max_images,
                progress: !no_progress,
            };
            let say = |msg: &str| eprintln!("{msg}");
            let s = generate(scene, out, &opts, &say)
                .with_context(|| format!("generating the benchmark of {}", scene.display()))?;
            println!("benchmark written to {}", s.out.display());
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
    }
}
