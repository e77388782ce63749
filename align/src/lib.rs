//! relockit's alignment stage: how ground truth between real sequences is made (lidar accumulated
//! along odometry, FPFH + RANSAC global registration, point-to-plane ICP, chained along the route),
//! and the pixel correspondences training needs. Reads what `gen` wrote through
//! `relockit_core::dataset`, never by calling `gen`.
//!
//! Pieces: `grid` (voxel hash index), `normals`, `icp`, `fpfh`, `ransac` (global registration),
//! `accumulate` (scans along odometry), `correspondences`, `config` (the typed configuration),
//! `register` (the per-pair decision), `refine` (the drift-aware refinement with the rig's 3D
//! lidar), `ambiguity` (is a solution the only minimum along its weakest direction), `graph` (the sequence-level pose graph over all frame pairs), `output` (what is written), `pipeline` (the two drivers), `recording`, `synthetic` (a
//! street cloud for tests and benchmarks).

pub mod accumulate;
pub mod ambiguity;
pub mod bench;
pub mod config;
pub mod correspondences;
pub mod fpfh;
pub mod graph;
pub mod grid;
pub mod icp;
pub mod normals;
pub mod odometry;
pub mod output;
pub mod pipeline;
pub mod ransac;
pub mod recording;
pub mod refine;
pub mod register;
pub mod robotcar;
pub mod synthetic;
pub mod verdict;
pub mod windows;

/// Errors of the alignment stage; each names the file or the step.
#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    #[error("{0}")]
    Input(String),
    #[error(transparent)]
    Core(#[from] relockit_core::Error),
}

pub type Result<T> = std::result::Result<T, AlignError>;
