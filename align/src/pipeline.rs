//! `align-sequences`, the two drivers: for every frame pair of a reference and a query sequence,
//! accumulate both lidar clouds around the pair's frames, register query to reference (chained
//! along the route, with global registration as the fallback: `register`), and write the outputs
//! (`output`). `align_sequences` takes its frame pairs from a benchmark's relocalization pairs;
//! `align_generic` makes one every few metres of two drives in the generic format.

use std::collections::BTreeSet;
use std::path::Path;

use nalgebra::Vector3;
use relockit_core::dataset::{Dataset, LidarKind};
use relockit_core::outputs::alignment::AlignPath;
use relockit_core::pairs::{Pair, read_pairs};
use relockit_core::pose::Pose;

use crate::accumulate::{SequenceScans, load_scans};
pub use crate::config::{AlignConfig, CorrespondencesFrom, OdometrySource};
pub use crate::output::AlignSummary;
use crate::recording::AlignRecorder;
use crate::refine::LocalMaps;
use crate::register::{FrameResult, Registration, register_pair};
use crate::windows::StageSeconds;
use crate::{AlignError, Result};

/// The two sequences' local maps of the refinement (`refine`), when it runs.
type Local<'a> = (LocalMaps<'a>, LocalMaps<'a>);

/// Registers one frame pair from `guess`, refines it with the local maps, logs it and says how it
/// went; with where its time went.
#[allow(clippy::too_many_arguments)]
fn solve_frame_pair(
    (rf, qf): (usize, usize),
    reference: &[Vector3<f64>],
    query: &[Vector3<f64>],
    guess: Option<(Pose, AlignPath)>,
    cfg: &AlignConfig,
    local: Option<&Local>,
    recorder: &mut AlignRecorder,
    (k, n): (usize, usize),
    say: &dyn Fn(&str),
) -> Result<(FrameResult, StageSeconds)> {
    let clock = std::time::Instant::now();
    let Registration {
        solution,
        unconstrained,
        covariance,
    } = register_pair(reference, query, guess, cfg);
    let mut r = FrameResult {
        ref_frame: rf,
        query_frame: qf,
        solution,
        unconstrained,
        covariance,
        candidate: None,
        unmodelled: None,
    };
    let mut seconds = StageSeconds {
        window: clock.elapsed().as_secs_f64(),
        ..StageSeconds::default()
    };
    if let Some((rl, ql)) = local {
        seconds.refine = crate::refine::apply(&mut r, rl, ql, &cfg.refine, guess);
    }
    let clock = std::time::Instant::now();
    let solution = &r.solution;
    let decision = format!(
        "{}{}",
        solution.path.name(),
        if solution.reason.is_empty() {
            String::new()
        } else {
            format!(": {}", solution.reason)
        }
    );
    recorder.log_pair(
        qf,
        reference,
        query,
        guess.map(|g| g.0),
        solution.pose,
        &decision,
    )?;
    say(&format!(
        "pair {}/{n}: reference frame {rf}, query frame {qf}: {}{}",
        k + 1,
        solution.path.name(),
        if solution.reason.is_empty() {
            String::new()
        } else {
            format!(" ({})", solution.reason)
        }
    ));
    seconds.log = clock.elapsed().as_secs_f64();
    Ok((r, seconds))
}

fn pick_lidar(ds: &Dataset, cfg: &AlignConfig) -> Result<String> {
    if !cfg.lidar.is_empty() {
        return Ok(cfg.lidar.clone());
    }
    let l = &ds.manifest.lidars;
    l.iter()
        .find(|l| l.kind == LidarKind::Pushbroom)
        .or(l.first())
        .map(|l| l.name.clone())
        .ok_or_else(|| {
            AlignError::Input(format!(
                "{}: the benchmark has no lidar",
                ds.layout.manifest().display()
            ))
        })
}

/// The 3D lidar of the refinement, when it is on and the rig has one.
fn refine_lidar(ds: &Dataset, cfg: &AlignConfig) -> Option<String> {
    if !cfg.refine.enabled {
        return None;
    }
    let l = &ds.manifest.lidars;
    if cfg.refine.lidar.is_empty() {
        l.iter()
            .find(|l| l.kind == LidarKind::Spinning)
            .map(|l| l.name.clone())
    } else {
        Some(cfg.refine.lidar.clone())
    }
}

/// The pairs between `reference` and `query` from every pairs file (withheld truth is not needed).
fn pairs_between(ds: &Dataset, reference: &str, query: &str) -> Result<Vec<Pair>> {
    let mut out = Vec::new();
    for split in ds.manifest.pairs.keys() {
        let p = ds.layout.pairs(split);
        if p.is_file() {
            out.extend(
                read_pairs(&p, &ds.manifest, &ds.layout)?
                    .into_iter()
                    .filter(|x| x.ref_sequence == reference && x.query_sequence == query),
            );
        }
    }
    if out.is_empty() {
        return Err(AlignError::Input(format!(
            "no relocalization pairs between {reference} and {query} in {}/pairs: they do not share a route",
            ds.layout.root.display()
        )));
    }
    Ok(out)
}

/// Aligns `query` to `reference` and writes `out`; with `export`, every window's clouds, truth and
/// result go to `export/window_NNNN/` as well (`crate::windows`).
#[allow(clippy::too_many_arguments)]
pub fn align_sequences(
    ds: &Dataset,
    reference: &str,
    query: &str,
    init: Option<Pose>,
    cfg: &AlignConfig,
    out: &Path,
    export: Option<&Path>,
    say: &dyn Fn(&str),
) -> Result<AlignSummary> {
    let pairs = pairs_between(ds, reference, query)?;
    if cfg.correspondences_from == CorrespondencesFrom::GroundTruth && export.is_none() {
        return labels_from_truth(ds, reference, query, cfg, out, &pairs);
    }
    // The exact poses, read only for the exported windows (the outputs read their own).
    let truth = export.map(|_| crate::windows::Truth::of(ds, reference, query));
    let lidar = pick_lidar(ds, cfg)?;
    let rs = load_along_odometry(ds, reference, &lidar, cfg, say)?;
    let qs = load_along_odometry(ds, query, &lidar, cfg, say)?;
    let spinning = refine_lidar(ds, cfg);
    let (rspin, qspin) = match &spinning {
        Some(l) => (
            Some(load_along_odometry(ds, reference, l, cfg, say)?),
            Some(load_along_odometry(ds, query, l, cfg, say)?),
        ),
        None => (None, None),
    };
    let local: Option<Local> = rspin.as_ref().zip(qspin.as_ref()).map(|(r, q)| {
        (
            LocalMaps::new(r, &cfg.refine),
            LocalMaps::new(q, &cfg.refine),
        )
    });
    let frames: BTreeSet<(usize, usize)> =
        pairs.iter().map(|p| (p.query_frame, p.ref_frame)).collect();
    let mut results: Vec<FrameResult> = Vec::new();
    let mut last_good: Option<(usize, usize, Pose)> = None;
    let contents = crate::recording::Contents {
        truth: ds.poses(reference).is_ok() && ds.poses(query).is_ok(),
        images: crate::output::has_images(ds),
    };
    let mut recorder = AlignRecorder::new(out, reference, query, contents)?;
    let mut exported = Vec::new();
    for (k, &(qf, rf)) in frames.iter().enumerate() {
        let rc = rs.accumulate(rf, cfg.window_m, cfg.accumulate_voxel_m);
        let qc = qs.accumulate(qf, cfg.window_m, cfg.accumulate_voxel_m);
        let guess = match (&last_good, init) {
            (Some((prf, pqf, t)), _) => Some((
                propagate(&rs, &qs, *prf, *pqf, rf, qf, t),
                AlignPath::Chained,
            )),
            (None, Some(i)) => Some((i, AlignPath::Init)),
            (None, None) => None,
        };
        let t0 = std::time::Instant::now();
        let (r, stages) = solve_frame_pair(
            (rf, qf),
            &rc,
            &qc,
            guess,
            cfg,
            local.as_ref(),
            &mut recorder,
            (k, frames.len()),
            say,
        )?;
        if let (Some(dir), Some(truth)) = (export, &truth) {
            exported.push(crate::windows::Exported {
                seconds: t0.elapsed().as_secs_f64(),
                stages,
                reference_points: rc.len(),
                query_points: qc.len(),
            });
            crate::windows::export_clouds(dir, k, &rc, &qc, truth.at(rf, qf))?;
        }
        if let Some(p) = r.solution.pose {
            last_good = Some((rf, qf, p));
        }
        results.push(r);
    }
    if local.is_some() {
        let g = crate::graph::apply(&mut results, &rs, &qs, &cfg.graph);
        if g.bridged + g.still_failed > 0 {
            say(&format!(
                "sequence solution: {} pairs bridged from their neighbours ({} with their own partial registration), {} still could not be aligned ({} of them before the first or after the last registered pair)",
                g.bridged, g.candidates_used, g.still_failed, g.open_ends
            ));
        }
        let uncertain =
            crate::output::refuse_uncertain(&mut results, cfg.refine.max_sigma_m, |r| {
                crate::output::written_sigma_m(ds, r, &pairs)
            });
        if !uncertain.is_empty() {
            say(&format!(
                "{} pairs refused: their sigma is above [refine] max_sigma_m ({} m)",
                uncertain.len(),
                cfg.refine.max_sigma_m
            ));
        }
        for &k in &uncertain {
            let r = &results[k];
            recorder.log_refused(r.query_frame, &r.solution.reason)?;
        }
        for r in &results {
            if let (AlignPath::Bridged, Some(p)) = (r.solution.path, &r.solution.pose) {
                let qc = qs.accumulate(r.query_frame, cfg.window_m, cfg.accumulate_voxel_m);
                recorder.log_bridged(r.query_frame, &qc, p)?;
            }
        }
    }
    if let (Some(dir), Some(truth)) = (export, &truth) {
        for (k, (r, x)) in results.iter().zip(exported).enumerate() {
            crate::windows::export_result(dir, k, truth.at(r.ref_frame, r.query_frame), r, x)?;
        }
    }
    crate::output::write_benchmark_pair(ds, reference, query, cfg, out, &pairs, &results, recorder)
}

/// The exact-truth labels of `reference` and `query`: every frame pair's pose from the
/// renderer's poses (no lidar is read, nothing registered), written by the same outputs and
/// correspondence code as an alignment, so only the poses differ.
fn labels_from_truth(
    ds: &Dataset,
    reference: &str,
    query: &str,
    cfg: &AlignConfig,
    out: &Path,
    pairs: &[Pair],
) -> Result<AlignSummary> {
    let (a, b) = (ds.poses(reference)?, ds.poses(query)?);
    let frames: BTreeSet<(usize, usize)> =
        pairs.iter().map(|p| (p.query_frame, p.ref_frame)).collect();
    let mut results = Vec::with_capacity(frames.len());
    for (qf, rf) in frames {
        let (Some(ra), Some(qb)) = (a.get(rf), b.get(qf)) else {
            return Err(AlignError::Input(format!(
                "pair frames {rf} / {qf} outside the poses of {reference} ({}) or {query} ({})",
                a.len(),
                b.len()
            )));
        };
        results.push(FrameResult {
            ref_frame: rf,
            query_frame: qf,
            solution: relockit_core::outputs::alignment::Solution {
                path: AlignPath::Truth,
                fitness: 1.0,
                inlier_rmse_m: 0.0,
                iterations: 0,
                pose: Some(ra.pose.inverse() * qb.pose),
                sigma: None,
                reason: String::new(),
            },
            unconstrained: None,
            covariance: None,
            candidate: None,
            unmodelled: None,
        });
    }
    let contents = crate::recording::Contents {
        truth: true,
        images: crate::output::has_images(ds),
    };
    let recorder = AlignRecorder::new(out, reference, query, contents)?;
    crate::output::write_benchmark_pair(ds, reference, query, cfg, out, pairs, &results, recorder)
}

/// The scans of `seq` placed along the configured odometry.
fn load_along_odometry(
    ds: &Dataset,
    seq: &str,
    lidar: &str,
    cfg: &AlignConfig,
    say: &dyn Fn(&str),
) -> Result<SequenceScans> {
    match cfg.odometry {
        OdometrySource::Odometry => load_scans(ds, seq, lidar, None),
        OdometrySource::Truth => {
            let truth = ds.poses(seq)?;
            let exact = |frames: &[relockit_core::pose_io::StampedPose]| {
                if frames.len() != truth.len() {
                    return Err(AlignError::from(relockit_core::Error::format(
                        ds.layout.poses(seq),
                        format!(
                            "{} poses, the odometry has {} frames",
                            truth.len(),
                            frames.len()
                        ),
                    )));
                }
                Ok(truth.clone())
            };
            load_scans(ds, seq, lidar, Some(&exact))
        }
        OdometrySource::Lidar => {
            let run = crate::odometry::run_benchmark(
                ds,
                seq,
                &cfg.odometry_lidar,
                &cfg.lidar_odometry,
                false,
            )?;
            say(&format!(
                "{seq}: lidar odometry over {} scans, {:.1} ms per scan{}",
                run.scans,
                run.ms_per_scan,
                run.drift.as_ref().map_or(String::new(), |d| format!(
                    ", drift {:.2} % ({:.2} deg/100 m)",
                    d.translation_percent, d.rotation_deg_per_100m
                ))
            ));
            let resample = |frames: &[relockit_core::pose_io::StampedPose]| {
                let times: Vec<f64> = frames.iter().map(|f| f.timestamp).collect();
                Ok(crate::odometry::resample(&run, &times))
            };
            load_scans(ds, seq, lidar, Some(&resample))
        }
    }
}

/// The chained guess: the last solution moved by both sequences' odometry.
fn propagate(
    rs: &SequenceScans,
    qs: &SequenceScans,
    prf: usize,
    pqf: usize,
    rf: usize,
    qf: usize,
    t: &Pose,
) -> Pose {
    let ref_k_from_prev = rs.frame_odom[rf].inverse() * rs.frame_odom[prf];
    let q_prev_from_k = qs.frame_odom[pqf].inverse() * qs.frame_odom[qf];
    ref_k_from_prev * t * q_prev_from_k
}

/// Aligns two sequences given in the generic format (`accumulate::load_generic`), e.g. a user's own
/// drives: a pair every `step_m` metres of query travel; `init` is `refvehicle_from_queryvehicle`
/// at the first frames of both (else global registration). Each query frame is paired with the
/// reference frame nearest to where the current solution puts it. Writes `poses.csv`
/// (vehicle level), `config.json` and `recording.rrd` to `out`.
pub fn align_generic(
    reference_dir: &Path,
    query_dir: &Path,
    init: Option<Pose>,
    step_m: f64,
    cfg: &AlignConfig,
    out: &Path,
    say: &dyn Fn(&str),
) -> Result<AlignSummary> {
    let rs = crate::accumulate::load_generic(reference_dir)?;
    let qs = crate::accumulate::load_generic(query_dir)?;
    let contents = crate::recording::Contents {
        truth: false,
        images: false,
    };
    let mut recorder = AlignRecorder::new(out, &rs.sequence, &qs.sequence, contents)?;
    // Query frames every step_m of travel.
    let mut qframes = vec![0];
    for (i, d) in qs.frame_distance.iter().enumerate() {
        if d - qs.frame_distance[qframes[qframes.len() - 1]] >= step_m {
            qframes.push(i);
        }
    }
    let mut results = Vec::new();
    // (ref frame, query frame, solution) of the last success; before any: frames 0, 0 and `init`.
    let mut anchor: Option<(usize, usize, Pose)> = init.map(|t| (0, 0, t));
    let mut solved = false;
    for (k, &qf) in qframes.iter().enumerate() {
        // Where the current solution puts this query frame, in the reference odometry frame.
        let (rf, guess) = match &anchor {
            Some((arf, aqf, t)) => {
                let refodom_from_q =
                    rs.frame_odom[*arf] * t * (qs.frame_odom[*aqf].inverse() * qs.frame_odom[qf]);
                let rf = (0..rs.frame_odom.len())
                    .min_by(|&a, &b| {
                        let da = (rs.frame_odom[a].translation.vector
                            - refodom_from_q.translation.vector)
                            .norm();
                        let db = (rs.frame_odom[b].translation.vector
                            - refodom_from_q.translation.vector)
                            .norm();
                        da.total_cmp(&db)
                    })
                    .unwrap_or(0);
                let path = if solved {
                    AlignPath::Chained
                } else {
                    AlignPath::Init
                };
                (
                    rf,
                    Some((rs.frame_odom[rf].inverse() * refodom_from_q, path)),
                )
            }
            None => (0, None),
        };
        let rc = rs.accumulate(rf, cfg.window_m, cfg.accumulate_voxel_m);
        let qc = qs.accumulate(qf, cfg.window_m, cfg.accumulate_voxel_m);
        let (r, _) = solve_frame_pair(
            (rf, qf),
            &rc,
            &qc,
            guess,
            cfg,
            None,
            &mut recorder,
            (k, qframes.len()),
            say,
        )?;
        if let Some(p) = r.solution.pose {
            anchor = Some((rf, qf, p));
            solved = true;
        }
        results.push(r);
    }
    crate::output::write_generic_pair(
        reference_dir,
        query_dir,
        step_m,
        cfg,
        out,
        &results,
        recorder,
    )
}
