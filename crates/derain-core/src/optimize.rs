//! How a checked ONNX graph becomes the plan we run, and an optional ConvTranspose rewrite.
//!
//! tract 0.23 lowers `ConvTranspose` to a matrix product producing every (output channel, kernel
//! tap, input pixel) triple, followed by `DeconvSum`, a scatter-add of those products into the
//! output. A stride-`s` transposed convolution whose kernel is `s·t` wide and whose padding makes
//! the output exactly `s×` the input is the same as `s²` ordinary convolutions with `t×t` kernels,
//! one per output phase, interleaved ("sub-pixel convolution"): each output pixel of phase
//! `(a, b)` sees exactly the kernel taps congruent to it; `DepthToSpace` interleaves the phases.
//! The multiply-adds are the same and the scatter is gone.
//!
//! Measured with tract 0.23.10 on derain_net width 32 (`examples/op_profile.rs`, dev profile, on
//! the loaded shared 2-core machine) the rewrite is *slower*: about 180-210 ms a frame against
//! 140-165 ms for tract's own lowering. `DeconvSum` is only ~9% of the plain plan, and the four
//! small `Conv`s add eager `Im2col`, `Pad` and `MoveAxis` work and run their matrix products less
//! efficiently than one large one. So it is off by default ([`crate::LoadOptions`]), and kept,
//! tested equal to the plain plan, for re-measuring on other tract versions and machines.

use tract_onnx::pb;
use tract_onnx::prelude::*;

/// Declutters and optimises `model` for a single-threaded CPU run.
pub(crate) fn optimize(model: TypedModel) -> TractResult<TypedModel> {
    model.into_optimized()
}

/// ONNX's `TensorProto.DataType` code for float32.
const FLOAT: i32 = 1;

/// Rewrites every eligible `ConvTranspose` of `proto` into per-phase `Conv`s, a `Concat` and a
/// `DepthToSpace`; returns how many were rewritten. Nodes that do not fit the pattern exactly
/// (groups, dilation, output padding, non-constant weights, uneven strides...) are left alone.
pub(crate) fn rewrite_conv_transposes(proto: &mut pb::ModelProto) -> usize {
    let Some(graph) = proto.graph.as_mut() else {
        return 0;
    };
    let mut rewritten = 0;
    let mut index = 0;
    while index < graph.node.len() {
        let replacement = subpixel_nodes(graph, &graph.node[index]);
        match replacement {
            Some((nodes, initializers)) => {
                let count = nodes.len();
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
    if s < 2 || k % s != 0 || k < s || k.checked_sub(2 * p)? != s {
        return None;
    }
    let mut phases = Vec::with_capacity(s);
    for r in 0..s {
        let mut taps: Vec<(i64, usize)> = (0..k)
            .filter(|kh| (r + p + s * k - kh) % s == 0)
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
        if tensor.raw_data.len() % 4 != 0 {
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

type Replacement = (Vec<pb::NodeProto>, Vec<pb::TensorProto>);

/// The replacement of one node, or `None` when it is not an eligible `ConvTranspose`.
fn subpixel_nodes(graph: &pb::GraphProto, node: &pb::NodeProto) -> Option<Replacement> {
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
    let (cin, cout, kh, kw) = (cin as usize, cout as usize, kh as usize, kw as usize);
    let values = float_values(weight)?;
    if values.len() != cin * cout * kh * kw || values.is_empty() {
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

    let prefix = if node.name.is_empty() {
        output.clone()
    } else {
        node.name.clone()
    };
    let mut nodes = Vec::with_capacity(s * s + 2);
    let mut initializers = Vec::with_capacity(s * s);
    let mut phase_outputs = Vec::with_capacity(s * s);
    // DepthToSpace "DCR" reads channel (a·s + b)·C + c as output pixel (s·i + a, s·j + b).
    for (a, row) in rows.iter().enumerate() {
        for (b, col) in cols.iter().enumerate() {
            // ConvTranspose weights are [Cin, Cout, kh, kw]; Conv weights are [Cout, Cin, t, t].
            let mut phase_weight = Vec::with_capacity(cout * cin * th * tw);
            for co in 0..cout {
                for ci in 0..cin {
                    for &ty in &row.taps {
                        for &tx in &col.taps {
                            phase_weight.push(values[((ci * cout + co) * kh + ty) * kw + tx]);
                        }
                    }
                }
            }
            let weight_name = format!("{prefix}.subpixel_{a}{b}.weight");
            initializers.push(pb::TensorProto {
                name: weight_name.clone(),
                dims: vec![cout as i64, cin as i64, th as i64, tw as i64],
                data_type: FLOAT,
                raw_data: phase_weight.iter().flat_map(|v| v.to_le_bytes()).collect(),
                ..Default::default()
            });
            let phase_output = format!("{prefix}.subpixel_{a}{b}");
            let mut inputs = vec![x.clone(), weight_name];
            inputs.extend(bias.cloned());
            nodes.push(pb::NodeProto {
                name: phase_output.clone(),
                op_type: "Conv".into(),
                input: inputs,
                output: vec![phase_output.clone()],
                attribute: vec![
                    ints_attribute("kernel_shape", vec![th as i64, tw as i64]),
                    ints_attribute("strides", vec![1, 1]),
                    ints_attribute(
                        "pads",
                        vec![
                            row.pad_before as i64,
                            col.pad_before as i64,
                            row.pad_after as i64,
                            col.pad_after as i64,
                        ],
                    ),
                ],
                ..Default::default()
            });
            phase_outputs.push(phase_output);
        }
    }
    let concat_output = format!("{prefix}.subpixel_phases");
    nodes.push(pb::NodeProto {
        name: concat_output.clone(),
        op_type: "Concat".into(),
        input: phase_outputs,
        output: vec![concat_output.clone()],
        attribute: vec![int_attribute("axis", 1)],
        ..Default::default()
    });
    nodes.push(pb::NodeProto {
        name: format!("{prefix}.subpixel_interleave"),
        op_type: "DepthToSpace".into(),
        input: vec![concat_output],
        output: vec![output.clone()],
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
    Some((nodes, initializers))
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
