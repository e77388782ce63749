//! `relockit`: one binary, one subcommand per job.

use anyhow::Result;
use clap::Parser;

mod align;
mod bench;
mod cli;
mod generate;
mod locate;
mod reproduce;
mod slurm;
mod towns;
mod track;
mod train;
mod view;

use cli::{BenchCommand, Cli, Command, ImportCommand};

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

fn run(cli: &Cli) -> Result<()> {
    match &cli.command {
        Command::CliDocs => {
            print!("{}", cli::markdown());
            Ok(())
        }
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
            select_pairs,
            patience,
        } => {
            let benchmark = &locate::benchmark(benchmark.as_deref())?;
            let cfg = train::resolve_config(preset, config.as_deref(), *loss, *steps, *seed)?;
            let out = out
                .clone()
                .unwrap_or_else(|| train::default_out(benchmark, cfg.loss.mode));
            let subset = match select_pairs {
                Some(n) => Some(reproduce::select_subset(benchmark, *n)?.0),
                None => None,
            };
            let name = out
                .file_name()
                .map_or(String::new(), |n| n.to_string_lossy().to_string());
            let score = |step: usize, dir: &std::path::Path| -> relockit_train::Result<f64> {
                let subset = subset.unwrap_or(relockit_track::evaluate::Subset::ALL);
                reproduce::checkpoint_auc(benchmark, &name, step, dir, subset, device).map_err(
                    |e| relockit_train::Error::Other(format!("validation tracking: {e:#}")),
                )
            };
            let early = subset.map(|_| relockit_train::training::EarlyStop {
                patience: if *patience == 0 {
                    usize::MAX
                } else {
                    *patience
                },
                score: &score,
            });
            let summary = train::train(
                benchmark,
                alignment.as_deref(),
                Some(&out),
                cfg,
                *resume,
                device,
                !no_recording,
                !no_progress,
                early,
            )?;
            if let Some(r) = &summary.early_stop {
                for (step, auc) in &r.scores {
                    println!("validation tracking AUC at step {step}: {auc:.3}");
                }
                if let Some(best) = r.best_step {
                    println!(
                        "best validation tracking AUC: step {best} -> {}",
                        relockit_train::checkpoint::step_dir(&out, best).display()
                    );
                }
            }
            Ok(())
        }
        Command::Track {
            benchmark,
            split,
            pair,
            method,
            config,
            device,
        } => track::track_one(
            &locate::benchmark(benchmark.as_deref())?,
            split,
            *pair,
            method,
            config.as_deref(),
            device,
        ),
        Command::Evaluate {
            benchmark,
            split,
            methods,
            config,
            out,
            every,
            limit,
            shard,
            device,
        } => track::evaluate(
            &locate::benchmark(benchmark.as_deref())?,
            split,
            methods,
            config.as_deref(),
            out.as_deref(),
            relockit_track::evaluate::Subset {
                every: *every as usize,
                limit: limit.map(|n| n as usize),
                shard: *shard,
            },
            device,
        )
        .map(|_| ()),
        Command::View {
            folder,
            print,
            screenshot,
        } => {
            let folder = locate::view_folder(folder.as_deref())?;
            match screenshot {
                Some(dir) => view::screenshots(&folder, dir),
                None => view::view(&folder, *print),
            }
        }
        Command::Import {
            what:
                ImportCommand::Robotcar {
                    folder,
                    out,
                    lidar,
                    extrinsics,
                    max_images,
                },
        } => align::import_robotcar(folder, lidar, extrinsics.as_deref(), out, *max_images),
        Command::LidarOdometry {
            benchmark,
            sequence,
            lidar,
            dir,
            out,
            deskew,
            config,
            no_progress,
        } => align::lidar_odometry(
            match dir {
                Some(_) => None,
                None => Some(locate::benchmark(benchmark.as_deref())?),
            }
            .as_deref(),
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
            select_pairs,
            device,
            no_progress,
            stage,
            shard,
            train_config,
            seeds,
            no_truth_run,
            no_pose_run,
        } => reproduce::reproduce(&reproduce::Options {
            preset: preset.clone(),
            out: out
                .clone()
                .unwrap_or_else(|| reproduce::default_out(preset)),
            steps: *steps,
            select_pairs: (*select_pairs).max(1),
            device: device.clone(),
            progress: !no_progress,
            stage: *stage,
            shard: *shard,
            train_config: train_config.clone(),
            seeds: (*seeds).max(1),
            truth_run: !no_truth_run,
            pose_run: !no_pose_run,
        }),
        Command::Slurm {
            preset,
            out,
            partition,
            gpu_partition,
            shards,
            cpus,
            steps,
            select_pairs,
            train_config,
            seeds,
            no_truth_run,
            no_pose_run,
            dry_run,
        } => slurm::slurm(&slurm::Options {
            target: preset.clone(),
            out: out.clone(),
            partition: partition.clone(),
            gpu_partition: gpu_partition.clone(),
            shards: *shards,
            cpus: (*cpus).max(1),
            steps: *steps,
            select_pairs: (*select_pairs).max(1),
            train_config: train_config.clone(),
            seeds: (*seeds).max(1),
            truth_run: !no_truth_run,
            pose_run: !no_pose_run,
            dry_run: *dry_run,
        }),
        Command::Features {
            checkpoint,
            image,
            out,
            device,
        } => train::features(checkpoint, image, out, device),
        Command::Keypoints {
            image,
            out,
            weights,
            config,
        } => track::keypoints(image, out, weights.as_deref(), config.as_deref()),
        Command::Bench {
            what:
                BenchCommand::Track {
                    size,
                    dims,
                    points,
                    repeats,
                    runs,
                },
        } => bench::bench_track(*size, dims, points, *repeats, *runs),
        Command::Bench {
            what:
                BenchCommand::Train {
                    preset,
                    config,
                    loss,
                    size,
                    steps,
                    device,
                    inference_sizes,
                    json,
                    backend_conv,
                    burn_autodiff,
                },
        } => {
            relockit_train::model::use_backend_conv(*backend_conv);
            relockit_train::model::use_burn_autodiff(*burn_autodiff);
            let cfg = train::resolve_config(preset, config.as_deref(), *loss, None, None)?;
            let size = size.unwrap_or(if preset == "paper" { 512 } else { 128 });
            train::bench(&cfg, size, *steps, device, inference_sizes, *json)
        }
        Command::Bench {
            what: BenchCommand::Align { out, trials },
        } => bench::bench_align(out, *trials),
        Command::Bench {
            what:
                BenchCommand::Towns {
                    seeds,
                    out,
                    config,
                    max_sigma,
                    no_progress,
                },
        } => towns::bench_towns(
            out,
            seeds.clone(),
            config.as_deref(),
            *max_sigma,
            !no_progress,
        ),
        Command::Bench {
            what:
                BenchCommand::Render {
                    scene,
                    sequence,
                    cameras,
                    frames,
                    quality,
                    reference_spp,
                    before_spp,
                    out,
                },
        } => bench::bench_render(
            scene,
            relockit_gen::bench_render::RenderBenchOptions {
                sequences: sequence.clone(),
                cameras: cameras.clone(),
                frames: frames.clone(),
                qualities: Vec::new(),
                reference_spp: *reference_spp,
                before_spp: *before_spp,
            },
            quality,
            out,
        ),
        Command::AlignSequences {
            reference_dir: Some(rdir),
            query_dir: Some(qdir),
            init,
            out: Some(out),
            step_m,
            ..
        } => align::align_generic(rdir, qdir, init.as_deref(), *step_m, out),
        Command::AlignSequences {
            benchmark,
            reference,
            query,
            all,
            shard,
            init,
            correspondences_from,
            odometry,
            config,
            out,
            export_windows,
            ..
        } => align::align_benchmark(
            Some(locate::benchmark(benchmark.as_deref())?.as_path()),
            reference.as_deref(),
            query.as_deref(),
            match (*all, shard) {
                (true, s) => Some(s.unwrap_or(relockit_core::shard::Shard::ALL)),
                (false, None) => None,
                (false, Some(_)) => anyhow::bail!("--shard splits the pairs of --all: give --all"),
            },
            init.as_deref(),
            &align::config(config.as_deref(), *correspondences_from, *odometry)?,
            out.as_deref(),
            export_windows.as_deref(),
        ),
        Command::GenerateBenchmark {
            scene,
            out,
            shard,
            max_images,
            no_progress,
            lidar_only,
        } => {
            generate::generate_benchmark(scene, out, *shard, *max_images, !no_progress, *lidar_only)
        }
    }
}
