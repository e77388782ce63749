//! relockit's tracking stage: direct image alignment (DSO's coarse tracker) on gray images or on
//! GN-Net feature pyramids, and the relocalization-tracking evaluation.
//!
//! | file | question it answers |
//! | --- | --- |
//! | `planes.rs` | multi-channel images, pyramids, bilinear lookups with gradients |
//! | `points.rs` | which reference pixels are tracked, with which depth |
//! | `direct.rs` | the tracker: LM on SE(3) (+ affine brightness) per level, coarse to fine |
//! | `indirect.rs` | the indirect baseline: FAST + BRIEF, ratio-test matching, DLT-RANSAC PnP + LM |
//! | `evaluate.rs` | the benchmark: every pair of a split, every method, scores |
//! | `plot.rs` | the cumulative-error plot |
//! | `recording.rs` | the evaluation's Rerun recording |

pub mod bench;
pub mod direct;
pub mod evaluate;
pub mod indirect;
pub mod planes;
pub mod plot;
pub mod points;
pub mod recording;
