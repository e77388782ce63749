//! `relockit`: one binary, one subcommand per job.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use relockit_gen::pipeline::{GenerateOptions, Shard, generate};

mod reproduce;
mod track;
mod train;
mod view;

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
    /// Align sequences with lidar (accumulation along odometry, global registration, ICP), write
    /// the estimated inter-sequence poses, their error against the exact truth, and pixel
    /// correspondences for training.
    AlignSequences {
        /// Benchmark folder (or give --reference-dir and --query-dir for sequences in the generic format).
        #[arg(required_unless_present = "reference_dir")]
        benchmark: Option<PathBuf>,
        /// Reference sequence.
        #[arg(long, required_unless_present_any = ["all", "reference_dir"])]
        reference: Option<String>,
        /// Query sequence.
        #[arg(long, required_unless_present_any = ["all", "reference_dir"])]
        query: Option<String>,
        /// A reference sequence in the generic format (scans/, timestamps.txt, odometry.txt, vehicle_from_lidar.txt).
        #[arg(long, requires_all = ["query_dir", "out"], conflicts_with_all = ["benchmark", "all"])]
        reference_dir: Option<PathBuf>,
        /// A query sequence in the generic format.
        #[arg(long, requires = "reference_dir")]
        query_dir: Option<PathBuf>,
        /// Generic format: a pair every this many metres of query travel.
        #[arg(long, default_value_t = 5.0)]
        step_m: f64,
        /// Every query sequence against its route's reference sequence.
        #[arg(long, conflicts_with_all = ["reference", "query"])]
        all: bool,
        /// Rough first pose `refvehicle_from_queryvehicle` as "tx ty tz yaw_deg" (else global registration).
        #[arg(long)]
        init: Option<String>,
        /// Correspondences from the `aligned` poses or the benchmark's `ground_truth`.
        #[arg(long, default_value = "aligned")]
        correspondences_from: String,
        /// Accumulate the scans along the sequence's `odometry` file, or along `lidar` odometry
        /// estimated from its 3D lidar scans (KISS-ICP style).
        #[arg(long, default_value = "odometry")]
        odometry: String,
        /// Output folder (default: BENCHMARK/alignment).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Train a GN-Net feature network (Siamese U-Net, Gauss-Newton + contrastive loss) on the
    /// benchmark's training split, using the correspondences of `align-sequences`.
    ///
    /// Checkpoints go to OUT/checkpoints, the best one (on the validation split) to OUT/best;
    /// `--resume` continues a killed run exactly.
    Train {
        /// Benchmark folder.
        #[arg(default_value = "benchmark")]
        benchmark: PathBuf,
        /// Alignment folder with the correspondences (default: BENCHMARK/alignment).
        #[arg(long)]
        alignment: Option<PathBuf>,
        /// Run folder (default: BENCHMARK/training/gn, .../contrastive or .../gn-only by loss).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Training config (TOML; only the values to change), instead of --preset.
        #[arg(long)]
        config: Option<PathBuf>,
        /// `default` (2-core CPU, minutes) or `paper` (GPU).
        #[arg(long, default_value = "default")]
        preset: String,
        /// Loss: both (GN-Net), contrastive (the paper's ablation) or gn.
        #[arg(long)]
        loss: Option<String>,
        /// Optimizer steps (overrides the config).
        #[arg(long)]
        steps: Option<usize>,
        /// Random seed (overrides the config).
        #[arg(long)]
        seed: Option<u64>,
        /// Continue the run in OUT from its newest checkpoint.
        #[arg(long)]
        resume: bool,
        /// Compute device: cpu, or cuda in a build with `--features cuda`.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Do not write OUT/recording.rrd.
        #[arg(long)]
        no_recording: bool,
        /// No progress bar.
        #[arg(long)]
        no_progress: bool,
    },
    /// Open every Rerun recording under a relockit folder (benchmark, alignment, training run,
    /// evaluation) in one viewer; without a `rerun` on the PATH, print the command instead.
    View {
        #[arg(default_value = "benchmark")]
        folder: PathBuf,
        /// Only print the viewer command.
        #[arg(long)]
        print: bool,
    },
    /// Write the feature pyramid of an image (level_L.npy, shape (H, W, D)) and a PCA picture.
    Features {
        /// Checkpoint folder (RUN/best or RUN/checkpoints/step-N).
        checkpoint: PathBuf,
        /// An RGB PNG.
        image: PathBuf,
        /// Output folder.
        #[arg(long, default_value = "features")]
        out: PathBuf,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Track one pair of a split (direct image alignment from identity) and print the result.
    Track {
        #[arg(default_value = "benchmark")]
        benchmark: PathBuf,
        #[arg(long, default_value = "test")]
        split: String,
        /// Row of pairs/SPLIT.csv (0-based).
        #[arg(long, default_value_t = 0)]
        pair: usize,
        /// gray, indirect or features:<checkpoint folder>.
        #[arg(long, default_value = "gray")]
        method: String,
        /// Tracker config (TOML; only the values to change).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// The relocalization-tracking benchmark: every pair of a split, every method, from identity;
    /// results.csv per method, summary.json/md, cumulative-error plots and a Rerun recording.
    ///
    /// Re-running resumes: pairs already in a method's results.csv are kept.
    Evaluate {
        #[arg(default_value = "benchmark")]
        benchmark: PathBuf,
        #[arg(long, default_value = "test")]
        split: String,
        /// gray, indirect, features:<checkpoint folder> (repeat the flag for several methods); a
        /// suffix @L tracks on at most L pyramid levels (e.g. gray@2).
        #[arg(long = "method", default_values_t = vec!["gray".to_string()])]
        methods: Vec<String>,
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output folder (default: BENCHMARK/evaluation/SPLIT).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Only every N-th pair of the split.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Only the first N pairs (of those).
        #[arg(long)]
        limit: Option<usize>,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// The whole experiment for a preset (smoke, medium, paper): generate, align, train GN-Net and
    /// the contrastive-only ablation, evaluate gray, both models and the indirect baseline on the
    /// test split, and write a report (tables, plots, alignment accuracy, timings, configs).
    ///
    /// Re-running continues where a killed run stopped; damaged intermediate files are named and redone.
    Reproduce {
        /// smoke (minutes), medium (hours on 2 cores) or paper (a cluster and a GPU).
        #[arg(default_value = "smoke")]
        preset: String,
        /// Output folder (default: runs/PRESET).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Training steps of each model (default: the preset's).
        #[arg(long)]
        steps: Option<usize>,
        /// Training and feature device: cpu, or cuda in a build with `--features cuda`.
        #[arg(long, default_value = "cpu")]
        device: String,
        /// No progress bars.
        #[arg(long)]
        no_progress: bool,
    },
    /// Lidar odometry (KISS-ICP style: constant velocity, voxel-hash local map, adaptive threshold,
    /// robust point-to-point ICP) from a sequence's 3D lidar scans: writes a TUM trajectory
    /// (`odom_from_vehicle` at the scan times) and prints the time per scan and, for a generated
    /// sequence, the drift against the ground truth (KITTI's relative translation error).
    LidarOdometry {
        /// Benchmark folder (or give --dir for a sequence in the generic format).
        #[arg(required_unless_present = "dir")]
        benchmark: Option<PathBuf>,
        /// Sequence of the benchmark.
        #[arg(long, required_unless_present = "dir")]
        sequence: Option<String>,
        /// The benchmark's 3D lidar.
        #[arg(long, default_value = "spinning")]
        lidar: String,
        /// A sequence in the generic format (scans/, timestamps.txt, vehicle_from_lidar.txt).
        #[arg(long, conflicts_with_all = ["benchmark", "sequence"])]
        dir: Option<PathBuf>,
        /// Trajectory file (default: BENCHMARK/lidar_odometry/SEQ.txt or DIR/lidar_odometry.txt).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Deskew each scan with the predicted motion.
        #[arg(long)]
        deskew: bool,
        /// Odometry settings (TOML, `align/src/odometry.rs` `OdometryConfig`; only what changes).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long)]
        no_progress: bool,
    },
    /// Import real recordings into relockit's generic sequence format (for `align-sequences
    /// --reference-dir/--query-dir` and `lidar-odometry --dir`).
    Import {
        #[command(subcommand)]
        what: ImportCommand,
    },
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        what: BenchCommand,
    },
}

#[derive(Subcommand, Debug)]
enum ImportCommand {
    /// An Oxford RobotCar drive as its SDK documents it: 2D laser scans (`lms_front/<t>.bin`),
    /// visual odometry (`vo/vo.csv`), the SDK's `extrinsics/`, and the Bayer centre stereo images.
    Robotcar {
        /// The drive's folder.
        folder: PathBuf,
        /// The sequence folder to write (generic format).
        #[arg(long)]
        out: PathBuf,
        /// The 2D laser.
        #[arg(long, default_value = "lms_front")]
        lidar: String,
        /// The SDK's extrinsics folder (default: FOLDER/extrinsics).
        #[arg(long)]
        extrinsics: Option<PathBuf>,
        /// At most this many demosaiced images (default: all; 0: none).
        #[arg(long)]
        max_images: Option<usize>,
    },
}

#[derive(Subcommand, Debug)]
enum BenchCommand {
    /// Time the direct tracker on a synthetic pair with exact truth: gray and D-channel features,
    /// several point counts, one core and all cores.
    Track {
        /// Image side in pixels.
        #[arg(long, default_value_t = 512)]
        size: u32,
        /// Feature channels to time (comma-separated).
        #[arg(long, default_value = "1,4,16,32", value_delimiter = ',')]
        dims: Vec<usize>,
        /// Reference points at level 0 (comma-separated).
        #[arg(long, default_value = "1000,2000,4000", value_delimiter = ',')]
        points: Vec<usize>,
        #[arg(long, default_value_t = 5)]
        repeats: usize,
    },
    /// Time training steps (forward + backward + Adam) on synthetic images of a preset's size.
    Train {
        /// `default` or `paper`.
        #[arg(long, default_value = "default")]
        preset: String,
        /// A training config file instead of the preset.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Image side in pixels (default: 128 for `default`, 512 for `paper`).
        #[arg(long)]
        size: Option<u32>,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 5)]
        steps: usize,
        #[arg(long, default_value = "cpu")]
        device: String,
    },
    /// Time each registration stage on a fixed synthetic street pair with a known transform; the
    /// clouds are written as PLY for `bench/open3d_align.py`.
    Align {
        /// Where the clouds and the report go.
        #[arg(long, default_value = "bench-out/align")]
        out: PathBuf,
        /// Trials: different known transforms of the same street, up to 5 (median times are reported).
        #[arg(long, default_value_t = 5)]
        trials: usize,
    },
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn parse_init(s: &str) -> Result<relockit_core::pose::Pose> {
    let v: Vec<f64> = s
        .split_whitespace()
        .map(str::parse)
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--init {s:?}: expected four numbers \"tx ty tz yaw_deg\""))?;
    if v.len() != 4 || v.iter().any(|x| !x.is_finite()) {
        bail!("--init {s:?}: expected four finite numbers \"tx ty tz yaw_deg\"");
    }
    Ok(relockit_core::pose::from_translation_ypr(
        nalgebra::Vector3::new(v[0], v[1], v[2]),
        v[3].to_radians(),
        0.0,
        0.0,
    ))
}

/// Every query sequence with its route's reference-weather sequence: `(reference, query)`.
fn all_alignment_pairs(ds: &relockit_core::dataset::Dataset) -> Vec<(String, String)> {
    let m = &ds.manifest;
    let mut v = Vec::new();
    for r in m
        .sequences
        .iter()
        .filter(|s| s.weather == m.reference_weather)
    {
        for q in m
            .sequences
            .iter()
            .filter(|s| s.route == r.route && s.name != r.name)
        {
            v.push((r.name.clone(), q.name.clone()));
        }
    }
    v
}

fn align(
    benchmark: &std::path::Path,
    pairs: &[(String, String)],
    init: Option<&str>,
    correspondences_from: &str,
    odometry: &str,
    out: Option<&std::path::Path>,
) -> Result<()> {
    use relockit_align::pipeline::{AlignConfig, align_sequences};
    if !["aligned", "ground_truth"].contains(&correspondences_from) {
        bail!("--correspondences-from {correspondences_from:?}: use aligned or ground_truth");
    }
    let ds = relockit_core::dataset::Dataset::open(benchmark)
        .with_context(|| format!("opening {}", benchmark.display()))?;
    let init = init.map(parse_init).transpose()?;
    if !["odometry", "lidar"].contains(&odometry) {
        bail!("--odometry {odometry:?}: use odometry (the sequence's file) or lidar");
    }
    let cfg = AlignConfig {
        correspondences_from: correspondences_from.to_string(),
        odometry: odometry.to_string(),
        ..AlignConfig::default()
    };
    let root = out
        .map(std::path::Path::to_path_buf)
        .unwrap_or_else(|| benchmark.join("alignment"));
    let say = |m: &str| eprintln!("{m}");
    for (r, q) in pairs {
        let dir = root.join(format!("{r}__{q}"));
        let s = align_sequences(&ds, r, q, init, &cfg, &dir, &say)
            .with_context(|| format!("aligning {q} to {r}"))?;
        println!(
            "{q} -> {r}: {} frame pairs, {} could not be aligned; output in {}",
            s.frame_pairs,
            s.failed,
            s.out.display()
        );
        if let Some(e) = &s.errors {
            println!(
                "  error against the exact truth ({} of {} camera pairs aligned): translation median {:.3} m, p95 {:.3} m, max {:.3} m; rotation median {:.3} deg, p95 {:.3}, max {:.3}",
                e.aligned,
                e.pairs,
                e.translation_m.median,
                e.translation_m.p95,
                e.translation_m.max,
                e.rotation_deg.median,
                e.rotation_deg.p95,
                e.rotation_deg.max
            );
        }
        println!(
            "  {} correspondence files, {} correspondences; view: rerun {}",
            s.correspondence_files,
            s.correspondences,
            dir.join("recording.rrd").display()
        );
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn lidar_odometry(
    benchmark: Option<&std::path::Path>,
    sequence: Option<&str>,
    lidar: &str,
    dir: Option<&std::path::Path>,
    out: Option<&std::path::Path>,
    deskew: bool,
    config: Option<&std::path::Path>,
    progress: bool,
) -> Result<()> {
    use relockit_align::odometry::{OdometryConfig, run_benchmark, run_generic};
    let mut cfg: OdometryConfig = match config {
        None => OdometryConfig::default(),
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
    };
    cfg.deskew |= deskew;
    let (run, default_out) = match (dir, benchmark, sequence) {
        (Some(d), _, _) => (
            run_generic(d, &cfg, progress)
                .with_context(|| format!("lidar odometry of {}", d.display()))?,
            d.join("lidar_odometry.txt"),
        ),
        (None, Some(b), Some(s)) => {
            let ds = relockit_core::dataset::Dataset::open(b)
                .with_context(|| format!("opening {}", b.display()))?;
            (
                run_benchmark(&ds, s, lidar, &cfg, progress)
                    .with_context(|| format!("lidar odometry of {s}"))?,
                b.join("lidar_odometry").join(format!("{s}.txt")),
            )
        }
        _ => bail!("give a benchmark and --sequence, or --dir"),
    };
    let out = out.map_or(default_out, std::path::Path::to_path_buf);
    relockit_core::atomic::create_parent(&out)?;
    relockit_core::pose_io::write_tum(&out, &run.poses)?;
    let summary = out.with_extension("json");
    let json = serde_json::json!({
        "tool": {"name": "relockit", "version": relockit_core::TOOL_VERSION},
        "config": cfg,
        "run": run,
    });
    relockit_core::atomic::write_bytes(&summary, serde_json::to_string_pretty(&json)?.as_bytes())?;
    println!(
        "{}: {} scans ({:.0} points each), {:.1} ms per scan",
        run.sequence, run.scans, run.points_per_scan, run.ms_per_scan
    );
    if let Some(d) = &run.drift {
        println!(
            "  drift against the ground truth over {:.0} m: {:.2} % translation, {:.3} deg/100 m rotation ({} segments of {:?} m)",
            d.trajectory_m, d.translation_percent, d.rotation_deg_per_100m, d.segments, d.lengths_m
        );
    }
    println!(
        "  trajectory (TUM) in {}, summary in {}",
        out.display(),
        summary.display()
    );
    Ok(())
}

fn run(cli: &Cli) -> Result<()> {
    match &cli.command {
        Command::Train {
            benchmark,
            alignment,
            out,
            config,
            preset,
            loss,
            steps,
            seed,
            resume,
            device,
            no_recording,
            no_progress,
        } => {
            let cfg =
                train::resolve_config(preset, config.as_deref(), loss.as_deref(), *steps, *seed)?;
            train::train(
                benchmark,
                alignment.as_deref(),
                out.as_deref(),
                cfg,
                *resume,
                device,
                !no_recording,
                !no_progress,
            )
        }
        Command::Track {
            benchmark,
            split,
            pair,
            method,
            config,
            device,
        } => track::track_one(benchmark, split, *pair, method, config.as_deref(), device),
        Command::Evaluate {
            benchmark,
            split,
            methods,
            config,
            out,
            every,
            limit,
            device,
        } => track::evaluate(
            benchmark,
            split,
            methods,
            config.as_deref(),
            out.as_deref(),
            relockit_track::evaluate::Subset {
                every: *every,
                limit: *limit,
            },
            device,
        )
        .map(|_| ()),
        Command::View { folder, print } => view::view(folder, *print),
        Command::Import {
            what:
                ImportCommand::Robotcar {
                    folder,
                    out,
                    lidar,
                    extrinsics,
                    max_images,
                },
        } => {
            let s = relockit_align::robotcar::import(
                folder,
                lidar,
                extrinsics.as_deref(),
                out,
                *max_images,
            )
            .with_context(|| format!("importing the RobotCar drive {}", folder.display()))?;
            println!(
                "{}: {} scans ({} outside the visual odometry's span skipped), {} odometry poses, {} images",
                s.out.display(),
                s.scans,
                s.scans_outside_odometry,
                s.odometry_poses,
                s.images
            );
            Ok(())
        }
        Command::LidarOdometry {
            benchmark,
            sequence,
            lidar,
            dir,
            out,
            deskew,
            config,
            no_progress,
        } => lidar_odometry(
            benchmark.as_deref(),
            sequence.as_deref(),
            lidar,
            dir.as_deref(),
            out.as_deref(),
            *deskew,
            config.as_deref(),
            !no_progress,
        ),
        Command::Reproduce {
            preset,
            out,
            steps,
            device,
            no_progress,
        } => reproduce::reproduce(&reproduce::Options {
            preset: preset.clone(),
            out: out
                .clone()
                .unwrap_or_else(|| PathBuf::from("runs").join(preset)),
            steps: *steps,
            device: device.clone(),
            progress: !no_progress,
        }),
        Command::Features {
            checkpoint,
            image,
            out,
            device,
        } => train::features(checkpoint, image, out, device),
        Command::Bench {
            what:
                BenchCommand::Track {
                    size,
                    dims,
                    points,
                    repeats,
                },
        } => {
            println!(
                "direct tracking of a synthetic {size}x{size} pair (5 levels, known motion 0.14 m), {} threads:",
                rayon_threads()
            );
            println!("  mode      D  points  ms (1 core)  ms/pair (all cores)  error [m]");
            for t in relockit_track::bench::run(*size, dims, points, *repeats) {
                println!(
                    "  {:<8} {:>2}  {:>6}  {:>11.2}  {:>19.2}  {:.5}",
                    t.mode, t.channels, t.points, t.ms_single, t.ms_parallel, t.translation_error_m
                );
            }
            Ok(())
        }
        Command::Bench {
            what:
                BenchCommand::Train {
                    preset,
                    config,
                    size,
                    steps,
                    device,
                },
        } => {
            let cfg = train::resolve_config(preset, config.as_deref(), None, None, None)?;
            let size = size.unwrap_or(if preset == "paper" { 512 } else { 128 });
            train::bench(&cfg, size, *steps, device)
        }
        Command::Bench {
            what: BenchCommand::Align { out, trials },
        } => {
            let r = relockit_align::bench::bench_align(out, *trials).context("bench align")?;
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
        Command::AlignSequences {
            reference_dir: Some(rdir),
            query_dir: Some(qdir),
            init,
            out: Some(out),
            step_m,
            ..
        } => {
            let init = init.as_deref().map(parse_init).transpose()?;
            let cfg = relockit_align::pipeline::AlignConfig::default();
            let say = |m: &str| eprintln!("{m}");
            let s =
                relockit_align::pipeline::align_generic(rdir, qdir, init, *step_m, &cfg, out, &say)
                    .with_context(|| {
                        format!("aligning {} to {}", qdir.display(), rdir.display())
                    })?;
            println!(
                "{} frame pairs, {} could not be aligned; output in {}",
                s.frame_pairs,
                s.failed,
                s.out.display()
            );
            Ok(())
        }
        Command::AlignSequences {
            benchmark,
            reference,
            query,
            all,
            init,
            correspondences_from,
            odometry,
            out,
            ..
        } => {
            let Some(benchmark) = benchmark else {
                bail!("give a benchmark folder, or --reference-dir, --query-dir and --out")
            };
            let pairs: Vec<(String, String)> = if *all {
                let ds = relockit_core::dataset::Dataset::open(benchmark)
                    .with_context(|| format!("opening {}", benchmark.display()))?;
                all_alignment_pairs(&ds)
            } else {
                match (reference, query) {
                    (Some(r), Some(q)) => vec![(r.clone(), q.clone())],
                    _ => bail!("give --reference and --query, or --all"),
                }
            };
            align(
                benchmark,
                &pairs,
                init.as_deref(),
                correspondences_from,
                odometry,
                out.as_deref(),
            )
        }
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
