//! How a checked ONNX graph becomes the plan we run: a ConvTranspose rewrite on the ONNX graph
//! and two of tract's lowering choices, each measured on this project's networks.
//!
//! **ConvTranspose as one convolution.** tract 0.23 lowers `ConvTranspose` to a matrix product
//! producing every (output channel, kernel tap, input pixel) triple, then `DeconvSum`, a
//! scatter-add of those products into the output (with a slow element-by-element path for
//! inputs narrower than 16 pixels). A stride-`s` transposed convolution whose kernel is `s·t`
//! wide and whose padding makes the output exactly `s×` the input is `s²` ordinary `t×t`
//! convolutions, one per output phase (each output pixel of phase `(a, b)` sees exactly the
//! kernel taps congruent to it). All phases are computed by *one* convolution over the union of
//! their windows, with `s²·Cout` output channels; `DepthToSpace` interleaves them and one `Slice`
//! aligns them (the phases are placed among DepthToSpace's slots so that a constant shift
//! does it, see [`axis_placement`]). The multiply-adds are the same, the scatter is gone, and an
//! inference-mode `BatchNormalization` after the node is folded into the new weights.
//!
//! **Direct strided convolutions.** On the decluttered graph, before tract's codegen, the 4×4
//! stride-2 convolutions that fit (`strided_conv.rs`) and the 4×4 stride-2 `ConvTranspose`s
//! (`strided_conv_transpose.rs`: the few-channel output layer, and the decoder's layers with output
//! channels in eights, which the rewrite above then leaves alone, folding only their BatchNorm)
//! become this crate's own ops: direct loops with register-blocked accumulators, where tract's
//! wide, shallow matrix products over a gathered im2col (and, for the transposed one, a
//! scatter-add or the rewrite's `DepthToSpace` copies) ran at a fifth to two thirds of their rate.
//! Every other convolution with a kernel larger than one pixel (PilotNet's, derain_net's narrow last
//! layers) becomes `LaneConv` (`lane_conv.rs`, output channels in the vector lanes), and, before
//! the declutter, the 1×1 skip mixes over wide maps `PointwiseConv` (`pointwise_conv.rs`: pixels in
//! the lanes, the `Concat` before them absorbed, no packing of the activations). The ReLU after
//! each of them goes into its loop (`direct_conv::fuse_relus`).
//! On the 2-core Zen 4 they take the shipped model from about 1.9-2.2× onnxruntime's one-thread
//! time to 0.98-1.13×, and PilotNet from 1.8-2.3× to 0.78-1.12× (the crate's README).
//!
//! **Row-wise data movement.** After those, `narrow_axis_ops.rs` takes the running sums along a
//! last axis, the sums and means over interior axes and the concatenations of short pieces, the
//! guided output's box means, 2×2 block means and interleave, from tract's one-value-a-step loops
//! (on the shipped model 15.1-15.5 → 12.0-12.8 ms a frame, the 2-core AMD EPYC Zen 3). Before the
//! declutter, `window_sum.rs` puts one `WindowSum` in the place of each box sum the exporter
//! wrote as a running sum, four slices, two concatenations and a difference, and
//! `bilinear_upsample.rs` one `Upsample2` in the place of each axis of the 2× bilinear
//! upsampling (shifted copies, blends, an interleave).
//!
//! **Lowering knobs.** tract picks a direct spatial convolution for the 3-channel input layer and
//! eager im2col for 2×2 kernels; im2col with a lazily packed matrix product is faster for both
//! here.
//!
//! Measured with tract 0.23.10, release profile, one thread pinned to one core of the 2-core
//! AMD EPYC machine (`examples/op_profile.rs`, per-op times summed): derain_net width 16 went from
//! 26.1 to 23.6 ms a frame (onnxruntime 18.5 ms), width 32 from 80.3 to 73.4 ms (onnxruntime
//! 62.3 ms); criterion's numbers are in the crate's README. An earlier form of the rewrite, four
//! separate convolutions and a `Concat`, was slower than tract's own lowering.
//! [`crate::LoadOptions`] turns each choice off, for re-measuring on other tract versions and
//! machines.

use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::model::LoadOptions;

/// Declutters, optimises and plans `model` for a single-threaded CPU run.
pub(crate) fn optimize(
    model: TypedModel,
    options: &LoadOptions,
) -> TractResult<Arc<TypedRunnableModel>> {
    // tract's `into_optimized` is `declutter` then `optimize` (its codegen); the direct ops go in
    // between, where its `Conv` and `Deconv` nodes have their final form and are not lowered yet.
    // Decluttering reads none of the knobs scoped below, only the codegen does.
    let mut model = model;
    if options.exported_patterns {
        // before the declutter, which splits their slices per channel group
        crate::window_sum::use_window_sums(&mut model)?;
        crate::bilinear_upsample::use_bilinear_upsamples(&mut model)?;
    }
    if options.direct_strided_conv {
        // before the declutter, which turns 1×1 convolutions into `EinSum`s split over a `Concat`
        crate::pointwise_conv::use_pointwise_convs(&mut model, options.direct_lanes)?;
    }
    model.declutter()?;
    if options.direct_strided_conv {
        // The lane loop first: on a CPU with AVX2 + FMA it takes every convolution with a kernel
        // larger than a pixel, the encoder's 4×4 stride-2 layers included (faster there than the
        // strided loop, see strided_conv.rs); the strided loop takes them on other CPUs.
        crate::lane_conv::use_lane_convs(&mut model, options.direct_lanes)?;
        crate::strided_conv::use_direct_strided_convs(&mut model)?;
        crate::strided_conv_transpose::use_direct_conv_transposes(
            &mut model,
            options.direct_lanes,
        )?;
        // after the replacements: the ReLUs read their ops' outputs now
        use crate::direct_conv::fuse_relus;
        fuse_relus::<crate::strided_conv::StridedConvShape>(&mut model)?;
        fuse_relus::<crate::strided_conv_transpose::TransposedShape>(&mut model)?;
        fuse_relus::<crate::lane_conv::LaneConvShape>(&mut model)?;
        fuse_relus::<crate::pointwise_conv::PointwiseShape>(&mut model)?;
    }
    if options.narrow_axis_ops {
        crate::narrow_axis_ops::use_narrow_axis_ops(&mut model)?;
    }
    let plan = move || {
        model.optimize()?;
        model.into_runnable()
    };
    if !options.prefer_im2col {
        return plan();
    }
    // Scoped to this model's planning: other models and threads keep tract's defaults.
    tract_onnx::tract_core::knobs::KnobScope::new([
        ("TRACT_DISABLE_DIRECT_SPATIAL", "true"),
        ("TRACT_LAZY_IM2COL_MIN_KERNEL", "4"),
    ])?
    .enter(plan)
}

/// Replaces every node of `model` for which `find` gives the outlets a new op reads and that op
/// (in eval order, each node's match read on the graph as the earlier replacements left it);
/// returns how many. The one loop behind every pass of this crate's ops.
pub(crate) fn replace_nodes<O: Into<Box<dyn TypedOp>>>(
    model: &mut TypedModel,
    find: impl Fn(&TypedModel, &TypedNode) -> TractResult<Option<(TVec<OutletId>, O)>>,
) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some((inputs, op)) = find(model, node)? else {
            continue;
        };
        let patch = TypedModelPatch::replace_single_op(model, node, &inputs, op)?;
        patch.apply(model)?;
        replaced += 1;
    }
    Ok(replaced)
}

/// The fewest output channels (phases × Cout) worth one convolution: below it the matrix product
/// has too few rows to fill its tiles. Measured on derain_net's 3-channel output layer (12 phase
/// channels): 2.3 ms rewritten against 1.8 ms in tract's own lowering; every layer with 64 or
/// more phase channels was faster rewritten.
pub(crate) const MIN_PHASE_CHANNELS: usize = 16;

/// ONNX's `TensorProto.DataType` codes for float32 and int64.
const FLOAT: i32 = 1;
const INT64: i32 = 7;

/// Rewrites every eligible `ConvTranspose` of `proto` into one all-phase `Conv`, a
/// `DepthToSpace` and a `Slice`; returns how many were rewritten. Nodes that do not fit the
/// pattern exactly (groups, dilation, output padding, non-constant weights, uneven strides, fewer
/// than `min_phase_channels` phase channels, [`MIN_PHASE_CHANNELS`] by default...) are left alone.
/// With `direct_wide` (the direct ops are on and the CPU runs them), the layers the direct
/// transposed convolution takes (`strided_conv_transpose::wide_loop_takes`) stay `ConvTranspose`s,
/// faster there than rewritten; only the `BatchNormalization` after them is folded in.
pub(crate) fn rewrite_conv_transposes(
    proto: &mut pb::ModelProto,
    min_phase_channels: usize,
    direct_wide: bool,
) -> usize {
    let Some(graph) = proto.graph.as_mut() else {
        return 0;
    };
    let mut rewritten = 0;
    let mut index = 0;
    while index < graph.node.len() {
        match subpixel_nodes(graph, index, min_phase_channels, direct_wide) {
            Some(Replacement {
                nodes,
                initializers,
                folded,
            }) => {
                let count = nodes.len();
                // After `index`, so removing it first leaves `index` where it was.
                if let Some(folded) = folded {
                    graph.node.remove(folded);
                }
                graph.node.splice(index..=index, nodes);
                graph.initializer.extend(initializers);
                index += count;
                rewritten += 1;
            }
            None => index += 1,
        }
    }
    if rewritten > 0 {
        drop_unused_initializers(graph);
    }
    rewritten
}

/// The per-axis plan of one output phase: which kernel taps it uses (in input order) and the
/// padding that aligns them.
#[derive(Debug, Clone, PartialEq)]
struct Phase {
    taps: Vec<usize>,
    pad_before: usize,
    pad_after: usize,
}

/// For a transposed convolution with kernel `k`, stride `s` and symmetric padding `p` along one
/// axis, `out[s·m + r] = Σ x[m + d] · w[kh]` over the taps `kh ≡ r + p (mod s)`, with
/// `d = (r + p − kh) / s`. Each phase is then an ordinary convolution over `x` padded by `−min d`
/// before and `max d` after. Returns `None` unless the output is exactly `s×` the input
/// (`k − 2p = s`) and every phase has the same number of taps (`k % s = 0`).
fn axis_phases(k: usize, s: usize, p: usize) -> Option<Vec<Phase>> {
    if s < 2 || !k.is_multiple_of(s) || k < s || k.checked_sub(2 * p)? != s {
        return None;
    }
    let mut phases = Vec::with_capacity(s);
    for r in 0..s {
        let mut taps: Vec<(i64, usize)> = (0..k)
            .filter(|kh| (r + p + s * k - kh).is_multiple_of(s))
            .map(|kh| ((r as i64 + p as i64 - kh as i64) / s as i64, kh))
            .collect();
        taps.sort();
        let d_min = taps.first()?.0;
        let d_max = taps.last()?.0;
        if d_min > 0 || d_max < 0 || (d_max - d_min + 1) as usize != taps.len() {
            return None;
        }
        phases.push(Phase {
            taps: taps.into_iter().map(|(_, kh)| kh).collect(),
            pad_before: (-d_min) as usize,
            pad_after: d_max as usize,
        });
    }
    Some(phases)
}

/// Where each phase goes among DepthToSpace's `s` slots so that the interleaved windows are
/// the output shifted by a constant: phase `r`'s window for output `m` is window `m + off_r`,
/// which lands at `s·(m + off_r) + slot_r`; that is `s·m + r + shift` for every `r` when
/// `slot_r = r + shift − s·off_r`. Returns the slots and the shift, or `None` when no shift makes
/// the slots a permutation of `0..s`.
fn axis_placement(offsets: &[usize], s: usize) -> Option<(Vec<usize>, usize)> {
    (0..s).find_map(|shift| {
        let slots: Vec<usize> = offsets
            .iter()
            .enumerate()
            .map(|(r, &off)| (r + shift).checked_sub(s * off).filter(|&slot| slot < s))
            .collect::<Option<_>>()?;
        let mut seen = vec![false; s];
        slots
            .iter()
            .all(|&slot| !std::mem::replace(&mut seen[slot], true))
            .then_some((slots, shift))
    })
}

fn attribute<'a>(node: &'a pb::NodeProto, name: &str) -> Option<&'a pb::AttributeProto> {
    node.attribute.iter().find(|a| a.name == name)
}

fn ints_or(node: &pb::NodeProto, name: &str, default: Vec<i64>) -> Vec<i64> {
    attribute(node, name)
        .map(|a| a.ints.clone())
        .unwrap_or(default)
}

fn float_values(tensor: &pb::TensorProto) -> Option<Vec<f32>> {
    if tensor.data_type != FLOAT
        || tensor.data_location.unwrap_or(0) != 0
        || !tensor.external_data.is_empty()
    {
        return None;
    }
    if !tensor.raw_data.is_empty() {
        if !tensor.raw_data.len().is_multiple_of(4) {
            return None;
        }
        return Some(
            tensor
                .raw_data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        );
    }
    Some(tensor.float_data.clone())
}

/// What replaces one `ConvTranspose`: its nodes and their initializers, and the index of the
/// `BatchNormalization` folded into them, which goes too.
struct Replacement {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
    folded: Option<usize>,
}

/// The replacement of node `index`, or `None` when it is not an eligible `ConvTranspose`.
fn subpixel_nodes(
    graph: &pb::GraphProto,
    index: usize,
    min_phase_channels: usize,
    direct_wide: bool,
) -> Option<Replacement> {
    let node = graph.node.get(index)?;
    if node.op_type != "ConvTranspose" || !(node.domain.is_empty() || node.domain == "ai.onnx") {
        return None;
    }
    let [x, w_name, rest @ ..] = node.input.as_slice() else {
        return None;
    };
    let bias = rest.first().filter(|b| !b.is_empty());
    let [output] = node.output.as_slice() else {
        return None;
    };
    let weight = graph.initializer.iter().find(|t| &t.name == w_name)?;
    let &[cin, cout, kh, kw] = weight.dims.as_slice() else {
        return None;
    };
    // The dims come from the file: negative ones, or a product past usize, leave the node to
    // tract, which refuses it.
    let dim = |d: i64| usize::try_from(d).ok().filter(|&d| d > 0);
    let (cin, cout, kh, kw) = (dim(cin)?, dim(cout)?, dim(kh)?, dim(kw)?);
    let count = [cout, kh, kw]
        .iter()
        .try_fold(cin, |n, &d| n.checked_mul(d))?;
    let values = float_values(weight)?;
    if values.len() != count {
        return None;
    }
    // Only the attributes whose defaults we can honour.
    let supported = [
        "kernel_shape",
        "strides",
        "pads",
        "dilations",
        "group",
        "auto_pad",
        "output_padding",
    ];
    if node
        .attribute
        .iter()
        .any(|a| !supported.contains(&a.name.as_str()))
    {
        return None;
    }
    if let Some(auto_pad) = attribute(node, "auto_pad") {
        if !(auto_pad.s.is_empty() || auto_pad.s == b"NOTSET") {
            return None;
        }
    }
    if attribute(node, "group").is_some_and(|g| g.i != 1)
        || ints_or(node, "dilations", vec![1, 1]) != [1, 1]
        || ints_or(node, "output_padding", vec![0, 0]) != [0, 0]
        || ints_or(node, "kernel_shape", vec![kh as i64, kw as i64]) != [kh as i64, kw as i64]
    {
        return None;
    }
    let strides = ints_or(node, "strides", vec![1, 1]);
    let pads = ints_or(node, "pads", vec![0, 0, 0, 0]);
    let (&[sh, sw], &[pt, pl, pb_, pr]) = (strides.as_slice(), pads.as_slice()) else {
        return None;
    };
    // DepthToSpace interleaves with one block size; symmetric pads only.
    if sh != sw || pt != pb_ || pl != pr || pt < 0 || pl < 0 {
        return None;
    }
    let s = sh as usize;
    let rows = axis_phases(kh, s, pt as usize)?;
    let cols = axis_phases(kw, s, pl as usize)?;
    let (th, tw) = (rows[0].taps.len(), cols[0].taps.len());
    if s * s * cout < min_phase_channels {
        return None;
    }
    // Nodes are topologically sorted, so a reader comes after what it reads.
    let fold = foldable_batch_norm(graph, node, cout).filter(|bn| bn.index > index);
    let bias_values = match bias {
        None => None,
        Some(name) => Some(float_values(
            graph.initializer.iter().find(|t| &t.name == name)?,
        )?)
        .filter(|b| b.len() == cout),
    };
    if bias.is_some() && bias_values.is_none() {
        return None;
    }
    let (pad, kernel) = (pt as usize, [kh, kw]);
    if direct_wide
        && pl == pt
        && crate::strided_conv_transpose::wide_loop_takes(kernel, s, pad, cout)
    {
        let bn = fold?;
        return Some(folded_conv_transpose(
            node,
            &values,
            bias_values,
            bn,
            [cin, cout, kh, kw],
        ));
    }
    let fold = fold.as_ref();

    // One convolution computes every phase: its window is the union of the phases' windows
    // (all `t` taps wide, padded by the widest pad on each side), so phase `r` of output `m`
    // sits at window position `m + offset_r`. Its output channels are the phases in
    // DepthToSpace "DCR" order: channel (a·s + b)·Cout + c is output pixel (s·i + a, s·j + b).
    let offset = |phases: &[Phase]| -> Vec<usize> {
        let widest = phases.iter().map(|p| p.pad_before).max().unwrap_or(0);
        phases.iter().map(|p| widest - p.pad_before).collect()
    };
    let (row_offsets, col_offsets) = (offset(&rows), offset(&cols));
    let (row_slots, row_shift) = axis_placement(&row_offsets, s)?;
    let (col_slots, col_shift) = axis_placement(&col_offsets, s)?;
    let pads = [
        rows.iter().map(|p| p.pad_before).max().unwrap_or(0),
        cols.iter().map(|p| p.pad_before).max().unwrap_or(0),
        rows.iter().map(|p| p.pad_after).max().unwrap_or(0),
        cols.iter().map(|p| p.pad_after).max().unwrap_or(0),
    ];
    let phases = s * s;
    let mut weight = Vec::with_capacity(phases * cout * cin * th * tw);
    // DepthToSpace slot `a'` of each axis holds the phase placed there.
    let by_slot = |slots: &[usize]| -> Vec<usize> {
        let mut phases = vec![0; slots.len()];
        for (phase, &slot) in slots.iter().enumerate() {
            phases[slot] = phase;
        }
        phases
    };
    let (row_phases, col_phases) = (by_slot(&row_slots), by_slot(&col_slots));
    for row in row_phases.iter().map(|&r| &rows[r]) {
        for col in col_phases.iter().map(|&c| &cols[c]) {
            // ConvTranspose weights are [Cin, Cout, kh, kw]; Conv weights are [Cout, Cin, t, t].
            for co in 0..cout {
                let scale = fold.map_or(1.0, |bn| bn.scale[co]);
                for ci in 0..cin {
                    for &ty in &row.taps {
                        for &tx in &col.taps {
                            weight.push(values[((ci * cout + co) * kh + ty) * kw + tx] * scale);
                        }
                    }
                }
            }
        }
    }
    let phase_bias: Option<Vec<f32>> = match (fold, &bias_values) {
        (None, None) => None,
        (fold, bias) => Some(
            (0..phases * cout)
                .map(|i| {
                    let co = i % cout;
                    let b = bias.as_ref().map_or(0.0, |b| b[co]);
                    fold.map_or(b, |bn| b * bn.scale[co] + bn.shift[co])
                })
                .collect(),
        ),
    };

    let output = fold.map_or(output, |bn| &bn.output);
    let prefix = if node.name.is_empty() {
        output.clone()
    } else {
        node.name.clone()
    };
    let tensor = float_tensor;
    let weight_name = format!("{prefix}.subpixel.weight");
    let mut initializers = vec![tensor(
        weight_name.clone(),
        vec![(phases * cout) as i64, cin as i64, th as i64, tw as i64],
        &weight,
    )];
    let mut conv_inputs = vec![x.clone(), weight_name];
    if let Some(phase_bias) = &phase_bias {
        let name = format!("{prefix}.subpixel.bias");
        initializers.push(tensor(
            name.clone(),
            vec![phase_bias.len() as i64],
            phase_bias,
        ));
        conv_inputs.push(name);
    }
    let all_phases = format!("{prefix}.subpixel.phases");
    let mut nodes = vec![pb::NodeProto {
        name: all_phases.clone(),
        op_type: "Conv".into(),
        input: conv_inputs,
        output: vec![all_phases.clone()],
        attribute: vec![
            ints_attribute("kernel_shape", vec![th as i64, tw as i64]),
            ints_attribute("strides", vec![1, 1]),
            ints_attribute("pads", pads.iter().map(|&p| p as i64).collect()),
        ],
        ..Default::default()
    }];

    let interleaved = format!("{prefix}.subpixel.interleaved");
    nodes.push(pb::NodeProto {
        name: interleaved.clone(),
        op_type: "DepthToSpace".into(),
        input: vec![all_phases],
        output: vec![interleaved.clone()],
        attribute: vec![
            int_attribute("blocksize", s as i64),
            pb::AttributeProto {
                name: "mode".into(),
                r#type: pb::attribute_proto::AttributeType::String as i32,
                s: b"DCR".to_vec(),
                ..Default::default()
            },
        ],
        ..Default::default()
    });
    // The interleaved windows run `shift` pixels ahead of the output and `s·widest − shift`
    // past its end; one slice cuts the output out (ends relative to the end, so the graph needs
    // no spatial size).
    let row_widest = row_offsets.iter().copied().max().unwrap_or(0);
    let col_widest = col_offsets.iter().copied().max().unwrap_or(0);
    let end = |shift: usize, widest: usize| match (s * widest) as i64 - shift as i64 {
        0 => i64::MAX,
        past => -past,
    };
    if row_shift == 0 && col_shift == 0 && row_widest == 0 && col_widest == 0 {
        nodes.last_mut()?.output = vec![output.clone()];
    } else {
        let ints = |suffix: &str, values: [i64; 2]| pb::TensorProto {
            name: format!("{prefix}.subpixel.crop.{suffix}"),
            dims: vec![2],
            data_type: INT64,
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        };
        let parts = [
            ints("starts", [row_shift as i64, col_shift as i64]),
            ints(
                "ends",
                [end(row_shift, row_widest), end(col_shift, col_widest)],
            ),
            ints("axes", [2, 3]),
        ];
        let mut inputs = vec![interleaved];
        inputs.extend(parts.iter().map(|t| t.name.clone()));
        initializers.extend(parts);
        nodes.push(pb::NodeProto {
            name: format!("{prefix}.subpixel.crop"),
            op_type: "Slice".into(),
            input: inputs,
            output: vec![output.clone()],
            ..Default::default()
        });
    }
    Some(Replacement {
        nodes,
        initializers,
        folded: fold.map(|bn| bn.index),
    })
}

/// `node` (a `ConvTranspose` with weights `values`, `[C_in, C_out, kh, kw]`, and optional `bias`)
/// with the `BatchNormalization` `bn` after it folded into its weights and bias.
fn folded_conv_transpose(
    node: &pb::NodeProto,
    values: &[f32],
    bias: Option<Vec<f32>>,
    bn: FoldedBatchNorm,
    dims: [usize; 4],
) -> Replacement {
    let [_, cout, kh, kw] = dims;
    let weight: Vec<f32> = values
        .iter()
        .enumerate()
        .map(|(i, v)| v * bn.scale[(i / (kh * kw)) % cout])
        .collect();
    let bias: Vec<f32> = (0..cout)
        .map(|co| bias.as_ref().map_or(0.0, |b| b[co]) * bn.scale[co] + bn.shift[co])
        .collect();
    let prefix = if node.name.is_empty() {
        bn.output.clone()
    } else {
        node.name.clone()
    };
    let weight_name = format!("{prefix}.folded.weight");
    let bias_name = format!("{prefix}.folded.bias");
    let initializers = vec![
        float_tensor(
            weight_name.clone(),
            dims.iter().map(|&d| d as i64).collect(),
            &weight,
        ),
        float_tensor(bias_name.clone(), vec![cout as i64], &bias),
    ];
    let mut folded = node.clone();
    folded.input = vec![node.input[0].clone(), weight_name, bias_name];
    folded.output = vec![bn.output];
    Replacement {
        nodes: vec![folded],
        initializers,
        folded: Some(bn.index),
    }
}

fn float_tensor(name: String, dims: Vec<i64>, values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims,
        data_type: FLOAT,
        raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// An inference-mode `BatchNormalization` right after a `ConvTranspose`, as the per-channel
/// affine map it is, so the rewrite folds it into the convolution's weights and bias.
struct FoldedBatchNorm {
    index: usize,
    scale: Vec<f32>,
    shift: Vec<f32>,
    output: String,
}

/// The `BatchNormalization` that is the only reader of `node`'s output, when its parameters are
/// constants for `channels` channels and it runs in inference mode.
fn foldable_batch_norm(
    graph: &pb::GraphProto,
    node: &pb::NodeProto,
    channels: usize,
) -> Option<FoldedBatchNorm> {
    let [produced] = node.output.as_slice() else {
        return None;
    };
    if graph.output.iter().any(|o| &o.name == produced) {
        return None;
    }
    let mut readers = graph
        .node
        .iter()
        .enumerate()
        .filter(|(_, n)| n.input.iter().any(|i| i == produced));
    let (index, bn) = readers.next()?;
    if readers.next().is_some() || bn.op_type != "BatchNormalization" {
        return None;
    }
    if bn
        .attribute
        .iter()
        .any(|a| a.name == "training_mode" && a.i != 0)
        || bn
            .attribute
            .iter()
            .any(|a| !["epsilon", "momentum", "training_mode"].contains(&a.name.as_str()))
    {
        return None;
    }
    let [x, gamma, beta, mean, var] = bn.input.as_slice() else {
        return None;
    };
    let [bn_output] = bn.output.as_slice() else {
        return None;
    };
    if x != produced {
        return None;
    }
    let constant = |name: &String| {
        float_values(graph.initializer.iter().find(|t| &t.name == name)?)
            .filter(|v| v.len() == channels)
    };
    let (gamma, beta, mean, var) = (
        constant(gamma)?,
        constant(beta)?,
        constant(mean)?,
        constant(var)?,
    );
    let epsilon = attribute(bn, "epsilon").map_or(1e-5, |a| a.f);
    let scale: Vec<f32> = gamma
        .iter()
        .zip(&var)
        .map(|(g, v)| g / (v + epsilon).sqrt())
        .collect();
    let shift = beta
        .iter()
        .zip(&mean)
        .zip(&scale)
        .map(|((b, m), s)| b - m * s)
        .collect();
    Some(FoldedBatchNorm {
        index,
        scale,
        shift,
        output: bn_output.clone(),
    })
}

fn ints_attribute(name: &str, ints: Vec<i64>) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints,
        ..Default::default()
    }
}

fn int_attribute(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn drop_unused_initializers(graph: &mut pb::GraphProto) {
    let used: std::collections::HashSet<String> = graph
        .node
        .iter()
        .flat_map(|n| n.input.iter().cloned())
        .chain(graph.output.iter().map(|o| o.name.clone()))
        .collect();
    graph.initializer.retain(|t| used.contains(&t.name));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_of_the_dcgan_upsampler() {
        // k=4, s=2, p=1: even outputs read x[m-1]·w3 + x[m]·w1, odd ones x[m]·w2 + x[m+1]·w0.
        let phases = axis_phases(4, 2, 1).unwrap();
        assert_eq!(
            phases,
            vec![
                Phase {
                    taps: vec![3, 1],
                    pad_before: 1,
                    pad_after: 0
                },
                Phase {
                    taps: vec![2, 0],
                    pad_before: 0,
                    pad_after: 1
                },
            ]
        );
        // Kernel equal to stride, no padding: one tap per phase, no overlap.
        assert_eq!(
            axis_phases(2, 2, 0).unwrap(),
            vec![
                Phase {
                    taps: vec![0],
                    pad_before: 0,
                    pad_after: 0
                },
                Phase {
                    taps: vec![1],
                    pad_before: 0,
                    pad_after: 0
                },
            ]
        );
        assert!(axis_phases(4, 1, 0).is_none()); // stride 1: nothing to gain
        assert!(axis_phases(3, 2, 1).is_none()); // output is not exactly 2x
        assert!(axis_phases(4, 2, 0).is_none()); // output 2H + 2
    }

    /// On derain_net the five stride-2 upsamplers with BatchNorm are rewritten and their
    /// BatchNorms folded; the stride-1 first one and the 3-channel output layer are left alone.
    #[test]
    fn rewrites_the_derain_net_upsamplers_it_pays_for() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/derain_net.onnx"
        );
        let bytes = std::fs::read(path).unwrap();
        let mut proto = tract_onnx::onnx()
            .proto_model_for_read(&mut bytes.as_slice())
            .unwrap();
        let count = |proto: &pb::ModelProto, op: &str| {
            let graph = proto.graph.as_ref().unwrap();
            graph.node.iter().filter(|n| n.op_type == op).count()
        };
        let batch_norms = count(&proto, "BatchNormalization");
        assert_eq!(count(&proto, "ConvTranspose"), 7);
        let original = proto.clone();
        assert_eq!(
            rewrite_conv_transposes(&mut proto, MIN_PHASE_CHANNELS, false),
            5
        );
        assert_eq!(count(&proto, "ConvTranspose"), 2);
        assert_eq!(count(&proto, "DepthToSpace"), 5);
        assert_eq!(count(&proto, "BatchNormalization"), batch_norms - 5);

        // With the direct transposed convolution, the layers with output channels in eights
        // keep their node, their BatchNorm folded in; the others are rewritten as before.
        let mut proto = original;
        let wide = {
            let graph = proto.graph.as_ref().unwrap();
            let dims = |n: &pb::NodeProto| {
                let w = graph.initializer.iter().find(|t| t.name == n.input[1]);
                w.map(|w| w.dims.clone()).unwrap_or_default()
            };
            graph
                .node
                .iter()
                .filter(|n| n.op_type == "ConvTranspose")
                .filter(|n| {
                    let d = dims(n);
                    d.len() == 4
                        && d[1] % 8 == 0
                        && d[2] == 4
                        && ints_or(n, "strides", vec![1, 1]) == [2, 2]
                })
                .count()
        };
        assert!(wide > 0, "the fixture has layers for the wide loop");
        assert_eq!(
            rewrite_conv_transposes(&mut proto, MIN_PHASE_CHANNELS, true),
            5
        );
        assert_eq!(count(&proto, "ConvTranspose"), 2 + wide);
        assert_eq!(count(&proto, "DepthToSpace"), 5 - wide);
        assert_eq!(count(&proto, "BatchNormalization"), batch_norms - 5);
    }

    #[test]
    fn phases_are_placed_so_that_one_slice_aligns_them() {
        // DCGAN's k4 s2 p1: the odd phase's window starts one later, so it takes the even slot
        // and the interleaved windows run one pixel ahead of the output.
        assert_eq!(axis_placement(&[0, 1], 2), Some((vec![1, 0], 1)));
        // Already aligned phases keep their slots.
        assert_eq!(axis_placement(&[0, 0], 2), Some((vec![0, 1], 0)));
        assert_eq!(axis_placement(&[0, 0, 0], 3), Some((vec![0, 1, 2], 0)));
        // Offsets two windows apart cannot share one shift.
        assert_eq!(axis_placement(&[0, 2], 2), None);
        // Every placement found reproduces `s·m + r + shift`.
        for (k, s, p) in [(4, 2, 1), (6, 2, 2), (2, 2, 0), (8, 4, 2)] {
            let phases = axis_phases(k, s, p).unwrap();
            let widest = phases.iter().map(|ph| ph.pad_before).max().unwrap();
            let offsets: Vec<usize> = phases.iter().map(|ph| widest - ph.pad_before).collect();
            let (slots, shift) = axis_placement(&offsets, s).unwrap();
            for m in 0..5 {
                for (r, (&slot, &off)) in slots.iter().zip(&offsets).enumerate() {
                    assert_eq!(s * (m + off) + slot, s * m + r + shift, "k{k} s{s} p{p}");
                }
            }
        }
    }

    /// The phase decomposition against a direct 1-D transposed convolution.
    #[test]
    fn phases_reproduce_a_transposed_convolution() {
        for (k, s, p) in [
            (4, 2, 1),
            (6, 3, 0), /* rejected */
            (6, 2, 2),
            (2, 2, 0),
            (8, 4, 2),
        ] {
            let Some(phases) = axis_phases(k, s, p) else {
                continue;
            };
            let x: Vec<f32> = (0..7).map(|i| (i as f32 * 0.37).sin()).collect();
            let w: Vec<f32> = (0..k).map(|i| 1.0 + i as f32 * 0.5).collect();
            let n_out = (x.len() - 1) * s + k - 2 * p;
            let mut direct = vec![0.0f32; n_out];
            for (i, xi) in x.iter().enumerate() {
                for (kh, wk) in w.iter().enumerate() {
                    let o = (i * s + kh) as i64 - p as i64;
                    if (0..n_out as i64).contains(&o) {
                        direct[o as usize] += xi * wk;
                    }
                }
            }
            for (r, phase) in phases.iter().enumerate() {
                for m in 0..x.len() {
                    let mut y = 0.0;
                    for (t, &kh) in phase.taps.iter().enumerate() {
                        let i = m as i64 + t as i64 - phase.pad_before as i64;
                        if (0..x.len() as i64).contains(&i) {
                            y += x[i as usize] * w[kh];
                        }
                    }
                    assert!(
                        (y - direct[s * m + r]).abs() < 1e-5,
                        "k{k} s{s} p{p} r{r} m{m}"
                    );
                }
            }
        }
    }
}
