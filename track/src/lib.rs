//! relockit's tracking stage: direct image alignment (DSO's coarse tracker) on gray images or on
//! GN-Net feature pyramids, and the relocalization-tracking evaluation.
//!
//! | file | question it answers |
//! | --- | --- |
//! | `config.rs` | the tracker's settings |
//! | `result.rs` | what tracking one query gives (every tracker) |
//! | `planes.rs` | multi-channel images, pyramids, bilinear lookups with gradients |
//! | `points.rs` | which reference pixels are tracked, with which depth |
//! | `direct.rs` | the tracker: LM on SE(3) (+ affine brightness) per level, coarse to fine |
//! | `indirect.rs` | the indirect baseline: FAST + BRIEF, ratio-test matching, DLT-RANSAC PnP + LM |
//! | `evaluate.rs` | the benchmark: every pair of a split, every method (resume, shards) |
//! | `evaluate/pair.rs` | one pair: its inputs prepared for its method, tracked, scored |
//! | `evaluate/cache.rs` | each image through the feature network once, within a memory cap |
//! | `evaluate/summary.rs` | the scores per weather pair and start distance, `summary.md` |
//! | `plot.rs` | the cumulative-error plot |
//! | `recording.rs` | the evaluation's Rerun recording |

pub mod bench;
pub mod config;
pub mod direct;
pub mod evaluate;
pub mod indirect;
pub mod orb;
pub mod planes;
pub mod plot;
pub mod points;
pub mod recording;
pub mod result;

/// Errors of the tracking stage.
#[derive(Debug, thiserror::Error)]
pub enum TrackError {
    /// A file could not be read or written, or is not what it should be (names the file).
    #[error(transparent)]
    Core(#[from] relockit_core::Error),
    /// An image, depth map or pyramid level does not have the camera's size.
    #[error("{0}")]
    Size(String),
    /// The reference image has too few points to track.
    #[error("{0}")]
    Points(String),
    /// The feature network failed on an image.
    #[error("feature network: {0}")]
    Features(String),
    /// A split without pairs, a pair naming a camera the rig lacks.
    #[error("{0}")]
    Pairs(String),
    /// The cumulative-error plot could not be drawn (fonts, backend).
    #[error("plot: {0}")]
    Plot(String),
    /// The Rerun recording could not be written.
    #[error("rerun: {0}")]
    Recording(String),
}

pub type Result<T> = std::result::Result<T, TrackError>;
