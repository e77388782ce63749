//! `align-sequences`: for every pair of a reference and a query sequence, accumulate both lidar
//! clouds around the pair's frames, register query to reference (chained along the route, with
//! global registration as the fallback), check the solution, write the poses, the error against the
//! renderer's exact truth when present, the pixel correspondences, and a Rerun recording.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use relockit_core::dataset::Dataset;
use relockit_core::pairs::{Pair, read_pairs};
use relockit_core::pose::{Pose, rotation_error_deg, translation_error};
use relockit_core::{atomic, npy};
use serde::{Deserialize, Serialize};

use crate::accumulate::{SequenceScans, load_scans};
use crate::correspondences::{CorrespondenceConfig, find_correspondences};
use crate::icp::{IcpConfig, IcpResult, icp};
use crate::ransac::{GlobalConfig, global_register};
use crate::{AlignError, Result};

/// The typed configuration of the alignment, written beside its output.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct AlignConfig {
    /// The lidar to accumulate (empty = the first push-broom, else the first lidar).
    pub lidar: String,
    /// Travel window of the accumulation around each frame, metres.
    pub window_m: f64,
    /// De-duplication voxel of the accumulated clouds.
    pub accumulate_voxel_m: f64,
    pub icp: IcpConfig,
    pub global: GlobalConfig,
    /// Validity: ICP fitness, inlier RMSE, and how well the translation is constrained.
    pub min_fitness: f64,
    pub max_rmse_m: f64,
    pub min_translation_constraint: f64,
    /// Validity of a global solution: its ambiguity (see `ransac`).
    pub max_uniqueness: f64,
    /// Validity of a chained solution: how far ICP may move from the odometry-propagated guess.
    pub max_jump_m: f64,
    pub max_jump_deg: f64,
    pub correspondences: CorrespondenceConfig,
    /// Use the aligned poses (`aligned`) or the benchmark's ground truth (`ground_truth`).
    pub correspondences_from: String,
    /// Intra-sequence correspondence pairs of the reference sequence, frame offsets (<= 5).
    pub intra_offsets: Vec<usize>,
    /// The trajectory the scans are accumulated along: the sequence's `odometry` file, or `lidar`
    /// odometry (KISS-ICP style, `odometry.rs`) from the 3D lidar `odometry_lidar`.
    pub odometry: String,
    pub odometry_lidar: String,
    pub lidar_odometry: crate::odometry::OdometryConfig,
}

impl Default for AlignConfig {
    fn default() -> Self {
        AlignConfig {
            lidar: String::new(),
            window_m: 60.0,
            accumulate_voxel_m: 0.1,
            icp: IcpConfig::default(),
            global: GlobalConfig::default(),
            min_fitness: 0.5,
            max_rmse_m: 0.15,
            min_translation_constraint: 0.01,
            max_uniqueness: 0.85,
            max_jump_m: 1.5,
            max_jump_deg: 5.0,
            correspondences: CorrespondenceConfig::default(),
            correspondences_from: "aligned".into(),
            intra_offsets: vec![2, 5],
            odometry: "odometry".into(),
            odometry_lidar: "spinning".into(),
            lidar_odometry: crate::odometry::OdometryConfig::default(),
        }
    }
}

/// How a pair's pose was obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignPath {
    Init,
    Chained,
    Global,
    Failed,
}

impl AlignPath {
    fn name(self) -> &'static str {
        match self {
            AlignPath::Init => "init",
            AlignPath::Chained => "chained",
            AlignPath::Global => "global",
            AlignPath::Failed => "failed",
        }
    }
}

/// The result of one frame pair (vehicle level).
#[derive(Clone, Debug)]
pub struct FrameResult {
    pub ref_frame: usize,
    pub query_frame: usize,
    pub path: AlignPath,
    pub refveh_from_queryveh: Option<Pose>,
    pub fitness: f64,
    pub inlier_rmse: f64,
    pub iterations: usize,
    pub reason: String,
}

impl FrameResult {
    fn new(
        ref_frame: usize,
        query_frame: usize,
        path: AlignPath,
        pose: Option<Pose>,
        res: Option<&IcpResult>,
        reason: String,
    ) -> Self {
        FrameResult {
            ref_frame,
            query_frame,
            path,
            refveh_from_queryveh: pose,
            fitness: res.map_or(0.0, |r| r.fitness),
            inlier_rmse: res.map_or(f64::NAN, |r| r.inlier_rmse),
            iterations: res.map_or(0, |r| r.iterations),
            reason,
        }
    }
}

/// Writes pretty JSON atomically (the resolved configuration beside every output).
fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| AlignError::Input(format!("{}: {e}", path.display())))?;
    Ok(atomic::write_bytes(path, text.as_bytes())?)
}

/// Appends `,r00,...,tz` (12 columns, empty when there is no pose).
fn push_pose_columns(csv: &mut String, pose: Option<&Pose>) {
    match pose {
        Some(t) => {
            for v in relockit_core::pose::to_3x4_row_major(t) {
                let _ = write!(csv, ",{v:.9}");
            }
        }
        None => csv.push_str(&",".repeat(12)),
    }
}

/// Error statistics against the exact truth.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ErrorReport {
    pub pairs: usize,
    pub aligned: usize,
    pub translation_m: Stats,
    pub rotation_deg: Stats,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Stats {
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

fn stats(mut v: Vec<f64>) -> Stats {
    if v.is_empty() {
        return Stats::default();
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    Stats {
        median: at(0.5),
        p95: at(0.95),
        max: v[v.len() - 1],
    }
}

/// What `align_sequences` did.
#[derive(Clone, Debug, Serialize)]
pub struct AlignSummary {
    pub out: PathBuf,
    pub frame_pairs: usize,
    pub failed: usize,
    pub errors: Option<ErrorReport>,
    pub correspondence_files: usize,
    pub correspondences: usize,
}

impl AlignSummary {
    fn new(
        out: &Path,
        results: &[FrameResult],
        errors: Option<ErrorReport>,
        correspondence_files: usize,
        correspondences: usize,
    ) -> AlignSummary {
        AlignSummary {
            out: out.to_path_buf(),
            frame_pairs: results.len(),
            failed: results
                .iter()
                .filter(|r| r.path == AlignPath::Failed)
                .count(),
            errors,
            correspondence_files,
            correspondences,
        }
    }
}

/// Judges an ICP solution; `prior` is the guess it started from (for chained solutions).
fn check(
    res: &IcpResult,
    prior: Option<&Pose>,
    cfg: &AlignConfig,
) -> std::result::Result<(), String> {
    if res.fitness < cfg.min_fitness {
        return Err(format!("fitness {:.2} < {}", res.fitness, cfg.min_fitness));
    }
    if res.inlier_rmse > cfg.max_rmse_m {
        return Err(format!(
            "inlier RMSE {:.3} m > {}",
            res.inlier_rmse, cfg.max_rmse_m
        ));
    }
    if res.translation_constraint < cfg.min_translation_constraint {
        return Err(format!(
            "translation unconstrained ({:.4})",
            res.translation_constraint
        ));
    }
    if let Some(p) = prior {
        let (t, r) = (
            translation_error(p, &res.target_from_source),
            rotation_error_deg(p, &res.target_from_source),
        );
        if t > cfg.max_jump_m || r > cfg.max_jump_deg {
            return Err(format!(
                "moved {t:.2} m / {r:.1} deg from the chained guess"
            ));
        }
    }
    Ok(())
}

/// Registers the query cloud to the reference cloud: ICP from `guess` if given and valid, else
/// global registration + ICP.
pub fn register_pair(
    reference: &[nalgebra::Vector3<f64>],
    query: &[nalgebra::Vector3<f64>],
    guess: Option<(Pose, AlignPath)>,
    cfg: &AlignConfig,
) -> (AlignPath, Option<IcpResult>, String) {
    let mut reason = String::new();
    if let Some((g, path)) = guess {
        let res = icp(query, reference, &g, &cfg.icp);
        let prior = (path == AlignPath::Chained).then_some(&g);
        match check(&res, prior, cfg) {
            Ok(()) => return (path, Some(res), String::new()),
            Err(e) => reason = format!("{} failed: {e}; ", path.name()),
        }
    }
    match global_register(query, reference, &cfg.global) {
        None => (
            AlignPath::Failed,
            None,
            format!("{reason}global registration found no matches: could not align"),
        ),
        Some(g) if g.uniqueness > cfg.max_uniqueness => (
            AlignPath::Failed,
            None,
            format!(
                "{reason}global registration ambiguous (uniqueness {:.2}): could not align",
                g.uniqueness
            ),
        ),
        Some(g) => {
            let res = icp(query, reference, &g.target_from_source, &cfg.icp);
            match check(&res, None, cfg) {
                Ok(()) => (AlignPath::Global, Some(res), String::new()),
                Err(e) => (
                    AlignPath::Failed,
                    Some(res),
                    format!("{reason}global + ICP failed: {e}: could not align"),
                ),
            }
        }
    }
}

fn pick_lidar(ds: &Dataset, cfg: &AlignConfig) -> Result<String> {
    if !cfg.lidar.is_empty() {
        return Ok(cfg.lidar.clone());
    }
    let l = &ds.manifest.lidars;
    l.iter()
        .find(|l| l.kind == "pushbroom")
        .or(l.first())
        .map(|l| l.name.clone())
        .ok_or_else(|| {
            AlignError::Input(format!(
                "{}: the benchmark has no lidar",
                ds.layout.manifest().display()
            ))
        })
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

/// Aligns `query` to `reference` and writes `out`.
pub fn align_sequences(
    ds: &Dataset,
    reference: &str,
    query: &str,
    init: Option<Pose>,
    cfg: &AlignConfig,
    out: &Path,
    say: &dyn Fn(&str),
) -> Result<AlignSummary> {
    let pairs = pairs_between(ds, reference, query)?;
    let lidar = pick_lidar(ds, cfg)?;
    let rs = load_along_odometry(ds, reference, &lidar, cfg, say)?;
    let qs = load_along_odometry(ds, query, &lidar, cfg, say)?;
    let frames: BTreeSet<(usize, usize)> =
        pairs.iter().map(|p| (p.query_frame, p.ref_frame)).collect();
    let mut results: Vec<FrameResult> = Vec::new();
    let mut last_good: Option<(usize, usize, Pose)> = None;
    let mut recorder = crate::recording::AlignRecorder::new(out, reference, query)?;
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
        let (path, res, reason) = register_pair(&rc, &qc, guess, cfg);
        let pose = (path != AlignPath::Failed)
            .then(|| res.as_ref().map(|r| r.target_from_source))
            .flatten();
        if let Some(p) = pose {
            last_good = Some((rf, qf, p));
        }
        recorder.log_pair(qf, &rc, &qc, guess.map(|g| g.0), pose)?;
        say(&format!(
            "pair {}/{}: reference frame {rf}, query frame {qf}: {}{}",
            k + 1,
            frames.len(),
            path.name(),
            if reason.is_empty() {
                String::new()
            } else {
                format!(" ({reason})")
            }
        ));
        results.push(FrameResult::new(rf, qf, path, pose, res.as_ref(), reason));
    }
    write_outputs(ds, reference, query, cfg, out, &pairs, &results, recorder)
}

/// The scans of `seq` placed along the configured odometry.
fn load_along_odometry(
    ds: &Dataset,
    seq: &str,
    lidar: &str,
    cfg: &AlignConfig,
    say: &dyn Fn(&str),
) -> Result<crate::accumulate::SequenceScans> {
    match cfg.odometry.as_str() {
        "odometry" => load_scans(ds, seq, lidar, None),
        "lidar" => {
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
        other => Err(AlignError::Input(format!(
            "odometry {other:?}: use odometry (the sequence's file) or lidar"
        ))),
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

#[allow(clippy::too_many_arguments)]
fn write_outputs(
    ds: &Dataset,
    reference: &str,
    query: &str,
    cfg: &AlignConfig,
    out: &Path,
    pairs: &[Pair],
    results: &[FrameResult],
    mut recorder: crate::recording::AlignRecorder,
) -> Result<AlignSummary> {
    let by_frames: BTreeMap<(usize, usize), &FrameResult> = results
        .iter()
        .map(|r| ((r.ref_frame, r.query_frame), r))
        .collect();
    let rig = ds.manifest.rig();
    let gt_ref = ds.poses(reference).ok();
    let gt_query = ds.poses(query).ok();
    let mut csv = String::from(
        "ref_sequence,ref_frame,ref_camera,query_sequence,query_frame,query_camera,path,fitness,inlier_rmse_m,iterations,\
         r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz,translation_error_m,rotation_error_deg,reason\n",
    );
    let (mut t_err, mut r_err) = (Vec::new(), Vec::new());
    let mut n_files = 0;
    let mut n_corr = 0;
    let mut index = String::from(
        "file,kind,ref_sequence,ref_frame,ref_camera,query_sequence,query_frame,query_camera,count\n",
    );
    for p in pairs {
        let r = by_frames[&(p.ref_frame, p.query_frame)];
        let (Some(rc), Some(qc)) = (rig.camera(&p.ref_camera), rig.camera(&p.query_camera)) else {
            continue;
        };
        let est = r
            .refveh_from_queryveh
            .map(|t| rc.vehicle_from_cam.inverse() * t * qc.vehicle_from_cam);
        let gt = match (&gt_ref, &gt_query) {
            (Some(a), Some(b)) => Some(
                (a[p.ref_frame].pose * rc.vehicle_from_cam).inverse()
                    * (b[p.query_frame].pose * qc.vehicle_from_cam),
            ),
            _ => None,
        };
        let _ = write!(
            csv,
            "{},{},{:.4},{:.5},{}",
            p.id_columns(),
            r.path.name(),
            r.fitness,
            r.inlier_rmse,
            r.iterations
        );
        push_pose_columns(&mut csv, est.as_ref());
        match (est, gt) {
            (Some(e), Some(g)) => {
                let (te, re) = (translation_error(&e, &g), rotation_error_deg(&e, &g));
                t_err.push(te);
                r_err.push(re);
                let _ = write!(csv, ",{te:.5},{re:.4}");
            }
            _ => csv.push_str(",,"),
        }
        let _ = writeln!(csv, ",{}", r.reason.replace(',', ";"));
        // Correspondences from the aligned or the exact pose.
        let pose = if cfg.correspondences_from == "ground_truth" {
            gt
        } else {
            est
        };
        if let Some(refcam_from_querycam) = pose {
            let file = format!(
                "correspondences/inter/{}_{}__{}_{}.npy",
                p.ref_frame, p.ref_camera, p.query_frame, p.query_camera
            );
            let n = write_correspondences(
                ds,
                cfg,
                out,
                &file,
                (&p.ref_sequence, p.ref_frame, &p.ref_camera),
                (&p.query_sequence, p.query_frame, &p.query_camera),
                &refcam_from_querycam,
                &mut recorder,
            )?;
            let _ = writeln!(index, "{file},inter,{},{n}", p.id_columns());
            n_files += 1;
            n_corr += n;
        }
    }
    // Intra-sequence pairs of the reference sequence, from its ground truth when the benchmark has it.
    if let Some(gt) = &gt_ref {
        let ref_frames: BTreeSet<(usize, String)> = pairs
            .iter()
            .map(|p| (p.ref_frame, p.ref_camera.clone()))
            .collect();
        for (f, cam) in &ref_frames {
            for &d in cfg.intra_offsets.iter().filter(|d| **d >= 1 && **d <= 5) {
                let g = f + d;
                if g >= gt.len() {
                    continue;
                }
                let Some(rc) = rig.camera(cam) else { continue };
                let t = (gt[*f].pose * rc.vehicle_from_cam).inverse()
                    * (gt[g].pose * rc.vehicle_from_cam);
                let file = format!("correspondences/intra/{reference}/{f}_{cam}__{g}_{cam}.npy");
                let n = write_correspondences(
                    ds,
                    cfg,
                    out,
                    &file,
                    (reference, *f, cam),
                    (reference, g, cam),
                    &t,
                    &mut recorder,
                )?;
                let _ = writeln!(
                    index,
                    "{file},intra,{reference},{f},{cam},{reference},{g},{cam},{n}"
                );
                n_files += 1;
                n_corr += n;
            }
        }
    }
    atomic::write_bytes(&out.join("poses.csv"), csv.as_bytes())?;
    atomic::write_bytes(
        &out.join("correspondences").join("index.csv"),
        index.as_bytes(),
    )?;
    let resolved = serde_json::json!({
        "tool": {"name": "relockit", "version": relockit_core::TOOL_VERSION},
        "benchmark": ds.layout.root.display().to_string(),
        "reference": reference,
        "query": query,
        "config": cfg,
    });
    write_json(&out.join("config.json"), &resolved)?;
    let errors = (!t_err.is_empty() || gt_ref.is_some()).then(|| ErrorReport {
        pairs: pairs.len(),
        aligned: t_err.len(),
        translation_m: stats(t_err.clone()),
        rotation_deg: stats(r_err.clone()),
    });
    if let Some(e) = &errors {
        write_json(&out.join("errors.json"), e)?;
    }
    let vehicle_errors: Vec<Option<f64>> = results
        .iter()
        .map(|r| match (&gt_ref, &gt_query, r.refveh_from_queryveh) {
            (Some(a), Some(b), Some(t)) => Some(translation_error(
                &t,
                &(a[r.ref_frame].pose.inverse() * b[r.query_frame].pose),
            )),
            _ => None,
        })
        .collect();
    recorder.log_series(results, &vehicle_errors)?;
    if let (Some(a), Some(b)) = (&gt_ref, &gt_query) {
        let pa: Vec<Pose> = a.iter().map(|s| s.pose).collect();
        let pb: Vec<Pose> = b.iter().map(|s| s.pose).collect();
        recorder.log_trajectories(reference, query, &pa, &pb)?;
    }
    recorder.finish()?;
    Ok(AlignSummary::new(out, results, errors, n_files, n_corr))
}

#[allow(clippy::too_many_arguments)]
fn write_correspondences(
    ds: &Dataset,
    cfg: &AlignConfig,
    out: &Path,
    file: &str,
    r: (&str, usize, &str),
    q: (&str, usize, &str),
    refcam_from_querycam: &Isometry3<f64>,
    recorder: &mut crate::recording::AlignRecorder,
) -> Result<usize> {
    let rig = ds.manifest.rig();
    let (Some(rc), Some(qc)) = (rig.camera(r.2), rig.camera(q.2)) else {
        return Ok(0);
    };
    let gray = image::DynamicImage::ImageRgb8(ds.rgb(r.0, r.2, r.1)?).to_luma8();
    let ref_depth = ds.depth(r.0, r.2, r.1)?;
    let query_depth = ds.depth(q.0, q.2, q.1)?;
    let c = find_correspondences(
        &gray,
        &ref_depth,
        &rc.intrinsics,
        &query_depth,
        &qc.intrinsics,
        &refcam_from_querycam.inverse(),
        &cfg.correspondences,
    );
    npy::write_npy_f32(&out.join(file), &c.rows)?;
    recorder.log_correspondences(ds, r, q, &c.rows)?;
    Ok(c.rows.len())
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
    let mut recorder = crate::recording::AlignRecorder::new(out, &rs.sequence, &qs.sequence)?;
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
        let (path, res, reason) = register_pair(&rc, &qc, guess, cfg);
        let pose = (path != AlignPath::Failed)
            .then(|| res.as_ref().map(|r| r.target_from_source))
            .flatten();
        if let Some(p) = pose {
            anchor = Some((rf, qf, p));
            solved = true;
        }
        recorder.log_pair(qf, &rc, &qc, guess.map(|g| g.0), pose)?;
        say(&format!(
            "pair {}/{}: reference frame {rf}, query frame {qf}: {} {reason}",
            k + 1,
            qframes.len(),
            path.name()
        ));
        results.push(FrameResult::new(rf, qf, path, pose, res.as_ref(), reason));
    }
    let mut csv = String::from(
        "ref_frame,query_frame,path,fitness,inlier_rmse_m,iterations,r00,r01,r02,tx,r10,r11,r12,ty,r20,r21,r22,tz,reason\n",
    );
    for r in &results {
        let _ = write!(
            csv,
            "{},{},{},{:.4},{:.5},{}",
            r.ref_frame,
            r.query_frame,
            r.path.name(),
            r.fitness,
            r.inlier_rmse,
            r.iterations
        );
        push_pose_columns(&mut csv, r.refveh_from_queryveh.as_ref());
        let _ = writeln!(csv, ",{}", r.reason.replace(',', ";"));
    }
    atomic::write_bytes(&out.join("poses.csv"), csv.as_bytes())?;
    let resolved = serde_json::json!({
        "tool": {"name": "relockit", "version": relockit_core::TOOL_VERSION},
        "reference_dir": reference_dir.display().to_string(),
        "query_dir": query_dir.display().to_string(),
        "step_m": step_m,
        "config": cfg,
    });
    write_json(&out.join("config.json"), &resolved)?;
    recorder.log_series(&results, &vec![None; results.len()])?;
    recorder.finish()?;
    Ok(AlignSummary::new(out, &results, None, 0, 0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::street_cloud;

    #[test]
    fn non_overlapping_clouds_are_not_aligned() {
        // A street and an open square seen elsewhere: there is no right answer, so none may be given.
        let a = street_cloud(50.0, 0.2, 1, 1);
        let b: Vec<_> = (0..40_000)
            .map(|i| {
                nalgebra::Vector3::new(
                    (i % 200) as f64 * 0.2 - 20.0,
                    (i / 200) as f64 * 0.2 - 20.0,
                    0.0,
                )
            })
            .collect();
        let (path, _, reason) = register_pair(&a, &b, None, &AlignConfig::default());
        assert_eq!(path, AlignPath::Failed, "{reason}");
        assert!(reason.contains("could not align"), "{reason}");
    }
}
