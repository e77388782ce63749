//! What one frame pair's registration concluded, shared by the stages that make and use it (a
//! leaf of the crate: registration, refinement and the sequence solution all import it, it
//! imports none of them): the per-pair result, the graph's candidate measurement, and the checks
//! an ICP solution must pass.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use relockit_core::outputs::alignment::{AlignPath, Solution};
use relockit_core::pose::{Pose, rotation_error_deg, translation_error};

use crate::icp::IcpResult;

/// The result of one frame pair; `solution.pose` is `refvehicle_from_queryvehicle`.
#[derive(Clone, Debug)]
pub struct FrameResult {
    pub ref_frame: usize,
    pub query_frame: usize,
    pub solution: Solution,
    /// A failed pair's pose that failed only because the window does not pin the translation
    /// (a corridor): a starting point for the refinement, never an answer by itself.
    pub unconstrained: Option<(AlignPath, Pose)>,
    /// The accepted pose's covariance (`IcpResult::covariance`, reference vehicle frame).
    pub covariance: Option<Matrix6<f64>>,
    /// A refinement that failed only its fitness or translation-constraint check: a measurement
    /// the sequence-level solution may use where it agrees with its neighbours (`graph`).
    pub candidate: Option<Candidate>,
    /// Variance the written sigma adds to `covariance` (same frame): the local maps' error
    /// shared by neighbouring correspondences, which neither the ICP's covariance nor the
    /// sequence solution holds (`RefineConfig::sigma_correlation_factor`).
    pub unmodelled: Option<Matrix6<f64>>,
}

/// A refinement that failed only its fitness or translation-constraint check: its pose and
/// information, the graph's candidate measurement (`FrameResult::candidate`).
#[derive(Clone, Debug)]
pub struct Candidate {
    pub pose: Pose,
    /// Information of the left perturbation, weak translation directions removed.
    pub information: Matrix6<f64>,
    /// The removed translation directions (unit vectors, reference vehicle frame).
    pub weak: Vec<Vector3<f64>>,
}

impl Candidate {
    /// From a refinement's ICP result (its covariance as the ICP gave it) and the covariance
    /// `floor` added to it; translation directions constrained less than `min_constraint` (the
    /// normalised eigenvalue `IcpResult::translation_constraint` uses) carry no information.
    /// `None` without a covariance.
    pub fn from_icp(
        res: &IcpResult,
        min_constraint: f64,
        floor: &Matrix6<f64>,
    ) -> Option<Candidate> {
        let raw = res.covariance?;
        let t: Matrix3<f64> = raw.try_inverse()?.fixed_view::<3, 3>(0, 0).into_owned();
        let info = (raw + floor).try_inverse()?;
        let eig = nalgebra::SymmetricEigen::new(t);
        let smallest = eig.eigenvalues.min();
        // Eigenvalues of the information scale with the normalised ones by one factor.
        let scale = if smallest > 0.0 && res.translation_constraint > 0.0 {
            res.translation_constraint / smallest
        } else {
            0.0
        };
        let mut p = Matrix6::identity();
        let mut weak = Vec::new();
        for i in 0..3 {
            if eig.eigenvalues[i] * scale < min_constraint {
                let u = eig.eigenvectors.column(i).into_owned();
                weak.push(u);
                let mut u6 = Vector6::zeros();
                u6.fixed_rows_mut::<3>(0).copy_from(&u);
                p -= u6 * u6.transpose();
            }
        }
        let information = p * info * p;
        Some(Candidate {
            pose: res.target_from_source,
            information: (information + information.transpose()) * 0.5,
            weak,
        })
    }
}

impl Candidate {
    /// How far the candidate is from `pose` in translation, along the directions it constrains.
    pub(crate) fn gap(&self, pose: &Pose) -> f64 {
        let mut d = self.pose.translation.vector - pose.translation.vector;
        for u in &self.weak {
            d -= u * u.dot(&d);
        }
        d.norm()
    }
}

/// The checks an ICP solution must pass beyond converging.
pub(crate) struct Limits {
    pub min_fitness: f64,
    pub max_rmse_m: f64,
    pub min_translation_constraint: f64,
}

/// Judges an ICP solution against `limits` and, with `prior = (pose, metres, degrees, what)`,
/// how far it may move from `pose`; `Err` says which check failed.
pub(crate) fn judge(
    res: &IcpResult,
    limits: &Limits,
    prior: Option<(&Pose, f64, f64, &str)>,
) -> Result<(), String> {
    if res.fitness < limits.min_fitness {
        return Err(format!(
            "fitness {:.2} < {}",
            res.fitness, limits.min_fitness
        ));
    }
    if res.inlier_rmse > limits.max_rmse_m {
        return Err(format!(
            "inlier RMSE {:.3} m > {}",
            res.inlier_rmse, limits.max_rmse_m
        ));
    }
    if res.translation_constraint < limits.min_translation_constraint {
        return Err(format!(
            "translation unconstrained ({:.4})",
            res.translation_constraint
        ));
    }
    if let Some((p, max_m, max_deg, what)) = prior {
        let (t, r) = (
            translation_error(p, &res.target_from_source),
            rotation_error_deg(p, &res.target_from_source),
        );
        if t > max_m || r > max_deg {
            return Err(format!("moved {t:.2} m / {r:.1} deg from {what}"));
        }
    }
    Ok(())
}
