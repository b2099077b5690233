//! A 1×1 convolution over the concatenation of its inputs, as a tract op: derain_net's skip mixes
//! (`Concat` of the decoder's and the encoder's maps, then a 1×1 `Conv`), with the pixels in the
//! vector lanes and no concatenated copy.
//!
//! tract 0.23 declutters a 1×1 convolution into an `EinSum`, splits it over the `Concat`, and runs
//! each half as a matrix product whose rows are the pixels: it first packs (transposes) the NCHW
//! activations, and on the 2-core Zen 4 that packing cost as much as the product itself (fuse.5 of
//! the shipped model: 0.46 ms packing + 0.46 ms product for 17 MFLOP). In NCHW a channel's pixels
//! are already contiguous: here blocks of three 8-pixel vectors × four output channels (twelve
//! accumulators in registers) take, per input channel, three loads and four broadcast weights,
//! over tiles of 96 pixels copied out of the input planes first ([`TILE`]). With AVX-512
//! (`vector.rs`) the vectors hold sixteen pixels and each weight is broadcast from memory.
//! Exact fp32 apart from the order of the sums.
//!
//! It replaces, before tract's declutter turns it into an `EinSum`, a `Conv` where it fits
//! ([`eligible`]): f32, NCHW, one group, a 1×1 kernel, stride 1, no padding, batch 1, a map of at
//! least [`MIN_PIXELS`], constant weights and bias, a CPU with AVX2 and FMA; a `Concat` along the channels feeding only it is
//! absorbed (its inputs become this op's).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::TypedConcat;

use crate::direct_conv::{
    batch_one_f32_map, host_has_avx2_fma, plain_conv, replace_with_ops_reading, Activation,
    ConstantWeights, DirectLoop, DirectOp,
};
#[cfg(target_arch = "x86_64")]
use crate::vector::{host_runs_avx512, Avx2, Avx2Pair, Avx512, F32Vector};

/// Output channels per register block.
const CHANNELS: usize = 4;
/// Pixel vectors per register block: `4 × 3` accumulators, three loads, one broadcast.
const VECTORS: usize = 3;

/// The smallest map worth this op. tract's product packs (transposes) the activations first, which
/// costs most on wide maps. With the weights loaded as broadcast vectors ([`layout`]) this op
/// takes the shipped model's 32² and 64² mixes from tract too (node profile of the 2-core Zen 3,
/// three alternating rounds, the mix's nodes added up: 32² 0.57-0.61 → 0.41-0.43 ms, 64²
/// 0.66-0.76 → 0.45-0.48; the 128² one, already this op's, 0.73-0.77 → 0.60-0.68 with the vector
/// weights), and leaves the 16² one (256 input channels), where tract stays ahead (0.37-0.40
/// against 0.47-0.48). Before the vector weights the 2-core Zen 4 had this op behind tract at 64²
/// (0.55 against 0.46 ms) and level at 32² (0.47 against 0.41-0.50).
const MIN_PIXELS: usize = 1024;

/// Inputs `[1, c_i, h, w]` (their channels concatenated in order), output `[1, oc, h, w]`;
/// `lanes` pixels per vector (8 for AVX2, 16 for AVX-512: [`crate::VectorWidth`]), which the weights
/// are laid out for ([`PointwiseShape::copies`]).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct PointwiseShape {
    pub channels: TVec<usize>,
    pub h: usize,
    pub w: usize,
    pub oc: usize,
    pub lanes: usize,
}

impl PointwiseShape {
    /// How many copies of each weight of a full block of [`CHANNELS`] [`layout`] writes: a
    /// vector's worth with eight lanes, loaded as a plain vector (on AMD's Zen a broadcast from
    /// memory also takes a shuffle: see [`layout`]), one with sixteen, broadcast from memory (a
    /// plain load on Intel's cores; sixteen copies would take the 32² mix's weights from 32 KiB
    /// to 512 KiB, past L1 and L2's share).
    fn copies(&self) -> usize {
        if self.lanes == 8 {
            8
        } else {
            1
        }
    }

    fn c_in(&self) -> usize {
        self.channels.iter().sum()
    }

    fn pixels(&self) -> usize {
        self.h * self.w
    }
}

/// The 1×1 convolution, its constant weights laid out once, at plan time: the kernel as
/// [`layout`] writes it, the bias `[oc]`.
pub type PointwiseConv = DirectOp<PointwiseShape>;

impl PointwiseConv {
    /// The op for `shape` from an OIHW `kernel` `[oc, c_in, 1, 1]` and a `bias` of `oc` values,
    /// one value, or none.
    pub fn new(shape: PointwiseShape, kernel: &Tensor, bias: &Tensor) -> TractResult<Self> {
        ensure!(
            shape.oc > 0 && shape.c_in() > 0 && shape.pixels() > 0 && matches!(shape.lanes, 8 | 16),
            "unsupported shape {shape:?}"
        );
        let (oc, c_in) = (shape.oc, shape.c_in());
        let constants =
            ConstantWeights::new(kernel, bias, oc * c_in, oc, |kernel| layout(&shape, kernel))?;
        Ok(PointwiseConv { shape, constants })
    }
}

impl DirectLoop for PointwiseShape {
    const NAME: &'static str = "PointwiseConv";

    fn describe(&self) -> String {
        format!(
            "{:?} × {}×{} → {} ({} lanes)",
            self.channels.as_slice(),
            self.h,
            self.w,
            self.oc,
            self.lanes
        )
    }

    fn input_lens(&self) -> TVec<usize> {
        self.channels.iter().map(|c| c * self.pixels()).collect()
    }

    fn output_shape(&self) -> [usize; 4] {
        [1, self.oc, self.h, self.w]
    }

    fn run(&self, xs: &[&[f32]], weights: &[f32], bias: &[f32], act: Activation, out: &mut [f32]) {
        run(self, xs, weights, bias, act, out)
    }
}

/// The shape a tract `Conv` node would hand this op and the outlets it reads (the `Concat`'s
/// inputs where one along the channels feeds only it), or None where it does not fit.
pub(crate) fn eligible(
    model: &TypedModel,
    node: &TypedNode,
    lanes: usize,
) -> Option<(PointwiseShape, TVec<OutletId>)> {
    let (conv, [c_in, h, w]) = plain_conv(model, node)?;
    let spec = &conv.pool_spec;
    if spec.kernel_shape.as_slice() != [1, 1]
        || spec.strides().iter().any(|&s| s != 1)
        || !host_has_avx2_fma()
    {
        return None;
    }
    let unpadded = spec
        .computed_padding(&[h, w])
        .iter()
        .zip([h, w])
        .all(|(p, n)| p.pad_before == 0 && p.pad_after == 0 && p.convoluted == n);
    let oc = conv.output_channels();
    let output = model.outlet_fact(OutletId::new(node.id, 0)).ok()?;
    if !unpadded || h * w < MIN_PIXELS || output.shape.as_concrete() != Some(&[1, oc, h, w][..]) {
        return None;
    }
    let (inputs, channels) =
        concat_parts(model, node.inputs[0]).unwrap_or_else(|| (tvec![node.inputs[0]], tvec![c_in]));
    let shape = PointwiseShape {
        channels,
        h,
        w,
        oc,
        lanes,
    };
    matches!(lanes, 8 | 16).then_some((shape, inputs))
}

/// The inputs of a `Concat` along the channels of f32 `[1, c, h, w]` maps that produces `outlet`
/// and feeds nothing else, with their channel counts.
fn concat_parts(model: &TypedModel, outlet: OutletId) -> Option<(TVec<OutletId>, TVec<usize>)> {
    let node = model.node(outlet.node);
    let concat = node.op_as::<TypedConcat>()?;
    if concat.axis != 1 || model.outlet_successors(outlet).len() != 1 {
        return None;
    }
    let channels = node
        .inputs
        .iter()
        .map(|&input| batch_one_f32_map(model, input).map(|[c, _, _]| c))
        .collect::<Option<TVec<usize>>>()?;
    Some((node.inputs.iter().copied().collect(), channels))
}

/// Replaces every eligible `Conv` of a typed (not yet decluttered) `model` whose kernel and bias
/// are constants by [`PointwiseConv`] with `lanes` pixels per vector; returns how many were
/// replaced.
pub(crate) fn use_pointwise_convs(model: &mut TypedModel, lanes: usize) -> TractResult<usize> {
    let eligible = |model: &TypedModel, node: &TypedNode| eligible(model, node, lanes);
    replace_with_ops_reading(model, eligible, PointwiseConv::new)
}

/// The OIHW kernel `[oc][c_in]` as `[oc / 4][c_in][4][copies]` for the blocks of [`CHANNELS`]
/// output channels, each weight repeated [`PointwiseShape::copies`] times (across the eight lanes
/// of AVX2, once for AVX-512), then `[c_in][rest]` for the `oc % 4` channels left; [`weight`] says
/// where each value went (its first copy).
///
/// The repeated weights are loaded as plain vectors: a broadcast from memory costs the loop's
/// vector pipes a shuffle besides the load, and with four of them for every twelve multiply-adds
/// the 1×1 loop ran 25-30% slower (a stand-alone copy of the loop, one core of the 2-core Zen 3:
/// 32 → 16 channels over 128² pixels 0.56 → 0.44 ms, 256 → 128 over 16² 0.40 → 0.30 ms). Eight
/// times the bytes: 16 KiB for the shipped model's 128² mix.
fn layout(s: &PointwiseShape, kernel: &[f32]) -> Vec<f32> {
    let c_in = s.c_in();
    let mut out = vec![0.0f32; weights_len(s)];
    let full = s.oc - s.oc % CHANNELS;
    for o in 0..s.oc {
        for c in 0..c_in {
            let value = kernel[o * c_in + c];
            let at = weight(s, o, c);
            let copies = if o < full { s.copies() } else { 1 };
            out[at..at + copies].fill(value);
        }
    }
    out
}

/// How many floats [`layout`] writes.
fn weights_len(s: &PointwiseShape) -> usize {
    let full = s.oc - s.oc % CHANNELS;
    s.c_in() * (full * s.copies() + (s.oc - full))
}

/// Where [`layout`] puts output channel `o`'s weight for input channel `c` (the first of its
/// copies in a full block).
fn weight(s: &PointwiseShape, o: usize, c: usize) -> usize {
    let (c_in, full) = (s.c_in(), s.oc - s.oc % CHANNELS);
    if o < full {
        (((o / CHANNELS) * c_in + c) * CHANNELS + o % CHANNELS) * s.copies()
    } else {
        full * c_in * s.copies() + c * (s.oc - full) + (o - full)
    }
}

/// The inputs' channel planes into `out` `[oc, pixels]`, with the weights of [`layout`], each
/// value written through `act`.
fn run(
    s: &PointwiseShape,
    xs: &[&[f32]],
    weights: &[f32],
    bias: &[f32],
    act: Activation,
    out: &mut [f32],
) {
    assert_eq!(xs.len(), s.channels.len());
    for (x, c) in xs.iter().zip(&s.channels) {
        assert_eq!(x.len(), c * s.pixels());
    }
    assert_eq!(weights.len(), weights_len(s));
    assert_eq!(bias.len(), s.oc);
    assert_eq!(out.len(), s.oc * s.pixels());
    let planes: Vec<&[f32]> = xs.iter().flat_map(|x| x.chunks_exact(s.pixels())).collect();
    let operands = Operands {
        s,
        planes: &planes,
        weights,
        bias,
        act,
    };
    #[cfg(target_arch = "x86_64")]
    {
        if host_has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (and AVX-512 where that loop runs); the sizes are
            // checked above.
            unsafe {
                match s.lanes {
                    16 if host_runs_avx512() => accumulate_avx512(&operands, out),
                    16 => accumulate_avx2_pair(&operands, out),
                    _ => accumulate_avx2_fma(&operands, out),
                }
            }
            return;
        }
    }
    accumulate_portable(&operands, out, 0..s.pixels(), 0..s.oc);
}

/// What both loops read: the input channel planes (`[pixels]` each), the weights of [`layout`],
/// the bias `[oc]`, and the activation each value is written through.
struct Operands<'a> {
    s: &'a PointwiseShape,
    planes: &'a [&'a [f32]],
    weights: &'a [f32],
    bias: &'a [f32],
    act: Activation,
}

/// Pixels `pixels` × output channels `channels` in plain Rust (the vector loops' remainders and
/// the tests' second opinion).
fn accumulate_portable(
    at: &Operands,
    out: &mut [f32],
    pixels: std::ops::Range<usize>,
    channels: std::ops::Range<usize>,
) {
    let s = at.s;
    for o in channels {
        for p in pixels.clone() {
            let mut sum = at.bias[o];
            for (c, plane) in at.planes.iter().enumerate() {
                sum += plane[p] * at.weights[weight(s, o, c)];
            }
            out[o * s.pixels() + p] = at.act.apply(sum);
        }
    }
}

/// Pixels per tile that [`accumulate`] copies out of the input planes first: four register
/// blocks of eight lanes wide (two of sixteen). The shipped model's three mixes on one core of the
/// 2-core Zen 3, the loop alone on warm inputs, best of 300 alternating calls: 32² (128 → 64
/// channels) 0.39-0.41 → 0.32-0.34 ms, 64² (64 → 32) 0.39-0.43 → 0.24-0.25, 128² (32 → 16)
/// 0.42-0.45 → 0.27-0.29 without → with the copy; tiles of 48 and 192 pixels were slower
/// (0.32/0.25/0.31 and 0.34/0.25/0.29). In the whole network (node profile, three alternating
/// rounds) the three nodes went 0.37-0.41 → 0.33-0.38, 0.41-0.43 → 0.34-0.37 and 0.54-0.65 →
/// 0.54-0.60 ms: their inputs come from L2 and L3 there.
const TILE: usize = 96;

/// Eight lanes, AVX2 + FMA, each weight loaded as a vector of its copies.
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.lanes` be 8, and the slices the sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_fma(operands: &Operands, out: &mut [f32]) {
    accumulate::<Avx2, 8>(operands, out)
}

/// Sixteen lanes, AVX-512, each weight broadcast from memory.
///
/// # Safety
/// The CPU must have AVX-512F, AVX2 and FMA, `s.lanes` be 16, and the slices the sizes [`run`]
/// checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn accumulate_avx512(operands: &Operands, out: &mut [f32]) {
    accumulate::<Avx512, 1>(operands, out)
}

/// Sixteen lanes as two AVX2 registers each (the tests run it in place of
/// [`accumulate_avx512`] on a CPU without AVX-512).
///
/// # Safety
/// The CPU must have AVX2 and FMA, `s.lanes` be 16, and the slices the sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2_pair(operands: &Operands, out: &mut [f32]) {
    accumulate::<Avx2Pair, 1>(operands, out)
}

/// The vector loop: tiles of [`TILE`] pixels, each copied from every input plane into one
/// contiguous scratch block, then register blocks of [`VECTORS`] vectors of pixels (then of
/// one) against every block of [`CHANNELS`] output channels; remainders portable. `COPIES` is
/// [`PointwiseShape::copies`].
///
/// Why the copy: the planes of a map are a power of two apart (64 KiB at 128², 16 KiB at 64²,
/// 4 KiB at 32²), so the same pixel of every input channel falls in the same L1 set, and 32 to 128
/// of them cannot stay in an 8-way cache between one block of output channels and the next.
///
/// # Safety
/// The CPU must have `V`'s features, `s.lanes == V::LANES`, `s.copies() == COPIES`, and the
/// slices the sizes [`run`] checks.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn accumulate<V: F32Vector, const COPIES: usize>(operands: &Operands, out: &mut [f32]) {
    let s = operands.s;
    let lanes = V::LANES;
    debug_assert!(s.lanes == lanes && s.copies() == COPIES && TILE.is_multiple_of(VECTORS * lanes));
    let full_channels = s.oc - s.oc % CHANNELS;
    let vector_end = s.pixels() - s.pixels() % lanes;
    let mut tile = vec![0.0f32; s.c_in() * TILE];
    let at = Block {
        s,
        weights: operands.weights.as_ptr(),
        bias: operands.bias,
        floor: operands.act.floor(),
    };
    for t0 in (0..vector_end).step_by(TILE) {
        let n = TILE.min(vector_end - t0);
        for (row, plane) in tile.chunks_exact_mut(TILE).zip(operands.planes) {
            row[..n].copy_from_slice(&plane[t0..t0 + n]);
        }
        let wide_end = n - n % (VECTORS * lanes);
        let mut p = 0;
        while p < n {
            let vectors = if p < wide_end { VECTORS } else { 1 };
            for o0 in (0..full_channels).step_by(CHANNELS) {
                if vectors == VECTORS {
                    block::<V, VECTORS, COPIES>(&at, &tile, p, t0, o0, out);
                } else {
                    block::<V, 1, COPIES>(&at, &tile, p, t0, o0, out);
                }
            }
            p += vectors * lanes;
        }
    }
    accumulate_portable(operands, out, 0..vector_end, full_channels..s.oc);
    accumulate_portable(operands, out, vector_end..s.pixels(), 0..s.oc);
}

/// What every register block shares.
#[cfg(target_arch = "x86_64")]
struct Block<'a> {
    s: &'a PointwiseShape,
    weights: *const f32,
    bias: &'a [f32],
    /// What every value is raised to as it is written ([`Activation::floor`]).
    floor: f32,
}

/// The tile's pixels `p .. p + V·lanes` (the map's `t0 + p ..`), output channels
/// `o0 .. o0 + CHANNELS`; `tile` is the input planes' copy, `[c_in][TILE]`.
///
/// # Safety
/// As [`accumulate`], `p + V·lanes <= TILE`, `t0 + p + V·lanes <= pixels` and
/// `o0 + CHANNELS <= oc`.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::needless_range_loop)] // constant-index accumulators stay in registers
unsafe fn block<V: F32Vector, const VS: usize, const COPIES: usize>(
    at: &Block,
    tile: &[f32],
    p: usize,
    t0: usize,
    o0: usize,
    out: &mut [f32],
) {
    let s = at.s;
    let lanes = V::LANES;
    let mut acc = [[V::zero(); VS]; CHANNELS];
    for o in 0..CHANNELS {
        let bias = V::splat(at.bias[o0 + o]);
        for v in 0..VS {
            acc[o][v] = bias;
        }
    }
    let weights = at.weights.add(o0 * s.c_in() * COPIES);
    for c in 0..s.c_in() {
        let row = tile.as_ptr().add(c * TILE + p);
        let x: [V; VS] = std::array::from_fn(|v| V::load(row.add(v * lanes)));
        let w = weights.add(c * CHANNELS * COPIES);
        for o in 0..CHANNELS {
            let wv = if COPIES == 1 {
                V::broadcast(w.add(o))
            } else {
                V::load(w.add(o * COPIES))
            };
            for v in 0..VS {
                acc[o][v] = acc[o][v].mul_add(wv, x[v]);
            }
        }
    }
    let floor = V::splat(at.floor);
    for o in 0..CHANNELS {
        let dst = out.as_mut_ptr().add((o0 + o) * s.pixels() + t0 + p);
        for v in 0..VS {
            acc[o][v].at_least(floor).store(dst.add(v * lanes));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values as values};

    #[test]
    fn both_loops_match_the_definition() {
        // the skip mix at two sizes, one input, remainders in pixels (5×7) and channels (6), and
        // maps of several tiles: 221 pixels end in a wide block and five left, 110 in one vector
        // and six left
        for (channels, h, w, oc) in [
            (tvec![16, 16], 8, 8, 16),
            (tvec![64, 64], 4, 4, 128),
            (tvec![5], 5, 7, 6),
            (tvec![3, 2, 4], 6, 9, 9),
            (tvec![8, 5], 13, 17, 6),
            (tvec![4, 4], 10, 11, 8),
            (tvec![6], 9, 16, 5),
        ] {
            // eight lanes (AVX2) and sixteen (AVX-512, or two AVX2 registers per vector without
            // it), each with its own layout
            for lanes in [8, 16] {
                let s = PointwiseShape {
                    channels: channels.clone(),
                    h,
                    w,
                    oc,
                    lanes,
                };
                let xs: Vec<Vec<f32>> = s
                    .channels
                    .iter()
                    .enumerate()
                    .map(|(i, c)| values(c * s.pixels(), 1 + i as u32))
                    .collect();
                let kernel = values(oc * s.c_in(), 7);
                let bias = values(oc, 8);
                let concat: Vec<f32> = xs.concat();
                let mut want = vec![0.0f32; oc * s.pixels()];
                for o in 0..oc {
                    for p in 0..s.pixels() {
                        let mut sum = bias[o] as f64;
                        for c in 0..s.c_in() {
                            sum +=
                                concat[c * s.pixels() + p] as f64 * kernel[o * s.c_in() + c] as f64;
                        }
                        want[o * s.pixels() + p] = sum as f32;
                    }
                }
                // the op's own layout, from the constructor
                let op = PointwiseConv::new(
                    s.clone(),
                    &Tensor::from_shape(&[oc, s.c_in(), 1, 1], &kernel).unwrap(),
                    &Tensor::from_shape(&[oc], &bias).unwrap(),
                )
                .unwrap();
                let laid_out = op.constants.weights();
                let weights = layout(&s, &kernel);
                assert_eq!(weights, laid_out);
                let refs: Vec<&[f32]> = xs.iter().map(|x| x.as_slice()).collect();
                let planes: Vec<&[f32]> = concat.chunks_exact(s.pixels()).collect();
                for act in [Activation::Identity, Activation::Relu] {
                    let want: Vec<f32> = want.iter().map(|&v| act.apply(v)).collect();
                    let mut dispatched = vec![f32::NAN; want.len()];
                    run(&s, &refs, &laid_out, &bias, act, &mut dispatched);
                    let mut portable = vec![f32::NAN; want.len()];
                    let operands = Operands {
                        s: &s,
                        planes: &planes,
                        weights: &weights,
                        bias: &bias,
                        act,
                    };
                    accumulate_portable(&operands, &mut portable, 0..s.pixels(), 0..oc);
                    for (name, got) in [("dispatched", &dispatched), ("portable", &portable)] {
                        let worst = max_abs_difference(got, &want);
                        assert!(
                            worst <= 1e-5,
                            "{name} {act:?} {s:?}: max abs difference {worst}"
                        );
                    }
                }
            }
        }
    }
}
