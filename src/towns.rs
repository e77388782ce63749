//! `relockit bench towns`: the lidar alignment's accuracy over many random towns
//! (`relockit_gen::random_town`), cheaply: each town is generated without images
//! (`--lidar-only`), every sequence pair of every route is aligned with the default settings, and
//! the exact truth scores every camera pair. Prints a table per town and for all towns together,
//! and writes it to `OUT/towns.md` and `OUT/towns.json`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use relockit_core::outputs::alignment::{AlignPath, PoseRow, read_poses};
use serde::Serialize;

/// One town's figures.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TownRow {
    pub seed: u64,
    pub sequence_pairs: usize,
    pub camera_pairs: usize,
    pub aligned: usize,
    /// Refused as ambiguous along the street (a second minimum of the alignment cost).
    pub ambiguous: usize,
    /// Refused because their sigma was above `[refine] max_sigma_m`.
    pub uncertain: usize,
    pub median_m: f64,
    pub p95_m: f64,
    pub max_m: f64,
    /// Accepted camera pairs more than 0.1 m off.
    pub over_10cm: usize,
    /// Of the accepted pairs with a sigma: within 2 sigma, and beyond 5 sigma (translation).
    pub within_2_sigma: Option<f64>,
    pub beyond_5_sigma: usize,
    /// Of the same pairs: the median sigma (how sharp the sigmas are, beside how well they
    /// cover) and the largest error in sigmas, metres and a ratio.
    pub median_sigma_m: Option<f64>,
    pub max_error_in_sigmas: Option<f64>,
    /// The worst accepted pair: its sequence pair and reason.
    pub worst: String,
    pub seconds: f64,
}

impl TownRow {
    /// The figures of a town's (or all towns') pose rows.
    fn of(seed: u64, sequence_pairs: usize, rows: &[PoseRow], seconds: f64) -> TownRow {
        let accepted: Vec<&PoseRow> = rows
            .iter()
            .filter(|r| r.path != AlignPath::Failed && r.translation_error_m.is_some())
            .collect();
        let mut err: Vec<f64> = accepted
            .iter()
            .filter_map(|r| r.translation_error_m)
            .collect();
        err.sort_by(f64::total_cmp);
        let q = |x| relockit_core::stats::quantile_sorted(&err, x);
        let sig: Vec<(f64, f64)> = accepted
            .iter()
            .filter_map(|r| Some((r.translation_error_m?, r.sigma_translation_m?)))
            .collect();
        let worst = accepted
            .iter()
            .max_by(|a, b| {
                a.translation_error_m
                    .unwrap_or(0.0)
                    .total_cmp(&b.translation_error_m.unwrap_or(0.0))
            })
            .map(|r| {
                format!(
                    "{} -> {}: {:.3} m ({})",
                    r.query_sequence,
                    r.ref_sequence,
                    r.translation_error_m.unwrap_or(f64::NAN),
                    r.reason
                )
            })
            .unwrap_or_default();
        TownRow {
            seed,
            sequence_pairs,
            camera_pairs: rows.len(),
            aligned: accepted.len(),
            ambiguous: rows.iter().filter(|r| r.refused_as_ambiguous()).count(),
            uncertain: rows.iter().filter(|r| r.refused_as_uncertain()).count(),
            median_m: q(0.5),
            p95_m: q(0.95),
            max_m: err.last().copied().unwrap_or(f64::NAN),
            over_10cm: err.iter().filter(|e| **e > 0.1).count(),
            within_2_sigma: (!sig.is_empty()).then(|| {
                sig.iter().filter(|(e, s)| *e <= 2.0 * s).count() as f64 / sig.len() as f64
            }),
            beyond_5_sigma: sig.iter().filter(|(e, s)| *e > 5.0 * s).count(),
            median_sigma_m: (!sig.is_empty()).then(|| {
                let mut s: Vec<f64> = sig.iter().map(|x| x.1).collect();
                s.sort_by(f64::total_cmp);
                relockit_core::stats::quantile_sorted(&s, 0.5)
            }),
            max_error_in_sigmas: sig.iter().map(|(e, s)| e / s).reduce(f64::max),
            worst,
            seconds,
        }
    }
}

/// The repository's weather presets (`scenes/weather`), for the towns' scene files.
fn weather_dir() -> Result<PathBuf> {
    let here = PathBuf::from("scenes/weather");
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/weather");
    [here, repo]
        .into_iter()
        .find(|p| p.is_dir())
        .context("scenes/weather not found: run from the repository root")
}

/// Generates (or reuses) town `seed` under `out` and aligns every sequence pair; its rows.
fn town(
    out: &Path,
    seed: u64,
    cfg: &relockit_align::config::AlignConfig,
    progress: bool,
) -> Result<(usize, Vec<PoseRow>)> {
    let dir = out.join(format!("town-{seed}"));
    let wdir = dir.join("weather");
    std::fs::create_dir_all(&wdir).with_context(|| wdir.display().to_string())?;
    for e in std::fs::read_dir(weather_dir()?)? {
        let e = e?;
        std::fs::copy(e.path(), wdir.join(e.file_name()))?;
    }
    let scene = dir.join("scene.toml");
    let toml = relockit_gen::random_town::random_scene(seed).to_toml()?;
    relockit_core::atomic::write_bytes(&scene, toml.as_bytes())?;
    let bench = dir.join("benchmark");
    let opts = relockit_gen::pipeline::GenerateOptions {
        progress,
        lidar_only: true,
        ..Default::default()
    };
    let quiet = |_: &str| {};
    relockit_gen::pipeline::generate(&scene, &bench, &opts, &quiet)
        .with_context(|| format!("generating town {seed}"))?;
    let ds = relockit_core::dataset::Dataset::open(&bench)?;
    let pairs = crate::align::all_alignment_pairs(&ds);
    let root = bench.join("alignment");
    // A sequence pair already aligned with this version and `cfg` is kept (the towns are
    // deterministic); one aligned with other settings, or left incomplete, is aligned again
    // (`align_quiet` makes the same check as `align-sequences`' resume).
    crate::align::align_quiet(&bench, &pairs, cfg)?;
    let mut rows = Vec::new();
    for (r, q) in &pairs {
        rows.extend(read_poses(&root.join(format!("{r}__{q}")))?);
    }
    Ok((pairs.len(), rows))
}

fn fmt(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else {
        format!("{v:.3}")
    }
}

/// The table of `rows` as Markdown.
fn markdown(rows: &[TownRow], total: &TownRow) -> String {
    let mut md = String::from(
        "| town (seed) | sequence pairs | camera pairs | aligned | ambiguous | sigma above limit | median [m] | p95 [m] | max [m] | accepted > 0.1 m | within 2 sigma | beyond 5 sigma | median sigma [m] | max error / sigma | seconds |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows.iter().chain(std::iter::once(total)) {
        let name = if std::ptr::eq(r, total) {
            "all".to_string()
        } else {
            r.seed.to_string()
        };
        md.push_str(&format!(
            "| {name} | {} | {} | {} ({:.1} %) | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.0} |\n",
            r.sequence_pairs,
            r.camera_pairs,
            r.aligned,
            100.0 * r.aligned as f64 / r.camera_pairs.max(1) as f64,
            r.ambiguous,
            r.uncertain,
            fmt(r.median_m),
            fmt(r.p95_m),
            fmt(r.max_m),
            r.over_10cm,
            r.within_2_sigma
                .map_or("-".into(), |f| format!("{:.0} %", 100.0 * f)),
            r.beyond_5_sigma,
            r.median_sigma_m.map_or("-".into(), fmt),
            r.max_error_in_sigmas
                .map_or("-".into(), |z| format!("{z:.1}")),
            r.seconds
        ));
    }
    md
}

/// The accepted rows of each frame pair whose largest sigma (over its camera pairs) is above
/// `max_sigma_m`, refused as the alignment's `[refine] max_sigma_m` refuses a frame pair
/// (`--max-sigma`: a limit chosen on towns already aligned).
fn refuse_above(rows: &mut [PoseRow], max_sigma_m: f64) {
    type FramePair = (String, String, usize, usize);
    let frame_pair = |r: &PoseRow| -> FramePair {
        (
            r.ref_sequence.clone(),
            r.query_sequence.clone(),
            r.ref_frame,
            r.query_frame,
        )
    };
    let mut largest: std::collections::HashMap<FramePair, f64> = Default::default();
    for r in rows.iter().filter(|r| r.path != AlignPath::Failed) {
        if let Some(s) = r.sigma_translation_m {
            let e = largest.entry(frame_pair(r)).or_insert(s);
            *e = e.max(s);
        }
    }
    for r in rows.iter_mut().filter(|r| r.path != AlignPath::Failed) {
        let Some(&s) = largest.get(&frame_pair(r)).filter(|s| **s > max_sigma_m) else {
            continue;
        };
        r.path = AlignPath::Failed;
        r.reason = relockit_core::outputs::alignment::uncertain_reason(s, max_sigma_m, &r.reason);
    }
}

/// Aligns the random towns of `seeds` under `out` and prints their table; with `max_sigma_m`,
/// the pairs above that sigma counted as refused.
pub fn bench_towns(
    out: &Path,
    seeds: std::ops::Range<u64>,
    config: Option<&Path>,
    max_sigma_m: Option<f64>,
    progress: bool,
) -> Result<()> {
    let cfg = &crate::align::config(config, None, None)?;
    if let Some(m) = max_sigma_m.filter(|m| !(m.is_finite() && *m > 0.0)) {
        anyhow::bail!("--max-sigma {m}: must be a positive number of metres");
    }
    std::fs::create_dir_all(out).with_context(|| out.display().to_string())?;
    let mut rows = Vec::new();
    let mut all = Vec::new();
    let mut sequence_pairs = 0;
    let t_all = std::time::Instant::now();
    for seed in seeds.clone() {
        let t0 = std::time::Instant::now();
        let (n, mut r) = town(out, seed, cfg, progress)?;
        if let Some(m) = max_sigma_m {
            refuse_above(&mut r, m);
        }
        let row = TownRow::of(seed, n, &r, t0.elapsed().as_secs_f64());
        eprintln!(
            "town {seed}: {} of {} camera pairs aligned, median {} m, max {} m, {} over 0.1 m ({:.0} s)",
            row.aligned,
            row.camera_pairs,
            fmt(row.median_m),
            fmt(row.max_m),
            row.over_10cm,
            row.seconds
        );
        sequence_pairs += n;
        all.extend(r);
        rows.push(row);
    }
    let total = TownRow::of(0, sequence_pairs, &all, t_all.elapsed().as_secs_f64());
    let worst = rows
        .iter()
        .min_by(|a, b| {
            let f = |r: &TownRow| r.aligned as f64 / r.camera_pairs.max(1) as f64;
            f(a).total_cmp(&f(b))
        })
        .map(|r| r.seed);
    let (mut flag, mut settings) = match config {
        Some(c) => (
            format!(" --config {}", c.display()),
            format!("the settings of {}", c.display()),
        ),
        None => (String::new(), "default settings".to_string()),
    };
    if let Some(m) = max_sigma_m {
        flag.push_str(&format!(" --max-sigma {m}"));
        settings.push_str(&format!(" but pairs with a sigma above {m} m refused"));
    }
    let mut md = format!(
        "Lidar alignment over the random towns {}..{} (`relockit bench towns --seeds {}..{}{flag}`), {settings}, every sequence pair of every route; translation error of the accepted camera pairs against the exact truth.\n\n",
        seeds.start, seeds.end, seeds.start, seeds.end
    );
    md.push_str(&markdown(&rows, &total));
    if let Some(w) = worst {
        md.push_str(&format!("\nFewest aligned: town {w}.\n"));
    }
    md.push_str(&format!(
        "\nWorst accepted pair over all towns: {}\n",
        total.worst
    ));
    print!("{md}");
    relockit_core::atomic::write_bytes(&out.join("towns.md"), md.as_bytes())?;
    relockit_core::atomic::write_bytes(
        &out.join("towns.json"),
        serde_json::to_string_pretty(&serde_json::json!({"towns": rows, "all": total}))?.as_bytes(),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(frame: usize, camera: &str, sigma: Option<f64>, path: AlignPath) -> PoseRow {
        let pair = relockit_core::pairs::Pair {
            ref_sequence: "a".into(),
            ref_frame: frame,
            ref_camera: camera.into(),
            query_sequence: "b".into(),
            query_frame: frame,
            query_camera: camera.into(),
            refcam_from_querycam: None,
        };
        let solution = relockit_core::outputs::alignment::Solution {
            path,
            fitness: 0.5,
            inlier_rmse_m: 0.02,
            iterations: 10,
            pose: (path != AlignPath::Failed).then(relockit_core::pose::Pose::identity),
            sigma: sigma.map(|s| (s, 0.1)),
            reason: "pinned by the 3D lidar".into(),
        };
        PoseRow::new(&pair, &solution, Some((0.01, 0.05)))
    }

    /// `--max-sigma` refuses a frame pair's camera pairs together when the largest of their
    /// sigmas is above it, as the alignment's limit does; the table counts them apart from the
    /// ambiguous ones and leaves them out of the errors.
    #[test]
    fn a_sigma_limit_refuses_the_frame_pairs_above_it() {
        let mut rows = vec![
            row(0, "front", Some(0.01), AlignPath::Chained),
            row(0, "left", Some(0.012), AlignPath::Chained),
            row(1, "front", Some(0.02), AlignPath::Chained),
            row(1, "left", Some(0.04), AlignPath::Chained),
            row(2, "front", None, AlignPath::Failed),
        ];
        refuse_above(&mut rows, 0.025);
        for k in [2, 3] {
            assert!(rows[k].refused_as_uncertain() && !rows[k].refused_as_ambiguous());
            assert!(
                rows[k].reason.contains("sigma 0.040 m"),
                "{}",
                rows[k].reason
            );
        }
        for k in [0, 1, 4] {
            assert!(!rows[k].refused_as_uncertain());
        }
        let t = TownRow::of(1, 1, &rows, 0.0);
        assert_eq!((t.aligned, t.uncertain, t.ambiguous), (2, 2, 0));
        assert_eq!(t.median_sigma_m, Some(0.012));
    }
}
