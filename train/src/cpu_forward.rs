//! The network's forward pass for inference on the CPU, outside burn: direct 3x3 and 1x1
//! convolutions on a layout made for them, rows in parallel.
//!
//! burn's CPU forward is a chain of single-threaded tensor ops with an allocation each (the
//! unfolded taps, the sums of the three products, the bias), and its matrix products are thin
//! (8-64 output channels against tens of thousands of pixels). Here an activation is stored row
//! by row with the channels of a row together and a zero border ([`Act`]), so one output row
//! depends on three input rows that sit next to each other, and rows run on all cores. The kernel
//! keeps eight output channels of eight neighbouring pixels in registers and adds every input
//! channel's 3x3 taps to them (one load of eight pixels, eight broadcast weights and eight
//! multiply-adds per tap), compiled
//! for AVX2 + FMA when the CPU has them (`pulp`'s V3, detected at run time; plain arrays
//! elsewhere). The result is burn's forward up to rounding (`model.rs` tests compare them);
//! training still runs through burn (autodiff).

use rayon::prelude::*;

/// Output channels per kernel block, and pixels per block.
pub(crate) const LANES: usize = 8;

/// `c` channels of `h` x `w` values with a zero border of one pixel, stored row by row with a
/// row's channels together: interior `(ch, y, x)` is `data[((y + 1) * c + ch) * (w + 2) + x + 1]`.
#[derive(Clone, Debug)]
pub(crate) struct Act {
    pub(crate) c: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) data: Vec<f32>,
}

impl Act {
    pub(crate) fn zeros(c: usize, h: usize, w: usize) -> Act {
        Act {
            c,
            h,
            w,
            data: vec![0.0; (h + 2) * c * (w + 2)],
        }
    }

    /// Floats per stored row (all channels of one row, with the border columns).
    pub(crate) fn row_len(&self) -> usize {
        self.c * (self.w + 2)
    }

    pub(crate) fn index(&self, ch: usize, y: usize, x: usize) -> usize {
        ((y + 1) * self.c + ch) * (self.w + 2) + x + 1
    }

    /// From `[C, H, W]` values plus `offset`.
    pub(crate) fn from_chw(chw: &[f32], c: usize, h: usize, w: usize, offset: f32) -> Act {
        let mut a = Act::zeros(c, h, w);
        for ch in 0..c {
            for y in 0..h {
                let i = a.index(ch, y, 0);
                let src = &chw[(ch * h + y) * w..][..w];
                for (d, s) in a.data[i..i + w].iter_mut().zip(src) {
                    *d = s + offset;
                }
            }
        }
        a
    }

    /// `[C, H, W]`, C order.
    pub(crate) fn to_chw(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.c * self.h * self.w);
        for ch in 0..self.c {
            for y in 0..self.h {
                let i = self.index(ch, y, 0);
                out.extend_from_slice(&self.data[i..i + self.w]);
            }
        }
        out
    }
}

/// A 3x3 ("same" padding) or 1x1 convolution's parameters for [`conv`]: for each input channel
/// and tap the weights of every output channel together, their count padded with zeros to a
/// multiple of [`LANES`]: `weights[(ci * k * k + tap) * o_pad + oc]`.
#[derive(Clone, Debug)]
pub(crate) struct Conv {
    pub(crate) o: usize,
    o_pad: usize,
    pub(crate) c: usize,
    pub(crate) k: usize,
    weights: Vec<f32>,
    bias: Vec<f32>,
}

impl Conv {
    /// From burn's `[O, C, K, K]` weight and `[O]` bias.
    pub(crate) fn new(weight: &[f32], bias: Option<&[f32]>, o: usize, c: usize, k: usize) -> Conv {
        let o_pad = o.div_ceil(LANES) * LANES;
        let taps = k * k;
        let mut weights = vec![0.0; c * taps * o_pad];
        for oc in 0..o {
            for ci in 0..c {
                for t in 0..taps {
                    weights[(ci * taps + t) * o_pad + oc] = weight[(oc * c + ci) * taps + t];
                }
            }
        }
        let mut b = vec![0.0; o_pad];
        if let Some(bias) = bias {
            b[..o].copy_from_slice(&bias[..o]);
        }
        Conv {
            o,
            o_pad,
            c,
            k,
            weights,
            bias: b,
        }
    }

    /// The layer whose output is the gradient of this layer's input for a gradient of its
    /// output (the "transposed convolution" for stride 1 and "same" padding): input and output
    /// channels swapped, taps mirrored, no bias.
    pub(crate) fn transposed(&self) -> Conv {
        let taps = self.k * self.k;
        // `[C][O][tap]`: the new layer's output channel is this one's input channel.
        let mut weight = vec![0.0; self.c * self.o * taps];
        for ci in 0..self.c {
            for oc in 0..self.o {
                for t in 0..taps {
                    weight[(ci * self.o + oc) * taps + t] =
                        self.weights[(ci * taps + (taps - 1 - t)) * self.o_pad + oc];
                }
            }
        }
        Conv::new(&weight, None, self.c, self.o, self.k)
    }
}

/// `layer` applied to `x` (then ReLU if `relu`), rows in parallel.
pub(crate) fn conv(x: &Act, layer: &Conv, relu: bool) -> Act {
    conv_with(x, layer, relu, false, 1)
}

/// [`conv`] at every `row_stride`-th row only (rows 0, s, 2s, ...; every column): a strided
/// convolution's rows, without computing the rows it skips.
pub(crate) fn conv_rows(x: &Act, layer: &Conv, relu: bool, row_stride: usize) -> Act {
    conv_with(x, layer, relu, false, row_stride)
}

/// [`conv`] at every `row_stride`-th row, on plain arrays even where the CPU has V3 when
/// `portable`.
fn conv_with(x: &Act, layer: &Conv, relu: bool, portable: bool, row_stride: usize) -> Act {
    assert_eq!(x.c, layer.c, "input channels");
    let mut out = Act::zeros(layer.o, x.h.div_ceil(row_stride), x.w);
    let row = out.row_len();
    out.data[row..row * (out.h + 1)]
        .par_chunks_mut(row)
        .enumerate()
        .for_each(|(yo, dst)| {
            let y = yo * row_stride;
            #[cfg(target_arch = "x86_64")]
            if let Some(simd) = pulp::x86::V3::try_new().filter(|_| !portable) {
                simd.vectorize(RowV3 {
                    simd,
                    x,
                    layer,
                    y,
                    dst,
                    relu,
                });
                return;
            }
            match layer.k {
                3 => conv_row::<_, 3>(Portable, x, layer, y, dst, relu),
                _ => conv_row::<_, 1>(Portable, x, layer, y, dst, relu),
            }
        });
    out
}

/// Eight lanes of f32 and the operations [`conv_row`] needs.
pub(crate) trait Lanes: Copy {
    type V: Copy;
    fn splat(self, v: f32) -> Self::V;
    fn load(self, s: &[f32; LANES]) -> Self::V;
    /// `a * b + c`.
    fn madd(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn store(self, v: Self::V) -> [f32; LANES];
}

/// Plain arrays: what the compiler makes of them for the build's target (no fused multiply-add,
/// which would be a library call without the CPU feature).
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Lanes for Portable {
    type V = [f32; LANES];
    #[inline(always)]
    fn splat(self, v: f32) -> Self::V {
        [v; LANES]
    }
    #[inline(always)]
    fn load(self, s: &[f32; LANES]) -> Self::V {
        *s
    }
    #[inline(always)]
    fn madd(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        std::array::from_fn(|l| a[l] * b[l] + c[l])
    }
    #[inline(always)]
    fn store(self, v: Self::V) -> [f32; LANES] {
        v
    }
}

/// AVX2 + FMA (x86-64-v3), detected at run time.
#[cfg(target_arch = "x86_64")]
impl Lanes for pulp::x86::V3 {
    type V = pulp::f32x8;
    #[inline(always)]
    fn splat(self, v: f32) -> Self::V {
        self.splat_f32x8(v)
    }
    #[inline(always)]
    fn load(self, s: &[f32; LANES]) -> Self::V {
        pulp::cast(*s)
    }
    #[inline(always)]
    fn madd(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        self.mul_add_f32x8(a, b, c)
    }
    #[inline(always)]
    fn store(self, v: Self::V) -> [f32; LANES] {
        pulp::cast(v)
    }
}

/// One output row of [`conv`] for `pulp`'s `vectorize`, which runs `call` (and everything it
/// inlines) compiled with the CPU features of V3.
#[cfg(target_arch = "x86_64")]
struct RowV3<'a> {
    simd: pulp::x86::V3,
    x: &'a Act,
    layer: &'a Conv,
    y: usize,
    dst: &'a mut [f32],
    relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl pulp::NullaryFnOnce for RowV3<'_> {
    type Output = ();

    #[inline(always)]
    fn call(self) {
        let Self {
            simd,
            x,
            layer,
            y,
            dst,
            relu,
        } = self;
        match layer.k {
            3 => conv_row::<_, 3>(simd, x, layer, y, dst, relu),
            _ => conv_row::<_, 1>(simd, x, layer, y, dst, relu),
        }
    }
}

/// Output row `y` of [`conv`] into `dst` (that row's channels, border columns included), for a
/// `K` x `K` layer: blocks of 8 pixels x 8 output channels, and one pixel at a time on rows
/// narrower than 8. A row's last block overlaps the one before it (the same values written
/// twice). (16 pixels x 4 channels, 6 loads per 8 multiply-adds instead of 9, took as long in
/// `perf record` of `relockit features` at 512x512; 24 x 4 ran out of registers.)
#[inline(always)]
fn conv_row<L: Lanes, const K: usize>(
    lanes: L,
    x: &Act,
    l: &Conv,
    y: usize,
    dst: &mut [f32],
    relu: bool,
) {
    let w = x.w;
    if w < LANES {
        conv_row_narrow::<K>(x, l, y, dst, relu);
        return;
    }
    let mut x0 = 0;
    while x0 < w {
        block::<L, K, 1, 8>(lanes, x, l, y, dst, relu, x0.min(w - LANES));
        x0 += LANES;
    }
}

/// Pixels `xs..xs + P * 8` of output row `y`, every output channel in blocks of `OB`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn block<L: Lanes, const K: usize, const P: usize, const OB: usize>(
    lanes: L,
    x: &Act,
    l: &Conv,
    y: usize,
    dst: &mut [f32],
    relu: bool,
    xs: usize,
) {
    let (c, wp, r) = (x.c, x.w + 2, K / 2);
    let row_in = x.row_len();
    let span = P * LANES + K - 1;
    for ob in (0..l.o).step_by(OB) {
        let bias = l.bias[ob..]
            .first_chunk::<OB>()
            .expect("bias padded to blocks");
        let mut acc: [[L::V; P]; OB] = std::array::from_fn(|j| [lanes.splat(bias[j]); P]);
        for ci in 0..c {
            for ky in 0..K {
                let base = (y + ky + 1 - r) * row_in + ci * wp + xs + 1 - r;
                let row = &x.data[base..base + span];
                for kx in 0..K {
                    let v: [L::V; P] = std::array::from_fn(|p| {
                        lanes.load(
                            row[kx + p * LANES..]
                                .first_chunk::<LANES>()
                                .expect("within the row"),
                        )
                    });
                    let t = (ci * K * K + ky * K + kx) * l.o_pad + ob;
                    let wt = l.weights[t..]
                        .first_chunk::<OB>()
                        .expect("weights padded to blocks");
                    for (a, &wj) in acc.iter_mut().zip(wt) {
                        let wj = lanes.splat(wj);
                        for (ap, &vp) in a.iter_mut().zip(&v) {
                            *ap = lanes.madd(vp, wj, *ap);
                        }
                    }
                }
            }
        }
        for (j, a) in acc.iter().enumerate().take(l.o - ob) {
            for (p, &ap) in a.iter().enumerate() {
                let d = &mut dst[(ob + j) * wp + xs + 1 + p * LANES..][..LANES];
                for (dl, al) in d.iter_mut().zip(lanes.store(ap)) {
                    *dl = if relu { al.max(0.0) } else { al };
                }
            }
        }
    }
}

/// [`conv_row`] on a row narrower than [`LANES`], one pixel at a time.
fn conv_row_narrow<const K: usize>(x: &Act, l: &Conv, y: usize, dst: &mut [f32], relu: bool) {
    let (c, wp, r) = (x.c, x.w + 2, K / 2);
    let row_in = x.row_len();
    for xo in 0..x.w {
        for oc in 0..l.o {
            let mut s = l.bias[oc];
            for ci in 0..c {
                for ky in 0..K {
                    let base = (y + ky + 1 - r) * row_in + ci * wp + xo + 1 - r;
                    for kx in 0..K {
                        s += x.data[base + kx]
                            * l.weights[(ci * K * K + ky * K + kx) * l.o_pad + oc];
                    }
                }
            }
            dst[oc * wp + xo + 1] = if relu { s.max(0.0) } else { s };
        }
    }
}

/// 2x2 max pooling with stride 2.
pub(crate) fn max_pool(x: &Act) -> Act {
    let (h, w) = (x.h / 2, x.w / 2);
    let mut out = Act::zeros(x.c, h, w);
    for ch in 0..x.c {
        for y in 0..h {
            for xo in 0..w {
                let (a, b) = (x.index(ch, 2 * y, 2 * xo), x.index(ch, 2 * y + 1, 2 * xo));
                let i = out.index(ch, y, xo);
                out.data[i] = x.data[a]
                    .max(x.data[a + 1])
                    .max(x.data[b])
                    .max(x.data[b + 1]);
            }
        }
    }
    out
}

/// Nearest-neighbour 2x upsampling of `coarse`, its channels followed by `skip`'s.
pub(crate) fn up_cat(coarse: &Act, skip: &Act) -> Act {
    let (h, w) = (skip.h, skip.w);
    let mut out = Act::zeros(coarse.c + skip.c, h, w);
    for y in 0..h {
        for ch in 0..coarse.c {
            let i = out.index(ch, y, 0);
            let s = coarse.index(ch, y / 2, 0);
            for xo in 0..w {
                out.data[i + xo] = coarse.data[s + xo / 2];
            }
        }
        for ch in 0..skip.c {
            let i = out.index(coarse.c + ch, y, 0);
            let s = skip.index(ch, y, 0);
            out.data[i..i + w].copy_from_slice(&skip.data[s..s + w]);
        }
    }
    out
}

/// The U-Net of `model.rs` as [`Conv`]s: `encoder[l]` and `decoder[l]` two 3x3 layers each,
/// `heads[l]` 1x1.
#[derive(Clone, Debug)]
pub(crate) struct CpuNet {
    pub(crate) encoder: Vec<[Conv; 2]>,
    pub(crate) decoder: Vec<[Conv; 2]>,
    pub(crate) heads: Vec<Conv>,
}

impl CpuNet {
    /// The pyramid of one `[C, H, W]` image (values in [0, 1]), fine to coarse: `(channels, width,
    /// height, [D, H_l, W_l] values)` per level.
    pub(crate) fn forward(
        &self,
        chw: &[f32],
        c: usize,
        h: usize,
        w: usize,
    ) -> Vec<(usize, usize, usize, Vec<f32>)> {
        let levels = self.encoder.len();
        let block = |x: &Act, [a, b]: &[Conv; 2]| conv(&conv(x, a, true), b, true);
        let mut skips: Vec<Act> = Vec::with_capacity(levels);
        let input = Act::from_chw(chw, c, h, w, -0.5);
        for (l, layers) in self.encoder.iter().enumerate() {
            let x = match skips.last() {
                Some(prev) if l > 0 => block(&max_pool(prev), layers),
                _ => block(&input, layers),
            };
            skips.push(x);
        }
        let level = |a: &Act| (a.c, a.w, a.h, a.to_chw());
        let Some(mut x) = skips.pop() else {
            return Vec::new();
        };
        let mut out = vec![level(&conv(&x, &self.heads[levels - 1], false))];
        for l in (0..levels - 1).rev() {
            x = block(&up_cat(&x, &skips[l]), &self.decoder[l]);
            out.push(level(&conv(&x, &self.heads[l], false)));
        }
        out.reverse();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both kernels (V3 where the CPU has it, and plain arrays) against a direct sum, for 3x3 and
    /// 1x1 layers, output channels that do not fill a block, rows narrower than a block, rows
    /// of both block shapes.
    #[test]
    fn convolutions_match_a_direct_sum() {
        let mut seed = 7u32;
        let mut next = || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        for (c, o, k, h, w) in [
            (3, 11, 3, 5, 13),
            (4, 8, 1, 3, 9),
            (2, 3, 3, 4, 5),
            (5, 6, 3, 3, 37),
            (3, 9, 1, 2, 16),
        ] {
            let input: Vec<f32> = (0..c * h * w).map(|_| next()).collect();
            let weight: Vec<f32> = (0..o * c * k * k).map(|_| next()).collect();
            let bias: Vec<f32> = (0..o).map(|_| next()).collect();
            let layer = Conv::new(&weight, Some(&bias), o, c, k);
            let x = Act::from_chw(&input, c, h, w, 0.0);
            let r = (k / 2) as isize;
            let mut want = vec![0.0f32; o * h * w];
            for oc in 0..o {
                for y in 0..h as isize {
                    for xo in 0..w as isize {
                        let mut s = bias[oc];
                        for ci in 0..c {
                            for ky in 0..k as isize {
                                for kx in 0..k as isize {
                                    let (yy, xx) = (y + ky - r, xo + kx - r);
                                    if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                                        continue;
                                    }
                                    let v = input[(ci * h + yy as usize) * w + xx as usize];
                                    let t = (ky * k as isize + kx) as usize;
                                    s += v * weight[(oc * c + ci) * k * k + t];
                                }
                            }
                        }
                        want[(oc * h + y as usize) * w + xo as usize] = s.max(0.0);
                    }
                }
            }
            for portable in [false, true] {
                let got = conv_with(&x, &layer, true, portable, 1).to_chw();
                let diff = got
                    .iter()
                    .zip(&want)
                    .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    diff < 1e-5,
                    "c {c} o {o} k {k} {h}x{w} portable {portable}: {diff}"
                );
                // Every second row only: those rows of the full result.
                let got = conv_with(&x, &layer, true, portable, 2).to_chw();
                let hs = h.div_ceil(2);
                assert_eq!(got.len(), o * hs * w);
                for oc in 0..o {
                    for yo in 0..hs {
                        let g = &got[(oc * hs + yo) * w..][..w];
                        let f = &want[(oc * h + 2 * yo) * w..][..w];
                        let d = g
                            .iter()
                            .zip(f)
                            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
                        assert!(d < 1e-5, "rows: c {c} o {o} k {k} {h}x{w}: {d}");
                    }
                }
            }
        }
    }
}
