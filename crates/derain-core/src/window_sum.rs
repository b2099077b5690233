//! The guided output's box sums along one axis as one op: `WindowSum`, the sum over positions
//! `i - before ..= i + after` (those inside the axis) of every position `i`.
//!
//! `python/derain/models/guided.py` exports each box sum as ONNX's plain operators: a `CumSum`
//! along the axis, four `Slice`s of it, a multiplication by zero, two `Concat`s and a `Sub` (the
//! running sum at the window's last position minus the one before its first). tract 0.23 runs
//! every one of those as its own pass over the map, and its declutter then splits the slices and
//! concatenations per channel group where a `Split` follows: on the shipped model the four box
//! sums' slices and concatenations took 0.97 ms of the guided output's 2.59 (node profile,
//! 2-core AMD EPYC Zen 3). For the short windows of the guided filter (three positions at radius 1)
//! adding the shifted neighbours directly is one pass: each output is `before + after + 1` adds of
//! values already in L1, with no running sum to carry.
//!
//! [`use_window_sums`] finds that pattern on the typed graph *before* tract's declutter (which
//! would split it into pieces no longer recognisable as one), checks that the slices compose to
//! exactly the clipped windows, and puts one `WindowSum` in the `Sub`'s place. The values are the
//! same sums in another order (within float rounding; closer to the exact sums, since no running
//! sum of a whole row is subtracted from another), except where the input holds an infinity or a
//! NaN: the running sums carry it to every later position, the window only to the windows that
//! contain it.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{CumSum, TypedConcat};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::Sub;

use crate::exported_patterns::{concat_positions, eval_along_axis};

/// The longest window (`before + after + 1` positions) taken: each output costs one add per
/// position, where the running sums cost a few passes whatever the length.
const MAX_WINDOW: usize = 9;

/// Sums along `axis` of an f32 tensor over the windows `i - before ..= i + after`, cut at the
/// axis's ends.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub struct WindowSum {
    pub axis: usize,
    pub before: usize,
    pub after: usize,
}

impl Op for WindowSum {
    fn name(&self) -> StaticName {
        "WindowSum".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "axis {}: i - {} ..= i + {}",
            self.axis, self.before, self.after
        )])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl EvalOp for WindowSum {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (before, after) = (self.before, self.after);
        eval_along_axis(
            inputs,
            self.axis,
            |len| len,
            |x, out, len, inner| window_sums(x, out, len, inner, before, after),
        )
    }
}

impl TypedOp for WindowSum {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(
            inputs[0].datum_type == f32::datum_type(),
            "WindowSum takes f32"
        );
        Ok(tvec!(f32::fact(inputs[0].shape.clone())))
    }

    crate::exported_patterns::along_axis_hooks!();

    tract_onnx::tract_core::as_op!();
}

/// Writes into `out` (every value) the window sums of `x` (blocks of `len` positions × `inner`
/// values): block by block (one channel plane of the guided output, in cache), the block itself,
/// then each
/// position's neighbours `1..=after` ahead and `1..=before` behind that lie inside the block added,
/// one vectorisable pass of whole shifted runs per neighbour.
pub(crate) fn window_sums(
    x: &[f32],
    out: &mut [f32],
    len: usize,
    inner: usize,
    before: usize,
    after: usize,
) {
    let block = len * inner;
    if block == 0 {
        return;
    }
    for (out, x) in out.chunks_exact_mut(block).zip(x.chunks_exact(block)) {
        out.copy_from_slice(x);
        for k in 1..=after.min(len - 1) {
            add(&mut out[..block - k * inner], &x[k * inner..]);
        }
        for k in 1..=before.min(len - 1) {
            add(&mut out[k * inner..], &x[..block - k * inner]);
        }
    }
}

fn add(out: &mut [f32], x: &[f32]) {
    for (o, v) in out.iter_mut().zip(x) {
        *o += *v;
    }
}

/// Where `node` is `upper - lower` with both `Concat`s of slices of one forward, inclusive
/// `CumSum` of `x`, composing to the windows of a [`WindowSum`]: `x` and that op.
pub(crate) fn window_sum_at(model: &TypedModel, node: &TypedNode) -> Option<(OutletId, WindowSum)> {
    let bin = node.op_as::<TypedBinOp>()?;
    if !bin.0.is::<Sub>() || node.inputs.len() != 2 {
        return None;
    }
    let concat = model.node(node.inputs[0].node).op_as::<TypedConcat>()?;
    let axis = concat.axis;
    let (upper, running) = concat_positions(model, node.inputs[0], axis)?;
    let (lower, lower_running) = concat_positions(model, node.inputs[1], axis)?;
    let cumsum_node = model.node(running.node);
    let cumsum = cumsum_node.op_as::<CumSum>()?;
    if lower_running != running || cumsum.axis != axis || cumsum.exclusive || cumsum.reverse {
        return None;
    }
    let x = cumsum_node.inputs[0];
    let fact = model.outlet_fact(x).ok()?;
    let shape = fact.shape.as_concrete()?;
    let output = model.outlet_fact(OutletId::new(node.id, 0)).ok()?;
    if fact.datum_type != f32::datum_type() || output.shape.as_concrete() != Some(shape) {
        return None;
    }
    let n = shape[axis];
    if upper.len() != n || lower.len() != n {
        return None;
    }
    // position i sums x over lo_i ..= hi_i: S[hi_i] - S[lo_i - 1] (S[-1] = 0)
    let windows: Vec<(usize, usize)> = upper
        .iter()
        .zip(&lower)
        .enumerate()
        .map(|(i, (&hi, &lower))| {
            let hi = hi?;
            let lo = lower.map_or(0, |l| l + 1);
            (lo <= i && i <= hi).then_some((lo, hi))
        })
        .collect::<Option<_>>()?;
    let middle = n / 2;
    let op = WindowSum {
        axis,
        before: middle - windows[middle].0,
        after: windows[middle].1 - middle,
    };
    let exact = windows
        .iter()
        .enumerate()
        .all(|(i, &(lo, hi))| lo == i.saturating_sub(op.before) && hi == (i + op.after).min(n - 1));
    (exact && op.before + op.after < MAX_WINDOW).then_some((x, op))
}

/// Replaces, in a typed `model` not yet decluttered, every box sum exported as running sums,
/// slices and concatenations by one [`WindowSum`]; returns how many.
pub(crate) fn use_window_sums(model: &mut TypedModel) -> TractResult<usize> {
    crate::optimize::replace_nodes(model, |model, node| {
        Ok(window_sum_at(model, node).map(|(x, op)| (tvec![x], op)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values};
    use crate::exported_patterns::test_graphs::{onnx_slice, run_plan};
    use tract_onnx::tract_core::ops::array::Slice;
    use tract_onnx::tract_core::ops::math;

    /// The window sums by their definition, in f64.
    fn reference(x: &[f32], shape: &[usize], op: WindowSum) -> Vec<f32> {
        let len = shape[op.axis];
        let inner: usize = shape[op.axis + 1..].iter().product();
        let mut out = vec![0.0f32; x.len()];
        for (b, block) in x.chunks_exact(len * inner).enumerate() {
            for i in 0..len {
                for j in 0..inner {
                    let lo = i.saturating_sub(op.before);
                    let hi = (i + op.after).min(len - 1);
                    let sum: f64 = (lo..=hi).map(|p| block[p * inner + j] as f64).sum();
                    out[b * len * inner + i * inner + j] = sum as f32;
                }
            }
        }
        out
    }

    #[test]
    fn window_sums_match_the_definition() {
        for (shape, axis) in [
            (vec![1, 3, 5, 7], 3),
            (vec![1, 3, 5, 7], 2),
            (vec![2, 4, 9], 1),
            (vec![2, 4, 9], 0),
            (vec![1, 1, 1, 6], 2),
            (vec![1, 2, 3, 1], 3),
        ] {
            for (before, after) in [(1, 1), (3, 3), (0, 2), (2, 0), (4, 4)] {
                let op = WindowSum {
                    axis,
                    before,
                    after,
                };
                let x = test_values(shape.iter().product(), 5);
                let input = Tensor::from_shape(&shape, &x).unwrap().into_tvalue();
                let got = op
                    .eval(&EvalContext::out_of_plan(), tvec!(input))
                    .unwrap()
                    .remove(0);
                assert_eq!(got.shape(), &shape[..]);
                let got = got
                    .try_as_plain_ram()
                    .unwrap()
                    .as_slice::<f32>()
                    .unwrap()
                    .to_vec();
                let diff = max_abs_difference(&got, &reference(&x, &shape, op));
                assert!(diff <= 1e-5, "{shape:?} {op:?}: {diff}");
            }
        }
    }

    /// `x`'s box sum along `axis` as `guided.py` exports it (before tract's declutter): the running
    /// sum, the slices of it (ONNX `Slice`s become `StridedSlice`s with constant bounds), the
    /// zeroed head, the two `Concat`s and the `Sub`. The exporter's radius `r` is
    /// `Slicing { upper_start: r, head: r + 1, tail_start: 0 }`.
    fn exported_box_sum(
        model: &mut TypedModel,
        x: OutletId,
        axis: usize,
        slicing: Slicing,
    ) -> TractResult<OutletId> {
        let n = model.outlet_fact(x)?.shape[axis].to_usize()? as i64;
        let Slicing {
            upper_start,
            head,
            tail_start,
        } = slicing;
        let running = model.wire_node(
            "cumsum",
            CumSum {
                axis,
                exclusive: false,
                reverse: false,
            },
            &[x],
        )?[0];
        let slice = |model: &mut TypedModel, begin: i64, end: i64| {
            onnx_slice(model, running, axis, (begin, end))
        };
        let mut upper_pieces = vec![slice(model, upper_start as i64, n)?];
        let last = slice(model, n - 1, n)?;
        upper_pieces.extend(std::iter::repeat_n(last, upper_start));
        let upper = model.wire_node("upper", TypedConcat { axis }, &upper_pieces)?[0];
        let head_slice = slice(model, 0, head as i64)?;
        let rank = model.outlet_fact(x)?.rank();
        let zero = model.add_const("zero", tensor0(0f32).broadcast_into_rank(rank)?)?;
        let head = model.wire_node("head", math::mul(), &[head_slice, zero])?[0];
        let tail_end = tail_start as i64 + n - slicing.head as i64;
        let tail = slice(model, tail_start as i64, tail_end)?;
        let lower = model.wire_node("lower", TypedConcat { axis }, &[head, tail])?[0];
        Ok(model.wire_node("box", math::sub(), &[upper, lower])?[0])
    }

    /// Where the pattern's slices start and how long its zeroed head is.
    #[derive(Debug, Clone, Copy)]
    struct Slicing {
        upper_start: usize,
        head: usize,
        tail_start: usize,
    }

    fn radius(r: usize) -> Slicing {
        Slicing {
            upper_start: r,
            head: r + 1,
            tail_start: 0,
        }
    }

    /// The pattern's value through tract's own ops, and with the rewrite (`replaced` windows).
    fn run(shape: &[usize], axis: usize, slicing: Slicing, rewrite: bool) -> (Vec<f32>, usize) {
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let out = exported_box_sum(&mut model, x, axis, slicing).unwrap();
        model.select_output_outlets(&[out]).unwrap();
        let replaced = if rewrite {
            use_window_sums(&mut model).unwrap()
        } else {
            0
        };
        (run_plan(model, shape, 9), replaced)
    }

    #[test]
    fn the_exported_box_sums_become_one_op_with_the_same_values() {
        let asymmetric = Slicing {
            upper_start: 2,
            head: 2,
            tail_start: 0,
        };
        for (shape, axis, slicing, want_op) in [
            (vec![1, 12, 16, 16], 3, radius(1), (1, 1)),
            (vec![1, 12, 16, 16], 2, radius(1), (1, 1)),
            (vec![1, 2, 20, 9], 2, radius(3), (3, 3)),
            (vec![1, 2, 5, 30], 3, radius(4), (4, 4)),
            // i - 1 ..= i + 2
            (vec![1, 3, 7, 11], 3, asymmetric, (1, 2)),
        ] {
            let (want, _) = run(&shape, axis, slicing, false);
            let (got, replaced) = run(&shape, axis, slicing, true);
            assert_eq!(replaced, 1, "{shape:?} axis {axis} {slicing:?}");
            let diff = max_abs_difference(&got, &want);
            assert!(diff <= 1e-5, "{shape:?} axis {axis}: {diff}");
            let mut model = TypedModel::default();
            let x = model.add_source("x", f32::fact(&shape)).unwrap();
            let out = exported_box_sum(&mut model, x, axis, slicing).unwrap();
            let (_, op) = window_sum_at(&model, model.node(out.node)).unwrap();
            assert_eq!((op.axis, op.before, op.after), (axis, want_op.0, want_op.1));
        }
    }

    #[test]
    fn other_slicings_and_long_windows_are_left_to_tract() {
        let shape = [1, 2, 12, 12];
        // the lower running sums shifted by one: position 1 sums 0 ..= 2, position 2 only 2 ..= 3,
        // not one window for every position
        let shifted = Slicing {
            tail_start: 1,
            ..radius(1)
        };
        // a window of 11 positions: the running sums are cheaper
        for slicing in [shifted, radius(5)] {
            let (want, _) = run(&shape, 3, slicing, false);
            let (got, replaced) = run(&shape, 3, slicing, true);
            assert_eq!(replaced, 0, "{slicing:?}");
            assert_eq!(got, want);
        }
    }

    /// A `Split` of the op's output along another axis (the guided filter's channels) moves above
    /// it: two ops on the two halves, the same values, no slice of the whole output left.
    #[test]
    fn a_split_along_another_axis_moves_above_the_op() {
        let shape = [1, 4, 6, 10];
        let op = WindowSum {
            axis: 3,
            before: 1,
            after: 1,
        };
        let mut model = TypedModel::default();
        let x = model.add_source("x", f32::fact(shape)).unwrap();
        let sums = model.wire_node("sums", op, &[x]).unwrap()[0];
        let halves: Vec<OutletId> = [(0, 2), (2, 4)]
            .into_iter()
            .map(|(start, end)| {
                let half = Slice::new(1, start, end);
                model
                    .wire_node(format!("half{start}"), half, &[sums])
                    .unwrap()[0]
            })
            .collect();
        let product = model.wire_node("product", math::mul(), &halves).unwrap()[0];
        model.select_output_outlets(&[product]).unwrap();
        let decluttered = model.clone().into_decluttered().unwrap();
        let ops: Vec<String> = decluttered
            .nodes()
            .iter()
            .map(|n| n.op.name().to_string())
            .collect();
        assert_eq!(
            ops.iter().filter(|o| *o == "WindowSum").count(),
            2,
            "{ops:?}"
        );
        let values = test_values(shape.iter().product(), 9);
        let whole = reference(&values, &shape, op);
        let plane = 6 * 10;
        let want: Vec<f32> = (0..2 * plane)
            .map(|i| whole[i] * whole[2 * plane + i])
            .collect();
        assert_eq!(run_plan(model, &shape, 9).len(), want.len());
        let diff = max_abs_difference(&run_plan(decluttered, &shape, 9), &want);
        assert!(diff <= 1e-5, "{diff}");
    }
}
