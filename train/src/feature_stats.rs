//! The feature scale of a model, stored with each checkpoint (`feature_stats.json`): how far its
//! level-0 features spread over training images, against how far gray (0..255) spreads on the
//! same images. The tracker multiplies gray's Huber threshold and outlier cutoff by this ratio to
//! get a feature model's thresholds in its own units, so no absolute constant assumes a scale.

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
    /// `feature_spread / gray_spread`: gray units to feature units.
    pub scale: f64,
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

/// Measures `model` (a non-autodiff model) on `images`.
pub fn measure(
    model: &UNet,
    images: &[image::RgbImage],
    in_channels: usize,
    device: &Device,
) -> Result<FeatureStats> {
    let (mut feats, mut gray) = (Moments::default(), Moments::default());
    for rgb in images {
        let (w, h) = rgb.dimensions();
        let x = crate::data::image_to_chw(rgb, in_channels);
        let input = Tensor::<4>::from_data(
            TensorData::new(x, [1, in_channels, h as usize, w as usize]),
            device,
        );
        let Some(level0) = model.forward(input).into_iter().next() else {
            return Err(Error::Other("the model gave no feature level".into()));
        };
        let [_, d, _, _] = level0.dims();
        let data = level0
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| Error::Other(format!("feature readback: {e:?}")))?;
        feats.add(d, &data);
        // The training input's gray (0..1), in gray units below.
        gray.add(1, &crate::data::image_to_chw(rgb, 1));
    }
    let (feature_spread, gray_spread) = (feats.spread(), 255.0 * gray.spread());
    if !(feature_spread > 0.0 && gray_spread > 0.0) {
        return Err(Error::Other(format!(
            "feature statistics on {} images: features spread {feature_spread}, gray {gray_spread} (constant images or features)",
            images.len()
        )));
    }
    Ok(FeatureStats {
        images: images.len(),
        feature_spread,
        gray_spread,
        scale: feature_spread / gray_spread,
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

    /// Two channels with variances 4 and 9 spread sqrt(13); a constant channel adds nothing.
    #[test]
    fn spread_by_hand() {
        let mut m = Moments::default();
        // channel 0: -2, 2 (var 4); channel 1: -3, 3 (var 9); channel 2: 5, 5.
        m.add(3, &[-2.0, 2.0, -3.0, 3.0, 5.0, 5.0]);
        assert!((m.spread() - 13f64.sqrt()).abs() < 1e-12);
    }
}
