//! The tracker's typed configuration (`relockit evaluate --config FILE` overrides it; the resolved
//! one is written beside every evaluation). Defaults are DSO's coarse tracker's
//! (`CoarseTracker::trackNewestCoarse` and `settings.cpp`); `track/README.md` lists each one.

use serde::{Deserialize, Serialize};

use crate::indirect::IndirectConfig;
use crate::points::PointConfig;

/// The tracker's settings.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrackConfig {
    pub points: PointConfig,
    /// Pyramid levels: halve while both sides are even and the level has more than
    /// `min_level_pixels` pixels (DSO: 5000), at most `pyramid_levels` (DSO's `PYR_LEVELS`: 6).
    pub min_level_pixels: usize,
    pub pyramid_levels: usize,
    /// Track on at most this many levels, the finest ones (0: every level of the pyramid).
    pub max_levels: usize,
    /// How many levels a feature method tracks: every level its network outputs (`trained`, the
    /// paper: "on all levels of the feature pyramid"), or DSO's rule for the image size as gray
    /// (`dso`, at most the network's levels).
    pub feature_levels: FeatureLevels,
    /// LM iterations per level, fine to coarse (the last entry serves coarser levels too).
    pub iterations: Vec<usize>,
    pub lambda_initial: f64,
    /// Below this lambda the step is lengthened by `(limit / lambda)^(1/4)` (DSO's
    /// `lambdaExtrapolationLimit`), and a failed step never leaves lambda under it.
    pub lambda_extrapolation_limit: f64,
    /// Huber threshold on a point's residual norm, gray units (0..255).
    pub huber_gray: f64,
    /// Residual norms above this count as outliers (cost of the cutoff, no normal equations).
    pub cutoff_gray: f64,
    /// A level's cutoff is doubled while more than this fraction of its points in view are
    /// outliers (up to `cutoff_relax_max` times the cutoff); a level that needed it is tracked once
    /// more (once per pair), as DSO.
    pub cutoff_relax_fraction: f64,
    pub cutoff_relax_max: f64,
    /// Feature methods' thresholds in feature units. Unset (the default): gray's thresholds times
    /// the model's feature-to-gray spread ratio, measured on the training split and stored with
    /// the checkpoint (`feature_stats.json`), per level.
    pub huber_features: Option<f64>,
    pub cutoff_features: Option<f64>,
    /// Scale each level's thresholds by that level's spread ratio (else every level by level 0's;
    /// a checkpoint whose `feature_stats.json` has level 0's only is always scaled so).
    pub per_level_thresholds: bool,
    /// DSO's energy test: a track whose finest-level mean energy is not below the start's is a
    /// failed track (it keeps the start pose).
    pub energy_test: bool,
    /// Estimate the affine brightness change in gray mode.
    pub affine: bool,
    /// Converged: at least this fraction of the finest level's points in view ...
    pub min_in_view: f64,
    /// ... and at least this fraction of those inliers.
    pub min_inliers: f64,
    /// A level stops when an increment (accepted or not) is at most this long (metres and
    /// radians, plus the affine terms).
    pub step_tolerance: f64,
    /// Points projecting closer than this to the border are out of view, pixels (DSO: 2).
    pub border_px: f64,
    /// The indirect baseline's settings (`relockit evaluate --method indirect`).
    pub indirect: IndirectConfig,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            points: PointConfig::default(),
            min_level_pixels: 5000,
            pyramid_levels: 6,
            max_levels: 0,
            feature_levels: FeatureLevels::Trained,
            iterations: vec![10, 20, 50, 50, 50],
            lambda_initial: 0.01,
            lambda_extrapolation_limit: 0.001,
            huber_gray: 9.0,
            cutoff_gray: 20.0,
            cutoff_relax_fraction: 0.6,
            cutoff_relax_max: 50.0,
            huber_features: None,
            cutoff_features: None,
            per_level_thresholds: true,
            energy_test: false,
            affine: true,
            min_in_view: 0.3,
            min_inliers: 0.5,
            step_tolerance: 1e-3,
            border_px: 2.0,
            indirect: IndirectConfig::default(),
        }
    }
}

/// How many pyramid levels a feature method tracks ([`TrackConfig::feature_levels`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeatureLevels {
    /// Every level the network outputs.
    Trained,
    /// DSO's rule for the image size, at most the network's levels.
    Dso,
}

/// The Huber threshold and outlier cutoff of one tracking mode, in its units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    pub huber: f64,
    pub cutoff: f64,
}

impl TrackConfig {
    /// The pyramid depth DSO uses for a `width x height` image (capped by `pyramid_levels`).
    pub fn levels_for(&self, width: u32, height: u32) -> usize {
        let (mut w, mut h, mut n) = (width as usize, height as usize, 1);
        while w % 2 == 0 && h % 2 == 0 && w * h > self.min_level_pixels && n < self.pyramid_levels {
            w /= 2;
            h /= 2;
            n += 1;
        }
        n
    }

    pub fn gray_thresholds(&self) -> Thresholds {
        Thresholds {
            huber: self.huber_gray,
            cutoff: self.cutoff_gray,
        }
    }

    /// The levels a feature method with a `trained`-level network tracks on a `width x height`
    /// image (before `max_levels`).
    pub fn feature_levels_for(&self, trained: usize, width: u32, height: u32) -> usize {
        match self.feature_levels {
            FeatureLevels::Trained => trained,
            FeatureLevels::Dso => trained.min(self.levels_for(width, height)),
        }
    }

    /// A feature model's thresholds per level, fine to coarse: the configured ones (every level),
    /// else gray's scaled by the model's feature-to-gray spread ratio of each level (`scales`,
    /// fine to coarse; only the first with `per_level_thresholds = false`); `None` when neither is
    /// known.
    pub fn feature_thresholds(&self, scales: &[f64]) -> Option<Vec<Thresholds>> {
        let g = self.gray_thresholds();
        let used = if self.per_level_thresholds {
            scales
        } else {
            &scales[..scales.len().min(1)]
        };
        let one = |s: Option<f64>| -> Option<Thresholds> {
            Some(Thresholds {
                huber: self.huber_features.or(s.map(|s| g.huber * s))?,
                cutoff: self.cutoff_features.or(s.map(|s| g.cutoff * s))?,
            })
        };
        if used.is_empty() || (self.huber_features.is_some() && self.cutoff_features.is_some()) {
            return one(None).map(|t| vec![t]);
        }
        used.iter().map(|s| one(Some(*s))).collect()
    }
}

impl relockit_core::config_file::Validate for TrackConfig {
    fn validate(&self) -> Result<(), String> {
        use relockit_core::config_file::check_range;
        check_range("min_level_pixels", self.min_level_pixels as f64, 16.0, 1e9)?;
        check_range("pyramid_levels", self.pyramid_levels as f64, 1.0, 12.0)?;
        check_range("max_levels", self.max_levels as f64, 0.0, 12.0)?;
        if self.iterations.is_empty() || self.iterations.iter().any(|&n| n == 0 || n > 10_000) {
            return Err(format!(
                "iterations = {:?}: give 1 to 10000 iterations per level (fine to coarse)",
                self.iterations
            ));
        }
        check_range("lambda_initial", self.lambda_initial, 0.0, 1e6)?;
        check_range(
            "lambda_extrapolation_limit",
            self.lambda_extrapolation_limit,
            0.0,
            1.0,
        )?;
        check_range("huber_gray", self.huber_gray, 1e-6, 255.0)?;
        check_range("cutoff_gray", self.cutoff_gray, 1e-6, 1e6)?;
        check_range(
            "cutoff_relax_fraction",
            self.cutoff_relax_fraction,
            0.0,
            1.0,
        )?;
        check_range("cutoff_relax_max", self.cutoff_relax_max, 1.0, 1e6)?;
        if let Some(v) = self.huber_features {
            check_range("huber_features", v, 1e-9, 1e6)?;
        }
        if let Some(v) = self.cutoff_features {
            check_range("cutoff_features", v, 1e-9, 1e6)?;
        }
        check_range("min_in_view", self.min_in_view, 0.0, 1.0)?;
        check_range("min_inliers", self.min_inliers, 0.0, 1.0)?;
        check_range("step_tolerance", self.step_tolerance, 0.0, 1.0)?;
        check_range("border_px", self.border_px, 0.0, 100.0)?;
        let p = &self.points;
        check_range("points.count", p.count as f64, 1.0, 1e6)?;
        check_range("points.block_px", p.block_px as f64, 1.0, 4096.0)?;
        check_range("points.potential", p.potential as f64, 1.0, 4096.0)?;
        check_range("points.gradient_add", f64::from(p.gradient_add), 0.0, 1e4)?;
        check_range(
            "points.level_downweight",
            f64::from(p.level_downweight),
            0.0,
            1.0,
        )?;
        check_range("points.depth_noise", p.depth_noise, 0.0, 1.0)?;
        check_range("points.depth_holes", p.depth_holes, 0.0, 1.0)?;
        check_range("points.max_depth_m", p.max_depth_m, 1e-3, 1e4)?;
        self.indirect.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every numeric key of the tracker config (from the struct, so a new key is covered) set to
    /// NaN, infinity, -1, 0 and 1e12: refused with a message naming the key, or the config tracks
    /// a small pair in every mode (gray, features, indirect) in bounded time without a panic.
    #[test]
    fn every_numeric_tracker_key_is_checked_or_bounded() {
        use relockit_core::config_file::{
            HOSTILE_NUMBERS, KeyStep, key_name, numeric_keys, parse_toml, with_number,
        };
        let doc = toml::Value::try_from(TrackConfig::default()).expect("as TOML");
        let keys = numeric_keys(&doc);
        assert!(keys.len() > 20, "{} keys", keys.len());
        let mut problems = Vec::new();
        for path in &keys {
            let name = key_name(path);
            let leaf = path
                .iter()
                .rev()
                .find_map(|s| match s {
                    KeyStep::Key(k) => Some(k.clone()),
                    KeyStep::Index(_) => None,
                })
                .unwrap_or_default();
            for v in HOSTILE_NUMBERS {
                let text = toml::to_string(&with_number(&doc, path, v)).expect("serialise");
                let parsed: Result<TrackConfig, _> =
                    parse_toml(&text, std::path::Path::new("track.toml"));
                let cfg = match parsed {
                    Err(e) => {
                        if !e.to_string().contains(&leaf) {
                            problems.push(format!("{name} = {v}: refused without naming it: {e}"));
                        }
                        continue;
                    }
                    Ok(c) => c,
                };
                // (Named first: an allocation abort would end the process with no other word.)
                eprintln!("bounded run: {name} = {v}");
                let (tx, rx) = std::sync::mpsc::channel();
                std::thread::spawn(move || {
                    let r = std::panic::catch_unwind(|| crate::bench::track_small_pair(&cfg).len());
                    let _ = tx.send(r.is_ok());
                });
                match rx.recv_timeout(std::time::Duration::from_secs(30)) {
                    Err(_) => problems.push(format!("{name} = {v}: no answer in 30 s (a hang)")),
                    Ok(false) => problems.push(format!("{name} = {v}: panicked")),
                    Ok(true) => {}
                }
            }
        }
        assert!(problems.is_empty(), "{}", problems.join("\n"));
    }

    /// DSO's level rule: halve while the level has more than 5000 pixels.
    #[test]
    fn pyramid_depth_follows_dso() {
        let c = TrackConfig::default();
        assert_eq!(c.levels_for(640, 480), 4); // 640, 320, 160, 80 (4800 px)
        assert_eq!(c.levels_for(512, 512), 4);
        assert_eq!(c.levels_for(256, 256), 3);
        assert_eq!(c.levels_for(128, 128), 2);
        assert_eq!(c.levels_for(160, 120), 2);
        assert_eq!(c.levels_for(70, 70), 1); // 4900 px
        assert_eq!(c.levels_for(126, 98), 2); // 63 x 49 is odd
    }

    /// Per-level spread ratios give per-level thresholds; without per-level thresholds every
    /// level takes level 0's; configured thresholds hold for every level.
    #[test]
    fn feature_thresholds_scale_gray_per_level_unless_given() {
        let c = TrackConfig::default();
        assert_eq!(c.feature_thresholds(&[]), None);
        let t = c.feature_thresholds(&[0.01, 0.1]).expect("scaled");
        assert_eq!(t.len(), 2);
        assert!((t[0].huber - 0.09).abs() < 1e-12 && (t[0].cutoff - 0.2).abs() < 1e-12);
        assert!((t[1].huber - 0.9).abs() < 1e-12 && (t[1].cutoff - 2.0).abs() < 1e-12);
        let level0 = TrackConfig {
            per_level_thresholds: false,
            ..c.clone()
        };
        assert_eq!(level0.feature_thresholds(&[0.01, 0.1]), Some(vec![t[0]]));
        let c = TrackConfig {
            huber_features: Some(0.5),
            cutoff_features: Some(2.0),
            ..c
        };
        let given = Thresholds {
            huber: 0.5,
            cutoff: 2.0,
        };
        assert_eq!(c.feature_thresholds(&[]), Some(vec![given]));
        assert_eq!(c.feature_thresholds(&[0.01, 0.1]), Some(vec![given]));
    }

    /// A 4-level network tracks 4 levels at 256 px (DSO's rule alone gives 3), unless the config
    /// asks for DSO's rule.
    #[test]
    fn feature_methods_track_every_trained_level() {
        let c = TrackConfig::default();
        assert_eq!(c.feature_levels_for(4, 256, 256), 4);
        assert_eq!(c.feature_levels_for(2, 256, 256), 2);
        let dso = TrackConfig {
            feature_levels: FeatureLevels::Dso,
            ..c
        };
        assert_eq!(dso.feature_levels_for(4, 256, 256), 3);
        assert_eq!(dso.feature_levels_for(2, 256, 256), 2);
    }
}
