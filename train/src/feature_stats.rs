//! The feature scale of a model, stored with each checkpoint (`feature_stats.json`): how far its
//! features spread over training images on each pyramid level, against how far gray (0..255)
//! spreads on the same images at the same level (the tracker's 2x2-mean gray pyramid). The
//! tracker multiplies gray's Huber threshold and outlier cutoff by a level's ratio to get a
//! feature model's thresholds on that level in its own units, so no absolute constant assumes a
//! scale (the coarse heads' magnitudes need not be the fine head's).

use std::path::Path;

use burn::prelude::*;
use serde::{Deserialize, Serialize};

use crate::model::UNet;
use crate::{Error, Result};

/// The file beside `model.bpk`.
pub const FILE: &str = "feature_stats.json";

/// Spread of features and of gray on the same training images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    /// Training images measured.
    pub images: usize,
    /// `sqrt(sum_c var_c)` of the level-0 features over every pixel of those images.
    pub feature_spread: f64,
    /// The standard deviation of gray (`0.299 R + 0.587 G + 0.114 B`, 0..255) on them.
    pub gray_spread: f64,
    /// `feature_spread / gray_spread`: gray units to feature units (level 0).
    pub scale: f64,
    /// Every level's spreads and ratio, fine to coarse (level 0 repeats the fields above; empty
    /// in a checkpoint made before they were measured).
    #[serde(default)]
    pub levels: Vec<LevelSpread>,
}

/// One pyramid level's spreads.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelSpread {
    pub feature_spread: f64,
    pub gray_spread: f64,
    pub scale: f64,
}

impl FeatureStats {
    /// The ratio per level, fine to coarse (level 0's alone for an older checkpoint).
    pub fn scales(&self) -> Vec<f64> {
        if self.levels.is_empty() {
            vec![self.scale]
        } else {
            self.levels.iter().map(|l| l.scale).collect()
        }
    }
}

/// The 2x2 mean of a `w x h` plane (the tracker's gray pyramid step; odd edges dropped).
fn halve(plane: &[f32], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
    let (w2, h2) = (w / 2, h / 2);
    let mut out = Vec::with_capacity(w2 * h2);
    for y in 0..h2 {
        for x in 0..w2 {
            let at = |dx, dy| plane[(2 * y + dy) * w + 2 * x + dx];
            out.push(0.25 * (at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1)));
        }
    }
    (out, w2, h2)
}

/// Running sums of one quantity per channel.
#[derive(Default)]
struct Moments {
    n: f64,
    sum: Vec<f64>,
    sq: Vec<f64>,
}

impl Moments {
    fn add(&mut self, channels: usize, planar: &[f32]) {
        if self.sum.is_empty() {
            self.sum = vec![0.0; channels];
            self.sq = vec![0.0; channels];
        }
        let per = planar.len() / channels.max(1);
        for c in 0..channels {
            for v in &planar[c * per..(c + 1) * per] {
                let v = f64::from(*v);
                self.sum[c] += v;
                self.sq[c] += v * v;
            }
        }
        self.n += per as f64;
    }

    /// `sqrt(sum_c var_c)`.
    fn spread(&self) -> f64 {
        let n = self.n.max(1.0);
        self.sum
            .iter()
            .zip(&self.sq)
            .map(|(s, q)| (q / n - (s / n).powi(2)).max(0.0))
            .sum::<f64>()
            .sqrt()
    }
}

/// Measures `model` (a non-autodiff model) on `images`, every level it outputs.
pub fn measure(
    model: &UNet,
    images: &[image::RgbImage],
    cfg: &crate::config::ModelConfig,
    device: &Device,
) -> Result<FeatureStats> {
    let in_channels = cfg.in_channels;
    let (mut feats, mut gray): (Vec<Moments>, Vec<Moments>) = (Vec::new(), Vec::new());
    for rgb in images {
        let (w, h) = rgb.dimensions();
        let x = crate::data::image_to_chw(rgb, in_channels);
        let input = Tensor::<4>::from_data(
            TensorData::new(x, [1, in_channels, h as usize, w as usize]),
            device,
        );
        let levels = model.forward(input);
        if levels.is_empty() {
            return Err(Error::Other("the model gave no feature level".into()));
        }
        // The training input's gray (0..1), in gray units below, halved per level.
        let (mut g, mut gw, mut gh) = (crate::data::image_to_chw(rgb, 1), w as usize, h as usize);
        for (l, level) in levels.into_iter().enumerate() {
            let [_, d, _, _] = level.dims();
            let mut data = level
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| Error::Other(format!("feature readback: {e:?}")))?;
            if cfg.normalize {
                crate::model::l2_normalize_host(&mut data, d);
            }
            if feats.len() <= l {
                feats.push(Moments::default());
                gray.push(Moments::default());
            }
            if l > 0 {
                (g, gw, gh) = halve(&g, gw, gh);
            }
            feats[l].add(d, &data);
            gray[l].add(1, &g);
        }
    }
    let mut spreads = Vec::with_capacity(feats.len());
    for (l, (f, g)) in feats.iter().zip(&gray).enumerate() {
        let (feature_spread, gray_spread) = (f.spread(), 255.0 * g.spread());
        if !(feature_spread > 0.0 && gray_spread > 0.0) {
            return Err(Error::Other(format!(
                "feature statistics of level {l} on {} images: features spread {feature_spread}, gray {gray_spread} (constant images or features)",
                images.len()
            )));
        }
        spreads.push(LevelSpread {
            feature_spread,
            gray_spread,
            scale: feature_spread / gray_spread,
        });
    }
    let l0 = spreads
        .first()
        .copied()
        .ok_or_else(|| Error::Other("feature statistics of no image".into()))?;
    Ok(FeatureStats {
        images: images.len(),
        feature_spread: l0.feature_spread,
        gray_spread: l0.gray_spread,
        scale: l0.scale,
        levels: spreads,
    })
}

/// The stats stored in checkpoint `dir`; `None` for a checkpoint made before they were.
pub fn read(dir: &Path) -> Result<Option<FeatureStats>> {
    let p = dir.join(FILE);
    if !p.exists() {
        return Ok(None);
    }
    Ok(Some(relockit_core::outputs::table::read_json(&p)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 2x2 mean of a 4x2 plane (and a 5x3 one's odd edges dropped).
    #[test]
    fn halving_by_hand() {
        let (p, w, h) = halve(&[0.0, 2.0, 4.0, 4.0, 2.0, 0.0, 8.0, 0.0], 4, 2);
        assert_eq!((p, w, h), (vec![1.0, 4.0], 2, 1));
        let (p, w, h) = halve(&[1.0; 15], 5, 3);
        assert_eq!((p, w, h), (vec![1.0, 1.0], 2, 1));
    }

    /// An older checkpoint's stats (level 0 only) give level 0's ratio.
    #[test]
    fn scales_of_old_and_new_stats() {
        let old: FeatureStats = serde_json::from_str(
            r#"{"images": 3, "feature_spread": 2.0, "gray_spread": 40.0, "scale": 0.05}"#,
        )
        .expect("old stats");
        assert_eq!(old.scales(), vec![0.05]);
        let level = |scale| LevelSpread {
            feature_spread: scale * 40.0,
            gray_spread: 40.0,
            scale,
        };
        let new = FeatureStats {
            levels: vec![level(0.05), level(0.2)],
            ..old
        };
        assert_eq!(new.scales(), vec![0.05, 0.2]);
    }

    /// Two channels with variances 4 and 9 spread sqrt(13); a constant channel adds nothing.
    #[test]
    fn spread_by_hand() {
        let mut m = Moments::default();
        // channel 0: -2, 2 (var 4); channel 1: -3, 3 (var 9); channel 2: 5, 5.
        m.add(3, &[-2.0, 2.0, -3.0, 3.0, 5.0, 5.0]);
        assert!((m.spread() - 13f64.sqrt()).abs() < 1e-12);
    }
}
