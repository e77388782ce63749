//! The Siamese U-Net of GN-Net: one network (shared weights for both images of a pair) mapping an
//! image to a feature pyramid.
//!
//! Encoder level `l` runs two 3x3 conv + ReLU at `1/2^l` resolution (max-pooling between levels);
//! the decoder climbs back with nearest-neighbour 2x upsampling, concatenation with the encoder's
//! skip connection and two 3x3 conv + ReLU. A 1x1 head after each decoder level (and after the
//! bottleneck) gives that level's D-channel feature map, so the pyramid has one map per level:
//! level `l` is `[B, D, H / 2^l, W / 2^l]` and lines up with `PinholeCamera::at_level(l)`.

use std::sync::atomic::{AtomicBool, Ordering};

use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::prelude::*;
use burn::tensor::activation::relu;
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions, PadMode};

use crate::config::ModelConfig;

/// Two 3x3 convolutions with ReLU.
#[derive(Module, Debug)]
pub struct ConvBlock {
    first: Conv2d,
    second: Conv2d,
}

impl ConvBlock {
    fn new(input: usize, output: usize, device: &Device) -> Self {
        let conv = |i, o| {
            Conv2dConfig::new([i, o], [3, 3])
                .with_padding(PaddingConfig2d::Same)
                .init(device)
        };
        ConvBlock {
            first: conv(input, output),
            second: conv(output, output),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(conv(&self.second, relu(conv(&self.first, x))))
    }
}

/// Use the backend's convolution on the CPU too (`relockit bench train --backend-conv`: the
/// comparison behind the matrix-product formulation).
static BACKEND_CONV: AtomicBool = AtomicBool::new(false);

/// Makes every later forward pass use the backend's own convolution (`true`) or, on the CPU, the
/// matrix-product formulation of [`conv`] (`false`, the default).
pub fn use_backend_conv(yes: bool) {
    BACKEND_CONV.store(yes, Ordering::Relaxed);
}

/// Train through burn's autodiff on the CPU too (`relockit bench train --burn-autodiff`: the
/// comparison behind `cpu_backward.rs`).
static BURN_AUTODIFF: AtomicBool = AtomicBool::new(false);

/// Makes every later training step on the CPU run the network through burn's autodiff (`true`)
/// or through `cpu_backward.rs` (`false`, the default). [`use_backend_conv`] implies it.
pub fn use_burn_autodiff(yes: bool) {
    BURN_AUTODIFF.store(yes, Ordering::Relaxed);
}

/// Whether a CPU training step runs the network through burn's autodiff.
pub fn burn_autodiff() -> bool {
    BURN_AUTODIFF.load(Ordering::Relaxed) || backend_conv()
}

/// Whether training on `device` runs the network's forward and backward passes outside burn
/// (`cpu_backward.rs`; on the CPU, unless [`use_burn_autodiff`] or [`use_backend_conv`]).
pub fn cpu_training(device: &Device) -> bool {
    device.clone().inner() == Device::flex() && !burn_autodiff()
}

/// What a training step on `device` runs the network through, in words (`relockit bench train`).
pub fn training_pass(device: &Device) -> &'static str {
    if device.clone().inner() != Device::flex() || backend_conv() {
        "the network through burn's autodiff with the backend's convolution"
    } else if burn_autodiff() {
        "the network through burn's autodiff with relockit's matrix-product convolution"
    } else {
        "the network's forward and backward passes of cpu_backward.rs, the loss in burn"
    }
}

/// The largest unfolded input [`conv`] makes (autodiff keeps it for the backward pass); a larger
/// layer (the paper preset's 8 pairs of 512x512 on the CPU) uses the backend's convolution, which
/// keeps only its input.
const UNFOLD_LIMIT_BYTES: usize = 512 << 20;

/// Whether [`use_backend_conv`] is on.
pub fn backend_conv() -> bool {
    BACKEND_CONV.load(Ordering::Relaxed)
}

/// `conv.forward(x)` for the network's 3x3 ("same" padding) and 1x1 convolutions, with the same
/// parameters and the same result up to rounding. On the CPU it is made of matrix products: Flex's
/// own convolution computes the weight gradient as a convolution with an image-sized kernel, which
/// made the backward pass ~5x slower than the forward (`relockit bench train`, issue 18). A 3x3
/// convolution unfolds only the three horizontal taps (`[B, 3C, H + 2, W]`, rows `kx C + c`, from
/// the zero-padded input); the three vertical taps are then row offsets of that tensor flattened,
/// views a strided matrix product reads without a copy: three products with `K = 3C` summed
/// instead of one with `K = 9C` over a 9x unfolded copy. On other devices (CUDA) the backend's
/// convolution is used: the unfolded input is 3x the activation, too much memory at the paper's
/// sizes.
fn conv(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    if x.device().inner() != Device::flex() || BACKEND_CONV.load(Ordering::Relaxed) {
        return conv.forward(x);
    }
    let [b, c, h, w] = x.dims();
    let [o, _, kh, kw] = conv.weight.dims();
    if !plain(conv) || (kh == 3 && b * 3 * c * (h + 2) * w * 4 > UNFOLD_LIMIT_BYTES) {
        return conv.forward(x);
    }
    let weight = conv.weight.val();
    let mut y = match (kh, kw) {
        (1, 1) => weight.reshape([1, o, c]).matmul(x.reshape([b, c, h * w])),
        (3, 3) => {
            let p = x.pad((1, 1, 1, 1), PadMode::Constant(0.0));
            let taps = (0..3)
                .map(|dx| p.clone().slice([0..b, 0..c, 0..h + 2, dx..dx + w]))
                .collect();
            let cols = Tensor::cat(taps, 1).reshape([b, 3 * c, (h + 2) * w]);
            let tap = |dy: usize| {
                let rows = cols.clone().slice([0..b, 0..3 * c, dy * w..(dy + h) * w]);
                let w_dy = weight
                    .clone()
                    .slice([0..o, 0..c, dy..dy + 1, 0..3])
                    .reshape([o, c, 3])
                    .swap_dims(1, 2)
                    .reshape([1, o, 3 * c]);
                w_dy.matmul(rows)
            };
            tap(0) + tap(1) + tap(2)
        }
        _ => return conv.forward(x),
    };
    if let Some(bias) = &conv.bias {
        y = y + bias.val().reshape([1, o, 1]);
    }
    y.reshape([b, o, h, w])
}

/// Whether [`conv`]'s matrix products apply: the network's own layers (stride 1, no dilation, no
/// groups, "same" padding for 3x3); anything else uses the backend's convolution.
fn plain(conv: &Conv2d) -> bool {
    conv.stride == [1, 1]
        && conv.dilation == [1, 1]
        && conv.groups == 1
        && (conv.kernel_size == [1, 1]
            || (conv.kernel_size == [3, 3] && matches!(conv.padding, PaddingConfig2d::Same)))
}

/// The feature network.
#[derive(Module, Debug)]
pub struct UNet {
    encoder: Vec<ConvBlock>,
    /// `decoder[l]` for levels `0..L-1` (the coarsest level is the bottleneck itself).
    decoder: Vec<ConvBlock>,
    /// `heads[l]`: 1x1 conv to D channels at level `l`.
    heads: Vec<Conv2d>,
}

impl UNet {
    /// A freshly initialised network (weights from the device's seeded RNG).
    pub fn new(cfg: &ModelConfig, device: &Device) -> Self {
        let w = &cfg.widths;
        let encoder = (0..w.len())
            .map(|l| {
                let input = if l == 0 { cfg.in_channels } else { w[l - 1] };
                ConvBlock::new(input, w[l], device)
            })
            .collect();
        let decoder = (0..w.len() - 1)
            .map(|l| ConvBlock::new(w[l + 1] + w[l], w[l], device))
            .collect();
        let heads = (0..w.len())
            .map(|l| Conv2dConfig::new([w[l], cfg.dim(l)], [1, 1]).init(device))
            .collect();
        UNet {
            encoder,
            decoder,
            heads,
        }
    }

    /// Number of pyramid levels.
    pub fn levels(&self) -> usize {
        self.encoder.len()
    }

    /// `images`: `[B, C, H, W]`, values in [0, 1]; H and W divisible by `2^(levels-1)`.
    /// Returns the pyramid, `out[l]`: `[B, D, H / 2^l, W / 2^l]`, fine to coarse.
    pub fn forward(&self, images: Tensor<4>) -> Vec<Tensor<4>> {
        let levels = self.levels();
        let mut skips = Vec::with_capacity(levels);
        let mut x = images.sub_scalar(0.5);
        for (l, block) in self.encoder.iter().enumerate() {
            if l > 0 {
                x = max_pool2d(x, MaxPoolOptions::new([2, 2]));
            }
            x = block.forward(x);
            skips.push(x.clone());
        }
        let mut out = vec![conv(&self.heads[levels - 1], x.clone())];
        for l in (0..levels - 1).rev() {
            let up = interpolate(
                x,
                InterpolateOptions::new(InterpolateMode::Nearest).with_scale_factor([2.0, 2.0]),
            );
            x = self.decoder[l].forward(Tensor::cat(vec![up, skips[l].clone()], 1));
            out.push(conv(&self.heads[l], x.clone()));
        }
        out.reverse();
        out
    }
}

impl UNet {
    /// The network's parameters for the CPU inference path of [`crate::cpu_forward`], or `None`
    /// when a layer is not one it computes (see [`plain`]).
    pub(crate) fn cpu_net(&self) -> Option<crate::cpu_forward::CpuNet> {
        use crate::cpu_forward::Conv as CpuConv;
        let layer = |l: &Conv2d| -> Option<CpuConv> {
            if !plain(l) {
                return None;
            }
            let [o, c, k, _] = l.weight.dims();
            let weight = l.weight.val().into_data().try_to_vec::<f32>().ok()?;
            let bias = match &l.bias {
                Some(b) => Some(b.val().into_data().try_to_vec::<f32>().ok()?),
                None => None,
            };
            Some(CpuConv::new(&weight, bias.as_deref(), o, c, k))
        };
        let block = |b: &ConvBlock| Some([layer(&b.first)?, layer(&b.second)?]);
        Some(crate::cpu_forward::CpuNet {
            encoder: self.encoder.iter().map(block).collect::<Option<_>>()?,
            decoder: self.decoder.iter().map(block).collect::<Option<_>>()?,
            heads: self.heads.iter().map(layer).collect::<Option<_>>()?,
        })
    }
}

impl UNet {
    /// The gradients `g` of [`Self::cpu_net`]'s layers as burn's gradients of this network's
    /// parameters, as tensors on `device` (the autodiff device's inner one, where burn's
    /// backward pass leaves them).
    pub(crate) fn cpu_gradients(
        &self,
        g: crate::cpu_backward::NetGrad,
        device: &Device,
    ) -> burn::optim::GradientsParams {
        use crate::cpu_backward::LayerGrad;
        let mut out = burn::optim::GradientsParams::new();
        let mut put = |l: &Conv2d, grad: LayerGrad| {
            let dims = l.weight.dims();
            let weight = Tensor::<4>::from_data(TensorData::new(grad.weight, dims), device);
            out.register(l.weight.id, weight);
            if let Some(b) = &l.bias {
                let bias = Tensor::<1>::from_data(TensorData::new(grad.bias, [dims[0]]), device);
                out.register(b.id, bias);
            }
        };
        let blocks = self.encoder.iter().zip(g.encoder);
        for (block, [first, second]) in blocks.chain(self.decoder.iter().zip(g.decoder)) {
            put(&block.first, first);
            put(&block.second, second);
        }
        for (head, grad) in self.heads.iter().zip(g.heads) {
            put(head, grad);
        }
        out
    }
}

/// Every pixel's feature vector divided by its L2 norm (`[B, D, H, W]`, over D; `model.normalize`),
/// differentiable.
pub fn l2_normalize(f: Tensor<4>) -> Tensor<4> {
    let norm = (f.clone().powi_scalar(2).sum_dim(1) + 1e-12).sqrt();
    f / norm
}

/// [`l2_normalize`] of one planar `[D, H, W]` map on the host.
pub fn l2_normalize_host(data: &mut [f32], channels: usize) {
    let n = data.len() / channels.max(1);
    for p in 0..n {
        let sq: f32 = (0..channels).map(|c| data[c * n + p].powi(2)).sum();
        let inv = 1.0 / (sq + 1e-12).sqrt();
        for c in 0..channels {
            data[c * n + p] *= inv;
        }
    }
}

/// Checks that an image of `width` x `height` fits a network with `levels` levels.
pub fn check_input_size(width: u32, height: u32, levels: usize) -> Result<(), String> {
    let m = 1u32 << (levels.saturating_sub(1));
    if !width.is_multiple_of(m) || !height.is_multiple_of(m) {
        return Err(format!(
            "images of {width}x{height} do not fit a {levels}-level U-Net: width and height must be \
             divisible by {m} (use fewer model.widths or another image size)"
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The host and the tensor normalisation agree, and give unit vectors.
    #[test]
    fn l2_normalisation_gives_unit_features() {
        let device = Device::flex();
        let v: Vec<f32> = (0..2 * 3 * 4)
            .map(|i| (i as f32 * 0.7).sin() * 3.0)
            .collect();
        let t = Tensor::<4>::from_data(TensorData::new(v.clone(), [1, 2, 3, 4]), &device);
        let ours: Vec<f32> = l2_normalize(t).into_data().try_to_vec().expect("f32");
        let mut host = v;
        l2_normalize_host(&mut host, 2);
        for p in 0..12 {
            let norm = host[p].hypot(host[12 + p]);
            assert!((norm - 1.0).abs() < 1e-5, "{norm}");
            assert!((ours[p] - host[p]).abs() < 1e-6 && (ours[12 + p] - host[12 + p]).abs() < 1e-6);
        }
    }

    #[test]
    fn pyramid_shapes_follow_the_levels() {
        let device = Device::flex();
        device.seed(1);
        let cfg = ModelConfig {
            in_channels: 3,
            widths: vec![4, 8, 8],
            feature_dim: 5,
            feature_dims: vec![5, 6],
            normalize: false,
        };
        let net = UNet::new(&cfg, &device);
        let out = net.forward(Tensor::zeros([2, 3, 16, 24], &device));
        let dims: Vec<[usize; 4]> = out.iter().map(|t| t.dims()).collect();
        assert_eq!(dims, vec![[2, 5, 16, 24], [2, 6, 8, 12], [2, 5, 4, 6]]);
        // The CPU path (one matrix product over the unfolded input) is the backend's convolution.
        let x = Tensor::<4>::random([2, 4, 8, 12], burn::tensor::Distribution::Default, &device);
        for layer in [&net.encoder[1].first, &net.heads[0]] {
            assert!(plain(layer), "the matrix-product path is the one compared");
            let (ours, burns) = (conv(layer, x.clone()), layer.forward(x.clone()));
            assert_eq!(ours.dims(), burns.dims());
            let diff: f32 = (ours - burns).abs().max().into_scalar();
            assert!(diff < 1e-5, "largest difference {diff}");
        }
        assert!(check_input_size(24, 16, 3).is_ok());
        assert!(
            check_input_size(30, 16, 3)
                .expect_err("must be refused")
                .contains("divisible by 4")
        );
    }

    /// The CPU inference path gives burn's forward pass up to rounding, on every level, for
    /// widths that are not multiples of its blocks and levels narrower than a block.
    #[test]
    fn the_cpu_inference_path_gives_the_burn_forward() {
        let device = Device::flex();
        device.seed(3);
        let cfg = ModelConfig {
            in_channels: 3,
            widths: vec![5, 12, 9],
            feature_dim: 11,
            feature_dims: vec![11, 6],
            normalize: false,
        };
        let net = UNet::new(&cfg, &device);
        let cpu = net.cpu_net().expect("plain layers");
        for (h, w) in [(16, 24), (36, 20)] {
            let x = Tensor::<4>::random([1, 3, h, w], burn::tensor::Distribution::Default, &device);
            let values = x.clone().into_data().try_to_vec::<f32>().expect("values");
            let ours = cpu.forward(&values, 3, h, w);
            let burns = net.forward(x);
            assert_eq!(ours.len(), burns.len());
            for ((d, wl, hl, data), b) in ours.into_iter().zip(burns) {
                assert_eq!([1, d, hl, wl], b.dims());
                let b = b.into_data().try_to_vec::<f32>().expect("values");
                let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let diff = data
                    .iter()
                    .zip(&b)
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    scale > 0.0 && diff < 1e-5 * scale.max(1.0),
                    "{h}x{w}: {diff} of {scale}"
                );
            }
        }
    }

    #[test]
    fn cpu_convolution_has_the_backends_gradients() {
        let device = Device::flex().autodiff();
        device.seed(2);
        assert!(
            device.clone().inner() == Device::flex(),
            "the CPU path is the one tested"
        );
        let layer = ConvBlock::new(3, 4, &device).first;
        assert!(plain(&layer), "the matrix-product path is the one compared");
        let x = Tensor::<4>::random([2, 3, 6, 10], burn::tensor::Distribution::Default, &device)
            .require_grad();
        let grads = |y: Tensor<4>| {
            let g = (y.clone() * y).sum().backward();
            let w = layer.weight.grad(&g).expect("weight gradient");
            let b = layer
                .bias
                .as_ref()
                .and_then(|b| b.grad(&g))
                .expect("bias gradient");
            let xg = x.grad(&g).expect("input gradient");
            [w.flatten::<1>(0, 3), b, xg.flatten::<1>(0, 3)]
        };
        let ours = grads(conv(&layer, x.clone()));
        let burns = grads(layer.forward(x.clone()));
        for (a, b) in ours.into_iter().zip(burns) {
            let scale: f32 = b.clone().abs().max().into_scalar();
            let diff: f32 = (a - b).abs().max().into_scalar();
            assert!(
                scale > 0.0 && diff < 1e-4 * scale,
                "gradient off by {diff} of {scale}"
            );
        }
    }
}
