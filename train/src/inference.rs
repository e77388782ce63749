//! A trained network applied to images: the feature pyramid for the tracker and for other tools.

use std::path::{Path, PathBuf};

use burn::prelude::*;

use crate::model::{UNet, check_input_size};
use crate::{Error, Result, TrainConfig};

/// A loaded checkpoint ready for inference.
pub struct FeatureNet {
    pub model: UNet,
    pub config: TrainConfig,
    pub device: Device,
    /// On the CPU, the network for [`crate::cpu_forward`] (burn's forward elsewhere).
    cpu: Option<crate::cpu_forward::CpuNet>,
}

/// One pyramid level on the host: `[D, H, W]`, C order.
#[derive(Clone, Debug)]
pub struct HostLevel {
    pub data: Vec<f32>,
    pub channels: usize,
    pub width: usize,
    pub height: usize,
}

impl FeatureNet {
    /// Loads `checkpoint` (a `checkpoints/step-N` or `best` folder) with its own config.
    pub fn load(checkpoint: &Path, device: &Device) -> Result<FeatureNet> {
        let (model, config) = crate::checkpoint::load_any(checkpoint, device)?;
        Ok(FeatureNet::new(model, config, device))
    }

    /// `model` for inference on `device`.
    pub fn new(model: UNet, config: TrainConfig, device: &Device) -> FeatureNet {
        let cpu = if device.clone().inner() == Device::flex() && !crate::model::backend_conv() {
            model.cpu_net()
        } else {
            None
        };
        FeatureNet {
            model,
            config,
            device: device.clone(),
            cpu,
        }
    }

    /// The pyramid of an RGB image, fine to coarse (L2-normalised per pixel with
    /// `model.normalize`).
    pub fn pyramid(&self, rgb: &image::RgbImage) -> Result<Vec<HostLevel>> {
        let mut levels = self.raw_pyramid(rgb)?;
        if self.config.model.normalize {
            for l in &mut levels {
                crate::model::l2_normalize_host(&mut l.data, l.channels);
            }
        }
        Ok(levels)
    }

    /// The network's own output, before any normalisation.
    fn raw_pyramid(&self, rgb: &image::RgbImage) -> Result<Vec<HostLevel>> {
        let (w, h) = rgb.dimensions();
        check_input_size(w, h, self.config.model.levels()).map_err(Error::Data)?;
        let c = self.config.model.in_channels;
        let x = crate::data::image_to_chw(rgb, c);
        if let Some(cpu) = &self.cpu {
            return Ok(cpu
                .forward(&x, c, h as usize, w as usize)
                .into_iter()
                .map(|(channels, width, height, data)| HostLevel {
                    data,
                    channels,
                    width,
                    height,
                })
                .collect());
        }
        let input = Tensor::<4>::from_data(
            TensorData::new(x, [1, c, h as usize, w as usize]),
            &self.device,
        );
        self.model
            .forward(input)
            .into_iter()
            .map(|t| {
                let [_, d, hl, wl] = t.dims();
                let data = t
                    .into_data()
                    .try_to_vec::<f32>()
                    .map_err(|e| Error::Other(format!("feature readback: {e:?}")))?;
                Ok(HostLevel {
                    data,
                    channels: d,
                    width: wl,
                    height: hl,
                })
            })
            .collect()
    }
}

/// `relockit features`: writes `level_<l>.npy` (shape `(H_l, W_l, D)`, float32, readable by
/// `numpy.load`) and `pca.png` (level-0 features, first three principal components as RGB) to `out`.
pub fn write_features(
    checkpoint: &Path,
    image_path: &Path,
    out: &Path,
    device: &Device,
) -> Result<Vec<PathBuf>> {
    let net = FeatureNet::load(checkpoint, device)?;
    let rgb = relockit_core::image_io::read_rgb_png(image_path, None)?;
    let pyramid = net.pyramid(&rgb)?;
    let mut written = Vec::new();
    for (l, level) in pyramid.iter().enumerate() {
        let n = level.width * level.height;
        let mut hwd = vec![0.0f32; level.data.len()];
        for c in 0..level.channels {
            for p in 0..n {
                hwd[p * level.channels + c] = level.data[c * n + p];
            }
        }
        let p = out.join(format!("level_{l}.npy"));
        relockit_core::npy::write_npy_f32_array(
            &p,
            &[level.height, level.width, level.channels],
            &hwd,
        )?;
        written.push(p);
    }
    let l0 = &pyramid[0];
    let pca = crate::pca::pca_rgb(&[crate::pca::FeatureMap {
        data: &l0.data,
        channels: l0.channels,
        width: l0.width,
        height: l0.height,
    }]);
    let picture = crate::pca::side_by_side(&[rgb, pca[0].clone()]);
    let p = out.join("pca.png");
    relockit_core::image_io::write_rgb_png(&p, &picture)?;
    written.push(p);
    Ok(written)
}
