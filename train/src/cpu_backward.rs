//! The network's training pass on the CPU, outside burn: the forward pass of `cpu_forward.rs`
//! keeping what the backward pass needs ([`Tape`]), and every layer's parameter gradients for the
//! gradients of the pyramid's levels ([`TrainNet::backward`]). The loss stays in burn (its
//! autodiff gives the levels' gradients); `training.rs` joins the two.
//!
//! burn's autodiff spent about a third of a CPU training step copying and allocating around its
//! matrix products (issue 18's profile: memmove, `copy_2d_tiled`, memset, page faults). Here:
//! - an input's gradient is a convolution of the output's gradient with the layer's taps
//!   mirrored and its channels swapped ([`Conv::transposed`]), so it runs on the forward kernel;
//! - a weight's gradient sums, over every pixel, the output's gradient times the input at the
//!   tap's offset ([`weight_grad`]): four output channels x three horizontal taps x eight pixels
//!   per register block; the rows are cut into chunks that depend only on the image's width and
//!   the chunks' sums are added in order, so the result is the same on every machine and for any
//!   number of threads (a resumed run equals an uninterrupted one byte for byte);
//! - ReLU, max pooling and the upsampling's concatenation pass the gradient on in place.

use std::ops::Range;

use rayon::prelude::*;

use crate::cpu_forward::{Act, Conv, CpuNet, LANES, Lanes, Portable, conv, max_pool, up_cat};

/// One layer's parameter gradients in burn's layouts: `weight` `[O, C, K, K]`, `bias` `[O]`.
#[derive(Clone, Debug)]
pub(crate) struct LayerGrad {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
}

impl LayerGrad {
    fn add(&mut self, other: &LayerGrad) {
        for (a, b) in self.weight.iter_mut().zip(&other.weight) {
            *a += b;
        }
        for (a, b) in self.bias.iter_mut().zip(&other.bias) {
            *a += b;
        }
    }
}

/// The gradients of every parameter of a [`CpuNet`], laid out as the net.
#[derive(Clone, Debug)]
pub(crate) struct NetGrad {
    pub(crate) encoder: Vec<[LayerGrad; 2]>,
    pub(crate) decoder: Vec<[LayerGrad; 2]>,
    pub(crate) heads: Vec<LayerGrad>,
}

impl NetGrad {
    /// Adds `other` (of the same net) to this one.
    pub(crate) fn add(&mut self, other: &NetGrad) {
        let blocks = |a: &mut [[LayerGrad; 2]], b: &[[LayerGrad; 2]]| {
            for (x, y) in a.iter_mut().zip(b) {
                x[0].add(&y[0]);
                x[1].add(&y[1]);
            }
        };
        blocks(&mut self.encoder, &other.encoder);
        blocks(&mut self.decoder, &other.decoder);
        for (x, y) in self.heads.iter_mut().zip(&other.heads) {
            x.add(y);
        }
    }
}

/// One block's activations: its input, its first layer's output and its second's (after ReLU).
struct BlockTape {
    input: Act,
    mid: Act,
    out: Act,
}

/// What one image's forward pass keeps for its backward pass.
pub(crate) struct Tape {
    encoder: Vec<BlockTape>,
    /// `decoder[l]`, as the net's.
    decoder: Vec<BlockTape>,
}

/// A [`CpuNet`] with the transposed layers of its backward pass.
pub(crate) struct TrainNet {
    net: CpuNet,
    encoder_t: Vec<[Conv; 2]>,
    decoder_t: Vec<[Conv; 2]>,
    heads_t: Vec<Conv>,
}

/// One level of the pyramid: `[D, H_l, W_l]` values and the shape.
pub(crate) struct LevelMap {
    pub(crate) d: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) values: Vec<f32>,
}

impl TrainNet {
    pub(crate) fn new(net: CpuNet) -> TrainNet {
        let pair = |[a, b]: &[Conv; 2]| [a.transposed(), b.transposed()];
        TrainNet {
            encoder_t: net.encoder.iter().map(pair).collect(),
            decoder_t: net.decoder.iter().map(pair).collect(),
            heads_t: net.heads.iter().map(Conv::transposed).collect(),
            net,
        }
    }

    /// The pyramid of one `[C, H, W]` image (values in [0, 1]), fine to coarse, as
    /// [`CpuNet::forward`] computes it, and the tape of its backward pass.
    pub(crate) fn forward(
        &self,
        chw: &[f32],
        c: usize,
        h: usize,
        w: usize,
    ) -> (Vec<LevelMap>, Tape) {
        let net = &self.net;
        let levels = net.encoder.len();
        let block = |input: Act, [a, b]: &[Conv; 2]| {
            let mid = conv(&input, a, true);
            let out = conv(&mid, b, true);
            BlockTape { input, mid, out }
        };
        let mut encoder: Vec<BlockTape> = Vec::with_capacity(levels);
        for layers in &net.encoder {
            let input = match encoder.last() {
                Some(prev) => max_pool(&prev.out),
                None => Act::from_chw(chw, c, h, w, -0.5),
            };
            encoder.push(block(input, layers));
        }
        let level = |x: &Act, head: &Conv| {
            let f = conv(x, head, false);
            LevelMap {
                d: f.c,
                h: f.h,
                w: f.w,
                values: f.to_chw(),
            }
        };
        let mut out = Vec::with_capacity(levels);
        let mut decoder: Vec<BlockTape> = Vec::with_capacity(levels.saturating_sub(1));
        if let Some(top) = encoder.last() {
            out.push(level(&top.out, &net.heads[levels - 1]));
            for l in (0..levels - 1).rev() {
                let coarse = decoder.last().map_or(&top.out, |d| &d.out);
                let t = block(up_cat(coarse, &encoder[l].out), &net.decoder[l]);
                out.push(level(&t.out, &net.heads[l]));
                decoder.push(t);
            }
        }
        out.reverse();
        decoder.reverse();
        (out, Tape { encoder, decoder })
    }

    /// The parameter gradients of one image for the gradients `d_levels` of its pyramid's levels
    /// (`[D, H_l, W_l]` each, fine to coarse), from its forward pass's `tape`.
    pub(crate) fn backward(&self, tape: &Tape, d_levels: &[Vec<f32>]) -> NetGrad {
        let net = &self.net;
        let levels = net.encoder.len();
        assert_eq!(d_levels.len(), levels, "one gradient per level");
        // The heads: their parameters' gradients and their inputs'.
        let mut heads = Vec::with_capacity(levels);
        let mut d_head_in = Vec::with_capacity(levels);
        for (l, d) in d_levels.iter().enumerate() {
            let x = if l + 1 == levels {
                &tape.encoder[l].out
            } else {
                &tape.decoder[l].out
            };
            let g = Act::from_chw(d, net.heads[l].o, x.h, x.w, 0.0);
            heads.push(weight_grad(x, &g, 1));
            d_head_in.push(conv(&g, &self.heads_t[l], false));
        }
        // The decoder, fine to coarse: level l's output gets its head's gradient and the
        // upsampled half of level l - 1's input gradient.
        let mut d_head_in = d_head_in.into_iter();
        let mut decoder = Vec::with_capacity(levels.saturating_sub(1));
        let mut d_skips = Vec::with_capacity(levels.saturating_sub(1));
        let mut carry: Option<Act> = None;
        for l in 0..levels - 1 {
            let mut g = d_head_in.next().expect("one per level");
            if let Some(c) = carry.take() {
                add_into(&mut g, &c);
            }
            let t = &tape.decoder[l];
            let (grads, d_in) = block_back(&net.decoder[l], &self.decoder_t[l], t, g, true);
            let d_in = d_in.expect("asked for");
            let skip_c = tape.encoder[l].out.c;
            let (coarse, skip) = up_cat_back(&d_in, d_in.c - skip_c, t.input.h / 2, t.input.w / 2);
            carry = Some(coarse);
            d_skips.push(skip);
            decoder.push(grads);
        }
        // The encoder, coarse to fine: level l's output gets its skip's gradient (the top level:
        // its head's and the decoder's) and the pooled input gradient of level l + 1.
        let mut g = d_head_in.next().expect("one per level");
        if let Some(c) = carry.take() {
            add_into(&mut g, &c);
        }
        let mut encoder = Vec::with_capacity(levels);
        let mut d_skips = d_skips.into_iter().rev();
        for l in (0..levels).rev() {
            if l + 1 < levels {
                let mut skip = d_skips.next().expect("one per decoder level");
                add_into(&mut skip, &g);
                g = skip;
            }
            let t = &tape.encoder[l];
            let (grads, d_in) = block_back(&net.encoder[l], &self.encoder_t[l], t, g, l > 0);
            encoder.push(grads);
            g = match d_in {
                Some(d) => max_pool_back(&d, &tape.encoder[l - 1].out),
                None => break,
            };
        }
        encoder.reverse();
        NetGrad {
            encoder,
            decoder,
            heads,
        }
    }
}

/// One block's parameter gradients for the gradient `g` of its output, and its input's gradient
/// when `need_input`.
fn block_back(
    layers: &[Conv; 2],
    transposed: &[Conv; 2],
    t: &BlockTape,
    mut g: Act,
    need_input: bool,
) -> ([LayerGrad; 2], Option<Act>) {
    relu_back(&mut g, &t.out);
    let second = weight_grad(&t.mid, &g, layers[1].k);
    let mut g_mid = conv(&g, &transposed[1], false);
    relu_back(&mut g_mid, &t.mid);
    let first = weight_grad(&t.input, &g_mid, layers[0].k);
    let d_in = need_input.then(|| conv(&g_mid, &transposed[0], false));
    ([first, second], d_in)
}

/// The gradient through a ReLU whose output was `out`: zero where the output is not positive.
fn relu_back(g: &mut Act, out: &Act) {
    assert_eq!(g.data.len(), out.data.len(), "ReLU gradient shape");
    for (d, &o) in g.data.iter_mut().zip(&out.data) {
        if o <= 0.0 {
            *d = 0.0;
        }
    }
}

fn add_into(a: &mut Act, b: &Act) {
    assert_eq!((a.c, a.h, a.w), (b.c, b.h, b.w), "gradient shapes");
    for (x, y) in a.data.iter_mut().zip(&b.data) {
        *x += y;
    }
}

/// The gradient of [`max_pool`]'s input `x` for its output's gradient `d`: each output's
/// gradient goes to the first of its four inputs (row by row) holding the maximum.
fn max_pool_back(d: &Act, x: &Act) -> Act {
    let mut out = Act::zeros(x.c, x.h, x.w);
    for ch in 0..d.c {
        for y in 0..d.h {
            for xo in 0..d.w {
                let (a, b) = (x.index(ch, 2 * y, 2 * xo), x.index(ch, 2 * y + 1, 2 * xo));
                let cand = [a, a + 1, b, b + 1];
                let m = cand
                    .iter()
                    .fold(f32::NEG_INFINITY, |m, &i| m.max(x.data[i]));
                let at = cand.into_iter().find(|&i| x.data[i] == m).unwrap_or(a);
                out.data[at] += d.data[d.index(ch, y, xo)];
            }
        }
    }
    out
}

/// The gradients of [`up_cat`]'s two inputs for its output's gradient `d`: the first `coarse_c`
/// channels summed over each 2x2 block (a `coarse_h` x `coarse_w` map), and the rest as they are.
fn up_cat_back(d: &Act, coarse_c: usize, coarse_h: usize, coarse_w: usize) -> (Act, Act) {
    let mut coarse = Act::zeros(coarse_c, coarse_h, coarse_w);
    let mut skip = Act::zeros(d.c - coarse_c, d.h, d.w);
    for y in 0..d.h {
        for ch in 0..coarse_c {
            let i = d.index(ch, y, 0);
            let o = coarse.index(ch, y / 2, 0);
            for xo in 0..d.w {
                coarse.data[o + xo / 2] += d.data[i + xo];
            }
        }
        for ch in 0..skip.c {
            let i = d.index(coarse_c + ch, y, 0);
            let o = skip.index(ch, y, 0);
            skip.data[o..o + d.w].copy_from_slice(&d.data[i..i + d.w]);
        }
    }
    (coarse, skip)
}

/// Rows per chunk of [`weight_grad`] for an image `w` pixels wide (a function of the width
/// only, so that the chunks' order of summation is the same on every machine).
fn chunk_rows(w: usize) -> usize {
    (1024 / w.max(1)).max(1)
}

/// The gradients of a `k` x `k` ("same" padding, stride 1) layer's weights and bias for the
/// gradient `g` of its output (before bias and ReLU) at input `x`.
pub(crate) fn weight_grad(x: &Act, g: &Act, k: usize) -> LayerGrad {
    weight_grad_with(x, g, k, false)
}

/// [`weight_grad`] on plain arrays even where the CPU has V3 when `portable`.
fn weight_grad_with(x: &Act, g: &Act, k: usize, portable: bool) -> LayerGrad {
    assert_eq!((x.h, x.w), (g.h, g.w), "input and output gradient sizes");
    let (o, per_oc) = (g.c, x.c * k * k);
    let rows = chunk_rows(x.w);
    // Tasks: a block of output channels (disjoint outputs) x a chunk of rows (summed in order).
    let blocks: Vec<usize> = (0..o).step_by(GRAD_OB).collect();
    let starts: Vec<usize> = (0..x.h).step_by(rows).collect();
    let tasks: Vec<(usize, usize)> = blocks
        .iter()
        .flat_map(|&ob| starts.iter().map(move |&y0| (ob, y0)))
        .collect();
    let parts: Vec<Vec<f32>> = tasks
        .par_iter()
        .map(|&(ob, y0)| {
            let ys = y0..(y0 + rows).min(x.h);
            // This block's weights (`[oc - ob][C K K]`) then its biases.
            let mut part = vec![0.0; GRAD_OB * (per_oc + 1)];
            #[cfg(target_arch = "x86_64")]
            if let Some(simd) = pulp::x86::V3::try_new().filter(|_| !portable) {
                simd.vectorize(GradV3 {
                    simd,
                    x,
                    g,
                    ys,
                    ob,
                    out: &mut part,
                    k,
                });
                return part;
            }
            match k {
                3 => grad_rows::<_, 3>(Portable, x, g, ys, ob, &mut part),
                _ => grad_rows::<_, 1>(Portable, x, g, ys, ob, &mut part),
            }
            part
        })
        .collect();
    let mut weight = vec![0.0; o * per_oc];
    let mut bias = vec![0.0; o];
    for (&(ob, _), part) in tasks.iter().zip(&parts) {
        let jn = (o - ob).min(GRAD_OB);
        for (t, p) in weight[ob * per_oc..(ob + jn) * per_oc].iter_mut().zip(part) {
            *t += p;
        }
        for (t, p) in bias[ob..ob + jn].iter_mut().zip(&part[GRAD_OB * per_oc..]) {
            *t += p;
        }
    }
    LayerGrad { weight, bias }
}

/// [`grad_rows`] for `pulp`'s `vectorize` (compiled with V3's features).
#[cfg(target_arch = "x86_64")]
struct GradV3<'a> {
    simd: pulp::x86::V3,
    x: &'a Act,
    g: &'a Act,
    ys: Range<usize>,
    ob: usize,
    out: &'a mut [f32],
    k: usize,
}

#[cfg(target_arch = "x86_64")]
impl pulp::NullaryFnOnce for GradV3<'_> {
    type Output = ();

    #[inline(always)]
    fn call(self) {
        let Self {
            simd,
            x,
            g,
            ys,
            ob,
            out,
            k,
        } = self;
        match k {
            3 => grad_rows::<_, 3>(simd, x, g, ys, ob, out),
            _ => grad_rows::<_, 1>(simd, x, g, ys, ob, out),
        }
    }
}

/// Output channels per register block of [`grad_rows`].
const GRAD_OB: usize = 4;

/// Adds rows `ys`' share of the weight gradient of output channels `ob..ob + GRAD_OB` of a
/// `K` x `K` layer (`out[(oc - ob) C K K + (ci K + ky) K + kx]`) and of their biases
/// (`out[GRAD_OB C K K + oc - ob]`).
#[inline(always)]
fn grad_rows<L: Lanes, const K: usize>(
    lanes: L,
    x: &Act,
    g: &Act,
    ys: Range<usize>,
    ob: usize,
    out: &mut [f32],
) {
    let (o, c, w, wp, r) = (g.c, x.c, x.w, x.w + 2, K / 2);
    let (x_row, g_row) = (x.row_len(), g.row_len());
    let full = w / LANES * LANES;
    let per_oc = c * K * K;
    let jn = (o - ob).min(GRAD_OB);
    // Lanes past the last output channel repeat channel `ob` (and are not kept).
    let oc = |j: usize| ob + if j < jn { j } else { 0 };
    for ci in 0..c {
        for ky in 0..K {
            let mut acc = [[lanes.splat(0.0); K]; GRAD_OB];
            let mut tail = [[0.0f32; K]; GRAD_OB];
            for y in ys.clone() {
                let xb = (y + ky + 1 - r) * x_row + ci * wp + 1 - r;
                let xr = &x.data[xb..xb + w + K - 1];
                let gb = (y + 1) * g_row + 1;
                let gr: [&[f32]; GRAD_OB] =
                    std::array::from_fn(|j| &g.data[gb + oc(j) * wp..][..w]);
                let mut xs = 0;
                while xs < full {
                    let xv: [L::V; K] = std::array::from_fn(|kx| {
                        lanes.load(xr[xs + kx..].first_chunk().expect("within the row"))
                    });
                    for (a, gj) in acc.iter_mut().zip(&gr) {
                        let gv = lanes.load(gj[xs..].first_chunk().expect("within the row"));
                        for (ak, &xk) in a.iter_mut().zip(&xv) {
                            *ak = lanes.madd(gv, xk, *ak);
                        }
                    }
                    xs += LANES;
                }
                for xt in full..w {
                    for (t, gj) in tail.iter_mut().zip(&gr).take(jn) {
                        for (kx, tk) in t.iter_mut().enumerate() {
                            *tk += gj[xt] * xr[xt + kx];
                        }
                    }
                }
            }
            for j in 0..jn {
                for kx in 0..K {
                    let s = lanes.store(acc[j][kx]).iter().sum::<f32>() + tail[j][kx];
                    out[j * per_oc + (ci * K + ky) * K + kx] += s;
                }
            }
        }
    }
    for j in 0..jn {
        for y in ys.clone() {
            let gb = (y + 1) * g_row + oc(j) * wp + 1;
            out[GRAD_OB * per_oc + j] += g.data[gb..gb + w].iter().sum::<f32>();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both kernels against a direct sum, for 3x3 and 1x1 layers, output channel counts that do
    /// not fill a block, rows narrower than a block and rows with a tail past the last block,
    /// images taller than one chunk.
    #[test]
    fn weight_gradients_match_a_direct_sum() {
        let mut seed = 11u32;
        let mut next = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        for (c, o, k, h, w) in [
            (3, 8, 3, 5, 13),
            (4, 6, 1, 3, 9),
            (2, 3, 3, 4, 5),
            (5, 9, 3, 70, 16),
            (3, 4, 1, 2, 16),
        ] {
            let input: Vec<f32> = (0..c * h * w).map(|_| next()).collect();
            let grad: Vec<f32> = (0..o * h * w).map(|_| next()).collect();
            let (x, g) = (
                Act::from_chw(&input, c, h, w, 0.0),
                Act::from_chw(&grad, o, h, w, 0.0),
            );
            let r = (k / 2) as isize;
            let mut want = vec![0.0f64; o * c * k * k];
            let mut want_bias = vec![0.0f64; o];
            for oc in 0..o {
                for y in 0..h as isize {
                    for xo in 0..w as isize {
                        let gv = f64::from(grad[(oc * h + y as usize) * w + xo as usize]);
                        want_bias[oc] += gv;
                        for ci in 0..c {
                            for ky in 0..k as isize {
                                for kx in 0..k as isize {
                                    let (yy, xx) = (y + ky - r, xo + kx - r);
                                    if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                                        continue;
                                    }
                                    let v = input[(ci * h + yy as usize) * w + xx as usize];
                                    let t = (ky * k as isize + kx) as usize;
                                    want[(oc * c + ci) * k * k + t] += gv * f64::from(v);
                                }
                            }
                        }
                    }
                }
            }
            for portable in [false, true] {
                let got = weight_grad_with(&x, &g, k, portable);
                for (what, a, b) in [
                    ("weight", &got.weight, &want),
                    ("bias", &got.bias, &want_bias),
                ] {
                    assert_eq!(a.len(), b.len(), "{what}");
                    let diff = a
                        .iter()
                        .zip(b)
                        .fold(0.0f64, |m, (a, b)| m.max((f64::from(*a) - b).abs()));
                    assert!(
                        diff < 1e-4,
                        "{what}: c {c} o {o} k {k} {h}x{w} portable {portable}: {diff}"
                    );
                }
            }
        }
    }

    /// The transposed layer gives the input's gradient: for a loss `sum(g * conv(x))`, its
    /// derivative by each input value, against the forward pass moved by a step.
    #[test]
    fn the_transposed_layer_gives_the_input_gradient() {
        let (c, o, h, w) = (3, 5, 6, 11);
        let v = |i: usize, s: f32| ((i as f32 + 1.0) * s).sin();
        for k in [1, 3] {
            let weight: Vec<f32> = (0..o * c * k * k).map(|i| v(i, 0.7)).collect();
            let layer = Conv::new(&weight, None, o, c, k);
            let input: Vec<f32> = (0..c * h * w).map(|i| v(i, 1.3)).collect();
            let grad: Vec<f32> = (0..o * h * w).map(|i| v(i, 0.29)).collect();
            let g = Act::from_chw(&grad, o, h, w, 0.0);
            let got = conv(&g, &layer.transposed(), false).to_chw();
            // The loss is linear in the input: its derivative is exact by differences.
            let loss = |x: &[f32]| -> f64 {
                let y = conv(&Act::from_chw(x, c, h, w, 0.0), &layer, false).to_chw();
                y.iter().zip(&grad).map(|(a, b)| f64::from(a * b)).sum()
            };
            let base = loss(&input);
            for i in (0..c * h * w).step_by(7) {
                let mut moved = input.clone();
                moved[i] += 1.0;
                let want = loss(&moved) - base;
                assert!(
                    (f64::from(got[i]) - want).abs() < 1e-3,
                    "k {k} input {i}: {} against {want}",
                    got[i]
                );
            }
        }
    }
}
