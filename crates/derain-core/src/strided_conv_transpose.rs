//! A direct 4×4, stride-2, pad-1 transposed convolution, as a tract op: derain_net's output layer
//! (16 → 3 channels, 128×128 → 256×256) and, in `wide.rs`, its decoder's upsampling layers (a
//! multiple of eight output channels).
//!
//! tract 0.23 lowers `ConvTranspose` to a matrix product giving every (output channel, kernel tap,
//! input pixel) triple and `DeconvSum`, a scatter-add of them into the output. On the 2-core Zen 4
//! the 3-channel output layer was the costliest node of the shipped model: 1.6 ms product + 0.7 ms
//! packing + 1.2 ms scatter for 25 MFLOP. `optimize.rs` otherwise rewrites the wide layers as one
//! all-phase convolution + `DepthToSpace` + crop (41-61 GFLOP/s there, and the copies).
//!
//! With one to four output channels (this file's loop) each output pixel of phase `(a, b)` (row parity, column parity) sees 2×2 of the 16 taps: two
//! input rows ([`phase_rows`]) and the input columns `x - 1, x` (b = 0) or `x, x + 1` (b = 1),
//! for output column `2x + b`. So for eight consecutive input columns three loads of a
//! zero-padded input row (at `x - 1`, `x`, `x + 1`) serve both column phases of eight output pixel
//! pairs, which are then interleaved into sixteen consecutive output floats. Every output channel
//! keeps its two 8-lane accumulators in registers over the `C_in × 2` input rows of its row phase;
//! nothing is scattered. With AVX-512 (`vector.rs`) both loops run sixteen lanes where they fit:
//! sixteen input columns here, sixteen output channels in `wide.rs`. Exact fp32 apart from the
//! order of the sums.
//!
//! It replaces a `ConvTranspose` only where it fits ([`eligible`]): f32, NCHW, one group, an ONNX
//! kernel `[C_in, C_out, 4, 4]` (which tract holds as OIHW `[C_out, C_in, 4, 4]`), stride 2, no
//! dilation, one pixel of padding on every side and no output padding, one to four output
//! channels and an input width that is a multiple of eight, or any multiple of eight output channels
//! and any width, and a CPU with AVX2 and FMA (elsewhere tract's lowering stays).

mod wide;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Deconv, KernelFormat, PaddingSpec};
use tract_onnx::tract_core::ops::nn::DataFormat;

use crate::direct_conv::{
    batch_one_f32_map, host_has_avx2_fma, replace_with_direct_ops, Activation, ConstantWeights,
    DirectLoop, DirectOp,
};
#[cfg(target_arch = "x86_64")]
use crate::vector::{host_runs_avx512, Avx2, Avx2Pair, Avx512, F32Vector};

/// Input columns computed together by the few-channel loop with AVX2, and the lanes of either loop
/// where sixteen do not fit: eight f32, one 256-bit vector.
const LANES: usize = 8;
/// The kernel's side.
const K: usize = 4;
/// The most output channels the loop keeps in registers (two accumulators each).
const MAX_OC: usize = 4;

/// Input `[1, c_in, h, w]`, kernel `[oc, c_in, 4, 4]` (tract's OIHW), output `[1, oc, 2h, 2w]`;
/// `lanes` f32 per vector, 8 (AVX2) or 16 (AVX-512): output channels in the wide loop (its
/// weights are laid out for them), input columns in the few-channel loop.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub struct TransposedShape {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub oc: usize,
    pub lanes: usize,
}

impl TransposedShape {
    /// The shape with the lanes its loop uses when the direct ops run `lanes` per vector: sixteen
    /// where they divide the output channels (wide loop) or the input width (few-channel loop),
    /// else eight.
    fn new(c_in: usize, h: usize, w: usize, oc: usize, lanes: usize) -> Self {
        let fits = if (1..=MAX_OC).contains(&oc) {
            w.is_multiple_of(16)
        } else {
            oc.is_multiple_of(16)
        };
        let lanes = if lanes == 16 && !fits { LANES } else { lanes };
        TransposedShape {
            c_in,
            h,
            w,
            oc,
            lanes,
        }
    }

    fn supported(&self) -> bool {
        let few = (1..=MAX_OC).contains(&self.oc)
            && matches!(self.lanes, 8 | 16)
            && self.w.is_multiple_of(self.lanes);
        let wide =
            self.is_wide() && matches!(self.lanes, 8 | 16) && self.oc.is_multiple_of(self.lanes);
        self.c_in > 0 && self.h > 0 && self.w > 0 && (few || wide)
    }

    /// Eight or more output channels, in blocks of `lanes`: `wide.rs`'s loop.
    fn is_wide(&self) -> bool {
        self.oc > 0 && self.oc.is_multiple_of(wide::OC_BLOCK)
    }
}

/// The two (padded input row, kernel row) pairs an output row of parity `a` sums, for input row
/// `y = oy / 2`; the padded input has one zero row above (padded row `r` is input row `r - 1`).
/// Output row `2y` reads input row `y` with kernel row 1 and `y - 1` with row 3; output row
/// `2y + 1` reads `y + 1` with row 0 and `y` with row 2 (ConvTranspose: `oy = 2 iy - 1 + ky`).
fn phase_rows(a: usize, y: usize) -> [(usize, usize); 2] {
    if a == 0 {
        [(y + 1, 1), (y, 3)]
    } else {
        [(y + 2, 0), (y + 1, 2)]
    }
}

/// The direct transposed convolution, its constant weights laid out once, at plan time: the
/// kernel as the loop reads it, and the bias. Few channels: `[a][c_in][j][4][oc]`, for row phase
/// `a`, input channel `c` and its `j`-th row pair, the weights of kernel columns 1 and 3 (even
/// output columns, inputs `x` and `x - 1`), then 0 and 2 (odd output columns, inputs `x + 1` and
/// `x`), each for every output channel. Wide: `wide::layout`.
pub type DirectStridedConvTranspose = DirectOp<TransposedShape>;

impl DirectStridedConvTranspose {
    /// The op for `shape` from tract's OIHW `[oc, c_in, 4, 4]` `kernel` (ONNX's `[c_in, oc, 4, 4]`
    /// transposed when tract loads the graph) and a `bias` of `oc` values, one value, or none.
    pub fn new(shape: TransposedShape, kernel: &Tensor, bias: &Tensor) -> TractResult<Self> {
        ensure!(shape.supported(), "unsupported shape {shape:?}");
        let kernel_len = shape.c_in * shape.oc * K * K;
        let constants = ConstantWeights::new(kernel, bias, kernel_len, shape.oc, |kernel| {
            layout(&shape, kernel)
        })?;
        Ok(DirectStridedConvTranspose { shape, constants })
    }
}

impl DirectLoop for TransposedShape {
    const NAME: &'static str = "DirectStridedConvTranspose4x4";

    fn describe(&self) -> String {
        let s = self;
        format!(
            "{}×{}×{} → {}×{}×{} (4×4, stride 2, pad 1, {} lanes)",
            s.c_in,
            s.h,
            s.w,
            s.oc,
            2 * s.h,
            2 * s.w,
            s.lanes
        )
    }

    fn input_lens(&self) -> TVec<usize> {
        tvec![self.c_in * self.h * self.w]
    }

    fn output_shape(&self) -> [usize; 4] {
        [1, self.oc, 2 * self.h, 2 * self.w]
    }

    /// The wide loop (the decoder's layers, each followed by a ReLU) applies any; the few-channel
    /// one (the output layer) none.
    fn writes_through(&self, activation: Activation) -> bool {
        self.is_wide() || activation == Activation::Identity
    }

    fn run(&self, xs: &[&[f32]], weights: &[f32], bias: &[f32], act: Activation, out: &mut [f32]) {
        run(self, xs[0], weights, bias, act, out)
    }
}

/// The shape a tract `Deconv` node would hand this op with up to `lanes` output channels per
/// vector, or None where it does not fit exactly.
pub(crate) fn eligible(
    model: &TypedModel,
    node: &TypedNode,
    lanes: usize,
) -> Option<TransposedShape> {
    let deconv = node.op_as::<Deconv>()?;
    let spec = &deconv.pool_spec;
    let one_each_side = match &spec.padding {
        PaddingSpec::Explicit(before, after) | PaddingSpec::ExplicitOnnxPool(before, after, _) => {
            before.as_slice() == [1, 1] && after.as_slice() == [1, 1]
        }
        _ => false,
    };
    if !one_each_side
        || deconv.group != 1
        || deconv.kernel_format != KernelFormat::OIHW
        || deconv.adjustments.iter().any(|&a| a != 0)
        || spec.data_format != DataFormat::NCHW
        || node.inputs.len() != 3
        || spec.kernel_shape.as_slice() != [K, K]
        || spec.strides().as_ref() != [2, 2]
        || spec.dilations().as_ref() != [1, 1]
    {
        return None;
    }
    let [c_in, h, w] = batch_one_f32_map(model, node.inputs[0])?;
    let output = model.outlet_fact(OutletId::new(node.id, 0)).ok()?;
    let &[1, oc, ho, wo] = output.shape.as_concrete()? else {
        return None;
    };
    let kernel = model.outlet_fact(node.inputs[1]).ok()?;
    let shape = TransposedShape::new(c_in, h, w, oc, lanes);
    (kernel.shape.as_concrete() == Some(&[oc, c_in, K, K][..])
        && ho == 2 * h
        && wo == 2 * w
        && shape.supported()
        && host_has_avx2_fma())
    .then_some(shape)
}

/// Whether the wide loop takes an ONNX `ConvTranspose` with this kernel, stride, symmetric padding
/// and output channel count (one group, no dilation or output padding, constant weights: the
/// caller's checks), whatever its input size: what `optimize.rs` leaves to it rather than
/// rewriting, on a CPU with AVX2 and FMA.
pub(crate) fn wide_loop_takes(kernel: [usize; 2], stride: usize, pad: usize, oc: usize) -> bool {
    kernel == [K, K] && stride == 2 && pad == 1 && oc > 0 && oc.is_multiple_of(wide::OC_BLOCK)
}

/// Replaces every eligible `ConvTranspose` (tract's `Deconv`) of a decluttered `model` whose
/// kernel and bias are constants by [`DirectStridedConvTranspose`], with up to `lanes` output
/// channels per vector; returns how many.
pub(crate) fn use_direct_conv_transposes(
    model: &mut TypedModel,
    lanes: usize,
) -> TractResult<usize> {
    let eligible = |model: &TypedModel, node: &TypedNode| eligible(model, node, lanes);
    replace_with_direct_ops(model, eligible, DirectStridedConvTranspose::new)
}

/// The OIHW kernel `[oc][c_in][ky][kx]` as the loop for `s` reads it.
fn layout(s: &TransposedShape, kernel: &[f32]) -> Vec<f32> {
    if s.is_wide() {
        wide::layout(s, kernel)
    } else {
        phase_weights(s, kernel)
    }
}

/// The few-channel loop's layout of the OIHW kernel `[oc][c_in][ky][kx]` (see
/// [`DirectStridedConvTranspose::constants`]).
fn phase_weights(s: &TransposedShape, kernel: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(kernel.len());
    for a in 0..2 {
        for c in 0..s.c_in {
            for (_, ky) in phase_rows(a, 0) {
                for kx in [1, 3, 0, 2] {
                    for o in 0..s.oc {
                        out.push(kernel[((o * s.c_in + c) * K + ky) * K + kx]);
                    }
                }
            }
        }
    }
    out
}

/// The input with one zero pixel on every side: `[c_in][h + 2][w + 2]`.
fn padded(s: &TransposedShape, x: &[f32]) -> Vec<f32> {
    let (hp, wp) = (s.h + 2, s.w + 2);
    let mut out = vec![0.0f32; s.c_in * hp * wp];
    for c in 0..s.c_in {
        for y in 0..s.h {
            let dst = &mut out[(c * hp + y + 1) * wp + 1..][..s.w];
            dst.copy_from_slice(&x[(c * s.h + y) * s.w..][..s.w]);
        }
    }
    out
}

/// `x` `[c_in, h, w]` into `out` `[oc, 2h, 2w]`, with the weights of [`phase_weights`], each
/// value written through `act` (the wide loop's shapes only).
fn run(
    s: &TransposedShape,
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    assert!(s.supported(), "unsupported shape {s:?}");
    assert!(
        act == Activation::Identity || s.is_wide(),
        "{act:?} on {s:?}"
    );
    assert_eq!(x.len(), s.c_in * s.h * s.w);
    assert_eq!(weights.len(), s.c_in * s.oc * K * K);
    assert_eq!(bias.len(), s.oc);
    assert_eq!(out.len(), s.oc * 4 * s.h * s.w);
    let padded = padded(s, x);
    #[cfg(target_arch = "x86_64")]
    {
        if host_has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA; the sizes are checked above.
            unsafe {
                if s.is_wide() {
                    wide::accumulate_vectors(s, &padded, weights, bias, act, out)
                } else {
                    accumulate_few_vectors(s, &padded, weights, bias, out)
                }
            }
            return;
        }
    }
    if s.is_wide() {
        wide::accumulate_portable(s, &padded, weights, bias, act, out);
    } else {
        accumulate_portable(s, &padded, weights, bias, out);
    }
}

/// The loop in plain Rust (for CPUs without AVX2 + FMA, and as the tests' second opinion).
fn accumulate_portable(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    let (hp, wp) = (s.h + 2, s.w + 2);
    let (ho, wo) = (2 * s.h, 2 * s.w);
    for oy in 0..ho {
        let (y, a) = (oy / 2, oy % 2);
        for x in 0..s.w {
            for o in 0..s.oc {
                let (mut even, mut odd) = (bias[o], bias[o]);
                for c in 0..s.c_in {
                    for (j, (row, _)) in phase_rows(a, y).into_iter().enumerate() {
                        let p = &padded[(c * hp + row) * wp + x..][..3];
                        let w = &weights[((a * s.c_in + c) * 2 + j) * 4 * s.oc..][..4 * s.oc];
                        even += p[1] * w[o] + p[0] * w[s.oc + o];
                        odd += p[2] * w[2 * s.oc + o] + p[1] * w[3 * s.oc + o];
                    }
                }
                out[(o * ho + oy) * wo + 2 * x] = even;
                out[(o * ho + oy) * wo + 2 * x + 1] = odd;
            }
        }
    }
}

/// The few-channel loop for `s.lanes` input columns per vector: AVX-512 for sixteen where the CPU
/// has it, two AVX2 registers per vector for sixteen where it does not, AVX2 for eight.
///
/// # Safety
/// The CPU must have AVX2 and FMA, `1 <= s.oc <= MAX_OC`, and the slices the sizes [`run`]
/// checks.
#[cfg(target_arch = "x86_64")]
unsafe fn accumulate_few_vectors(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    match (s.lanes, s.oc) {
        (16, oc) if host_runs_avx512() => match oc {
            1 => accumulate_avx512::<1>(s, padded, weights, bias, out),
            2 => accumulate_avx512::<2>(s, padded, weights, bias, out),
            3 => accumulate_avx512::<3>(s, padded, weights, bias, out),
            _ => accumulate_avx512::<4>(s, padded, weights, bias, out),
        },
        (16, oc) => match oc {
            1 => accumulate_avx2_pair::<1>(s, padded, weights, bias, out),
            2 => accumulate_avx2_pair::<2>(s, padded, weights, bias, out),
            3 => accumulate_avx2_pair::<3>(s, padded, weights, bias, out),
            _ => accumulate_avx2_pair::<4>(s, padded, weights, bias, out),
        },
        (_, oc) => match oc {
            1 => accumulate_avx2_fma::<1>(s, padded, weights, bias, out),
            2 => accumulate_avx2_fma::<2>(s, padded, weights, bias, out),
            3 => accumulate_avx2_fma::<3>(s, padded, weights, bias, out),
            _ => accumulate_avx2_fma::<4>(s, padded, weights, bias, out),
        },
    }
}

/// Eight input columns per vector, AVX2 + FMA.
///
/// # Safety
/// As [`accumulate_few`], with `s.lanes` 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_fma<const OC: usize>(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    accumulate_few::<Avx2, OC>(s, padded, weights, bias, out)
}

/// Sixteen input columns per vector, AVX-512.
///
/// # Safety
/// As [`accumulate_few`], with `s.lanes` 16 and AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn accumulate_avx512<const OC: usize>(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    accumulate_few::<Avx512, OC>(s, padded, weights, bias, out)
}

/// Sixteen input columns per vector as two AVX2 registers (the tests run it in place of
/// [`accumulate_avx512`] on a CPU without AVX-512).
///
/// # Safety
/// As [`accumulate_few`], with `s.lanes` 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_pair<const OC: usize>(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    accumulate_few::<Avx2Pair, OC>(s, padded, weights, bias, out)
}

/// The few-channel vector loop: per output row and `V::LANES` input columns, two accumulators
/// per output channel (even and odd output columns), three loads per input row serving both.
/// Measured and dropped (2026-12-24, node profile of the shipped model's 3-channel output layer,
/// alternating builds on the 2-core Zen 3, eight lanes): two blocks of eight columns together
/// (twelve accumulators) 0.66-0.74 ms, and four accumulators per channel to shorten the chains
/// of dependent multiply-adds 0.79-0.83 ms, against 0.58-0.63 ms for this loop; the weights
/// stored as vectors (what sped up `pointwise_conv.rs`) 0.64-0.80 against 0.65-0.90 ms, within
/// the host's noise, for eight times the weights' bytes.
///
/// # Safety
/// The CPU must have `V`'s features, `OC == s.oc`, `s.lanes == V::LANES`, and the slices the
/// sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn accumulate_few<V: F32Vector, const OC: usize>(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    out: &mut [f32],
) {
    debug_assert_eq!(s.lanes, V::LANES);
    let lanes = V::LANES;
    let (hp, wp) = (s.h + 2, s.w + 2);
    let (ho, wo) = (2 * s.h, 2 * s.w);
    let padded = padded.as_ptr();
    for oy in 0..ho {
        let (y, a) = (oy / 2, oy % 2);
        let rows = phase_rows(a, y);
        let phase_weights = weights[a * s.c_in * 2 * 4 * OC..][..s.c_in * 2 * 4 * OC].as_ptr();
        for x0 in (0..s.w).step_by(lanes) {
            let mut even = [V::zero(); OC];
            let mut odd = [V::zero(); OC];
            for o in 0..OC {
                even[o] = V::splat(bias[o]);
                odd[o] = even[o];
            }
            let mut w = phase_weights;
            for c in 0..s.c_in {
                for (row, _) in rows {
                    // SAFETY: row < h + 2 and x0 + 2 + lanes <= w + 2: inside the padded input.
                    let p = padded.add((c * hp + row) * wp + x0);
                    let (left, centre, right) = (V::load(p), V::load(p.add(1)), V::load(p.add(2)));
                    for o in 0..OC {
                        let tap = |k: usize| V::broadcast(w.add(k * OC + o));
                        even[o] = even[o].mul_add(centre, tap(0));
                        even[o] = even[o].mul_add(left, tap(1));
                        odd[o] = odd[o].mul_add(right, tap(2));
                        odd[o] = odd[o].mul_add(centre, tap(3));
                    }
                    w = w.add(4 * OC);
                }
            }
            for o in 0..OC {
                // even[i], odd[i] are output columns 2(x0 + i) and 2(x0 + i) + 1
                let dst = &mut out[(o * ho + oy) * wo + 2 * x0..][..2 * lanes];
                let [first, second] = even[o].interleave(odd[o]);
                first.store(dst.as_mut_ptr());
                second.store(dst.as_mut_ptr().add(lanes));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values as values};

    /// ConvTranspose by its definition (`oy = 2 iy - 1 + ky`, kernel `[oc][c_in][ky][kx]`), in f64.
    fn reference(s: &TransposedShape, x: &[f32], kernel: &[f32], bias: &[f32]) -> Vec<f32> {
        let (ho, wo) = (2 * s.h, 2 * s.w);
        let mut out: Vec<f64> = (0..s.oc * ho * wo)
            .map(|i| bias[i / (ho * wo)] as f64)
            .collect();
        for c in 0..s.c_in {
            for iy in 0..s.h {
                for ix in 0..s.w {
                    for o in 0..s.oc {
                        for ky in 0..K {
                            for kx in 0..K {
                                let (oy, ox) =
                                    ((2 * iy + ky) as isize - 1, (2 * ix + kx) as isize - 1);
                                if oy < 0 || ox < 0 || oy >= ho as isize || ox >= wo as isize {
                                    continue;
                                }
                                out[(o * ho + oy as usize) * wo + ox as usize] +=
                                    x[(c * s.h + iy) * s.w + ix] as f64
                                        * kernel[((o * s.c_in + c) * K + ky) * K + kx] as f64;
                            }
                        }
                    }
                }
            }
        }
        out.into_iter().map(|v| v as f32).collect()
    }

    #[test]
    fn both_loops_match_the_definition_on_every_border() {
        for s in [
            TransposedShape {
                c_in: 16,
                h: 5,
                w: 16,
                oc: 3,
                lanes: 8,
            },
            TransposedShape {
                c_in: 2,
                h: 1,
                w: 8,
                oc: 1,
                lanes: 8,
            },
            TransposedShape {
                c_in: 3,
                h: 4,
                w: 24,
                oc: 4,
                lanes: 8,
            },
            TransposedShape {
                c_in: 4,
                h: 3,
                w: 8,
                oc: 2,
                lanes: 8,
            },
            // The wide loop: full register blocks of five columns, every narrower remainder.
            TransposedShape {
                c_in: 5,
                h: 3,
                w: 13,
                oc: 16,
                lanes: 8,
            },
            TransposedShape {
                c_in: 3,
                h: 2,
                w: 4,
                oc: 8,
                lanes: 8,
            },
            TransposedShape {
                c_in: 2,
                h: 1,
                w: 1,
                oc: 8,
                lanes: 8,
            },
            TransposedShape {
                c_in: 4,
                h: 4,
                w: 12,
                oc: 24,
                lanes: 8,
            },
        ]
        .into_iter()
        // sixteen lanes (AVX-512, or two AVX2 registers per vector without it): the wide loop's
        // blocks of ten columns, then of five, then the remainder (widths 13, 16, 19, 20, 4, 25),
        // and the few-channel loop's sixteen input columns per vector
        .chain(
            [
                (5, 3, 13, 16),
                (3, 2, 16, 32),
                (2, 2, 19, 16),
                (2, 1, 20, 16),
                (3, 2, 4, 16),
            ]
            .into_iter()
            .chain([(2, 1, 25, 48)])
            .chain([(16, 5, 16, 3), (2, 1, 16, 1), (3, 4, 32, 4), (4, 3, 48, 2)])
            .map(|(c_in, h, w, oc)| TransposedShape {
                c_in,
                h,
                w,
                oc,
                lanes: 16,
            }),
        ) {
            assert!(s.supported(), "{s:?}");
            let x = values(s.c_in * s.h * s.w, 1);
            let kernel = values(s.c_in * s.oc * K * K, 2);
            let bias = values(s.oc, 3);
            let weights = layout(&s, &kernel);
            let activations = if s.is_wide() {
                &[Activation::Identity, Activation::Relu][..]
            } else {
                &[Activation::Identity][..]
            };
            for &act in activations {
                let mut want = reference(&s, &x, &kernel, &bias);
                want.iter_mut().for_each(|v| *v = act.apply(*v));
                let mut fast = vec![f32::NAN; want.len()];
                run(&s, &x, &weights, &bias, act, &mut fast);
                let mut portable = vec![f32::NAN; want.len()];
                let padded = padded(&s, &x);
                if s.is_wide() {
                    wide::accumulate_portable(&s, &padded, &weights, &bias, act, &mut portable);
                } else {
                    accumulate_portable(&s, &padded, &weights, &bias, &mut portable);
                }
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
    fn shapes_outside_the_loop_are_left_to_tract() {
        let ok = TransposedShape {
            c_in: 16,
            h: 128,
            w: 128,
            oc: 3,
            lanes: 8,
        };
        assert!(ok.supported());
        assert!(!TransposedShape { oc: 5, ..ok }.supported());
        assert!(!TransposedShape { oc: 12, ..ok }.supported());
        assert!(!TransposedShape { w: 12, ..ok }.supported());
        assert!(!TransposedShape { w: 4, ..ok }.supported());
        // Wide: any width, output channels in eights.
        assert!(TransposedShape { oc: 16, w: 4, ..ok }.supported());
        assert!(TransposedShape { oc: 8, w: 13, ..ok }.supported());
        // Sixteen lanes: the wide loop's channels in sixteens
        assert!(TransposedShape {
            oc: 32,
            lanes: 16,
            ..ok
        }
        .supported());
        assert!(!TransposedShape {
            oc: 24,
            lanes: 16,
            ..ok
        }
        .supported());
        // and the few-channel loop's input widths in sixteens
        assert!(TransposedShape { lanes: 16, ..ok }.supported());
        assert!(!TransposedShape {
            lanes: 16,
            w: 24,
            ..ok
        }
        .supported());
        assert_eq!(TransposedShape::new(16, 128, 24, 3, 16).lanes, 8);
        assert_eq!(TransposedShape::new(16, 128, 128, 3, 16).lanes, 16);
        assert_eq!(TransposedShape::new(16, 8, 8, 24, 16).lanes, 8);
    }
}
