//! The transposed convolution's loop for many output channels (a multiple of eight): the
//! decoder's upsampling layers (derain_net width 16: 128 → 128 at 4² and 8², 128 → 64 at 16²,
//! 64 → 32 at 32², 32 → 16 at 64²).
//!
//! The few-channel loop beside it keeps pixels in the vector lanes and broadcasts weights, which
//! costs one load per multiply-add; with eight or more output channels the lanes hold eight
//! output channels instead, and an input pixel is broadcast once for the four output pixels it
//! feeds. For [`COLUMNS`] consecutive input columns of one input row, `COLUMNS + 2` broadcasts
//! and the four kernel-column vectors of the row's tap serve `4 · COLUMNS` multiply-adds into
//! `2 · COLUMNS` accumulators (the even and odd output columns), all in registers. This is the
//! transposed convolution itself, one pass over the input: no all-phase convolution over a
//! one-pixel-larger window, no `DepthToSpace` copy and no crop, which `optimize.rs` otherwise
//! builds for these layers.

use super::{phase_rows, TransposedShape, K};
use crate::direct_conv::Activation;

/// Output channels per vector: eight f32 lanes.
pub(super) const OC_BLOCK: usize = 8;
/// Input columns per register block: `2 · 5` accumulators, four weight vectors and one broadcast
/// use 15 of the 16 vector registers.
const COLUMNS: usize = 5;

/// The OIHW kernel `[oc][c_in][ky][kx]` as the loops read it: `[oc / 8][a][c_in][j][kx][8]`, for
/// output block `ob`, row phase `a` and the `j`-th (input row, kernel row) pair of
/// [`phase_rows`], the four kernel columns' weights of eight output channels.
pub(super) fn layout(s: &TransposedShape, kernel: &[f32]) -> Vec<f32> {
    let mut out = Vec::with_capacity(kernel.len());
    for ob in 0..s.oc / OC_BLOCK {
        for a in 0..2 {
            for c in 0..s.c_in {
                for (_, ky) in phase_rows(a, 0) {
                    for kx in 0..K {
                        for o in ob * OC_BLOCK..(ob + 1) * OC_BLOCK {
                            out.push(kernel[((o * s.c_in + c) * K + ky) * K + kx]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// Where block `ob`, row phase `a` and input channel `c` start in [`layout`]'s weights.
fn weight_offset(s: &TransposedShape, ob: usize, a: usize, c: usize) -> usize {
    ((ob * 2 + a) * s.c_in + c) * 2 * K * OC_BLOCK
}

/// The loop in plain Rust (the tests' second opinion; the op runs the AVX2 + FMA loop).
///
/// Output column `2x` of a row sums input columns `x` (kernel column 1) and `x - 1` (column 3),
/// column `2x + 1` sums `x + 1` (column 0) and `x` (column 2); `padded` has one zero pixel on
/// every side, so padded column `x + 1` is input column `x`.
pub(super) fn accumulate_portable(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    let (hp, wp) = (s.h + 2, s.w + 2);
    let (ho, wo) = (2 * s.h, 2 * s.w);
    for ob in 0..s.oc / OC_BLOCK {
        for oy in 0..ho {
            let (y, a) = (oy / 2, oy % 2);
            for x in 0..s.w {
                for l in 0..OC_BLOCK {
                    let o = ob * OC_BLOCK + l;
                    let (mut even, mut odd) = (bias[o], bias[o]);
                    for c in 0..s.c_in {
                        let taps = &weights[weight_offset(s, ob, a, c)..][..2 * K * OC_BLOCK];
                        for (j, (row, _)) in phase_rows(a, y).into_iter().enumerate() {
                            let p = &padded[(c * hp + row) * wp + x..][..3];
                            let w = |kx: usize| taps[(j * K + kx) * OC_BLOCK + l];
                            even += p[1] * w(1) + p[0] * w(3);
                            odd += p[2] * w(0) + p[1] * w(2);
                        }
                    }
                    out[(o * ho + oy) * wo + 2 * x] = act.apply(even);
                    out[(o * ho + oy) * wo + 2 * x + 1] = act.apply(odd);
                }
            }
        }
    }
}

/// The loop with AVX2 + FMA: per block of eight output channels and output row, the input row's
/// columns in register blocks of [`COLUMNS`], the remainder in one narrower block.
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.oc` a multiple of eight, and the slices the sizes the
/// caller checks (`padded` `[c_in][h + 2][w + 2]`, `weights` as [`layout`], `bias` `[oc]`,
/// `out` `[oc][2h][2w]`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn accumulate_avx2_fma(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    use std::arch::x86_64::*;
    let (full, rest) = (s.w / COLUMNS, s.w % COLUMNS);
    for ob in 0..s.oc / OC_BLOCK {
        let bias = _mm256_loadu_ps(bias.as_ptr().add(ob * OC_BLOCK));
        for oy in 0..2 * s.h {
            let (y, a) = (oy / 2, oy % 2);
            let at = Block {
                s,
                padded: padded.as_ptr(),
                weights: weights.as_ptr().add(weight_offset(s, ob, a, 0)),
                rows: phase_rows(a, y),
                bias,
                floor: _mm256_set1_ps(act.floor()),
                ob,
                oy,
            };
            for x0 in (0..full).map(|b| b * COLUMNS) {
                block::<COLUMNS>(&at, x0, out);
            }
            let x0 = full * COLUMNS;
            match rest {
                1 => block::<1>(&at, x0, out),
                2 => block::<2>(&at, x0, out),
                3 => block::<3>(&at, x0, out),
                4 => block::<4>(&at, x0, out),
                _ => {}
            }
        }
    }
}

/// What every register block of one (output channel block, output row) shares.
#[cfg(target_arch = "x86_64")]
struct Block<'a> {
    s: &'a TransposedShape,
    padded: *const f32,
    /// This block's and row phase's weights, input channel 0.
    weights: *const f32,
    rows: [(usize, usize); 2],
    bias: std::arch::x86_64::__m256,
    /// What every value is raised to as it is written ([`Activation::floor`]).
    floor: std::arch::x86_64::__m256,
    ob: usize,
    oy: usize,
}

/// Output columns `2 · x0 .. 2 · (x0 + P)` of row `at.oy`, eight output channels: `2P`
/// accumulators over every input channel's two rows, then written out channel by channel.
///
/// # Safety
/// As [`accumulate_avx2_fma`], and `x0 + P <= s.w`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn block<const P: usize>(at: &Block, x0: usize, out: &mut [f32]) {
    use std::arch::x86_64::*;
    let s = at.s;
    let (hp, wp) = (s.h + 2, s.w + 2);
    let (ho, wo) = (2 * s.h, 2 * s.w);
    let mut even = [at.bias; P];
    let mut odd = [at.bias; P];
    let mut w = at.weights;
    for c in 0..s.c_in {
        for (row, _) in at.rows {
            // SAFETY: row < h + 2 and x0 + P + 1 < w + 2: padded columns x0 ..= x0 + P + 1.
            let p = at.padded.add((c * hp + row) * wp + x0);
            let tap = |kx: usize| _mm256_loadu_ps(w.add(kx * OC_BLOCK));
            let (w0, w1, w2, w3) = (tap(0), tap(1), tap(2), tap(3));
            // Padded column x0 + i is input column x0 + i - 1: it feeds even output column
            // i - 1 (kernel column 1) and i (column 3), odd column i - 2 (column 0) and i - 1
            // (column 2), of this block's.
            for i in 0..P + 2 {
                let v = _mm256_broadcast_ss(&*p.add(i));
                if (1..=P).contains(&i) {
                    even[i - 1] = _mm256_fmadd_ps(v, w1, even[i - 1]);
                    odd[i - 1] = _mm256_fmadd_ps(v, w2, odd[i - 1]);
                }
                if i < P {
                    even[i] = _mm256_fmadd_ps(v, w3, even[i]);
                }
                if i >= 2 {
                    odd[i - 2] = _mm256_fmadd_ps(v, w0, odd[i - 2]);
                }
            }
            w = w.add(K * OC_BLOCK);
        }
    }
    // Lanes are output channels: through a small buffer into the channels' rows (NCHW).
    let mut columns = [[0.0f32; OC_BLOCK]; 2 * COLUMNS];
    for k in 0..P {
        _mm256_storeu_ps(
            columns[2 * k].as_mut_ptr(),
            _mm256_max_ps(at.floor, even[k]),
        );
        _mm256_storeu_ps(
            columns[2 * k + 1].as_mut_ptr(),
            _mm256_max_ps(at.floor, odd[k]),
        );
    }
    for l in 0..OC_BLOCK {
        let o = at.ob * OC_BLOCK + l;
        let dst = &mut out[(o * ho + at.oy) * wo + 2 * x0..][..2 * P];
        for (q, value) in dst.iter_mut().enumerate() {
            *value = columns[q][l];
        }
    }
}
