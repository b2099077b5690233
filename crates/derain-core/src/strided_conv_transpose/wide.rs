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
#[cfg(target_arch = "x86_64")]
use crate::vector::{host_runs_avx512, Avx2, Avx2Pair, Avx512, F32Vector};

/// The fewest output channels per vector, eight f32 lanes (AVX2): the loop takes any multiple.
pub(super) const OC_BLOCK: usize = 8;
/// Input columns per register block with eight lanes: `2 · 5` accumulators, four weight vectors
/// and one broadcast use 15 of AVX2's 16 vector registers; the narrowest block above the
/// remainder's.
const COLUMNS: usize = 5;
/// Input columns per register block with sixteen lanes: `2 · 10` accumulators, four weight
/// vectors and one broadcast, 25 of AVX-512's 32 registers.
const WIDE_COLUMNS: usize = 10;
/// The most lanes a vector has ([`crate::vector::Avx512`]).
const MAX_LANES: usize = 16;

/// The OIHW kernel `[oc][c_in][ky][kx]` as the loops read it: `[oc / L][a][c_in][j][kx][L]` for
/// `L = s.lanes`, output block `ob`, row phase `a` and the `j`-th (input row, kernel row) pair of
/// [`phase_rows`], the four kernel columns' weights of `L` output channels.
pub(super) fn layout(s: &TransposedShape, kernel: &[f32]) -> Vec<f32> {
    let lanes = s.lanes;
    let mut out = Vec::with_capacity(kernel.len());
    for ob in 0..s.oc / lanes {
        for a in 0..2 {
            for c in 0..s.c_in {
                for (_, ky) in phase_rows(a, 0) {
                    for kx in 0..K {
                        for o in ob * lanes..(ob + 1) * lanes {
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
    ((ob * 2 + a) * s.c_in + c) * 2 * K * s.lanes
}

/// The loop in plain Rust (the tests' second opinion; the op runs a vector loop).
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
    let lanes = s.lanes;
    for ob in 0..s.oc / lanes {
        for oy in 0..ho {
            let (y, a) = (oy / 2, oy % 2);
            for x in 0..s.w {
                for l in 0..lanes {
                    let o = ob * lanes + l;
                    let (mut even, mut odd) = (bias[o], bias[o]);
                    for c in 0..s.c_in {
                        let taps = &weights[weight_offset(s, ob, a, c)..][..2 * K * lanes];
                        for (j, (row, _)) in phase_rows(a, y).into_iter().enumerate() {
                            let p = &padded[(c * hp + row) * wp + x..][..3];
                            let w = |kx: usize| taps[(j * K + kx) * lanes + l];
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

/// The loop for `s.lanes` output channels per vector: AVX-512 for sixteen where the CPU has it,
/// two AVX2 registers per vector for sixteen where it does not, AVX2 for eight.
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.oc` a multiple of `s.lanes`, and the slices the sizes the
/// caller checks (`padded` `[c_in][h + 2][w + 2]`, `weights` as [`layout`], `bias` `[oc]`,
/// `out` `[oc][2h][2w]`).
#[cfg(target_arch = "x86_64")]
pub(super) unsafe fn accumulate_vectors(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    match s.lanes {
        16 if host_runs_avx512() => accumulate_avx512(s, padded, weights, bias, act, out),
        16 => accumulate_avx2_pair(s, padded, weights, bias, act, out),
        _ => accumulate_avx2_fma(s, padded, weights, bias, act, out),
    }
}

/// Eight lanes, AVX2 + FMA, blocks of [`COLUMNS`].
///
/// # Safety
/// As [`accumulate_vectors`], with `s.lanes` 8.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_fma(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx2, COLUMNS>(s, padded, weights, bias, act, out)
}

/// Sixteen lanes, AVX-512, blocks of [`WIDE_COLUMNS`].
///
/// # Safety
/// As [`accumulate_vectors`], with `s.lanes` 16 and AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn accumulate_avx512(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx512, WIDE_COLUMNS>(s, padded, weights, bias, act, out)
}

/// Sixteen lanes as two AVX2 registers each, with the AVX-512 loop's blocking (the tests run it
/// in place of [`accumulate_avx512`] on a CPU without AVX-512).
///
/// # Safety
/// As [`accumulate_vectors`], with `s.lanes` 16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_pair(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    accumulate::<Avx2Pair, WIDE_COLUMNS>(s, padded, weights, bias, act, out)
}

/// Per block of `V::LANES` output channels and output row, the input row's columns in register
/// blocks of `P`, then of [`COLUMNS`], the remainder in one narrower block.
///
/// # Safety
/// As [`accumulate_vectors`], with `s.lanes == V::LANES`, the CPU having `V`'s features, and
/// `P` a multiple of [`COLUMNS`] no wider than [`WIDE_COLUMNS`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn accumulate<V: F32Vector, const P: usize>(
    s: &TransposedShape,
    padded: &[f32],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    debug_assert_eq!(s.lanes, V::LANES);
    let lanes = V::LANES;
    let (full, rest) = (s.w / P, s.w % P);
    for ob in 0..s.oc / lanes {
        let bias = V::load(bias.as_ptr().add(ob * lanes));
        for oy in 0..2 * s.h {
            let (y, a) = (oy / 2, oy % 2);
            let at = Block {
                s,
                padded: padded.as_ptr(),
                weights: weights.as_ptr().add(weight_offset(s, ob, a, 0)),
                rows: phase_rows(a, y),
                bias,
                floor: V::splat(act.floor()),
                ob,
                oy,
            };
            for x0 in (0..full).map(|b| b * P) {
                block::<V, P>(&at, x0, out);
            }
            let (mut x0, mut rest) = (full * P, rest);
            while rest >= COLUMNS {
                block::<V, COLUMNS>(&at, x0, out);
                x0 += COLUMNS;
                rest -= COLUMNS;
            }
            match rest {
                1 => block::<V, 1>(&at, x0, out),
                2 => block::<V, 2>(&at, x0, out),
                3 => block::<V, 3>(&at, x0, out),
                4 => block::<V, 4>(&at, x0, out),
                _ => {}
            }
        }
    }
}

/// What every register block of one (output channel block, output row) shares.
#[cfg(target_arch = "x86_64")]
struct Block<'a, V> {
    s: &'a TransposedShape,
    padded: *const f32,
    /// This block's and row phase's weights, input channel 0.
    weights: *const f32,
    rows: [(usize, usize); 2],
    bias: V,
    /// What every value is raised to as it is written ([`Activation::floor`]).
    floor: V,
    ob: usize,
    oy: usize,
}

/// Output columns `2 · x0 .. 2 · (x0 + P)` of row `at.oy`, `V::LANES` output channels: `2P`
/// accumulators over every input channel's two rows, then written out channel by channel.
///
/// # Safety
/// As [`accumulate`], and `x0 + P <= s.w`, `P <= WIDE_COLUMNS`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn block<V: F32Vector, const P: usize>(at: &Block<V>, x0: usize, out: &mut [f32]) {
    let s = at.s;
    let lanes = V::LANES;
    let (hp, wp) = (s.h + 2, s.w + 2);
    let (ho, wo) = (2 * s.h, 2 * s.w);
    let mut even = [at.bias; P];
    let mut odd = [at.bias; P];
    let mut w = at.weights;
    for c in 0..s.c_in {
        for (row, _) in at.rows {
            // SAFETY: row < h + 2 and x0 + P + 1 < w + 2: padded columns x0 ..= x0 + P + 1.
            let p = at.padded.add((c * hp + row) * wp + x0);
            let tap = |kx: usize| V::load(w.add(kx * lanes));
            let (w0, w1, w2, w3) = (tap(0), tap(1), tap(2), tap(3));
            // Padded column x0 + i is input column x0 + i - 1: it feeds even output column
            // i - 1 (kernel column 1) and i (column 3), odd column i - 2 (column 0) and i - 1
            // (column 2), of this block's.
            for i in 0..P + 2 {
                let v = V::broadcast(p.add(i));
                if (1..=P).contains(&i) {
                    even[i - 1] = even[i - 1].mul_add(v, w1);
                    odd[i - 1] = odd[i - 1].mul_add(v, w2);
                }
                if i < P {
                    even[i] = even[i].mul_add(v, w3);
                }
                if i >= 2 {
                    odd[i - 2] = odd[i - 2].mul_add(v, w0);
                }
            }
            w = w.add(K * lanes);
        }
    }
    // Lanes are output channels: through a small buffer into the channels' rows (NCHW).
    let mut columns = [0.0f32; MAX_LANES * 2 * WIDE_COLUMNS];
    for k in 0..P {
        let dst = columns.as_mut_ptr().add(2 * k * lanes);
        even[k].at_least(at.floor).store(dst);
        odd[k].at_least(at.floor).store(dst.add(lanes));
    }
    for l in 0..lanes {
        let o = at.ob * lanes + l;
        let dst = &mut out[(o * ho + at.oy) * wo + 2 * x0..][..2 * P];
        for (q, value) in dst.iter_mut().enumerate() {
            *value = columns[q * lanes + l];
        }
    }
}
