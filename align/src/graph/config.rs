//! The sequence-level solution's settings (`[graph]` of the alignment config) and their checks.

use serde::{Deserialize, Serialize};

/// The sequence-level solution's settings (`[graph]` of the alignment config).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GraphConfig {
    /// Solve the pose graph (off: every pair stands on its own registration).
    pub enabled: bool,
    /// The odometries' error model, that of the simulated odometry (`gen/src/odometry.rs`) with
    /// its defaults: each frame step's translation is off by this fraction of its length per
    /// axis (white) ...
    pub odometry_translation_noise: f64,
    /// ... and its rotation by this many degrees per metre of the step, per axis ...
    pub odometry_rotation_noise_deg_per_m: f64,
    /// ... and all translations are scaled by `1 + b`, `b` a random walk over the distance
    /// driven starting with this standard deviation ...
    pub odometry_scale_bias: f64,
    /// ... and walking this much per square-root metre. The scale errors of both sequences are
    /// unknowns of the solution, so a gap or an open end is carried by odometry with its scale
    /// estimated from the registered pairs.
    pub odometry_scale_walk_per_sqrt_m: f64,
    /// Floors of the odometry's error between consecutive pairs (per axis).
    pub odometry_translation_floor_m: f64,
    pub odometry_rotation_floor_deg: f64,
    /// A candidate registration enters when it is this close to the solution without it, and
    /// that solution's sigma at its pair is within `gate_m`.
    pub gate_m: f64,
    pub gate_deg: f64,
    /// The rotation std per axis a candidate's rotation enters with, degrees (its ICP's
    /// covariance is not used for the rotation: the rotation of a sparse or corridor
    /// registration was measured several times its sigma off); 0 = its rotation stays out.
    pub candidate_sigma_deg: f64,
    /// A pair without an accepted registration takes the solution's pose when its standard
    /// deviation (RMS norm of the translation / rotation parts) is within these: between two
    /// registered pairs or past the last one (the odometry carries it, scale included).
    pub max_sigma_m: f64,
    pub max_sigma_deg: f64,
    /// A registered pair takes the solution too (its registration combined with its neighbours'
    /// through the odometry, and the solution's covariance) instead of its own registration.
    pub smooth_registered: bool,
}

impl Default for GraphConfig {
    fn default() -> Self {
        GraphConfig {
            enabled: true,
            odometry_translation_noise: 0.01,
            odometry_rotation_noise_deg_per_m: 0.02,
            odometry_scale_bias: 0.01,
            odometry_scale_walk_per_sqrt_m: 0.0005,
            odometry_translation_floor_m: 0.001,
            odometry_rotation_floor_deg: 0.002,
            gate_m: 0.05,
            gate_deg: 0.3,
            candidate_sigma_deg: 0.07,
            max_sigma_m: 0.05,
            max_sigma_deg: 0.2,
            smooth_registered: true,
        }
    }
}

impl GraphConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (k, v, lo, hi) in [
            (
                "graph.odometry_translation_noise",
                self.odometry_translation_noise,
                0.0,
                1.0,
            ),
            (
                "graph.odometry_scale_bias",
                self.odometry_scale_bias,
                1e-6,
                1.0,
            ),
            (
                "graph.odometry_scale_walk_per_sqrt_m",
                self.odometry_scale_walk_per_sqrt_m,
                1e-9,
                1.0,
            ),
            (
                "graph.odometry_translation_floor_m",
                self.odometry_translation_floor_m,
                1e-6,
                1.0,
            ),
            (
                "graph.odometry_rotation_noise_deg_per_m",
                self.odometry_rotation_noise_deg_per_m,
                0.0,
                10.0,
            ),
            (
                "graph.odometry_rotation_floor_deg",
                self.odometry_rotation_floor_deg,
                1e-6,
                10.0,
            ),
            ("graph.gate_m", self.gate_m, 0.0, 10.0),
            ("graph.gate_deg", self.gate_deg, 0.0, 180.0),
            (
                "graph.candidate_sigma_deg",
                self.candidate_sigma_deg,
                0.0,
                10.0,
            ),
            ("graph.max_sigma_m", self.max_sigma_m, 0.0, 10.0),
            ("graph.max_sigma_deg", self.max_sigma_deg, 0.0, 180.0),
        ] {
            relockit_core::config_file::check_range(k, v, lo, hi)?;
        }
        Ok(())
    }
}
