//! A direct convolution of any kernel size, stride and padding with the output channels in the
//! vector lanes, as a tract op: PilotNet's 5×5 stride-2 and 3×3 layers, derain_net's 4×4 stride-2
//! encoder and its code layer.
//!
//! tract 0.23 computes these as an im2col matrix product whose rows are the output channels
//! (24-64 here: one or two of its tiles, 36 fits none) and whose depth is `C_in · k²`: on the 2-core
//! Zen 4 PilotNet's layers ran at 29-53 GFLOP/s and PilotNet took 3.3× onnxruntime's time. Here one
//! output row is computed in blocks of up to [`COLUMNS`] pixels × sixteen output channels (two
//! 8-lane vectors per pixel, twelve accumulators in registers): for every input channel, kernel row
//! and kernel column, two weight vectors and one broadcast per pixel feed two multiply-adds per
//! pixel (an odd block of eight channels alone: one weight vector, twelve pixels, as PilotNet's
//! 24-channel layer has). Output channels are padded to a multiple of eight with zero weights
//! (never written out); a last block that would be half zeros or more (PilotNet's 36 channels:
//! four blocks and four channels) runs with the pixels in the lanes instead (`pixel_tail.rs`).
//! With AVX-512 (`vector.rs`) the vectors have sixteen lanes and a pair of blocks is twelve
//! pixels wide (24 of its 32 registers), the channels padded to sixteens.
//! Exact fp32 apart from the order of the sums.
//!
//! It replaces a `Conv` where it fits ([`eligible`]): f32, NCHW, one group, OIHW kernel, no
//! dilation, batch 1, a kernel larger than one pixel (1×1 convolutions are matrix products, tract's
//! own strength), and a CPU with AVX2 and FMA.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::direct_conv::{
    host_has_avx2_fma, plain_conv, replace_with_direct_ops, Activation, ConstantWeights,
    DirectLoop, DirectOp,
};
#[cfg(target_arch = "x86_64")]
use crate::vector::{host_runs_avx512, Avx2, Avx2Pair, Avx512, F32Vector};

mod pixel_tail;

thread_local! {
    /// [`pixel_tail::split`]'s input, kept between frames so that a call does not allocate and
    /// zero it again (300 KB for PilotNet's 36-channel layer).
    static SPLIT_INPUT: std::cell::Cell<Vec<f32>> = const { std::cell::Cell::new(Vec::new()) };
}

/// Output pixels per register block of two 8-lane channel blocks: `6 × 2` accumulators, two
/// weight vectors, one broadcast (of AVX2's sixteen registers); the narrowest remainder block
/// below the wide ones.
const COLUMNS: usize = 6;
/// Output pixels per register block of one channel block, and of two 16-lane ones (`12 × 2`
/// accumulators of AVX-512's thirty-two registers): the widest block.
const SINGLE_COLUMNS: usize = 12;
/// The most lanes a vector has ([`crate::vector::Avx512`]).
const MAX_LANES: usize = 16;

/// Input `[1, c_in, h, w]`, kernel `[oc, c_in, kh, kw]`, stride `stride` both ways, padding
/// `[top, left, bottom, right]`; output `[1, oc, h_out, w_out]`; `lanes` output channels per
/// vector (8 for AVX2, 16 for AVX-512: [`crate::VectorWidth`]), which the weights are laid out
/// for.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub struct LaneConvShape {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub oc: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: [usize; 4],
    pub lanes: usize,
}

impl LaneConvShape {
    fn padded_h(&self) -> usize {
        self.h + self.pad[0] + self.pad[2]
    }

    fn padded_w(&self) -> usize {
        self.w + self.pad[1] + self.pad[3]
    }

    pub fn h_out(&self) -> usize {
        (self.padded_h() - self.kh) / self.stride + 1
    }

    pub fn w_out(&self) -> usize {
        (self.padded_w() - self.kw) / self.stride + 1
    }

    /// Output channel blocks of `lanes` (the last one padded with zero weights).
    fn blocks(&self) -> usize {
        self.oc.div_ceil(self.lanes)
    }

    fn supported(&self) -> bool {
        matches!(self.lanes, 8 | 16)
            && self.c_in > 0
            && self.oc > 0
            && self.stride > 0
            && self.kh > 0
            && self.kw > 0
            && self.kh * self.kw > 1
            && self.padded_h() >= self.kh
            && self.padded_w() >= self.kw
            && self.pad.iter().all(|&p| p < self.kh.max(self.kw))
    }
}

/// The direct convolution, its constant weights laid out once, at plan time: the kernel as
/// `[oc / lanes][c_in][kh][kw][lanes]` (zeros past the last output channel), and the bias padded
/// the same way.
pub type LaneConv = DirectOp<LaneConvShape>;

impl LaneConv {
    /// The op for `shape` from an OIHW `kernel` and a `bias` of `oc` values, one value, or none.
    pub fn new(shape: LaneConvShape, kernel: &Tensor, bias: &Tensor) -> TractResult<Self> {
        ensure!(shape.supported(), "unsupported shape {shape:?}");
        let kernel_len = shape.oc * shape.c_in * shape.kh * shape.kw;
        let constants = ConstantWeights::new(kernel, bias, kernel_len, shape.oc, |kernel| {
            layout(&shape, kernel)
        })?
        .with_bias_padded_to(shape.blocks() * shape.lanes)?;
        Ok(LaneConv { shape, constants })
    }
}

impl DirectLoop for LaneConvShape {
    const NAME: &'static str = "LaneConv";

    fn describe(&self) -> String {
        let s = self;
        let tail = match pixel_tail::channels(s) {
            0 => String::new(),
            r => format!(", the last {r} channels in pixel lanes"),
        };
        format!(
            "{}×{}×{} → {}×{}×{} ({}×{}, stride {}, pad {:?}, {} lanes{tail})",
            s.c_in,
            s.h,
            s.w,
            s.oc,
            s.h_out(),
            s.w_out(),
            s.kh,
            s.kw,
            s.stride,
            s.pad,
            s.lanes
        )
    }

    fn input_lens(&self) -> TVec<usize> {
        tvec![self.c_in * self.h * self.w]
    }

    fn output_shape(&self) -> [usize; 4] {
        [1, self.oc, self.h_out(), self.w_out()]
    }

    fn run(&self, xs: &[&[f32]], weights: &[f32], bias: &[f32], act: Activation, out: &mut [f32]) {
        run(self, xs[0], weights, bias, act, out)
    }
}

/// The shape a tract `Conv` node would hand this op with `lanes` output channels per vector, or
/// None where it does not fit exactly.
pub(crate) fn eligible(
    model: &TypedModel,
    node: &TypedNode,
    lanes: usize,
) -> Option<LaneConvShape> {
    let (conv, [c_in, h, w]) = plain_conv(model, node)?;
    let spec = &conv.pool_spec;
    let &[kh, kw] = spec.kernel_shape.as_slice() else {
        return None;
    };
    let strides = spec.strides();
    let &[stride, stride_w] = strides.as_ref() else {
        return None;
    };
    if stride != stride_w {
        return None;
    }
    let padding = spec.computed_padding(&[h, w]);
    let [rows, cols] = padding.as_slice() else {
        return None;
    };
    let shape = LaneConvShape {
        c_in,
        h,
        w,
        oc: conv.output_channels(),
        kh,
        kw,
        stride,
        pad: [
            rows.pad_before,
            cols.pad_before,
            rows.pad_after,
            cols.pad_after,
        ],
        lanes,
    };
    if !shape.supported() {
        return None;
    }
    let output = model.outlet_fact(OutletId::new(node.id, 0)).ok()?;
    let fits = output.shape.as_concrete() == Some(&[1, shape.oc, shape.h_out(), shape.w_out()][..])
        && rows.convoluted == shape.h_out()
        && cols.convoluted == shape.w_out()
        && host_has_avx2_fma();
    fits.then_some(shape)
}

/// Replaces every eligible `Conv` of a decluttered `model` whose kernel and bias are constants by
/// [`LaneConv`] with `lanes` output channels per vector; returns how many were replaced.
pub(crate) fn use_lane_convs(model: &mut TypedModel, lanes: usize) -> TractResult<usize> {
    let eligible = |model: &TypedModel, node: &TypedNode| eligible(model, node, lanes);
    replace_with_direct_ops(model, eligible, LaneConv::new)
}

/// The OIHW kernel `[oc][c_in][ky][kx]` as `[oc / lanes][c_in][ky][kx][lanes]`, zeros past `oc`.
fn layout(s: &LaneConvShape, kernel: &[f32]) -> Vec<f32> {
    let lanes = s.lanes;
    let mut out = Vec::with_capacity(s.blocks() * lanes * s.c_in * s.kh * s.kw);
    for ob in 0..s.blocks() {
        for c in 0..s.c_in {
            for ky in 0..s.kh {
                for kx in 0..s.kw {
                    for o in ob * lanes..(ob + 1) * lanes {
                        out.push(if o < s.oc {
                            kernel[((o * s.c_in + c) * s.kh + ky) * s.kw + kx]
                        } else {
                            0.0
                        });
                    }
                }
            }
        }
    }
    out
}

/// The input with its padding made zeros: `[c_in][padded_h][padded_w]`.
fn padded(s: &LaneConvShape, x: &[f32]) -> Vec<f32> {
    let (hp, wp) = (s.padded_h(), s.padded_w());
    let mut out = vec![0.0f32; s.c_in * hp * wp];
    for c in 0..s.c_in {
        for y in 0..s.h {
            let dst = &mut out[(c * hp + y + s.pad[0]) * wp + s.pad[1]..][..s.w];
            dst.copy_from_slice(&x[(c * s.h + y) * s.w..][..s.w]);
        }
    }
    out
}

/// `x` `[c_in, h, w]` into `out` `[oc, h_out, w_out]`, with the weights of [`layout`] and `bias`
/// padded the same way (`[oc]` zero-extended to whole blocks of `lanes`), each value written
/// through `act`.
fn run(
    s: &LaneConvShape,
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    assert!(s.supported(), "unsupported shape {s:?}");
    assert_eq!(x.len(), s.c_in * s.h * s.w);
    assert_eq!(weights.len(), s.blocks() * s.lanes * s.c_in * s.kh * s.kw);
    assert_eq!(bias.len(), s.blocks() * s.lanes);
    assert_eq!(out.len(), s.oc * s.h_out() * s.w_out());
    // PilotNet's layers have no padding: they read the input in place.
    let padded = if s.pad == [0; 4] {
        std::borrow::Cow::Borrowed(x)
    } else {
        std::borrow::Cow::Owned(padded(s, x))
    };
    #[cfg(target_arch = "x86_64")]
    {
        if host_has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (and AVX-512 where that loop runs); the sizes are
            // checked above.
            unsafe {
                match s.lanes {
                    16 if host_runs_avx512() => {
                        accumulate_avx512(s, &padded, weights, bias, act, out)
                    }
                    16 => accumulate_avx2_pair(s, &padded, weights, bias, act, out),
                    _ => accumulate_avx2_fma(s, &padded, weights, bias, act, out),
                }
            }
            return;
        }
    }
    accumulate_portable(s, &padded, weights, bias, act, out);
}

/// The loop in plain Rust (the tests' second opinion; the op runs a vector loop).
fn accumulate_portable(
    s: &LaneConvShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    let (hp, wp) = (s.padded_h(), s.padded_w());
    let (ho, wo) = (s.h_out(), s.w_out());
    let taps = s.c_in * s.kh * s.kw;
    let lanes = s.lanes;
    for o in 0..s.oc {
        let (ob, l) = (o / lanes, o % lanes);
        let w = &weights[ob * taps * lanes..][..taps * lanes];
        for oy in 0..ho {
            for ox in 0..wo {
                let mut sum = bias[o];
                for c in 0..s.c_in {
                    for ky in 0..s.kh {
                        let row = &padded[(c * hp + oy * s.stride + ky) * wp + ox * s.stride..];
                        for kx in 0..s.kw {
                            sum += row[kx] * w[((c * s.kh + ky) * s.kw + kx) * lanes + l];
                        }
                    }
                }
                out[(o * ho + oy) * wo + ox] = act.apply(sum);
            }
        }
    }
}

/// The loop with AVX2 + FMA, eight lanes: pairs of channel blocks [`COLUMNS`] pixels wide.
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.lanes` be 8, and the slices the sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_fma(
    s: &LaneConvShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx2, COLUMNS>(s, padded, weights, bias, act, out)
}

/// The loop with AVX-512, sixteen lanes: pairs of channel blocks [`SINGLE_COLUMNS`] pixels wide.
///
/// # Safety
/// The CPU must have AVX-512F, AVX2 and FMA, `s.lanes` be 16, and the slices the sizes [`run`]
/// checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn accumulate_avx512(
    s: &LaneConvShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx512, SINGLE_COLUMNS>(s, padded, weights, bias, act, out)
}

/// The AVX-512 loop's blocking on two 256-bit registers per vector (a sixteen-lane layout on a
/// CPU without AVX-512; the tests run it there in place of [`accumulate_avx512`]).
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.lanes` be 16, and the slices the sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_pair(
    s: &LaneConvShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx2Pair, SINGLE_COLUMNS>(s, padded, weights, bias, act, out)
}

/// The vector loop: output channel blocks in pairs (the first one alone where their count is
/// odd), each output row in register blocks of `PAIR` pixels (of [`SINGLE_COLUMNS`] for a block
/// alone), the remainder in narrower blocks.
///
/// # Safety
/// The CPU must have `V`'s features, `s.lanes == V::LANES`, and the slices the sizes [`run`]
/// checks (`bias` padded to the blocks).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn accumulate<V: F32Vector, const PAIR: usize>(
    s: &LaneConvShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    debug_assert_eq!(s.lanes, V::LANES);
    // A last block that would be half zeros or more goes to the pixel-lane loop.
    let tail = pixel_tail::channels(s);
    let blocks = (s.oc - tail).div_ceil(s.lanes);
    let mut ob = 0;
    while ob < blocks {
        // Pairs of channel blocks `PAIR` pixels wide, an odd block alone twelve wide. Three blocks
        // four pixels wide (what 24 and 40 lanes used before) took 20-35% longer on PilotNet's
        // first two layers (Zen 4 node profile: 0.36 → 0.27 ms and 0.74 → 0.63 ms this way).
        let group = if (blocks - ob) % 2 == 1 { 1 } else { 2 };
        for oy in 0..s.h_out() {
            let at = Row {
                s,
                padded: padded.as_ptr(),
                weights: weights.as_ptr(),
                bias,
                floor: act.floor(),
                ob,
                oy,
            };
            if group == 1 {
                row::<V, 1, SINGLE_COLUMNS>(&at, out);
            } else {
                row::<V, 2, PAIR>(&at, out);
            }
        }
        ob += group;
    }
    if tail > 0 {
        // Taken out of the thread's cell (not used in a closure, which would leave the vector
        // loop compiled without the CPU features).
        let mut split = SPLIT_INPUT.take();
        pixel_tail::split::<V>(s, padded, &mut split);
        pixel_tail::rows::<V>(s, &split, weights, bias, act.floor(), out);
        SPLIT_INPUT.set(split);
    }
}

/// One output row of `B` channel blocks: register blocks of `P` pixels, then the remainder.
///
/// # Safety
/// As [`block`] for every block; `P <= SINGLE_COLUMNS`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn row<V: F32Vector, const B: usize, const P: usize>(at: &Row, out: &mut [f32]) {
    let wo = at.s.w_out();
    let (full, rest) = (wo / P, wo % P);
    for x0 in (0..full).map(|b| b * P) {
        block::<V, P, B>(at, x0, out);
    }
    let (mut x0, mut rest) = (full * P, rest);
    if rest >= COLUMNS {
        block::<V, COLUMNS, B>(at, x0, out);
        x0 += COLUMNS;
        rest -= COLUMNS;
    }
    match rest {
        1 => block::<V, 1, B>(at, x0, out),
        2 => block::<V, 2, B>(at, x0, out),
        3 => block::<V, 3, B>(at, x0, out),
        4 => block::<V, 4, B>(at, x0, out),
        5 => block::<V, 5, B>(at, x0, out),
        _ => {}
    }
}

/// What every register block of one (output channel block, output row) shares.
#[cfg(target_arch = "x86_64")]
struct Row<'a> {
    s: &'a LaneConvShape,
    padded: *const f32,
    weights: *const f32,
    /// Padded to the blocks.
    bias: &'a [f32],
    /// What every value is raised to as it is written ([`Activation::floor`]).
    floor: f32,
    /// The first of this row's `B` output channel blocks.
    ob: usize,
    oy: usize,
}

/// Output pixels `x0 .. x0 + P` of row `at.oy`, output channel blocks `at.ob .. at.ob + B`:
/// `P · B` accumulators over every input channel and kernel tap, then written out channel by
/// channel (the channels past `oc` dropped).
///
/// # Safety
/// As [`accumulate`], `x0 + P <= w_out`, `at.ob + B <= blocks` and `P <= SINGLE_COLUMNS`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn block<V: F32Vector, const P: usize, const B: usize>(
    at: &Row,
    x0: usize,
    out: &mut [f32],
) {
    let s = at.s;
    let lanes = V::LANES;
    let (hp, wp) = (s.padded_h(), s.padded_w());
    let (ho, wo) = (s.h_out(), s.w_out());
    let taps = s.c_in * s.kh * s.kw;
    let mut acc = [[V::zero(); B]; P];
    for b in 0..B {
        let bias = V::load(at.bias.as_ptr().add((at.ob + b) * lanes));
        for k in 0..P {
            acc[k][b] = bias;
        }
    }
    let weights: [*const f32; B] =
        std::array::from_fn(|b| at.weights.add((at.ob + b) * taps * lanes));
    let mut tap = 0;
    for c in 0..s.c_in {
        for ky in 0..s.kh {
            // SAFETY: oy · stride + ky < padded_h, and the last pixel's window ends inside the
            // padded row: (x0 + P - 1) · stride + kw <= padded_w.
            let row = at
                .padded
                .add((c * hp + at.oy * s.stride + ky) * wp + x0 * s.stride);
            for kx in 0..s.kw {
                let w: [V; B] = std::array::from_fn(|b| V::load(weights[b].add(tap * lanes)));
                for k in 0..P {
                    let v = V::broadcast(row.add(k * s.stride + kx));
                    for b in 0..B {
                        acc[k][b] = acc[k][b].mul_add(v, w[b]);
                    }
                }
                tap += 1;
            }
        }
    }
    // Lanes are output channels: through a small buffer into the channels' rows (NCHW).
    let floor = V::splat(at.floor);
    let mut pixels = [0.0f32; MAX_LANES * SINGLE_COLUMNS];
    for b in 0..B {
        for k in 0..P {
            acc[k][b]
                .at_least(floor)
                .store(pixels.as_mut_ptr().add(k * lanes));
        }
        for l in 0..lanes {
            let o = (at.ob + b) * lanes + l;
            if o >= s.oc {
                break;
            }
            let dst = &mut out[(o * ho + at.oy) * wo + x0..][..P];
            for (k, value) in dst.iter_mut().enumerate() {
                *value = pixels[k * lanes + l];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values as values};

    /// The convolution by its definition, in f64, padding read as zeros.
    fn reference(s: &LaneConvShape, x: &[f32], kernel: &[f32], bias: &[f32]) -> Vec<f32> {
        let (ho, wo) = (s.h_out(), s.w_out());
        let mut out = vec![0.0f32; s.oc * ho * wo];
        for o in 0..s.oc {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut sum = bias[o] as f64;
                    for c in 0..s.c_in {
                        for ky in 0..s.kh {
                            for kx in 0..s.kw {
                                let iy = (oy * s.stride + ky) as isize - s.pad[0] as isize;
                                let ix = (ox * s.stride + kx) as isize - s.pad[1] as isize;
                                if iy < 0 || ix < 0 || iy >= s.h as isize || ix >= s.w as isize {
                                    continue;
                                }
                                sum += x[(c * s.h + iy as usize) * s.w + ix as usize] as f64
                                    * kernel[((o * s.c_in + c) * s.kh + ky) * s.kw + kx] as f64;
                            }
                        }
                    }
                    out[(o * ho + oy) * wo + ox] = sum as f32;
                }
            }
        }
        out
    }

    #[test]
    fn both_loops_match_the_definition() {
        let shape = |c_in, h, w, oc, k, stride, pad| LaneConvShape {
            c_in,
            h,
            w,
            oc,
            kh: k,
            kw: k,
            stride,
            pad,
            lanes: 8,
        };
        for s in [
            // PilotNet's first two layers, shrunk: 5×5 stride 2, no padding, 36 channels
            shape(3, 13, 29, 24, 5, 2, [0; 4]),
            // derain_net's encoder, shrunk: 4×4 stride 2, one pixel of padding
            shape(3, 16, 34, 16, 4, 2, [1; 4]),
            shape(16, 8, 10, 32, 4, 2, [1; 4]),
            shape(4, 11, 17, 36, 5, 2, [0; 4]),
            // 3×3 stride 1, an odd block count, every remainder width
            shape(5, 6, 9, 8, 3, 1, [0; 4]),
            shape(2, 5, 7, 20, 3, 1, [1; 4]),
            shape(2, 4, 8, 24, 3, 1, [0; 4]),
            // derain_net's last encoder layer and its code layer
            shape(6, 8, 8, 16, 4, 2, [1; 4]),
            shape(7, 4, 4, 10, 4, 1, [0; 4]),
            // uneven padding (SAME-style), a non-square kernel
            LaneConvShape {
                kh: 2,
                kw: 3,
                pad: [0, 1, 1, 1],
                ..shape(3, 5, 6, 9, 2, 1, [0; 4])
            },
        ]
        .into_iter()
        // one block and three (the block alone, then a pair): every output width 1..=25
        .chain((3..=27).flat_map(|w| {
            [
                shape(2, 3, w, 8, 3, 1, [0; 4]),
                shape(2, 3, w, 20, 3, 1, [0; 4]),
            ]
        }))
        // the last channels in pixel lanes: 1-4 of them past whole blocks of eight (1-12 past
        // sixteen: several passes of four), strides 1-3, padding, 1 to 5 pixel vectors per row
        .chain(
            [1, 2, 3, 4, 12, 13, 16 + 4, 16 + 7]
                .into_iter()
                .flat_map(|oc| {
                    [
                        shape(3, 7, 61, oc, 5, 2, [0; 4]),
                        shape(2, 5, 23, oc, 3, 1, [1; 4]),
                        shape(2, 6, 40, oc, 4, 3, [1, 2, 0, 1]),
                        shape(2, 3, 84, oc + 32, 3, 1, [0; 4]),
                        // a column past the last window: one more even value than the phase row holds
                        shape(2, 5, 19, oc, 4, 2, [0; 4]),
                    ]
                }),
        )
        // every shape in both layouts: eight lanes (AVX2) and sixteen (AVX-512, or its stand-in
        // of two AVX2 registers per vector on a CPU without it)
        .flat_map(|s| [s, LaneConvShape { lanes: 16, ..s }])
        {
            assert!(s.supported(), "{s:?}");
            let x = values(s.c_in * s.h * s.w, 1);
            let kernel = values(s.oc * s.c_in * s.kh * s.kw, 2);
            let bias = values(s.oc, 3);
            let weights = layout(&s, &kernel);
            let mut lane_bias = bias.clone();
            lane_bias.resize(s.blocks() * s.lanes, 0.0);
            for act in [Activation::Identity, Activation::Relu] {
                let mut want = reference(&s, &x, &kernel, &bias);
                want.iter_mut().for_each(|v| *v = act.apply(*v));
                let mut fast = vec![f32::NAN; want.len()];
                run(&s, &x, &weights, &lane_bias, act, &mut fast);
                let mut portable = vec![f32::NAN; want.len()];
                accumulate_portable(
                    &s,
                    &padded(&s, &x),
                    &weights,
                    &lane_bias,
                    act,
                    &mut portable,
                );
                for (name, got) in [("dispatched", &fast), ("portable", &portable)] {
                    let worst = max_abs_difference(got, &want);
                    assert!(
                        worst <= 1e-5,
                        "{name} {act:?} {s:?}: max abs difference {worst}"
                    );
                }
            }
        }
    }

    #[test]
    fn half_empty_last_blocks_go_to_pixel_lanes() {
        let pilotnet = |c_in, h, w, oc, lanes| LaneConvShape {
            c_in,
            h,
            w,
            oc,
            kh: 5,
            kw: 5,
            stride: 2,
            pad: [0; 4],
            lanes,
        };
        // 36 channels: four blocks of eight (two of sixteen) and four channels in pixel lanes
        assert_eq!(pixel_tail::channels(&pilotnet(24, 31, 98, 36, 8)), 4);
        assert_eq!(pixel_tail::channels(&pilotnet(24, 31, 98, 36, 16)), 4);
        // 24 channels: three whole blocks of eight; one of sixteen and eight left
        assert_eq!(pixel_tail::channels(&pilotnet(3, 66, 200, 24, 8)), 0);
        assert_eq!(pixel_tail::channels(&pilotnet(3, 66, 200, 24, 16)), 8);
        // a last block more than half full stays in channel lanes
        assert_eq!(pixel_tail::channels(&pilotnet(3, 66, 200, 30, 8)), 0);
        // derain_net's code layer: 100 channels of one pixel stay in channel lanes
        let code = LaneConvShape {
            c_in: 128,
            h: 4,
            w: 4,
            oc: 100,
            kh: 4,
            kw: 4,
            stride: 1,
            pad: [0; 4],
            lanes: 8,
        };
        assert_eq!(pixel_tail::channels(&code), 0);
    }

    #[test]
    fn one_by_one_kernels_are_left_to_tract() {
        let s = LaneConvShape {
            c_in: 16,
            h: 8,
            w: 8,
            oc: 16,
            kh: 1,
            kw: 1,
            stride: 1,
            pad: [0; 4],
            lanes: 8,
        };
        assert!(!s.supported());
        assert!(!LaneConvShape {
            lanes: 4,
            kh: 3,
            kw: 3,
            ..s
        }
        .supported());
        assert!(LaneConvShape { kh: 3, kw: 3, ..s }.supported());
        assert!(!LaneConvShape {
            stride: 0,
            kh: 3,
            kw: 3,
            ..s
        }
        .supported());
    }
}
