//! Point-to-plane ICP, coarse to fine, with a robust kernel, on the shared solver of
//! `relockit_core::solver`.
//!
//! Per iteration: every source point `p' = T p` is matched to its nearest target point `q` (within
//! the stage's distance), residual `r = n_q . (p' - q)`, Jacobian `[n_q^T, (p' x n_q)^T]` for the
//! left perturbation; one Gauss-Newton step of the Huber-weighted normal equations.

use std::sync::OnceLock;

use nalgebra::{Isometry3, Matrix3, Matrix6, SVector, Vector3, Vector6};
use rayon::prelude::*;
use relockit_core::solver::{Kernel, NormalEquationsN, apply_left, lm_step, point_jacobian_along};
use serde::{Deserialize, Serialize};

use crate::grid::{Grid, reach_beyond, thin, voxel_downsample};
use crate::normals::normal_at;

/// One resolution of the coarse-to-fine schedule.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct IcpStage {
    /// Voxel size of both clouds at this stage (0 = as given).
    pub voxel_m: f64,
    /// Correspondences farther than this are ignored.
    pub max_correspondence_m: f64,
    pub iterations: usize,
}

/// The ICP schedule.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IcpConfig {
    pub stages: Vec<IcpStage>,
    /// Huber threshold as a fraction of the stage's correspondence distance.
    pub huber_fraction: f64,
    /// Stop a stage when the update is below this (metres / radians).
    pub min_update: f64,
    /// Also estimate a scale between the clouds about the source origin (a similarity, 7 DoF):
    /// two windows accumulated along odometries with different scale drift are stretched
    /// differently about their frames, which biases a rigid fit; the pose is the rigid part. On
    /// the smoke benchmark it changed the six sequence pairs' median errors by -0.018 to +0.003 m
    /// (the drift there is not a stretch about the frame), so it is off by default.
    pub estimate_scale: bool,
    /// Estimate the translation only, keeping the starting rotation (3 DoF): for a scan placed
    /// by odometry whose rotation over a short span is better than ICP on sparse scans gives.
    pub translation_only: bool,
    /// At most this many source points per stage, an even stride through them (0 = all): the
    /// cost of an iteration is one nearest-neighbour search per source point.
    pub max_source_points: usize,
}

impl Default for IcpConfig {
    fn default() -> Self {
        IcpConfig {
            stages: vec![
                IcpStage {
                    voxel_m: 0.6,
                    max_correspondence_m: 2.0,
                    iterations: 30,
                },
                IcpStage {
                    voxel_m: 0.3,
                    max_correspondence_m: 0.8,
                    iterations: 30,
                },
                IcpStage {
                    voxel_m: 0.15,
                    max_correspondence_m: 0.3,
                    iterations: 40,
                },
            ],
            huber_fraction: 0.3,
            min_update: 1e-5,
            estimate_scale: false,
            translation_only: false,
            max_source_points: 0,
        }
    }
}

/// The outcome of ICP.
#[derive(Clone, Debug)]
pub struct IcpResult {
    pub target_from_source: Isometry3<f64>,
    /// Fraction of (last-stage) source points with a correspondence.
    pub fitness: f64,
    /// RMS point-to-plane residual of those correspondences, metres.
    pub inlier_rmse: f64,
    pub iterations: usize,
    /// Smallest eigenvalue of the translational block of `J^T J` per correspondence: how well the
    /// translation is constrained (near 0 for a bare corridor, which slides along itself).
    pub translation_constraint: f64,
    /// The estimated scale of the source about its origin (1 unless `estimate_scale`).
    pub scale: f64,
    /// Covariance of the pose's left perturbation `(translation, rotation)` in the target frame
    /// from the last stage (residual variance times the inverse of `J^T J`); `None` when it is
    /// singular. It counts every correspondence as independent, so it is a lower bound.
    pub covariance: Option<Matrix6<f64>>,
}

/// A target cloud at one voxel size with its normals, each estimated the first time a source
/// point is matched to it (most points of a local map or window never are; the normal is the one
/// `estimate_normals` gives, so the result does not depend on which are asked for).
struct Target<'a> {
    points: &'a [Vector3<f64>],
    /// One index for the normals' radius searches and the partners' nearest-neighbour
    /// searches (both exact at any cell size; cells of the larger reach).
    grid: Grid<'a>,
    normal_radius: f64,
    normals: Vec<OnceLock<Option<Vector3<f64>>>>,
}

impl<'a> Target<'a> {
    fn new(points: &'a [Vector3<f64>], normal_radius: f64, max_correspondence: f64) -> Self {
        Target {
            points,
            grid: Grid::new(points, normal_radius.max(max_correspondence)),
            normal_radius,
            normals: (0..points.len()).map(|_| OnceLock::new()).collect(),
        }
    }

    fn normal(&self, j: usize) -> Option<Vector3<f64>> {
        *self.normals[j].get_or_init(|| {
            normal_at(
                &self.grid,
                &self.points[j],
                self.normal_radius,
                30,
                &Vector3::new(0.0, 0.0, 100.0),
            )
        })
    }
}

fn prepare(points: &[Vector3<f64>], voxel: f64) -> Vec<Vector3<f64>> {
    if voxel > 0.0 {
        voxel_downsample(points, voxel)
    } else {
        points.to_vec()
    }
}

/// A cloud at each stage's voxel size (a source's at most `max_source_points` of them): the
/// preparation `icp` does, done once for several registrations of the same clouds.
pub struct Levels {
    points: Vec<Vec<Vector3<f64>>>,
}

impl Levels {
    /// The source side: each stage's downsampled cloud, strided to `max_source_points`.
    pub fn source(cloud: &[Vector3<f64>], cfg: &IcpConfig) -> Levels {
        Levels {
            points: (cfg.stages.iter())
                .map(|stage| thin(prepare(cloud, stage.voxel_m), cfg.max_source_points))
                .collect(),
        }
    }

    /// The target side: each stage's downsampled cloud.
    pub fn target(cloud: &[Vector3<f64>], cfg: &IcpConfig) -> Levels {
        Levels {
            points: (cfg.stages.iter())
                .map(|stage| prepare(cloud, stage.voxel_m))
                .collect(),
        }
    }
}

/// A target's levels indexed for the stages (normals estimated as they are first asked for):
/// shared by several registrations onto it, from several threads.
pub struct Prepared<'a> {
    stages: Vec<Target<'a>>,
}

impl<'a> Prepared<'a> {
    pub fn new(levels: &'a Levels, cfg: &IcpConfig) -> Prepared<'a> {
        Prepared {
            stages: (cfg.stages.iter().zip(&levels.points))
                .map(|(stage, pts)| {
                    Target::new(
                        pts,
                        (2.5 * stage.voxel_m).max(0.3),
                        stage.max_correspondence_m,
                    )
                })
                .collect(),
        }
    }
}

/// Registers `source` to `target` starting from `init` (`target_from_source`).
pub fn icp(
    source: &[Vector3<f64>],
    target: &[Vector3<f64>],
    init: &Isometry3<f64>,
    cfg: &IcpConfig,
) -> IcpResult {
    let src = Levels::source(source, cfg);
    let tgt = Levels::target(target, cfg);
    icp_prepared(&src, &Prepared::new(&tgt, cfg), init, cfg)
}

/// `icp` on clouds prepared for `cfg` (`Levels::source`, `Prepared::new`).
pub fn icp_prepared(
    source: &Levels,
    target: &Prepared,
    init: &Isometry3<f64>,
    cfg: &IcpConfig,
) -> IcpResult {
    let mut t = *init;
    let mut scale = 1.0f64;
    let mut iterations = 0;
    let mut last = Quality {
        fitness: 0.0,
        inlier_rmse: f64::INFINITY,
        translation_constraint: 0.0,
        covariance: None,
    };
    for ((stage, src), tgt) in cfg.stages.iter().zip(&source.points).zip(&target.stages) {
        let kernel = Kernel::Huber(cfg.huber_fraction * stage.max_correspondence_m);
        let d = stage.max_correspondence_m;
        let mut partners = Partners::new(src.len());
        for _ in 0..stage.iterations {
            iterations += 1;
            let m = Matcher::new(tgt, &t, scale, d);
            let delta = if cfg.translation_only {
                step::<3>(src, &m, &mut partners, kernel)
            } else if cfg.estimate_scale {
                step::<7>(src, &m, &mut partners, kernel)
            } else {
                step::<6>(src, &m, &mut partners, kernel)
            };
            let Some(delta) = delta else { break };
            let d6: Vector6<f64> = delta.fixed_rows::<6>(0).into_owned();
            t = apply_left(&d6, &t);
            scale *= delta[6].exp();
            if delta.norm() < cfg.min_update {
                break;
            }
        }
        last = evaluate(src, &Matcher::new(tgt, &t, scale, d), &mut partners);
    }
    IcpResult {
        target_from_source: t,
        fitness: last.fitness,
        inlier_rmse: last.inlier_rmse,
        iterations,
        translation_constraint: last.translation_constraint,
        covariance: last.covariance,
        scale,
    }
}

/// Each source point's partner of the previous iteration (`u32::MAX`: none): where the
/// transform moved little, the old partner is near, and the nearest neighbour is searched only
/// within its distance (the same answer in a cell or two instead of the whole reach).
struct Partners(Vec<u32>);

impl Partners {
    fn new(n: usize) -> Self {
        Partners(vec![u32::MAX; n])
    }
}

/// Finds source points' partners in a target level under the current transform.
struct Matcher<'a, 'b> {
    tgt: &'a Target<'b>,
    t: &'a Isometry3<f64>,
    scale: f64,
    max_d: f64,
}

impl<'a, 'b> Matcher<'a, 'b> {
    fn new(tgt: &'a Target<'b>, t: &'a Isometry3<f64>, scale: f64, max_d: f64) -> Self {
        Matcher {
            tgt,
            t,
            scale,
            max_d,
        }
    }

    /// The moved source point `p` and its partner with a normal, `(moved, partner index, normal)`;
    /// `last` is its previous partner, updated.
    #[inline]
    fn partner(
        &self,
        p: &Vector3<f64>,
        last: &mut u32,
    ) -> Option<(Vector3<f64>, usize, Vector3<f64>)> {
        let pt = (self.t * nalgebra::Point3::from(p * self.scale)).coords;
        // The previous partner bounds the nearest one's distance.
        let reach = match *last {
            u32::MAX => self.max_d,
            j => reach_beyond((pt - self.tgt.points[j as usize]).norm(), self.max_d),
        };
        let found = self.tgt.grid.nearest(&pt, reach);
        *last = found.map_or(u32::MAX, |(j, _)| j as u32);
        let (j, _) = found?;
        let n = self.tgt.normal(j)?;
        Some((pt, j, n))
    }
}

/// One Gauss-Newton step on the `N`-parameter system (3: translation; 6: rigid; 7: with the
/// log-scale), as the 7 numbers `[delta; log-scale]` (the parameters not estimated are 0); `None` with fewer than `N` correspondences or no step.
fn step<const N: usize>(
    src: &[Vector3<f64>],
    m: &Matcher,
    partners: &mut Partners,
    kernel: Kernel,
) -> Option<SVector<f64, 7>> {
    let eq = build_system::<N>(src, m, partners, kernel);
    if eq.count < N {
        return None;
    }
    let d = lm_step(&eq, 1e-9)?;
    let mut v = SVector::<f64, 7>::zeros();
    v.fixed_rows_mut::<N>(0).copy_from(&d);
    Some(v)
}

/// The system of `p' = T (s p)` in the left SE(3) perturbation (its translation part alone for
/// `N = 3`) and, for `N = 7`, the log-scale, whose Jacobian is `n . (p' - t)`.
fn build_system<const N: usize>(
    src: &[Vector3<f64>],
    m: &Matcher,
    partners: &mut Partners,
    kernel: Kernel,
) -> NormalEquationsN<N> {
    src.par_iter()
        .zip(partners.0.par_iter_mut())
        .fold(NormalEquationsN::<N>::default, |mut eq, (p, last)| {
            if let Some((pt, j, n)) = m.partner(p, last) {
                let r = n.dot(&(pt - m.tgt.points[j]));
                let mut jac = SVector::<f64, N>::zeros();
                let full = point_jacobian_along(&pt, &n);
                for (k, v) in jac.iter_mut().zip(full.iter()) {
                    *k = *v;
                }
                if N == 7 {
                    jac[6] = n.dot(&(pt - m.t.translation.vector));
                }
                eq.add(&jac, r, kernel);
            }
            eq
        })
        .reduce(NormalEquationsN::<N>::default, |a, b| a.merge(&b))
}

/// What the last stage says about its solution.
struct Quality {
    fitness: f64,
    inlier_rmse: f64,
    translation_constraint: f64,
    covariance: Option<Matrix6<f64>>,
}

/// Fitness, inlier RMSE, translation constraint and covariance at `m`'s transform.
fn evaluate(src: &[Vector3<f64>], m: &Matcher, partners: &mut Partners) -> Quality {
    let mut n = 0usize;
    let mut se = 0.0;
    let mut info = Matrix6::zeros();
    for (p, last) in src.iter().zip(partners.0.iter_mut()) {
        if let Some((pt, j, nq)) = m.partner(p, last) {
            let r = nq.dot(&(pt - m.tgt.points[j]));
            se += r * r;
            let jac = point_jacobian_along(&pt, &nq);
            info += jac * jac.transpose();
            n += 1;
        }
    }
    if n == 0 || src.is_empty() {
        return Quality {
            fitness: 0.0,
            inlier_rmse: f64::INFINITY,
            translation_constraint: 0.0,
            covariance: None,
        };
    }
    let translation: Matrix3<f64> = info.fixed_view::<3, 3>(0, 0).into_owned();
    let constraint = nalgebra::SymmetricEigen::new(translation / n as f64)
        .eigenvalues
        .min();
    // The Gauss-Newton covariance of the left perturbation (translation, rotation) in the
    // target frame: residual variance times the inverse information.
    let covariance = (n > 6)
        .then(|| info.try_inverse())
        .flatten()
        .map(|inv| inv * (se / (n - 6) as f64));
    Quality {
        fitness: n as f64 / src.len() as f64,
        inlier_rmse: (se / n as f64).sqrt(),
        translation_constraint: constraint,
        covariance,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::street_cloud;
    use nalgebra::{Translation3, UnitQuaternion};
    use relockit_core::pose::{rotation_error_deg, translation_error};

    #[test]
    fn recovers_a_known_transform_from_one_metre_and_five_degrees() {
        let target = street_cloud(60.0, 0.1, 3, 3);
        let truth = Isometry3::from_parts(
            Translation3::new(1.2, -0.7, 0.05),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.004, -0.003, 0.12)),
        );
        // source = truth^-1 * target, so target_from_source = truth.
        let source: Vec<Vector3<f64>> = target
            .iter()
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords)
            .collect();
        // Start 1 m and 5 degrees away from the truth.
        let err = Isometry3::from_parts(
            Translation3::new(0.6, 0.8, 0.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 5f64.to_radians())),
        );
        let init = err * truth;
        let mut cfg = IcpConfig::default();
        cfg.stages.push(IcpStage {
            voxel_m: 0.0,
            max_correspondence_m: 0.1,
            iterations: 30,
        });
        let res = icp(&source, &target, &init, &cfg);
        let (te, re) = (
            translation_error(&res.target_from_source, &truth),
            rotation_error_deg(&res.target_from_source, &truth),
        );
        assert!(
            te < 1e-3 && re < 0.01,
            "error {te} m, {re} deg after {} iterations",
            res.iterations
        );
        // Fitness counts the points matched to a target point with a normal: the boxes' edges
        // (neighbours along a line) have none.
        assert!(res.fitness > 0.85 && res.inlier_rmse < 1e-3, "{res:?}");
        assert!(res.translation_constraint > 0.01, "{res:?}");
    }

    /// With the rotation known, only the translation is estimated: a start with the true
    /// rotation and a wrong translation ends at the truth, a wrong rotation is kept.
    #[test]
    fn translation_only_keeps_the_starting_rotation() {
        let target = street_cloud(40.0, 0.1, 2, 2);
        let truth = Isometry3::from_parts(
            Translation3::new(0.3, -0.2, 0.05),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.03)),
        );
        let source: Vec<Vector3<f64>> = target
            .iter()
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords)
            .collect();
        let cfg = IcpConfig {
            translation_only: true,
            max_source_points: 8000,
            ..IcpConfig::default()
        };
        let start = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.0), truth.rotation);
        let res = icp(&source, &target, &start, &cfg);
        assert!(
            translation_error(&res.target_from_source, &truth) < 2e-3,
            "{res:?}"
        );
        assert_eq!(res.target_from_source.rotation, truth.rotation);
        let tilted = Isometry3::from_parts(
            truth.translation,
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.05)),
        );
        let res = icp(&source, &target, &tilted, &cfg);
        assert_eq!(res.target_from_source.rotation, tilted.rotation);
    }

    /// A source 2 % smaller about its origin: the similarity recovers the scale and the pose,
    /// the rigid fit does not.
    #[test]
    fn estimated_scale_undoes_a_stretch_about_the_source_origin() {
        let target = street_cloud(60.0, 0.1, 3, 3);
        let truth = Isometry3::from_parts(
            Translation3::new(0.4, -0.3, 0.02),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.05)),
        );
        let s = 1.02;
        // target = truth * (s * source).
        let source: Vec<Vector3<f64>> = target
            .iter()
            .map(|p| (truth.inverse() * nalgebra::Point3::from(*p)).coords / s)
            .collect();
        let mut cfg = IcpConfig::default();
        let rigid = icp(&source, &target, &truth, &cfg);
        cfg.estimate_scale = true;
        let sim = icp(&source, &target, &truth, &cfg);
        let te = |r: &IcpResult| translation_error(&r.target_from_source, &truth);
        assert!((sim.scale - s).abs() < 1e-4, "scale {}", sim.scale);
        assert!(te(&sim) < 2e-3, "{} m", te(&sim));
        assert!(
            rigid.scale == 1.0 && rigid.inlier_rmse > 10.0 * sim.inlier_rmse,
            "{rigid:?} {sim:?}"
        );
    }
}
