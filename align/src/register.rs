//! The per-pair decision: register the query cloud to the reference cloud (ICP from a guess,
//! else global registration + ICP) and accept a solution only when it passes every check.

use nalgebra::{Matrix6, Vector3};
use relockit_core::outputs::alignment::{AlignPath, Solution};
use relockit_core::pose::Pose;

use crate::config::AlignConfig;
use crate::icp::{IcpResult, icp};
use crate::ransac::global_register;
pub use crate::verdict::FrameResult;
use crate::verdict::{Limits, judge};

/// What registering one window pair gave: the solution, and for a pair that failed only the
/// translation-constraint check, the pose that failed it (`FrameResult::unconstrained`).
pub struct Registration {
    pub solution: Solution,
    pub unconstrained: Option<(AlignPath, Pose)>,
    pub covariance: Option<Matrix6<f64>>,
}

/// A solution of `path` from an ICP result (`pose` only when it was accepted).
fn solution(path: AlignPath, res: Option<&IcpResult>, reason: String) -> Solution {
    Solution {
        path,
        fitness: res.map_or(0.0, |r| r.fitness),
        inlier_rmse_m: res.map_or(f64::NAN, |r| r.inlier_rmse),
        iterations: res.map_or(0, |r| r.iterations),
        pose: res
            .filter(|_| path != AlignPath::Failed)
            .map(|r| r.target_from_source),
        // Camera-level sigmas are made from `FrameResult::covariance` when written.
        sigma: None,
        reason,
    }
}

/// Judges an ICP solution; `prior` is the guess it started from (for chained solutions).
fn check(res: &IcpResult, prior: Option<&Pose>, cfg: &AlignConfig) -> Result<(), String> {
    check_with(res, prior, cfg, cfg.min_translation_constraint)
}

/// `check` with the translation constraint required to be at least `min_constraint`.
fn check_with(
    res: &IcpResult,
    prior: Option<&Pose>,
    cfg: &AlignConfig,
    min_constraint: f64,
) -> Result<(), String> {
    let limits = Limits {
        min_fitness: cfg.min_fitness,
        max_rmse_m: cfg.max_rmse_m,
        min_translation_constraint: min_constraint,
    };
    judge(
        res,
        &limits,
        prior.map(|p| (p, cfg.max_jump_m, cfg.max_jump_deg, "the chained guess")),
    )
}

/// Registers the query cloud to the reference cloud: ICP from `guess` if given and valid, else
/// global registration + ICP. A pair no solution passes for is `Failed` ("could not align").
pub fn register_pair(
    reference: &[Vector3<f64>],
    query: &[Vector3<f64>],
    guess: Option<(Pose, AlignPath)>,
    cfg: &AlignConfig,
) -> Registration {
    let mut reason = String::new();
    // The first pose that failed only the translation constraint.
    let mut unconstrained: Option<(AlignPath, Pose)> = None;
    let note =
        |res: &IcpResult, prior: Option<&Pose>, path, slot: &mut Option<(AlignPath, Pose)>| {
            if slot.is_none() && check_with(res, prior, cfg, 0.0).is_ok() {
                *slot = Some((path, res.target_from_source));
            }
        };
    if let Some((g, path)) = guess {
        let res = icp(query, reference, &g, &cfg.icp);
        let prior = (path == AlignPath::Chained).then_some(&g);
        match check(&res, prior, cfg) {
            Ok(()) => {
                return Registration {
                    solution: solution(path, Some(&res), String::new()),
                    unconstrained: None,
                    covariance: res.covariance,
                };
            }
            Err(e) => {
                note(&res, prior, path, &mut unconstrained);
                reason = format!("{} failed: {e}; ", path.name());
            }
        }
    }
    let mut covariance = None;
    let solution = match global_register(query, reference, &cfg.global) {
        None => solution(
            AlignPath::Failed,
            None,
            format!("{reason}global registration found no matches: could not align"),
        ),
        Some(g) if g.uniqueness > cfg.max_uniqueness => solution(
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
                Ok(()) => {
                    covariance = res.covariance;
                    solution(AlignPath::Global, Some(&res), String::new())
                }
                Err(e) => {
                    note(&res, None, AlignPath::Global, &mut unconstrained);
                    solution(
                        AlignPath::Failed,
                        Some(&res),
                        format!("{reason}global + ICP failed: {e}: could not align"),
                    )
                }
            }
        }
    };
    Registration {
        solution,
        unconstrained,
        covariance,
    }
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
                Vector3::new(
                    (i % 200) as f64 * 0.2 - 20.0,
                    (i / 200) as f64 * 0.2 - 20.0,
                    0.0,
                )
            })
            .collect();
        let r = register_pair(&a, &b, None, &AlignConfig::default());
        assert!(r.unconstrained.is_none(), "no candidate either");
        let s = r.solution;
        assert_eq!(s.path, AlignPath::Failed, "{}", s.reason);
        assert!(s.pose.is_none());
        assert!(s.reason.contains("could not align"), "{}", s.reason);
    }
}
