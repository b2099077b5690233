//! A direct convolution for the encoder's 4×4, stride-2, pad-1 layers, as a tract op.
//!
//! tract 0.23 runs these convolutions as a matrix product over a lazily gathered im2col matrix.
//! For the first encoder layers of derain_net the product is wide and shallow (3 → 16 channels:
//! 16 × 48 × 16384; 16 → 32: 32 × 256 × 4096), and the per-node profile puts them at 8-22 GFLOP/s
//! (Intel and Zen 4), a third to a fifth of what the same kernels reach on the 1×1 convolutions: the
//! gathering and the tile overhead dominate when `k` is small. onnxruntime runs them as direct
//! convolutions.
//!
//! This op computes them directly. The padded input is first split by column parity into two
//! planes per channel (the even and the odd padded columns), so that for every kernel column the
//! inputs of eight consecutive output pixels are eight *consecutive* floats of one plane: a stride-2
//! window becomes a plain unaligned load. Eight output channels × eight output pixels are then
//! accumulated in registers over the `C_in × 4 × 4` taps, each loaded input vector feeding eight
//! fused multiply-adds (the register blocking of tract's own `BlockedConv`, which covers only
//! kernels one pixel wide). The arithmetic is exact fp32; only the order of the sums differs from
//! tract's, so outputs agree within the parity tests' tolerance.
//!
//! It replaces a `Conv` only where it fits exactly ([`eligible`]): f32, NCHW, one group, a 4×4
//! kernel in OIHW with stride 2, no dilation, one pixel of padding on every side, an even input,
//! a multiple of eight output channels and an output at least eight pixels wide and a multiple of
//! eight.
//!
//! On a CPU with AVX2 + FMA these layers go to [`crate::lane_conv`] instead, which is planned
//! first: its loop (output channels in the lanes, twelve accumulators, two weight vectors and six
//! broadcasts for twelve multiply-adds, where this one loads nine vectors for eight) ran the
//! shipped model's encoder.1-3 15-22% faster than this op's AVX2 copy (node profile, two pairs on
//! the 2-core Zen 3: 1.09 → 0.92, 1.13 → 0.88, 1.02 → 0.85 ms; encoder.0 and .4 level), the whole
//! model 12.28 → 11.43 and 14.67 → 13.21 ms. That copy is gone; this op is the portable loop for
//! the CPUs the lane loop does not run on.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;

use crate::direct_conv::{
    plain_conv, replace_with_direct_ops, Activation, ConstantWeights, DirectLoop, DirectOp,
};

/// Output pixels computed together: eight f32, one 256-bit vector.
const LANES: usize = 8;
/// Output channels whose accumulators stay in registers together.
const OC_BLOCK: usize = 8;
/// The kernel's side (4×4 taps).
const K: usize = 4;

/// The shape of one eligible convolution: input `[1, c_in, h, w]`, kernel `[oc, c_in, 4, 4]`,
/// output `[1, oc, h / 2, w / 2]`.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub struct StridedConvShape {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub oc: usize,
}

impl StridedConvShape {
    fn h_out(&self) -> usize {
        self.h / 2
    }
    fn w_out(&self) -> usize {
        self.w / 2
    }
    /// Padded rows, and the width of one column-parity plane of a padded row.
    fn plane_dims(&self) -> (usize, usize) {
        (self.h + 2, self.w_out() + 1)
    }
    /// Whether the direct loop handles this shape (the rest stays with tract).
    fn supported(&self) -> bool {
        self.c_in > 0
            && self.h >= 2
            && self.h.is_multiple_of(2)
            && self.w.is_multiple_of(2)
            && self.oc > 0
            && self.oc.is_multiple_of(OC_BLOCK)
            && self.w_out() >= LANES
            && self.w_out().is_multiple_of(LANES)
    }
}

/// The 4×4 stride-2 convolution of one NCHW input, its constant weights laid out for the loop
/// once, when the plan is made: the kernel as [`blocked_weights`] lays it out, and the bias.
pub type DirectStridedConv = DirectOp<StridedConvShape>;

impl DirectStridedConv {
    /// The op for `shape` from an OIHW `kernel` and a `bias` of `oc` values, one value, or none.
    pub fn new(shape: StridedConvShape, kernel: &Tensor, bias: &Tensor) -> TractResult<Self> {
        ensure!(shape.supported(), "unsupported shape {shape:?}");
        let kernel_len = shape.oc * shape.c_in * K * K;
        let constants = ConstantWeights::new(kernel, bias, kernel_len, shape.oc, |kernel| {
            blocked_weights(&shape, kernel)
        })?;
        Ok(DirectStridedConv { shape, constants })
    }
}

impl DirectLoop for StridedConvShape {
    const NAME: &'static str = "DirectStridedConv4x4";

    fn describe(&self) -> String {
        let s = self;
        format!(
            "{}×{}×{} → {}×{}×{} (4×4, stride 2, pad 1)",
            s.c_in,
            s.h,
            s.w,
            s.oc,
            s.h_out(),
            s.w_out()
        )
    }

    fn input_lens(&self) -> TVec<usize> {
        tvec![self.c_in * self.h * self.w]
    }

    fn output_shape(&self) -> [usize; 4] {
        [1, self.oc, self.h_out(), self.w_out()]
    }

    fn run(&self, xs: &[&[f32]], weights: &[f32], bias: &[f32], act: Activation, out: &mut [f32]) {
        run_blocked(self, xs[0], weights, bias, act, out)
    }
}

/// The shape a tract `Conv` node would hand this op, or None where it does not fit exactly.
pub(crate) fn eligible(model: &TypedModel, node: &TypedNode) -> Option<StridedConvShape> {
    let (conv, [c_in, h, w]) = plain_conv(model, node)?;
    let spec = &conv.pool_spec;
    if spec.kernel_shape.as_slice() != [K, K] || spec.strides().as_ref() != [2, 2] {
        return None;
    }
    let padding = spec.computed_padding(&[h, w]);
    let symmetric_one = padding
        .iter()
        .all(|p| p.pad_before == 1 && p.pad_after == 1);
    let shape = StridedConvShape {
        c_in,
        h,
        w,
        oc: conv.output_channels(),
    };
    let halves = padding.len() == 2
        && padding[0].convoluted == shape.h_out()
        && padding[1].convoluted == shape.w_out();
    (symmetric_one && halves && shape.supported()).then_some(shape)
}

/// Replaces every eligible `Conv` of a decluttered `model` whose kernel and bias are constants by
/// [`DirectStridedConv`]; returns how many were replaced.
pub(crate) fn use_direct_strided_convs(model: &mut TypedModel) -> TractResult<usize> {
    replace_with_direct_ops(model, eligible, DirectStridedConv::new)
}

/// The convolution itself (the op's loop, for tests): `x` `[c_in, h, w]`, `kernel`
/// `[oc, c_in, 4, 4]`, `bias` `[oc]`, into `out` `[oc, h / 2, w / 2]`. The shape must be
/// [`StridedConvShape::supported`].
#[cfg(test)]
fn conv4x4_stride2(s: &StridedConvShape, x: &[f32], kernel: &[f32], bias: &[f32], out: &mut [f32]) {
    assert_eq!(kernel.len(), s.oc * s.c_in * K * K);
    let weights = blocked_weights(s, kernel);
    run_blocked(s, x, &weights, bias, Activation::Identity, out);
}

/// [`conv4x4_stride2`] with the kernel already laid out by [`blocked_weights`], each value
/// written through `act`.
fn run_blocked(
    s: &StridedConvShape,
    x: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    assert!(s.supported(), "unsupported shape {s:?}");
    assert_eq!(x.len(), s.c_in * s.h * s.w);
    assert_eq!(weights.len(), s.oc * s.c_in * K * K);
    assert_eq!(bias.len(), s.oc);
    assert_eq!(out.len(), s.oc * s.h_out() * s.w_out());
    let planes = parity_planes(s, x);
    accumulate(s, &planes, weights, bias, act, out);
}

/// The zero-padded input split by padded column parity: `[c_in][parity][h + 2][w / 2 + 1]`.
/// Output pixel `ox`'s kernel column `kx` reads padded column `2·ox + kx`, which is entry
/// `ox + kx / 2` of plane `kx % 2`: eight neighbouring output pixels read eight neighbouring floats.
fn parity_planes(s: &StridedConvShape, x: &[f32]) -> Vec<f32> {
    let (rows, half) = s.plane_dims();
    let mut planes = vec![0.0f32; s.c_in * 2 * rows * half];
    for c in 0..s.c_in {
        for y in 0..s.h {
            let src = &x[(c * s.h + y) * s.w..][..s.w];
            // padded column xp = x + 1: input pair (2j, 2j + 1) lands at odd[j] and even[j + 1]
            let (before, after) = planes.split_at_mut(((c * 2 + 1) * rows + y + 1) * half);
            let even = &mut before[((c * 2) * rows + y + 1) * half..][1..half];
            let odd = &mut after[..half - 1];
            for ((pair, e), o) in src.chunks_exact(2).zip(even).zip(odd) {
                *o = pair[0];
                *e = pair[1];
            }
        }
    }
    planes
}

/// The kernel as `[oc / 8][c_in][4][4][8]`: the eight weights one input vector meets, together.
fn blocked_weights(s: &StridedConvShape, kernel: &[f32]) -> Vec<f32> {
    let mut out = vec![0.0f32; kernel.len()];
    for o in 0..s.oc {
        let (block, lane) = (o / OC_BLOCK, o % OC_BLOCK);
        for c in 0..s.c_in {
            for tap in 0..K * K {
                let dst = ((block * s.c_in + c) * K * K + tap) * OC_BLOCK + lane;
                out[dst] = kernel[(o * s.c_in + c) * K * K + tap];
            }
        }
    }
    out
}

/// The register-blocked loop (portable: eight output channels × eight pixels of accumulators, each
/// loaded input vector feeding eight multiply-adds, left to the compiler's vectoriser).
// Index loops over the constant-size accumulator keep it in registers (see tract's BlockedConv).
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn accumulate(
    s: &StridedConvShape,
    planes: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    let (rows, half) = s.plane_dims();
    let (h_out, w_out) = (s.h_out(), s.w_out());
    for block in 0..s.oc / OC_BLOCK {
        let block_weights =
            &weights[block * s.c_in * K * K * OC_BLOCK..][..s.c_in * K * K * OC_BLOCK];
        let block_bias = &bias[block * OC_BLOCK..][..OC_BLOCK];
        for oy in 0..h_out {
            for ox in (0..w_out).step_by(LANES) {
                let mut acc = [[0.0f32; LANES]; OC_BLOCK];
                for o in 0..OC_BLOCK {
                    acc[o] = [block_bias[o]; LANES];
                }
                for c in 0..s.c_in {
                    for ky in 0..K {
                        let row = 2 * oy + ky;
                        for kx in 0..K {
                            let plane = (c * 2 + kx % 2) * rows + row;
                            let start = plane * half + ox + kx / 2;
                            let v: &[f32; LANES] = planes[start..start + LANES]
                                .try_into()
                                .expect("a slice of LANES floats");
                            let tap = ((c * K + ky) * K + kx) * OC_BLOCK;
                            let wv: &[f32; OC_BLOCK] = block_weights[tap..tap + OC_BLOCK]
                                .try_into()
                                .expect("a slice of OC_BLOCK floats");
                            for o in 0..OC_BLOCK {
                                for l in 0..LANES {
                                    acc[o][l] += v[l] * wv[o];
                                }
                            }
                        }
                    }
                }
                for o in 0..OC_BLOCK {
                    let dst = ((block * OC_BLOCK + o) * h_out + oy) * w_out + ox;
                    for (value, &sum) in out[dst..dst + LANES].iter_mut().zip(&acc[o]) {
                        *value = act.apply(sum);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values as values};

    /// The convolution by its definition, in f64.
    fn reference(s: &StridedConvShape, x: &[f32], kernel: &[f32], bias: &[f32]) -> Vec<f32> {
        let (ho, wo) = (s.h_out(), s.w_out());
        let mut out = vec![0.0f32; s.oc * ho * wo];
        for o in 0..s.oc {
            for oy in 0..ho {
                for ox in 0..wo {
                    let mut sum = bias[o] as f64;
                    for c in 0..s.c_in {
                        for ky in 0..K {
                            for kx in 0..K {
                                let (y, xx) =
                                    ((2 * oy + ky) as isize - 1, (2 * ox + kx) as isize - 1);
                                if y < 0 || xx < 0 || y >= s.h as isize || xx >= s.w as isize {
                                    continue;
                                }
                                let v = x[(c * s.h + y as usize) * s.w + xx as usize] as f64;
                                sum += v * kernel[((o * s.c_in + c) * K + ky) * K + kx] as f64;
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
    fn matches_the_definition_on_every_border() {
        for s in [
            StridedConvShape {
                c_in: 3,
                h: 16,
                w: 16,
                oc: 8,
            },
            StridedConvShape {
                c_in: 5,
                h: 6,
                w: 32,
                oc: 16,
            },
            StridedConvShape {
                c_in: 1,
                h: 2,
                w: 16,
                oc: 8,
            },
        ] {
            let x = values(s.c_in * s.h * s.w, 1);
            let kernel = values(s.oc * s.c_in * K * K, 2);
            let bias = values(s.oc, 3);
            let mut out = vec![f32::NAN; s.oc * s.h_out() * s.w_out()];
            conv4x4_stride2(&s, &x, &kernel, &bias, &mut out);
            let want = reference(&s, &x, &kernel, &bias);
            let worst = max_abs_difference(&out, &want);
            assert!(worst <= 1e-5, "{s:?}: max abs difference {worst}");
        }
    }

    #[test]
    fn the_loop_applies_the_activation() {
        let s = StridedConvShape {
            c_in: 4,
            h: 8,
            w: 32,
            oc: 8,
        };
        let (x, kernel, bias) = (values(4 * 8 * 32, 4), values(8 * 4 * 16, 5), values(8, 6));
        let weights = blocked_weights(&s, &kernel);
        for act in [Activation::Identity, Activation::Relu] {
            let mut want = reference(&s, &x, &kernel, &bias);
            want.iter_mut().for_each(|v| *v = act.apply(*v));
            let mut got = vec![0.0; 8 * 4 * 16];
            run_blocked(&s, &x, &weights, &bias, act, &mut got);
            let worst = max_abs_difference(&got, &want);
            assert!(worst <= 1e-5, "{act:?}: max abs difference {worst}");
        }
    }

    #[test]
    fn shapes_outside_the_loop_are_left_to_tract() {
        let ok = StridedConvShape {
            c_in: 3,
            h: 256,
            w: 256,
            oc: 16,
        };
        assert!(ok.supported());
        assert!(!StridedConvShape { oc: 12, ..ok }.supported()); // not a multiple of eight
        assert!(!StridedConvShape { w: 8, ..ok }.supported()); // four output pixels
        assert!(!StridedConvShape { w: 40, ..ok }.supported()); // twenty: not a multiple of eight
        assert!(!StridedConvShape { h: 255, ..ok }.supported());
    }
}
