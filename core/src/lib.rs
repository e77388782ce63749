//! Shared types of relockit, used by every stage.
//!
//! # Conventions (everything depends on these)
//! - Transforms are `nalgebra::Isometry3<f64>` named `a_from_b`: a point in frame `b` maps to frame
//!   `a` as `p_a = a_from_b * p_b`, so `world_from_vehicle * vehicle_from_cam = world_from_cam`.
//! - World: right-handed, z up, metres. Vehicle and lidar frames: x forward, y left, z up.
//! - Camera: x right, y down, z forward (OpenCV / Rerun "RDF"). Pixel `(0, 0)` is the *centre* of the
//!   top-left pixel, so a `W`-pixel-wide image spans `u` in `[-0.5, W - 0.5)`.
//! - Depth: z-depth along the optical axis in metres; stored as 16-bit PNG with `value = z * scale`
//!   (the scale is in the manifest, 256 by default), 0 = invalid.
//! - Images: 8-bit sRGB PNG. Poses: TUM text (`t tx ty tz qx qy qz qw`) of `world_from_vehicle`.
//! - Every file is written atomically ([`atomic`]): a killed run never leaves a half-written file.

pub mod atomic;
pub mod camera;
pub mod config_file;
pub mod dataset;
pub mod depth;
pub mod drift;
pub mod error;
pub mod hash;
pub mod image_io;
pub mod memory;
pub mod names;
pub mod npy;
pub mod outputs;
pub mod pairs;
pub mod ply;
pub mod pointcloud;
pub mod pose;
pub mod pose_io;
pub mod progress;
pub mod rig;
pub mod shard;
pub mod solver;
pub mod stats;
pub mod viewer;
pub mod viz;

pub use camera::PinholeCamera;
pub use error::{Error, Result};
pub use rig::{Rig, RigCamera};

/// The relockit version written into every output folder.
pub const TOOL_VERSION: &str = env!("CARGO_PKG_VERSION");

/// A standard normal sample (Box-Muller) from `rng`.
pub fn standard_normal(rng: &mut impl rand::Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
