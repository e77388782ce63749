//! What `align-sequences` writes for one sequence pair (through the typed contracts of
//! `relockit_core::outputs::alignment`): camera-level poses with their error against the truth,
//! the error report, pixel correspondences with their index, the resolved config and the recording.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix6, Vector3};
use relockit_core::dataset::Dataset;
use relockit_core::npy;
use relockit_core::outputs::alignment::{
    AlignPath, CorrespondenceRow, ErrorReport, GenericPoseRow, PoseRow, Solution, write_errors,
    write_generic_poses, write_index, write_poses,
};
use relockit_core::outputs::table::write_json;
use relockit_core::pairs::Pair;
use relockit_core::pose::{Pose, rotation_error_deg, translation_error};
use relockit_core::rig::RigCamera;
use serde::Serialize;

use crate::Result;
use crate::config::{AlignConfig, CorrespondencesFrom};
use crate::correspondences::find_correspondences;
use crate::recording::AlignRecorder;
use crate::register::FrameResult;

/// The camera pair's `(translation m, rotation deg)` standard deviation: the vehicle-level
/// covariance `cov` of the left perturbation `T' = exp(d) T` (reference vehicle frame) carried
/// to the camera pose `P = A T B` (`A = refcam_from_refvehicle`), whose perturbation is
/// `exp(Ad_A d) P`; the sigma is the RMS norm of the translation and rotation parts.
pub(crate) fn camera_sigma(
    cov: &Matrix6<f64>,
    a: &Isometry3<f64>,
    p: &Isometry3<f64>,
) -> (f64, f64) {
    let ra = a.rotation.to_rotation_matrix().into_inner();
    let cross = |v: &Vector3<f64>| v.cross_matrix();
    let mut jt = nalgebra::Matrix3x6::zeros();
    jt.fixed_view_mut::<3, 3>(0, 0).copy_from(&ra);
    jt.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&((cross(&a.translation.vector) - cross(&p.translation.vector)) * ra));
    let ct = jt * cov * jt.transpose();
    let cr = ra * cov.fixed_view::<3, 3>(3, 3) * ra.transpose();
    (
        ct.trace().max(0.0).sqrt(),
        cr.trace().max(0.0).sqrt().to_degrees(),
    )
}

/// The largest translation sigma written for a frame pair's camera pairs (`poses.csv`): its
/// covariance and unmodelled variance carried to each camera pair of `pairs` at its frames.
/// `None` without a pose or a covariance.
pub(crate) fn written_sigma_m(ds: &Dataset, r: &FrameResult, pairs: &[Pair]) -> Option<f64> {
    r.solution.pose?;
    let broken = |m: &Matrix6<f64>| m.iter().any(|v| !v.is_finite());
    if broken(&r.covariance?) || r.unmodelled.as_ref().is_some_and(broken) {
        // `camera_sigma` would take a NaN trace for 0: no sigma is known, so none is small.
        return Some(f64::INFINITY);
    }
    let rig = ds.manifest.rig();
    pairs
        .iter()
        .filter(|p| (p.ref_frame, p.query_frame) == (r.ref_frame, r.query_frame))
        .filter_map(|p| {
            let (rc, qc) = (rig.camera(&p.ref_camera)?, rig.camera(&p.query_camera)?);
            Some(camera_pair(r, rc, qc).1?.0)
        })
        .reduce(f64::max)
}

/// A frame pair's result carried to one camera pair: its `refcam_from_querycam` and the sigma
/// `poses.csv` gets for it (the covariance with the unmodelled variance, `camera_sigma`).
fn camera_pair(
    r: &FrameResult,
    rc: &RigCamera,
    qc: &RigCamera,
) -> (Option<Pose>, Option<(f64, f64)>) {
    let est = r
        .solution
        .pose
        .map(|t| rc.vehicle_from_cam.inverse() * t * qc.vehicle_from_cam);
    let sigma = r
        .covariance
        .map(|c| r.unmodelled.map_or(c, |u| c + u))
        .zip(est)
        .map(|(c, e)| camera_sigma(&c, &rc.vehicle_from_cam.inverse(), &e));
    (est, sigma)
}

/// Refuses the frame pairs whose written translation sigma (`written_sigma_m`) is above
/// `max_sigma_m` (`RefineConfig::max_sigma_m`): "could not align: sigma X m above ...", with why
/// it had been accepted. Runs after the sequence solution, so no other pair's pose changes. The
/// indices of the pairs refused.
pub(crate) fn refuse_uncertain(
    results: &mut [FrameResult],
    max_sigma_m: f64,
    written_sigma_m: impl Fn(&FrameResult) -> Option<f64>,
) -> Vec<usize> {
    let mut refused = Vec::new();
    for (k, r) in results.iter_mut().enumerate() {
        let Some(s) = written_sigma_m(r).filter(|s| s.is_nan() || *s > max_sigma_m) else {
            continue;
        };
        r.solution.reason =
            relockit_core::outputs::alignment::uncertain_reason(s, max_sigma_m, &r.solution.reason);
        r.solution.path = AlignPath::Failed;
        r.solution.pose = None;
        r.solution.sigma = None;
        r.covariance = None;
        r.unmodelled = None;
        refused.push(k);
    }
    refused
}

/// What an alignment did.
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
        index: &[CorrespondenceRow],
    ) -> AlignSummary {
        AlignSummary {
            out: out.to_path_buf(),
            frame_pairs: results.len(),
            failed: results
                .iter()
                .filter(|r| r.solution.path == AlignPath::Failed)
                .count(),
            errors,
            correspondence_files: index.len(),
            correspondences: index.iter().map(|r| r.count).sum(),
        }
    }
}

/// The resolved configuration beside an alignment, with the tool version and its inputs.
#[derive(Serialize)]
struct Resolved<'a, I: Serialize> {
    tool: Tool,
    #[serde(flatten)]
    inputs: I,
    config: &'a AlignConfig,
}

#[derive(Serialize)]
struct Tool {
    name: &'static str,
    version: &'static str,
}

fn write_config(out: &Path, inputs: impl Serialize, cfg: &AlignConfig) -> Result<()> {
    let r = Resolved {
        tool: Tool {
            name: "relockit",
            version: relockit_core::TOOL_VERSION,
        },
        inputs,
        config: cfg,
    };
    Ok(write_json(&out.join("config.json"), &r)?)
}

/// Writes the outputs of a benchmark sequence pair: per camera pair of `pairs`, the pose
/// `refcam_from_querycam` of its frame pair's solution in `results`.
#[allow(clippy::too_many_arguments)]
pub fn write_benchmark_pair(
    ds: &Dataset,
    reference: &str,
    query: &str,
    cfg: &AlignConfig,
    out: &Path,
    pairs: &[Pair],
    results: &[FrameResult],
    mut recorder: AlignRecorder,
) -> Result<AlignSummary> {
    // A lidar-only benchmark has no images, so no correspondences.
    let images = has_images(ds);
    let by_frames: BTreeMap<(usize, usize), &FrameResult> = results
        .iter()
        .map(|r| ((r.ref_frame, r.query_frame), r))
        .collect();
    let rig = ds.manifest.rig();
    let gt_ref = ds.poses(reference).ok();
    let gt_query = ds.poses(query).ok();
    let mut rows = Vec::new();
    let mut errors = Vec::new();
    let mut sigmas = Vec::new();
    let mut bridged = Vec::new();
    let mut index = Vec::new();
    for p in pairs {
        let r = by_frames[&(p.ref_frame, p.query_frame)];
        let (Some(rc), Some(qc)) = (rig.camera(&p.ref_camera), rig.camera(&p.query_camera)) else {
            continue;
        };
        let (est, sigma) = camera_pair(r, rc, qc);
        let gt = match (&gt_ref, &gt_query) {
            (Some(a), Some(b)) => Some(
                (a[p.ref_frame].pose * rc.vehicle_from_cam).inverse()
                    * (b[p.query_frame].pose * qc.vehicle_from_cam),
            ),
            _ => None,
        };
        let error = match (est, gt) {
            (Some(e), Some(g)) => Some((translation_error(&e, &g), rotation_error_deg(&e, &g))),
            _ => None,
        };
        errors.extend(error);
        if r.solution.path == AlignPath::Bridged {
            bridged.extend(error.map(|e| e.0));
        }
        if error.is_some() {
            sigmas.push(sigma);
        }
        let cam_solution = Solution {
            pose: est,
            sigma,
            ..r.solution.clone()
        };
        rows.push(PoseRow::new(p, &cam_solution, error));
        let pose = match cfg.correspondences_from {
            CorrespondencesFrom::GroundTruth => gt,
            CorrespondencesFrom::Aligned => est,
        };
        if let Some(refcam_from_querycam) = pose.filter(|_| images) {
            let row = CorrespondenceRow::inter(p);
            index.push(write_correspondences(
                ds,
                cfg,
                out,
                row,
                &refcam_from_querycam,
                &mut recorder,
            )?);
        }
    }
    // Intra-sequence pairs of the reference sequence, from its ground truth when the benchmark has it.
    if let Some(gt) = gt_ref.as_ref().filter(|_| images) {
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
                let row = CorrespondenceRow::intra(reference, cam, (*f, g));
                index.push(write_correspondences(ds, cfg, out, row, &t, &mut recorder)?);
            }
        }
    }
    write_poses(out, &rows)?;
    write_index(out, &index)?;
    #[derive(Serialize)]
    struct Inputs<'a> {
        benchmark: String,
        reference: &'a str,
        query: &'a str,
    }
    write_config(
        out,
        Inputs {
            benchmark: ds.layout.root.display().to_string(),
            reference,
            query,
        },
        cfg,
    )?;
    let report = (!errors.is_empty() || gt_ref.is_some())
        .then(|| ErrorReport::of(pairs.len(), &errors, &sigmas).with_bridged(bridged));
    if let Some(e) = &report {
        write_errors(out, e)?;
    }
    let vehicle_errors: Vec<Option<f64>> = results
        .iter()
        .map(|r| match (&gt_ref, &gt_query, r.solution.pose) {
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
    Ok(AlignSummary::new(out, results, report, &index))
}

/// Whether the benchmark has images (not one generated with `--lidar-only`).
pub fn has_images(ds: &Dataset) -> bool {
    ds.manifest.renderer.name != relockit_core::dataset::NO_RENDERER
}

/// Writes the correspondences of `row`'s two images under `out` and returns the row with its count.
fn write_correspondences(
    ds: &Dataset,
    cfg: &AlignConfig,
    out: &Path,
    mut row: CorrespondenceRow,
    refcam_from_querycam: &Isometry3<f64>,
    recorder: &mut AlignRecorder,
) -> Result<CorrespondenceRow> {
    let rig = ds.manifest.rig();
    let (r, q) = (row.reference(), row.query());
    let (Some(rc), Some(qc)) = (rig.camera(&r.2), rig.camera(&q.2)) else {
        return Ok(row);
    };
    let gray = image::DynamicImage::ImageRgb8(ds.rgb(&r.0, &r.2, r.1)?).to_luma8();
    let ref_depth = ds.depth(&r.0, &r.2, r.1)?;
    let query_depth = ds.depth(&q.0, &q.2, q.1)?;
    let c = find_correspondences(
        &gray,
        &ref_depth,
        &rc.intrinsics,
        &query_depth,
        &qc.intrinsics,
        &refcam_from_querycam.inverse(),
        &cfg.correspondences,
    );
    npy::write_npy_f32(&row.path_in(out)?, &c.rows)?;
    recorder.log_correspondences(ds, (&r.0, r.1, &r.2), (&q.0, q.1, &q.2), &c.rows)?;
    row.count = c.rows.len();
    Ok(row)
}

/// Writes the outputs of two generic drives: vehicle-level poses, the config and the recording.
pub fn write_generic_pair(
    reference_dir: &Path,
    query_dir: &Path,
    step_m: f64,
    cfg: &AlignConfig,
    out: &Path,
    results: &[FrameResult],
    mut recorder: AlignRecorder,
) -> Result<AlignSummary> {
    let rows: Vec<GenericPoseRow> = results
        .iter()
        .map(|r| GenericPoseRow::new(r.ref_frame, r.query_frame, &r.solution))
        .collect();
    write_generic_poses(out, &rows)?;
    #[derive(Serialize)]
    struct Inputs {
        reference_dir: String,
        query_dir: String,
        step_m: f64,
    }
    write_config(
        out,
        Inputs {
            reference_dir: reference_dir.display().to_string(),
            query_dir: query_dir.display().to_string(),
            step_m,
        },
        cfg,
    )?;
    recorder.log_series(results, &vec![None; results.len()])?;
    recorder.finish()?;
    Ok(AlignSummary::new(out, results, None, &[]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector6};
    use relockit_core::solver::apply_left;

    /// The camera-level sigma of a covariance along one direction of the vehicle-level
    /// perturbation is what that perturbation does to the camera pose (finite differences).
    #[test]
    fn camera_sigma_carries_the_vehicle_covariance_to_the_cameras() {
        let t = Isometry3::from_parts(
            Translation3::new(1.5, -0.4, 0.1),
            UnitQuaternion::from_euler_angles(0.01, -0.02, 0.3),
        );
        // refcam_from_refvehicle and queryvehicle_from_querycam of a side camera.
        let a = Isometry3::from_parts(
            Translation3::new(0.3, 1.2, -0.8),
            UnitQuaternion::from_euler_angles(-1.4, 0.2, 1.6),
        );
        let b = Isometry3::from_parts(
            Translation3::new(-0.5, 0.9, 1.6),
            UnitQuaternion::from_euler_angles(1.5, -0.1, -1.5),
        );
        let p = a * t * b;
        let eps = 1e-6;
        for i in 0..6 {
            let mut d = Vector6::zeros();
            d[i] = eps;
            let q = a * apply_left(&d, &t) * b;
            let dt = (q.translation.vector - p.translation.vector).norm() / eps;
            let dr = (q.rotation * p.rotation.inverse()).angle().to_degrees() / eps;
            let mut cov = Matrix6::zeros();
            cov[(i, i)] = 1.0;
            let (st, sr) = camera_sigma(&cov, &a, &p);
            assert!((st - dt).abs() < 1e-4 * dt.max(1.0), "{i}: {st} vs {dt}");
            assert!((sr - dr).abs() < 1e-3 * dr.max(1.0), "{i}: {sr} vs {dr}");
        }
    }

    /// A pair whose written sigma is above the limit is refused with the sigma and why it had
    /// been accepted; one below it, and a failed one, are left as they were.
    #[test]
    fn a_pair_above_the_sigma_limit_is_refused_and_says_why() {
        let result = |k: usize, sigma: f64| FrameResult {
            ref_frame: k,
            query_frame: k,
            solution: Solution {
                path: AlignPath::Chained,
                fitness: 0.5,
                inlier_rmse_m: 0.02,
                iterations: 10,
                pose: Some(Pose::identity()),
                sigma: None,
                reason: "pinned by the 3D lidar".into(),
            },
            unconstrained: None,
            // Translation variance per axis: sigma^2 / 3, so the RMS norm is `sigma`.
            covariance: Some(crate::graph::diagonal(sigma * sigma / 3.0, 0.0)),
            candidate: None,
            unmodelled: None,
        };
        let mut failed = result(2, 0.1);
        failed.solution.path = AlignPath::Failed;
        failed.solution.pose = None;
        // A NaN sigma (a broken covariance) is no small sigma.
        let mut results = vec![
            result(0, 0.01),
            result(1, 0.03),
            failed,
            result(3, f64::NAN),
        ];
        let sigma_of = |r: &FrameResult| {
            let c = r.covariance?;
            r.solution.pose?;
            Some(c.fixed_view::<3, 3>(0, 0).trace().sqrt())
        };
        assert_eq!(refuse_uncertain(&mut results, 0.025, sigma_of), [1, 3]);
        assert_eq!(results[0].solution.path, AlignPath::Chained);
        assert!(results[0].solution.pose.is_some());
        let r = &results[1].solution;
        assert_eq!(r.path, AlignPath::Failed);
        assert!(r.pose.is_none() && results[1].covariance.is_none());
        assert!(
            r.reason
                .contains("sigma 0.030 m above [refine] max_sigma_m 0.025 m")
                && r.reason.contains("pinned by the 3D lidar"),
            "{}",
            r.reason
        );
        assert_eq!(results[2].solution.reason, "pinned by the 3D lidar");
    }
}
