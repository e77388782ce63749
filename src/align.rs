//! `relockit align-sequences`, `lidar-odometry` and `import robotcar`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use relockit_align::config::{AlignConfig, CorrespondencesFrom, OdometrySource};

pub fn parse_init(s: &str) -> Result<relockit_core::pose::Pose> {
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
pub fn all_alignment_pairs(ds: &relockit_core::dataset::Dataset) -> Vec<(String, String)> {
    alignment_pairs(&ds.manifest.sequences, &ds.manifest.reference_weather)
}

/// Every (reference, query) sequence pair `--all` aligns among `seqs`: each sequence of the
/// reference weather with every other sequence of its route.
pub fn alignment_pairs(
    seqs: &[relockit_core::dataset::SequenceInfo],
    reference_weather: &str,
) -> Vec<(String, String)> {
    let mut v = Vec::new();
    for r in seqs.iter().filter(|s| s.weather == reference_weather) {
        for q in seqs
            .iter()
            .filter(|s| s.route == r.route && s.name != r.name)
        {
            v.push((r.name.clone(), q.name.clone()));
        }
    }
    v
}

/// The alignment settings: the defaults, the file's values, then the flags given.
pub fn config(
    file: Option<&Path>,
    correspondences_from: Option<CorrespondencesFrom>,
    odometry: Option<OdometrySource>,
) -> Result<AlignConfig> {
    let mut cfg: AlignConfig = match file {
        None => AlignConfig::default(),
        Some(p) => relockit_core::config_file::load_toml(p)?,
    };
    if let Some(c) = correspondences_from {
        cfg.correspondences_from = c;
    }
    if let Some(o) = odometry {
        cfg.odometry = o;
    }
    Ok(cfg)
}

/// Aligns every `(reference, query)` of `pairs`, as many at once as the machine has cores (each
/// sequence pair is one chain of frame pairs, solved in order); with more than one at once, every
/// progress line names its sequence pair. Each pair's summary is printed as it finishes; the
/// first error (in the order of `pairs`) is returned once the others are done.
pub fn align(
    benchmark: &std::path::Path,
    pairs: &[(String, String)],
    init: Option<&str>,
    cfg: &AlignConfig,
    out: Option<&std::path::Path>,
    export_windows: Option<&std::path::Path>,
) -> Result<()> {
    align_with(benchmark, pairs, init, cfg, out, export_windows, false)
}

/// [`align`] of a benchmark's pairs into `BENCHMARK/alignment`, printing nothing but errors
/// (`bench towns`).
pub fn align_quiet(
    benchmark: &std::path::Path,
    pairs: &[(String, String)],
    cfg: &AlignConfig,
) -> Result<()> {
    align_with(benchmark, pairs, None, cfg, None, None, true)
}

fn align_with(
    benchmark: &std::path::Path,
    pairs: &[(String, String)],
    init: Option<&str>,
    cfg: &AlignConfig,
    out: Option<&std::path::Path>,
    export_windows: Option<&std::path::Path>,
    quiet: bool,
) -> Result<()> {
    let ds = relockit_core::dataset::Dataset::open(benchmark)
        .with_context(|| format!("opening {}", benchmark.display()))?;
    let init = init.map(parse_init).transpose()?;
    let root = out
        .map(std::path::Path::to_path_buf)
        .unwrap_or_else(|| benchmark.join("alignment"));
    // Resume: a sequence pair whose folder is complete and was made with these settings (and
    // this version) is kept; the others are aligned (again).
    let all = pairs;
    let todo: Vec<(String, String)> = if export_windows.is_some() {
        all.to_vec()
    } else {
        all.iter()
            .filter(|(r, q)| !aligned_with(&root.join(format!("{r}__{q}")), cfg, init.is_some()))
            .cloned()
            .collect()
    };
    if todo.len() < all.len() && !quiet {
        eprintln!(
            "{} of {} sequence pairs already aligned with these settings in {}: kept",
            all.len() - todo.len(),
            all.len(),
            root.display()
        );
    }
    let pairs = &todo[..];
    if pairs.is_empty() {
        return Ok(());
    }
    let workers = std::thread::available_parallelism()
        .map_or(1, std::num::NonZeroUsize::get)
        .min(pairs.len())
        .max(1);
    let t0 = std::time::Instant::now();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let outcomes = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((r, q)) = pairs.get(i) else { break };
                    let say = |m: &str| {
                        if quiet {
                        } else if workers > 1 {
                            eprintln!("{q} -> {r}: {m}");
                        } else {
                            eprintln!("{m}");
                        }
                    };
                    let dir = root.join(format!("{r}__{q}"));
                    let export = export_windows.map(|e| e.join(format!("{r}__{q}")));
                    let outcome = relockit_align::pipeline::align_sequences(
                        &ds,
                        r,
                        q,
                        init,
                        cfg,
                        &dir,
                        export.as_deref(),
                        &say,
                    )
                    .with_context(|| format!("aligning {q} to {r}"))
                    .map(|s| {
                        if !quiet {
                            println!("{}", summary_lines(r, q, &s, &dir));
                        }
                    });
                    outcomes
                        .lock()
                        .expect("no worker panics holding it")
                        .push((i, outcome));
                }
            });
        }
    });
    let mut outcomes = outcomes.into_inner().expect("no worker panicked");
    outcomes.sort_by_key(|(i, _)| *i);
    outcomes.into_iter().try_for_each(|(_, o)| o)?;
    if pairs.len() > 1 && !quiet {
        println!(
            "{} sequence pairs aligned in {:.1} min ({workers} at once)",
            pairs.len(),
            t0.elapsed().as_secs_f64() / 60.0
        );
    }
    Ok(())
}

/// Whether `dir` holds a complete alignment made by this version with `cfg` (and without an
/// `--init`, which only a new run can take into account).
fn aligned_with(dir: &Path, cfg: &AlignConfig, init: bool) -> bool {
    if init || relockit_core::outputs::alignment::verify(dir).is_err() {
        return false;
    }
    let Some(saved) = std::fs::read(dir.join("config.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
    else {
        return false;
    };
    saved["tool"]["version"] == relockit_core::TOOL_VERSION
        && serde_json::to_value(cfg).is_ok_and(|c| saved["config"] == c)
}

/// What `align-sequences` prints for one aligned sequence pair.
fn summary_lines(
    r: &str,
    q: &str,
    s: &relockit_align::pipeline::AlignSummary,
    dir: &Path,
) -> String {
    let mut lines = vec![format!(
        "{q} -> {r}: {} frame pairs, {} could not be aligned; output in {}",
        s.frame_pairs,
        s.failed,
        s.out.display()
    )];
    if let Some(e) = s.errors.as_ref().filter(|e| e.aligned == 0) {
        lines.push(format!(
            "  error against the exact truth: none of the {} camera pairs could be aligned (see the reasons in poses.csv)",
            e.pairs
        ));
    } else if let Some(e) = &s.errors {
        lines.push(format!(
            "  error against the exact truth ({} of {} camera pairs aligned): translation median {:.3} m, p95 {:.3} m, max {:.3} m; rotation median {:.3} deg, p95 {:.3}, max {:.3}",
            e.aligned,
            e.pairs,
            e.translation_m.median,
            e.translation_m.p95,
            e.translation_m.max,
            e.rotation_deg.median,
            e.rotation_deg.p95,
            e.rotation_deg.max
        ));
        if let Some(b) = &e.bridged_translation_m {
            lines.push(format!(
                "  of them {} bridged by the sequence solution: translation median {:.3} m, p95 {:.3} m, max {:.3} m",
                e.bridged, b.median, b.p95, b.max
            ));
        }
        if let (Some(t), Some(r)) = (e.translation_within_2_sigma, e.rotation_within_2_sigma) {
            lines.push(format!(
                "  per-pair sigma (poses.csv): error within 2 sigma for {:.0} % (translation), {:.0} % (rotation) of the aligned pairs",
                100.0 * t,
                100.0 * r
            ));
        }
    }
    lines.push(format!(
        "  {} correspondence files, {} correspondences; view: rerun {}",
        s.correspondence_files,
        s.correspondences,
        dir.join("recording.rrd").display()
    ));
    lines.join("\n")
}

#[allow(clippy::too_many_arguments)]
pub fn lidar_odometry(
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
        Some(p) => relockit_core::config_file::load_toml(p)?,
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

/// `align-sequences BENCHMARK (--reference SEQ --query SEQ | --all [--shard I/N])`; `all` holds
/// the shard of `--all`.
#[allow(clippy::too_many_arguments)]
pub fn align_benchmark(
    benchmark: Option<&Path>,
    reference: Option<&str>,
    query: Option<&str>,
    all: Option<relockit_core::shard::Shard>,
    init: Option<&str>,
    cfg: &AlignConfig,
    out: Option<&Path>,
    export_windows: Option<&Path>,
) -> Result<()> {
    let Some(benchmark) = benchmark else {
        bail!("give a benchmark folder, or --reference-dir, --query-dir and --out")
    };
    let pairs: Vec<(String, String)> = if let Some(shard) = all {
        let ds = relockit_core::dataset::Dataset::open(benchmark)
            .with_context(|| format!("opening {}", benchmark.display()))?;
        let every = all_alignment_pairs(&ds);
        let range = shard.range(every.len());
        if shard != relockit_core::shard::Shard::ALL {
            eprintln!(
                "shard {}/{}: sequence pairs {}..{} of {}",
                shard.index,
                shard.count,
                range.start,
                range.end,
                every.len()
            );
        }
        every[range].to_vec()
    } else {
        match (reference, query) {
            (Some(r), Some(q)) => vec![(r.to_string(), q.to_string())],
            _ => bail!("give --reference and --query, or --all"),
        }
    };
    align(benchmark, &pairs, init, cfg, out, export_windows)
}

/// `align-sequences --reference-dir A --query-dir B --out OUT`: two drives in the generic format.
pub fn align_generic(
    rdir: &Path,
    qdir: &Path,
    init: Option<&str>,
    step_m: f64,
    out: &Path,
) -> Result<()> {
    let init = init.map(parse_init).transpose()?;
    relockit_core::outputs::check_own_folder(out, "alignment")?;
    let cfg = relockit_align::pipeline::AlignConfig::default();
    let say = |m: &str| eprintln!("{m}");
    let s = relockit_align::pipeline::align_generic(rdir, qdir, init, step_m, &cfg, out, &say)
        .with_context(|| format!("aligning {} to {}", qdir.display(), rdir.display()))?;
    println!(
        "{} frame pairs, {} could not be aligned; output in {}",
        s.frame_pairs,
        s.failed,
        s.out.display()
    );
    Ok(())
}

/// `import robotcar DRIVE --out SEQ`.
pub fn import_robotcar(
    folder: &Path,
    lidar: &str,
    extrinsics: Option<&Path>,
    out: &Path,
    max_images: Option<usize>,
) -> Result<()> {
    let s = relockit_align::robotcar::import(folder, lidar, extrinsics, out, max_images)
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
