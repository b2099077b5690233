//! A lane convolution's last few output channels, with the output pixels in the vector lanes.
//!
//! Where `oc` is not a multiple of the lanes, the channel-lane loop pads its last block with zero
//! weights: PilotNet's 36-channel layer is four blocks of eight and a fifth with four real
//! channels, so a tenth of that layer's multiply-adds (its largest: half of PilotNet) are of
//! zeros; with AVX-512's sixteen lanes its 24 channels waste a quarter. Those `r` channels are
//! computed here one output row at a time with `lanes` neighbouring output pixels in a vector
//! instead: per kernel tap, one load of input pixels and one broadcast weight per channel, no
//! zeros but in the row's last vector.
//!
//! With a stride above one those input pixels are `stride` apart, so the input is first split by
//! column phase ([`split`]): `[c][y][phase][i] = padded[c][y][i · stride + phase]`, where tap
//! `kx` of output pixel `p` is `[kx % stride][p + kx / stride]`: consecutive floats.

use super::LaneConvShape;
#[cfg(target_arch = "x86_64")]
use crate::vector::F32Vector;

/// Vectors of output pixels per register block: `4 × 2` accumulators, two input vectors and a
/// broadcast weight of AVX2's sixteen registers (eight accumulators keep both FMA units busy).
/// Three vectors (`4 × 3` accumulators, sixteen registers with the inputs and the weight) made
/// the compiler spill and shuffle registers: 74 µs for PilotNet's tail instead of 48.
#[cfg(target_arch = "x86_64")]
const VECTORS: usize = 2;
/// Output channels per register block; more are done in several passes over the row.
#[cfg(target_arch = "x86_64")]
const CHANNELS: usize = 4;

/// How many of the last output channels are computed here: `oc % lanes` where that block would
/// be at least half zeros and its row takes fewer multiply-adds in pixel lanes (one per channel
/// and vector of `lanes` pixels) than in channel lanes (one per pixel), else 0. A code layer's
/// single output pixel stays in channel lanes.
pub(super) fn channels(s: &LaneConvShape) -> usize {
    let r = s.oc % s.lanes;
    let cheaper = r * s.w_out().div_ceil(s.lanes) < s.w_out();
    if r > 0 && 2 * r <= s.lanes && cheaper {
        r
    } else {
        0
    }
}

/// Floats in one phase row of [`split`]: every vector of the output row, plus the taps past it.
fn phase_row(s: &LaneConvShape) -> usize {
    s.w_out().div_ceil(s.lanes) * s.lanes + (s.kw - 1) / s.stride
}

/// The padded input `[c_in][padded_h][padded_w]` as `[c_in][padded_h][stride][phase_row]` in
/// `out` (resized to that), zeros past the row (read only by the last vector's lanes past
/// `w_out`, never written out). Stride 2 is split by vectors ([`F32Vector::deinterleave`]): the
/// compiler's code for a scalar loop took 31-56 µs of PilotNet's 36-channel layer, about what
/// the tail saves there.
///
/// # Safety
/// The CPU must have `V`'s features; `padded` is `[c_in][padded_h][padded_w]`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn split<V: F32Vector>(s: &LaneConvShape, padded: &[f32], out: &mut Vec<f32>) {
    let (wp, stride, pw, lanes) = (s.padded_w(), s.stride, phase_row(s), V::LANES);
    out.resize(s.c_in * s.padded_h() * stride * pw, 0.0);
    for (src, dst) in padded
        .chunks_exact(wp)
        .zip(out.chunks_exact_mut(stride * pw))
    {
        // Values of each phase row written by vectors.
        let mut done = 0;
        if stride == 2 {
            let (even, odd) = dst.split_at_mut(pw);
            while 2 * (done + lanes) <= wp && done + lanes <= pw {
                let first = V::load(src.as_ptr().add(2 * done));
                let [e, o] = first.deinterleave(V::load(src.as_ptr().add(2 * done + lanes)));
                e.store(even.as_mut_ptr().add(done));
                o.store(odd.as_mut_ptr().add(done));
                done += lanes;
            }
        }
        for (phase, dst) in dst.chunks_exact_mut(pw).enumerate() {
            // A column past the last window (a stride's remainder) is never read.
            let values = src.len().saturating_sub(phase).div_ceil(stride).min(pw);
            let (row, past) = dst.split_at_mut(values);
            if done < values {
                let rest = src[phase + done * stride..].iter().step_by(stride);
                for (d, &v) in row[done..].iter_mut().zip(rest) {
                    *d = v;
                }
            }
            past.fill(0.0);
        }
    }
}

/// Output channels `oc - channels(s) .. oc` of every output row into `out` `[oc, h_out, w_out]`,
/// from [`split`]'s input, the lane conv's weights and padded `bias`, each value raised to
/// `floor`.
///
/// # Safety
/// The CPU must have `V`'s features, `s.lanes == V::LANES`, `channels(s) > 0`, `split` the
/// length [`split`] makes, and `weights`, `bias`, `out` the sizes `super::run` checks.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn rows<V: F32Vector>(
    s: &LaneConvShape,
    split: &[f32],
    weights: &[f32],
    bias: &[f32],
    floor: f32,
    out: &mut [f32],
) {
    debug_assert_eq!(s.lanes, V::LANES);
    debug_assert_eq!(split.len(), s.c_in * s.padded_h() * s.stride * phase_row(s));
    let first = s.oc - channels(s);
    let taps = s.c_in * s.kh * s.kw;
    let at = Tail {
        s,
        split: split.as_ptr(),
        // The last block's weights `[c_in][kh][kw][lanes]`, its first `channels(s)` lanes real.
        weights: weights.as_ptr().add(first / s.lanes * taps * s.lanes),
        bias,
        floor,
        first,
    };
    let vectors = s.w_out().div_ceil(s.lanes);
    for oy in 0..s.h_out() {
        for c0 in (first..s.oc).step_by(CHANNELS) {
            let mut v0 = 0;
            while v0 < vectors {
                match (s.oc - c0, vectors - v0) {
                    (1, 1) => block::<V, 1, 1>(&at, oy, c0, v0, out),
                    (1, _) => block::<V, 1, VECTORS>(&at, oy, c0, v0, out),
                    (2, 1) => block::<V, 2, 1>(&at, oy, c0, v0, out),
                    (2, _) => block::<V, 2, VECTORS>(&at, oy, c0, v0, out),
                    (3, 1) => block::<V, 3, 1>(&at, oy, c0, v0, out),
                    (3, _) => block::<V, 3, VECTORS>(&at, oy, c0, v0, out),
                    (_, 1) => block::<V, CHANNELS, 1>(&at, oy, c0, v0, out),
                    (_, _) => block::<V, CHANNELS, VECTORS>(&at, oy, c0, v0, out),
                }
                v0 += VECTORS;
            }
        }
    }
}

/// What every register block of the tail shares.
#[cfg(target_arch = "x86_64")]
struct Tail<'a> {
    s: &'a LaneConvShape,
    split: *const f32,
    weights: *const f32,
    /// Padded to the blocks.
    bias: &'a [f32],
    floor: f32,
    /// The first output channel of the tail (a multiple of the lanes).
    first: usize,
}

/// Output channels `c0 .. c0 + C` of output row `oy`, pixels `v0 · lanes ..` in `N` vectors:
/// `C · N` accumulators over every input channel and tap, stored straight into the channels'
/// rows where a vector is whole, through a buffer where it runs past `w_out`.
///
/// # Safety
/// As [`rows`]; `c0 + C <= oc` and `v0 + N` at most the row's vectors.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn block<V: F32Vector, const C: usize, const N: usize>(
    at: &Tail,
    oy: usize,
    c0: usize,
    v0: usize,
    out: &mut [f32],
) {
    let s = at.s;
    let lanes = V::LANES;
    let (ho, wo, pw) = (s.h_out(), s.w_out(), phase_row(s));
    let lane = c0 - at.first;
    let mut acc = [[V::zero(); N]; C];
    for c in 0..C {
        let bias = V::broadcast(at.bias.as_ptr().add(c0 + c));
        acc[c] = [bias; N];
    }
    let mut tap = 0;
    for ci in 0..s.c_in {
        for ky in 0..s.kh {
            // SAFETY: oy · stride + ky < padded_h; every vector's lanes end inside the phase row
            // (v0 + N) · lanes + kx / stride <= phase_row.
            let row = at
                .split
                .add((ci * s.padded_h() + oy * s.stride + ky) * s.stride * pw + v0 * lanes);
            // Phase by phase, so that no tap divides by the stride (a division per tap took
            // longer than its multiply-adds).
            for phase in 0..s.stride.min(s.kw) {
                let (mut kx, mut pixels) = (phase, row.add(phase * pw));
                while kx < s.kw {
                    let x: [V; N] = std::array::from_fn(|v| V::load(pixels.add(v * lanes)));
                    let weights = at.weights.add((tap + kx) * lanes + lane);
                    for c in 0..C {
                        let w = V::broadcast(weights.add(c));
                        for v in 0..N {
                            acc[c][v] = acc[c][v].mul_add(x[v], w);
                        }
                    }
                    kx += s.stride;
                    pixels = pixels.add(1);
                }
            }
            tap += s.kw;
        }
    }
    let floor = V::splat(at.floor);
    for c in 0..C {
        let dst = out.as_mut_ptr().add(((c0 + c) * ho + oy) * wo);
        for v in 0..N {
            let x0 = (v0 + v) * lanes;
            let value = acc[c][v].at_least(floor);
            if x0 + lanes <= wo {
                value.store(dst.add(x0));
            } else {
                let mut last = [0.0f32; super::MAX_LANES];
                value.store(last.as_mut_ptr());
                std::ptr::copy_nonoverlapping(last.as_ptr(), dst.add(x0), wo - x0);
            }
        }
    }
}
