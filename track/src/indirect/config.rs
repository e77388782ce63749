//! The indirect baselines' settings: ORB's detector, matching, RANSAC and refinement, XFeat's.

use serde::{Deserialize, Serialize};

use super::Matching;
use crate::orb::OrbConfig;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IndirectConfig {
    /// The detector and descriptor.
    pub orb: OrbConfig,
    /// Lowe's ratio: best Hamming distance < ratio * second best (with the mutual check; smoke
    /// val AUC 0.588 at 0.9, 0.531 at 0.8, 0.585 at 0.95).
    pub ratio: f64,
    /// Matches farther apart than this are dropped (ORB-SLAM's `TH_HIGH` is 100, OpenCV's
    /// cross-checked matcher has none).
    pub max_hamming: u32,
    /// RANSAC: at most this many P3P samples, fewer once `confidence` is reached.
    pub ransac_iterations: usize,
    pub confidence: f64,
    /// Inlier reprojection error, pixels (at the keypoint's level with `level_scaled_errors`;
    /// smoke val AUC at full resolution: 0.581 at 2.5 px, 0.593 at 3, 0.567 at 4).
    pub inlier_px: f64,
    /// Refinement rounds on the inliers (each re-selects them).
    pub refine_rounds: usize,
    /// After the refinement, ORB-SLAM's search by projection: every reference keypoint with a
    /// depth is projected with the pose and matched to the query keypoint of least Hamming
    /// distance within this radius (level-0 pixels times the query keypoint's level scale; the
    /// ratio test and `max_hamming` among those candidates, one reference keypoint per query
    /// keypoint), and the refinement runs again on those matches when they have more inliers; 0:
    /// off (smoke val AUC 0.714 off, 0.759 at 3 px, 0.758 at 5, 0.760 at 8, 0.757 at 12, 0.756 at
    /// 16; failures 2 off, 0 with it).
    pub guided_radius_px: f64,
    /// Converged: at least this many inliers.
    pub min_inliers: usize,
    /// Reference points farther than this are not used, metres.
    pub max_depth_m: f64,
    /// Measure a match's reprojection error in pixels of its query keypoint's level (ORB-SLAM's
    /// octave weighting) rather than in full-resolution pixels (OpenCV's `solvePnPRansac`; smoke
    /// val AUC 0.593 at 3 px against 0.588 level-scaled at 2 px).
    pub level_scaled_errors: bool,
    pub seed: u64,
    /// The learned baseline's detector and matching (`--method xfeat`); the PnP settings above
    /// are shared with ORB.
    pub xfeat: XFeatSettings,
}

/// XFeat's detection and matching settings (`[indirect.xfeat]`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct XFeatSettings {
    /// At most this many keypoints per image, best first (XFeat's default 4096).
    pub top_k: usize,
    /// Minimum keypoint probability (XFeat's default 0.05).
    pub detection_threshold: f32,
    /// Upsample images whose shorter side is below this many pixels before detection (0: never;
    /// XFeat was trained on images of about 640 x 480). Chosen on the smoke benchmark's val split
    /// (264 pairs of 128 x 128, AUC): as is 0.553, 256 px 0.785, 384 px 0.847, 480 px 0.856, 640
    /// px 0.883 (209 ms per pair against 4 ms as is).
    pub min_side: usize,
    /// Matches need at least this cosine similarity; -1: none (XFeat's `match_xfeat` default;
    /// its `match` uses 0.82; smoke val AUC as is 0.553, 0.555 with 0.82).
    pub min_cossim: f64,
    /// Lowe's ratio on `1 - cos`; 1: only a strictly nearest neighbour (XFeat's matcher has no
    /// ratio test; smoke val AUC as is 0.575 with 0.9).
    pub ratio: f64,
}

impl Default for XFeatSettings {
    fn default() -> Self {
        XFeatSettings {
            top_k: 4096,
            detection_threshold: 0.05,
            min_side: 640,
            min_cossim: -1.0,
            ratio: 1.0,
        }
    }
}

impl XFeatSettings {
    /// The [`Matching`] of unit descriptors these settings ask for.
    pub fn matching(&self) -> Matching {
        Matching {
            ratio: self.ratio,
            max_dist: ((1.0 - self.min_cossim.clamp(-1.0, 1.0)) * 1e6).round() as u32,
        }
    }
}

impl IndirectConfig {
    /// Ranges of every setting (the upper limits bound the time and memory a pair may take).
    pub fn validate(&self) -> Result<(), String> {
        use relockit_core::config_file::check_range;
        let o = &self.orb;
        check_range("indirect.orb.features", o.features as f64, 1.0, 100_000.0)?;
        check_range("indirect.orb.levels", o.levels as f64, 1.0, 16.0)?;
        check_range("indirect.orb.scale_factor", o.scale_factor, 1.01, 4.0)?;
        check_range("indirect.orb.patch_size", o.patch_size as f64, 0.0, 255.0)?;
        check_range("indirect.orb.cell_px", o.cell_px as f64, 4.0, 4096.0)?;
        if o.min_fast_threshold > o.fast_threshold {
            return Err(format!(
                "indirect.orb.min_fast_threshold = {} must not exceed indirect.orb.fast_threshold = {}",
                o.min_fast_threshold, o.fast_threshold
            ));
        }
        check_range("indirect.ratio", self.ratio, 1e-6, 1.0)?;
        check_range(
            "indirect.max_hamming",
            f64::from(self.max_hamming),
            0.0,
            256.0,
        )?;
        check_range(
            "indirect.ransac_iterations",
            self.ransac_iterations as f64,
            1.0,
            100_000.0,
        )?;
        check_range("indirect.confidence", self.confidence, 1e-6, 1.0)?;
        check_range("indirect.inlier_px", self.inlier_px, 1e-3, 1000.0)?;
        check_range(
            "indirect.refine_rounds",
            self.refine_rounds as f64,
            0.0,
            100.0,
        )?;
        check_range(
            "indirect.guided_radius_px",
            self.guided_radius_px,
            0.0,
            1000.0,
        )?;
        check_range(
            "indirect.min_inliers",
            self.min_inliers as f64,
            1.0,
            100_000.0,
        )?;
        check_range("indirect.max_depth_m", self.max_depth_m, 1e-3, 10_000.0)?;
        let x = &self.xfeat;
        check_range("indirect.xfeat.top_k", x.top_k as f64, 1.0, 100_000.0)?;
        check_range(
            "indirect.xfeat.detection_threshold",
            f64::from(x.detection_threshold),
            0.0,
            1.0,
        )?;
        check_range("indirect.xfeat.min_side", x.min_side as f64, 0.0, 4096.0)?;
        check_range("indirect.xfeat.min_cossim", x.min_cossim, -1.0, 1.0)?;
        check_range("indirect.xfeat.ratio", x.ratio, 1e-6, 1.0)
    }
}

impl Default for IndirectConfig {
    fn default() -> Self {
        IndirectConfig {
            orb: OrbConfig::default(),
            ratio: 0.9,
            max_hamming: 100,
            ransac_iterations: 1000,
            confidence: 0.999,
            inlier_px: 3.0,
            refine_rounds: 4,
            guided_radius_px: 8.0,
            min_inliers: 15,
            max_depth_m: 80.0,
            level_scaled_errors: false,
            seed: 0,
            xfeat: XFeatSettings::default(),
        }
    }
}
