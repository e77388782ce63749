//! relockit's benchmark generator: a procedural town from a scene file, weather presets, routes and
//! trajectories, a 6-camera rig, rendering through one long-lived Mitsuba worker, and the dataset
//! writer with resume and sharding.
//!
//! The pipeline (`pipeline::generate`) composes: `config` (scene file) → `town` (meshes, textures) →
//! `trajectory` (poses per sequence) → `render` (Mitsuba worker) → `postprocess` (fog, rain, sRGB)
//! → `relockit_core::dataset` files → `recording` (Rerun).

pub mod config;
pub mod lidar;
pub mod mesh;
pub mod odometry;
pub mod pairs;
pub mod pipeline;
pub mod plan;
pub mod postprocess;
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

/// FNV-1a over the parts (with separators): a hash that is stable across Rust versions and
/// platforms, for deriving seeds.
pub fn stable_hash(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for b in part.iter().chain(&[0xff]) {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

pub use relockit_core::standard_normal;
