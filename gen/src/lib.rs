//! relockit's benchmark generator: a procedural town from a scene file, weather presets, routes and
//! trajectories, a 6-camera rig, rendering through one long-lived Mitsuba worker, and the dataset
//! writer with resume and sharding.
//!
//! The pipeline (`pipeline::generate`) composes: `config` (scene file) → `town` (meshes, textures) →
//! `trajectory` (poses per sequence) → `render` (Mitsuba worker) → `postprocess` (fog, rain, sRGB)
//! → `relockit_core::dataset` files → `recording` (Rerun).

pub mod bench_render;
pub mod config;
pub mod lidar;
pub mod mesh;
pub mod odometry;
pub mod out_folder;
pub mod pairs;
pub mod pipeline;
pub mod plan;
pub mod postprocess;
pub mod random_town;
pub mod raycast;
pub mod recording;
pub mod render;
pub mod sensors;
pub mod textures;
pub mod town;
pub mod trajectory;
pub mod weather;

use std::path::PathBuf;

/// Errors of the generator; each names the file or the step it is about.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    /// The scene file (or a file it references) is invalid.
    #[error("scene file {}: {msg}", path.display())]
    Scene { path: PathBuf, msg: String },
    /// The Mitsuba worker could not be started or failed.
    #[error("{0}")]
    Worker(String),
    #[error(transparent)]
    Core(#[from] relockit_core::Error),
    #[error("{0}")]
    Other(String),
}

pub type Result<T> = std::result::Result<T, GenError>;

/// A hash stable across Rust versions and platforms, for deriving seeds (FNV-1a over the parts).
pub use relockit_core::hash::fnv1a_parts as stable_hash;

pub use relockit_core::standard_normal;
