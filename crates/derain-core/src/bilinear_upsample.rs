//! The fast guided output's 2× bilinear upsampling along one axis as one op: `Upsample2`.
//!
//! `python/derain/models/guided.py` (`_upsample2_axis`) exports it in ONNX's plain operators: the
//! input shifted one position back and one forward along the axis (each a `Concat` of two
//! `Slice`s, the edge repeated), `0.75 · x + 0.25 · shifted` for the even and the odd outputs, and
//! the two interleaved (`Unsqueeze`, `Concat` on a new axis, `Reshape`). tract runs every one of
//! those as a pass over the map, and its declutter splits them per channel group where a `Split`
//! follows: on the shipped model the two axes' slices, concatenations, products and sums took
//! about 0.9 ms a frame (node profile, 2-core AMD EPYC Zen 3), for a map of 6 × 256 × 256 values.
//! Here each output value is computed once, from the two input values it blends.
//!
//! [`use_bilinear_upsamples`] finds the pattern on the typed graph before tract's declutter, reads
//! each phase's two coefficients from its constants and checks that each shifted input is exactly
//! the input moved by one position with the edge repeated. The values are tract's to the bit: the
//! same two products and one sum per value, in f32.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::TypedConcat;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::change_axes::AxisOp;
use tract_onnx::tract_core::ops::math::Add;

use crate::exported_patterns::{concat_positions, eval_along_axis, scaled};

/// One output phase: `own · x[k] + neighbour · x[k + offset]`, the position clamped to the axis.
#[derive(Debug, Clone, Copy)]
pub struct Blend {
    pub own: f32,
    pub neighbour: f32,
    pub offset: isize,
}

/// Equal as the same op: the coefficients' bits (tract compares ops to merge equal nodes).
impl PartialEq for Blend {
    fn eq(&self, other: &Self) -> bool {
        self.own.to_bits() == other.own.to_bits()
            && self.neighbour.to_bits() == other.neighbour.to_bits()
            && self.offset == other.offset
    }
}

impl Eq for Blend {}

impl Blend {
    fn at(&self, k: usize, n: usize) -> usize {
        (k as isize + self.offset).clamp(0, n as isize - 1) as usize
    }
}

/// Doubles `axis` of an f32 tensor: output `2k` is `even` at input position `k`, `2k + 1` is
/// `odd`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Upsample2 {
    pub axis: usize,
    pub even: Blend,
    pub odd: Blend,
}

impl Op for Upsample2 {
    fn name(&self) -> StaticName {
        "Upsample2".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "axis {}: even {:?}, odd {:?}",
            self.axis, self.even, self.odd
        )])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl EvalOp for Upsample2 {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (even, odd) = (self.even, self.odd);
        eval_along_axis(
            inputs,
            self.axis,
            |n| 2 * n,
            |x, out, n, inner| upsample2(x, out, n, inner, even, odd),
        )
    }
}

impl TypedOp for Upsample2 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs[0].datum_type == f32::datum_type(),
            "Upsample2 takes f32"
        );
        let mut shape = inputs[0].shape.to_tvec();
        shape[self.axis] = shape[self.axis].clone() * 2;
        Ok(tvec!(f32::fact(shape)))
    }

    crate::exported_patterns::along_axis_hooks!();

    tract_onnx::tract_core::as_op!();
}

/// `x` (blocks of `n` positions × `inner` values) into `out` (blocks of `2n` × `inner`); every
/// value of `out` is written.
fn upsample2(x: &[f32], out: &mut [f32], n: usize, inner: usize, even: Blend, odd: Blend) {
    if n == 0 || inner == 0 {
        return;
    }
    for (x, out) in x
        .chunks_exact(n * inner)
        .zip(out.chunks_exact_mut(2 * n * inner))
    {
        if inner == 1 {
            upsample2_row(x, out, even, odd);
            continue;
        }
        // along the columns: whole rows of `inner` values
        for (k, rows) in out.chunks_exact_mut(2 * inner).enumerate() {
            let own = &x[k * inner..][..inner];
            let (even_row, odd_row) = rows.split_at_mut(inner);
            for (row, blend) in [(even_row, even), (odd_row, odd)] {
                let neighbour = &x[blend.at(k, n) * inner..][..inner];
                for ((o, a), b) in row.iter_mut().zip(own).zip(neighbour) {
                    *o = blend.own * a + blend.neighbour * b;
                }
            }
        }
    }
}

/// One row along the last axis: the two phases side by side, the positions whose neighbours lie
/// inside the row without clamping (one run of zipped slices), the two ends clamped.
fn upsample2_row(x: &[f32], out: &mut [f32], even: Blend, odd: Blend) {
    let n = x.len();
    let edge = |k: usize, out: &mut [f32]| {
        out[2 * k] = even.own * x[k] + even.neighbour * x[even.at(k, n)];
        out[2 * k + 1] = odd.own * x[k] + odd.neighbour * x[odd.at(k, n)];
    };
    if n < 3 || even.offset.abs() != 1 || odd.offset.abs() != 1 {
        (0..n).for_each(|k| edge(k, out));
        return;
    }
    edge(0, out);
    edge(n - 1, out);
    // interior k = 1 .. n - 1: neighbours at k + offset, offsets of ±1
    let shifted = |offset: isize| &x[(1 + offset) as usize..][..n - 2];
    let (even_neighbours, odd_neighbours) = (shifted(even.offset), shifted(odd.offset));
    let pairs = out[2..2 * (n - 1)].chunks_exact_mut(2);
    for (((pair, own), e), o) in pairs
        .zip(&x[1..n - 1])
        .zip(even_neighbours)
        .zip(odd_neighbours)
    {
        pair[0] = even.own * own + even.neighbour * e;
        pair[1] = odd.own * own + odd.neighbour * o;
    }
}

/// Where `outlet` is `own · x + neighbour · shifted`, `shifted` a `Concat` of slices of `x` along
/// `axis` reading position `k + offset` (clamped) for every `k`: `x` and that [`Blend`].
fn blend_of(model: &TypedModel, outlet: OutletId, axis: usize) -> Option<(OutletId, Blend)> {
    let node = model.node(outlet.node);
    let bin = node.op_as::<TypedBinOp>()?;
    if !bin.0.is::<Add>() || node.inputs.len() != 2 {
        return None;
    }
    for (p, q) in [(0, 1), (1, 0)] {
        let Some((x, own)) = scaled(model, node.inputs[p]) else {
            continue;
        };
        let Some((shifted, neighbour)) = scaled(model, node.inputs[q]) else {
            continue;
        };
        let Some((positions, source)) = concat_positions(model, shifted, axis) else {
            continue;
        };
        let n = positions.len();
        let shape = model.outlet_fact(x).ok()?.shape.as_concrete()?.to_vec();
        if source != x || shape.get(axis) != Some(&n) || n < 2 {
            continue;
        }
        let middle = n / 2;
        let offset = positions[middle]? as isize - middle as isize;
        let blend = Blend {
            own,
            neighbour,
            offset,
        };
        let exact = offset.abs() == 1 && (0..n).all(|k| positions[k] == Some(blend.at(k, n)));
        if exact {
            return Some((x, blend));
        }
    }
    None
}

/// Where `node` is the `Reshape` interleaving two [`blend_of`]s of one input along `axis`: that
/// input and the op.
pub(crate) fn upsample2_at(model: &TypedModel, node: &TypedNode) -> Option<(OutletId, Upsample2)> {
    let AxisOp::Reshape(axis, from, to) = node.op_as::<AxisOp>()? else {
        return None;
    };
    let axis = *axis;
    let stacked = model.node(node.inputs.first()?.node);
    let concat = stacked.op_as::<TypedConcat>()?;
    if concat.axis != axis + 1 || stacked.inputs.len() != 2 {
        return None;
    }
    let phases: Vec<(OutletId, Blend)> = stacked
        .inputs
        .iter()
        .map(|&phase| {
            let unsqueeze = model.node(phase.node);
            match unsqueeze.op_as::<AxisOp>()? {
                AxisOp::Add(a) if *a == axis + 1 => blend_of(model, unsqueeze.inputs[0], axis),
                _ => None,
            }
        })
        .collect::<Option<_>>()?;
    let [(x, even), (odd_x, odd)] = phases.as_slice() else {
        return None;
    };
    let n = *model.outlet_fact(*x).ok()?.shape.as_concrete()?.get(axis)?;
    let interleaves =
        from.as_slice() == [n.to_dim(), 2.to_dim()] && to.as_slice() == [(2 * n).to_dim()];
    (x == odd_x && interleaves).then_some((
        *x,
        Upsample2 {
            axis,
            even: *even,
            odd: *odd,
        },
    ))
}

/// Replaces, in a typed `model` not yet decluttered, every 2× bilinear upsampling exported as
/// slices, blends and an interleave by one [`Upsample2`]; returns how many.
pub(crate) fn use_bilinear_upsamples(model: &mut TypedModel) -> TractResult<usize> {
    crate::optimize::replace_nodes(model, |model, node| {
        Ok(upsample2_at(model, node).map(|(x, op)| (tvec![x], op)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::test_values;
    use crate::exported_patterns::test_graphs::{onnx_slice, run_plan};
    use tract_onnx::tract_core::ops::math;

    /// `_upsample2_axis(x, axis)` as the exporter writes it (before tract's declutter), with the
    /// even phase's neighbour `even_shift` positions away and the odd one's `odd_shift`.
    fn exported_upsample(
        model: &mut TypedModel,
        x: OutletId,
        axis: usize,
        (even_shift, odd_shift): (isize, isize),
    ) -> TractResult<OutletId> {
        let n = model.outlet_fact(x)?.shape[axis].to_usize()? as i64;
        let rank = model.outlet_fact(x)?.rank();
        let slice =
            |model: &mut TypedModel, begin: i64, end: i64| onnx_slice(model, x, axis, (begin, end));
        // x moved by `shift` positions (edge repeated): shift -1 is [x0, x0 .. x(n-2)]
        let shifted = |model: &mut TypedModel, shift: isize| -> TractResult<OutletId> {
            let pieces = match shift {
                -1 => vec![slice(model, 0, 1)?, slice(model, 0, n - 1)?],
                1 => vec![slice(model, 1, n)?, slice(model, n - 1, n)?],
                // two positions ahead: not a bilinear neighbour
                _ => vec![slice(model, 2, n)?, slice(model, n - 2, n)?],
            };
            let name = format!("shifted{shift}");
            Ok(model.wire_node(name, TypedConcat { axis }, &pieces)?[0])
        };
        let constant = |model: &mut TypedModel, name: &str, v: f32| {
            model.add_const(name, tensor0(v).broadcast_into_rank(rank).unwrap())
        };
        let three_quarters = constant(model, "three_quarters", 0.75)?;
        let quarter = constant(model, "quarter", 0.25)?;
        let own = model.wire_node("own", math::mul(), &[x, three_quarters])?[0];
        let mut phases = vec![];
        for (i, shift) in [even_shift, odd_shift].into_iter().enumerate() {
            let s = shifted(model, shift)?;
            let weighted = model.wire_node(format!("w{i}"), math::mul(), &[s, quarter])?[0];
            let sum = model.wire_node(format!("sum{i}"), math::add(), &[own, weighted])?[0];
            phases.push(model.wire_node(format!("u{i}"), AxisOp::Add(axis + 1), &[sum])?[0]);
        }
        let stacked = model.wire_node("stack", TypedConcat { axis: axis + 1 }, &phases)?[0];
        let reshape = AxisOp::Reshape(
            axis,
            tvec![(n as usize).to_dim(), 2.to_dim()],
            tvec![(2 * n as usize).to_dim()],
        );
        Ok(model.wire_node("interleave", reshape, &[stacked])?[0])
    }

    fn run(
        shape: &[usize],
        axis: usize,
        shifts: (isize, isize),
        rewrite: bool,
    ) -> (Vec<f32>, usize) {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let out = exported_upsample(&mut model, x, axis, shifts).unwrap();
        model.select_output_outlets(&[out]).unwrap();
        let replaced = if rewrite {
            use_bilinear_upsamples(&mut model).unwrap()
        } else {
            0
        };
        (run_plan(model, shape, 4), replaced)
    }

    #[test]
    fn the_exported_upsampling_becomes_one_op_with_tracts_values() {
        for (shape, axis) in [
            (vec![1, 6, 8, 8], 3),
            (vec![1, 6, 8, 16], 2),
            (vec![1, 2, 3, 5], 3),
            (vec![2, 3, 2], 1),
        ] {
            let (want, _) = run(&shape, axis, (-1, 1), false);
            let (got, replaced) = run(&shape, axis, (-1, 1), true);
            assert_eq!(replaced, 1, "{shape:?} axis {axis}");
            assert_eq!(got, want, "{shape:?} axis {axis}");
        }
        // the phases' neighbours the other way round are an upsampling too
        let (want, _) = run(&[1, 2, 4, 6], 3, (1, -1), false);
        let (got, replaced) = run(&[1, 2, 4, 6], 3, (1, -1), true);
        assert_eq!((replaced, got), (1, want));
    }

    #[test]
    fn a_neighbour_two_positions_away_is_left_to_tract() {
        let (want, _) = run(&[1, 2, 6, 6], 3, (-1, 2), false);
        let (got, replaced) = run(&[1, 2, 6, 6], 3, (-1, 2), true);
        assert_eq!((replaced, got), (0, want));
    }

    #[test]
    fn the_blend_matches_the_definition() {
        // along the columns (inner 3) and along the rows (inner 1, short and long rows),
        // against an explicit bilinear upsampling
        let even = Blend {
            own: 0.75,
            neighbour: 0.25,
            offset: -1,
        };
        let odd = Blend { offset: 1, ..even };
        for (n, inner) in [(5, 3), (1, 1), (2, 1), (3, 1), (17, 1)] {
            let x = test_values(n * inner, 2);
            let mut out = vec![f32::NAN; 2 * n * inner];
            upsample2(&x, &mut out, n, inner, even, odd);
            for k in 0..n {
                for j in 0..inner {
                    let at = |p: usize| x[p * inner + j];
                    let before = at(k.saturating_sub(1));
                    let after = at((k + 1).min(n - 1));
                    assert_eq!(out[(2 * k) * inner + j], 0.75 * at(k) + 0.25 * before);
                    assert_eq!(out[(2 * k + 1) * inner + j], 0.75 * at(k) + 0.25 * after);
                }
            }
        }
    }
}
