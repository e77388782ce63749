//! The typed configuration of `align-sequences` (defaults in code, written beside every output as
//! `config.json`) and its choices.

use serde::{Deserialize, Serialize};

use crate::correspondences::CorrespondenceConfig;
use crate::icp::IcpConfig;
use crate::odometry::OdometryConfig;
use crate::ransac::GlobalConfig;
use crate::refine::RefineConfig;

/// The trajectory the scans are accumulated along.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum OdometrySource {
    /// The sequence's own `odometry` file (the paper's visual odometry).
    #[default]
    Odometry,
    /// Lidar odometry (KISS-ICP style, `odometry/`) from the 3D lidar `odometry_lidar`.
    Lidar,
    /// The renderer's exact poses: a diagnostic that separates the registration's own error from
    /// the accumulation's (a generated benchmark only).
    Truth,
}

/// The pose the pixel correspondences are computed from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum CorrespondencesFrom {
    /// The lidar-aligned pose (what a real benchmark has).
    #[default]
    Aligned,
    /// The renderer's exact truth (an upper bound for training).
    GroundTruth,
}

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
    pub correspondences_from: CorrespondencesFrom,
    /// Intra-sequence correspondence pairs of the reference sequence, frame offsets (<= 5).
    pub intra_offsets: Vec<usize>,
    pub odometry: OdometrySource,
    /// The 3D lidar of `odometry = "lidar"`.
    pub odometry_lidar: String,
    pub lidar_odometry: OdometryConfig,
    /// Drift-aware refinement of each window's solution with the rig's 3D lidar (`refine`).
    pub refine: RefineConfig,
    /// The sequence-level solution over all frame pairs (`graph`).
    pub graph: crate::graph::GraphConfig,
}

impl relockit_core::config_file::Validate for AlignConfig {
    fn validate(&self) -> Result<(), String> {
        for (k, v, lo, hi) in [
            ("window_m", self.window_m, 0.0, 10_000.0),
            ("accumulate_voxel_m", self.accumulate_voxel_m, 0.0, 10.0),
            ("min_fitness", self.min_fitness, 0.0, 1.0),
            ("max_rmse_m", self.max_rmse_m, 0.0, 10.0),
        ] {
            relockit_core::config_file::check_range(k, v, lo, hi)?;
        }
        self.refine.validate()?;
        self.graph.validate()
    }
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
            correspondences_from: CorrespondencesFrom::Aligned,
            intra_offsets: vec![2, 5],
            odometry: OdometrySource::Odometry,
            odometry_lidar: "spinning".into(),
            lidar_odometry: OdometryConfig::default(),
            refine: RefineConfig::default(),
            graph: crate::graph::GraphConfig::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn choices_are_spelled_as_before() {
        // Old config.json files (strings "aligned", "ground_truth", "odometry", "lidar") still read.
        let c: AlignConfig = serde_json::from_str(
            r#"{"correspondences_from": "ground_truth", "odometry": "lidar"}"#,
        )
        .expect("parse");
        assert_eq!(c.correspondences_from, CorrespondencesFrom::GroundTruth);
        assert_eq!(c.odometry, OdometrySource::Lidar);
        let e = serde_json::from_str::<AlignConfig>(r#"{"odometry": "visual"}"#)
            .expect_err("unknown choice")
            .to_string();
        assert!(e.contains("odometry") || e.contains("lidar"), "{e}");
    }
}
