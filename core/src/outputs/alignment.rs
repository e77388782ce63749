//! What `align-sequences` writes for one sequence pair, as typed files:
//!
//! ```text
//! <dir>/poses.csv                    PoseRow per camera pair (GenericPoseRow for generic drives)
//! <dir>/errors.json                  ErrorReport (against the renderer's exact truth)
//! <dir>/config.json                  the resolved configuration (the aligner's own type)
//! <dir>/correspondences/index.csv    CorrespondenceRow per .npy file
//! <dir>/correspondences/{inter,intra}/*.npy   (N, 4) float32 u_ref, v_ref, u_query, v_query
//! <dir>/recording.rrd
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::table::{Row, read_csv, read_json, write_csv, write_json};
use crate::pairs::Pair;
use crate::pose::{Pose, from_3x4_row_major, to_3x4_row_major};
use crate::stats::Stats;
use crate::{Error, Result};

/// Where a pair of correspondences comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PairKind {
    /// Different sequences (weathers) of the same route.
    Inter,
    /// Two frames of one sequence.
    Intra,
}

/// How a pair's pose was obtained.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignPath {
    /// ICP from the user's rough `--init`.
    Init,
    /// ICP from the previous solution moved by both odometries.
    Chained,
    /// Global registration, then ICP.
    Global,
    /// No registration of its own passed; the sequence-level solution pins it from its
    /// neighbours through both odometries.
    Bridged,
    /// No solution passed the checks: "could not align".
    Failed,
    /// The renderer's exact pose, no registration (exact-truth labels, `correspondences_from =
    /// "ground_truth"`).
    Truth,
}

impl AlignPath {
    pub fn name(self) -> &'static str {
        match self {
            AlignPath::Init => "init",
            AlignPath::Chained => "chained",
            AlignPath::Global => "global",
            AlignPath::Bridged => "bridged",
            AlignPath::Failed => "failed",
            AlignPath::Truth => "truth",
        }
    }
}

/// `(sequence, frame, camera)` of one image.
pub type ImageId = (String, usize, String);

/// One row of `correspondences/index.csv`: a `.npy` file (relative to the alignment folder) and
/// the two images whose pixels it matches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CorrespondenceRow {
    pub file: String,
    pub kind: PairKind,
    pub ref_sequence: String,
    pub ref_frame: usize,
    pub ref_camera: String,
    pub query_sequence: String,
    pub query_frame: usize,
    pub query_camera: String,
    /// Rows of the `.npy` file.
    pub count: usize,
}

impl Row for CorrespondenceRow {
    const COLUMNS: &'static [&'static str] = &[
        "file",
        "kind",
        "ref_sequence",
        "ref_frame",
        "ref_camera",
        "query_sequence",
        "query_frame",
        "query_camera",
        "count",
    ];
}

impl CorrespondenceRow {
    /// The row of an inter-sequence relocalization pair (its count is set once written).
    pub fn inter(p: &Pair) -> CorrespondenceRow {
        CorrespondenceRow {
            file: format!(
                "correspondences/inter/{}_{}__{}_{}.npy",
                p.ref_frame, p.ref_camera, p.query_frame, p.query_camera
            ),
            kind: PairKind::Inter,
            ref_sequence: p.ref_sequence.clone(),
            ref_frame: p.ref_frame,
            ref_camera: p.ref_camera.clone(),
            query_sequence: p.query_sequence.clone(),
            query_frame: p.query_frame,
            query_camera: p.query_camera.clone(),
            count: 0,
        }
    }

    /// The row of two frames `frames` of one camera of sequence `seq`.
    pub fn intra(seq: &str, camera: &str, frames: (usize, usize)) -> CorrespondenceRow {
        let (f, g) = frames;
        CorrespondenceRow {
            file: format!("correspondences/intra/{seq}/{f}_{camera}__{g}_{camera}.npy"),
            kind: PairKind::Intra,
            ref_sequence: seq.to_string(),
            ref_frame: f,
            ref_camera: camera.to_string(),
            query_sequence: seq.to_string(),
            query_frame: g,
            query_camera: camera.to_string(),
            count: 0,
        }
    }

    pub fn reference(&self) -> ImageId {
        (
            self.ref_sequence.clone(),
            self.ref_frame,
            self.ref_camera.clone(),
        )
    }

    pub fn query(&self) -> ImageId {
        (
            self.query_sequence.clone(),
            self.query_frame,
            self.query_camera.clone(),
        )
    }

    /// The `.npy` file, which must stay inside the alignment folder `dir`.
    pub fn path_in(&self, dir: &Path) -> Result<PathBuf> {
        crate::names::join_under(dir, Path::new(&self.file)).map_err(|e| {
            Error::format(
                index_path(dir),
                format!("file {:?} leaves the alignment folder: {e}", self.file),
            )
        })
    }
}

/// The 12 numbers of a row-major `[R | t]`, or 12 empty columns.
fn pose_columns(pose: Option<&Pose>) -> [Option<f64>; 12] {
    pose.map_or([None; 12], |p| to_3x4_row_major(p).map(Some))
}

/// The pose of 12 columns: none when all are empty, an error when only some are, or when they
/// are not a rigid transform.
fn columns_pose(c: [Option<f64>; 12]) -> std::result::Result<Option<Pose>, String> {
    if c.iter().all(Option::is_none) {
        return Ok(None);
    }
    let mut v = [0.0; 12];
    for (x, y) in v.iter_mut().zip(c) {
        *x = y.ok_or("some pose columns are empty, not all")?;
    }
    from_3x4_row_major(&v).map(Some)
}

macro_rules! pose_fields {
    ($name:ident { $($field:ident : $ty:ty),* $(,)? } columns [$($col:literal),*]) => {
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        pub struct $name {
            $(pub $field: $ty,)*
            pub r00: Option<f64>, pub r01: Option<f64>, pub r02: Option<f64>, pub tx: Option<f64>,
            pub r10: Option<f64>, pub r11: Option<f64>, pub r12: Option<f64>, pub ty: Option<f64>,
            pub r20: Option<f64>, pub r21: Option<f64>, pub r22: Option<f64>, pub tz: Option<f64>,
            pub reason: String,
        }

        impl $name {
            fn set_pose(&mut self, pose: Option<&Pose>) {
                let c = pose_columns(pose);
                [self.r00, self.r01, self.r02, self.tx] = [c[0], c[1], c[2], c[3]];
                [self.r10, self.r11, self.r12, self.ty] = [c[4], c[5], c[6], c[7]];
                [self.r20, self.r21, self.r22, self.tz] = [c[8], c[9], c[10], c[11]];
            }

            /// The estimated pose (`None` when the pair could not be aligned).
            pub fn pose(&self) -> std::result::Result<Option<Pose>, String> {
                columns_pose([
                    self.r00, self.r01, self.r02, self.tx, self.r10, self.r11, self.r12, self.ty,
                    self.r20, self.r21, self.r22, self.tz,
                ])
            }
        }

        impl Row for $name {
            const COLUMNS: &'static [&'static str] = &[
                $($col,)* "r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21",
                "r22", "tz", "reason",
            ];
        }
    };
}

pose_fields!(PoseRow {
    ref_sequence: String,
    ref_frame: usize,
    ref_camera: String,
    query_sequence: String,
    query_frame: usize,
    query_camera: String,
    path: AlignPath,
    fitness: f64,
    inlier_rmse_m: f64,
    iterations: usize,
    translation_error_m: Option<f64>,
    rotation_error_deg: Option<f64>,
    sigma_translation_m: Option<f64>,
    sigma_rotation_deg: Option<f64>,
} columns ["ref_sequence", "ref_frame", "ref_camera", "query_sequence", "query_frame",
    "query_camera", "path", "fitness", "inlier_rmse_m", "iterations", "translation_error_m",
    "rotation_error_deg", "sigma_translation_m", "sigma_rotation_deg"]);

pose_fields!(GenericPoseRow {
    ref_frame: usize,
    query_frame: usize,
    path: AlignPath,
    fitness: f64,
    inlier_rmse_m: f64,
    iterations: usize,
} columns ["ref_frame", "query_frame", "path", "fitness", "inlier_rmse_m", "iterations"]);

/// What one frame pair of the aligner produced (vehicle or camera level, as the file says).
#[derive(Clone, Debug)]
pub struct Solution {
    pub path: AlignPath,
    pub fitness: f64,
    pub inlier_rmse_m: f64,
    pub iterations: usize,
    pub pose: Option<Pose>,
    /// The pose's standard deviation `(translation m, rotation deg)` from the solution's
    /// covariance (the RMS of the error's norm if the covariance is right).
    pub sigma: Option<(f64, f64)>,
    pub reason: String,
}

/// The reason of a pair refused because its written sigma `sigma_m` is above `[refine]
/// max_sigma_m` (what [`PoseRow::refused_as_uncertain`] recognises), with why it had been
/// accepted (`was`, may be empty).
pub fn uncertain_reason(sigma_m: f64, max_sigma_m: f64, was: &str) -> String {
    let was = if was.is_empty() {
        String::new()
    } else {
        format!("; it was {was}")
    };
    format!(
        "could not align: sigma {sigma_m:.3} m above [refine] max_sigma_m {max_sigma_m:.3} m{was}"
    )
}

impl PoseRow {
    /// Refused because its written sigma was above `[refine] max_sigma_m` ([`uncertain_reason`]).
    pub fn refused_as_uncertain(&self) -> bool {
        self.path == AlignPath::Failed && self.reason.contains("max_sigma_m")
    }

    /// Refused as ambiguous along the street (a second minimum of the alignment cost), not for
    /// a global registration whose best match was not unique.
    pub fn refused_as_ambiguous(&self) -> bool {
        self.path == AlignPath::Failed
            && self.reason.contains("ambiguous along the street")
            && !self.refused_as_uncertain()
    }

    /// A camera pair's row: its ids, the solution (its pose `refcam_from_querycam`) and its error
    /// against the truth (`(translation m, rotation deg)`) when known.
    pub fn new(p: &Pair, s: &Solution, error: Option<(f64, f64)>) -> Self {
        let mut r = PoseRow {
            ref_sequence: p.ref_sequence.clone(),
            ref_frame: p.ref_frame,
            ref_camera: p.ref_camera.clone(),
            query_sequence: p.query_sequence.clone(),
            query_frame: p.query_frame,
            query_camera: p.query_camera.clone(),
            path: s.path,
            fitness: s.fitness,
            inlier_rmse_m: s.inlier_rmse_m,
            iterations: s.iterations,
            translation_error_m: error.map(|e| e.0),
            rotation_error_deg: error.map(|e| e.1),
            sigma_translation_m: s.sigma.map(|e| e.0),
            sigma_rotation_deg: s.sigma.map(|e| e.1),
            r00: None,
            r01: None,
            r02: None,
            tx: None,
            r10: None,
            r11: None,
            r12: None,
            ty: None,
            r20: None,
            r21: None,
            r22: None,
            tz: None,
            reason: s.reason.clone(),
        };
        r.set_pose(s.pose.as_ref());
        r
    }
}

impl GenericPoseRow {
    /// A frame pair's row; the pose is `refvehicle_from_queryvehicle`.
    pub fn new(ref_frame: usize, query_frame: usize, s: &Solution) -> Self {
        let mut r = GenericPoseRow {
            ref_frame,
            query_frame,
            path: s.path,
            fitness: s.fitness,
            inlier_rmse_m: s.inlier_rmse_m,
            iterations: s.iterations,
            r00: None,
            r01: None,
            r02: None,
            tx: None,
            r10: None,
            r11: None,
            r12: None,
            ty: None,
            r20: None,
            r21: None,
            r22: None,
            tz: None,
            reason: s.reason.clone(),
        };
        r.set_pose(s.pose.as_ref());
        r
    }
}

/// Error statistics of the aligned poses against the exact truth (`errors.json`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ErrorReport {
    /// Camera pairs of the sequence pair.
    pub pairs: usize,
    /// Of them, aligned (with a truth to compare against).
    pub aligned: usize,
    pub translation_m: Stats,
    pub rotation_deg: Stats,
    /// Calibration of the per-pair standard deviations: the fraction of the aligned pairs with
    /// a sigma whose error is within 2 sigma (`None` when no pair has one).
    #[serde(default)]
    pub translation_within_2_sigma: Option<f64>,
    #[serde(default)]
    pub rotation_within_2_sigma: Option<f64>,
    /// Of the aligned pairs, those the sequence-level solution bridged (`AlignPath::Bridged`),
    /// and their translation error alone.
    #[serde(default)]
    pub bridged: usize,
    #[serde(default)]
    pub bridged_translation_m: Option<Stats>,
}

impl ErrorReport {
    /// The report of the per-pair errors `(translation m, rotation deg)` of the aligned pairs
    /// and their sigmas, where known.
    pub fn of(pairs: usize, errors: &[(f64, f64)], sigmas: &[Option<(f64, f64)>]) -> ErrorReport {
        let within = |f: fn(&(f64, f64)) -> f64| {
            let known: Vec<bool> = errors
                .iter()
                .zip(sigmas)
                .filter_map(|(e, s)| s.as_ref().map(|s| f(e) <= 2.0 * f(s)))
                .collect();
            (!known.is_empty())
                .then(|| known.iter().filter(|w| **w).count() as f64 / known.len() as f64)
        };
        ErrorReport {
            pairs,
            aligned: errors.len(),
            translation_m: Stats::of(errors.iter().map(|e| e.0).collect()),
            rotation_deg: Stats::of(errors.iter().map(|e| e.1).collect()),
            translation_within_2_sigma: within(|e| e.0),
            rotation_within_2_sigma: within(|e| e.1),
            bridged: 0,
            bridged_translation_m: None,
        }
    }

    /// The report with the translation errors of its bridged pairs (metres).
    pub fn with_bridged(mut self, errors_m: Vec<f64>) -> ErrorReport {
        self.bridged = errors_m.len();
        self.bridged_translation_m = (!errors_m.is_empty()).then(|| Stats::of(errors_m));
        self
    }
}

pub fn poses_path(dir: &Path) -> PathBuf {
    dir.join("poses.csv")
}

pub fn errors_path(dir: &Path) -> PathBuf {
    dir.join("errors.json")
}

pub fn index_path(dir: &Path) -> PathBuf {
    dir.join("correspondences").join("index.csv")
}

pub fn write_poses(dir: &Path, rows: &[PoseRow]) -> Result<()> {
    write_csv(&poses_path(dir), rows)
}

/// Reads `poses.csv`, checking every pose (a partial or non-rigid one names its line).
pub fn read_poses(dir: &Path) -> Result<Vec<PoseRow>> {
    let path = poses_path(dir);
    let rows: Vec<PoseRow> = read_csv(&path)?;
    for (i, r) in rows.iter().enumerate() {
        r.pose()
            .map_err(|e| Error::format(&path, format!("row {}: {e}", i + 1)))?;
    }
    Ok(rows)
}

pub fn write_generic_poses(dir: &Path, rows: &[GenericPoseRow]) -> Result<()> {
    write_csv(&poses_path(dir), rows)
}

pub fn read_generic_poses(dir: &Path) -> Result<Vec<GenericPoseRow>> {
    let path = poses_path(dir);
    let rows: Vec<GenericPoseRow> = read_csv(&path)?;
    for (i, r) in rows.iter().enumerate() {
        r.pose()
            .map_err(|e| Error::format(&path, format!("row {}: {e}", i + 1)))?;
    }
    Ok(rows)
}

pub fn write_errors(dir: &Path, report: &ErrorReport) -> Result<()> {
    write_json(&errors_path(dir), report)
}

pub fn read_errors(dir: &Path) -> Result<ErrorReport> {
    read_json(&errors_path(dir))
}

pub fn write_index(dir: &Path, rows: &[CorrespondenceRow]) -> Result<()> {
    write_csv(&index_path(dir), rows)
}

/// Reads `correspondences/index.csv`; every file it names must stay inside `dir`.
pub fn read_index(dir: &Path) -> Result<Vec<CorrespondenceRow>> {
    let rows: Vec<CorrespondenceRow> = read_csv(&index_path(dir))?;
    for r in &rows {
        r.path_in(dir)?;
    }
    Ok(rows)
}

/// Checks that an alignment folder is complete and readable: its files exist, `poses.csv`,
/// `errors.json` and the index parse, and every correspondence file reads with the count of its
/// index row (in parallel). The first problem found is the error.
pub fn verify(dir: &Path) -> Result<Vec<CorrespondenceRow>> {
    use rayon::prelude::*;
    for f in ["config.json", "recording.rrd"] {
        let p = dir.join(f);
        if !p.is_file() {
            return Err(Error::format(&p, "missing"));
        }
    }
    read_poses(dir)?;
    read_errors(dir)?;
    let rows = read_index(dir)?;
    let problem = rows.par_iter().find_map_any(|r| {
        let file = match r.path_in(dir) {
            Ok(f) => f,
            Err(e) => return Some(e),
        };
        match crate::npy::read_npy_f32_array(&file) {
            Err(e) => Some(e),
            Ok((shape, _)) if shape.len() != 2 || shape[1] != 4 || shape[0] != r.count => {
                Some(Error::format(
                    &file,
                    format!("shape {shape:?}, the index says ({}, 4)", r.count),
                ))
            }
            Ok(_) => None,
        }
    });
    match problem {
        Some(e) => Err(e),
        None => Ok(rows),
    }
}

#[cfg(test)]
mod tests;
