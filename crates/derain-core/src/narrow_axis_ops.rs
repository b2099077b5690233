//! Three of tract's data-movement ops, rewritten for the case where their innermost unit of work is
//! a few floats: a running sum along the last axis, a sum or mean over small interior axes, and a
//! concatenation of short pieces. The guided output (`python/derain/models/guided.py`) is built
//! from exactly these: box means as differences of running sums along each axis, the fast filter's
//! 2×2 block means as a reshape to `[n, c, h/2, 2, w/2, 2]` and a mean over axes 3 and 5, and its
//! bilinear upsampling as an interleave (`Concat` of `[.., w, 1]` pieces along the last axis).
//!
//! tract 0.23 runs each with a loop whose step is one element, and pays per step for what is meant
//! to be paid per row: its `CumSum` adds rows of `inner` values (one value along the last axis), its
//! `Reduce` over several axes slices an `ndarray` view per output value, its `Concat` copies each
//! input's piece with a slice assignment (one float per piece when interleaving). On the shipped
//! model (guided radius 1 at half resolution, node profile on the 2-core AMD EPYC, Zen 3) the two
//! block means took 0.94-0.97 ms each, the running sums along the rows 0.36-0.72 ms, the interleave
//! 0.47 ms: 3.5 of the 5.6 ms the guided output adds to the network.
//!
//! Each op here computes what tract's does for the same node (the same output shape, every value
//! the same sum, only the order of the additions in a block mean differs), so any model may use
//! them; [`use_narrow_axis_ops`] replaces only the nodes where tract's own loop is the slow one
//! (the others are left to tract, whose loops are already row-wise there).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{CumSum, TypedConcat};
use tract_onnx::tract_core::ops::nn::{Reduce, Reducer};

/// Rows a running sum advances together: eight independent chains of additions, so the CPU
/// overlaps their latencies instead of waiting on one chain.
const SCAN_ROWS: usize = 8;

/// The longest piece (values per outer index) a concatenation may have for [`ShortConcat`] to
/// take it; longer pieces are copied by tract as memory blocks at full speed already.
const SHORT_PIECE: usize = 16;

/// `CumSum` of an f32 tensor along its last non-unit axis: `rows` rows of `len` values each.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct RowRunningSum {
    pub len: usize,
    pub exclusive: bool,
    pub reverse: bool,
}

impl Op for RowRunningSum {
    fn name(&self) -> StaticName {
        "RowRunningSum".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "len: {} exclusive: {} reverse: {}",
            self.len, self.exclusive, self.reverse
        )])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl EvalOp for RowRunningSum {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let mut tensor = args_1!(inputs).into_tensor();
        {
            let mut view = tensor.try_as_plain_ram_mut()?;
            let data = view.as_slice_mut::<f32>()?;
            ensure!(
                self.len > 0 && data.len() % self.len == 0,
                "{} values are not rows of {}",
                data.len(),
                self.len
            );
            running_sums(data, self.len, self.exclusive, self.reverse);
        }
        Ok(tvec!(tensor.into_tvalue()))
    }
}

impl TypedOp for RowRunningSum {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(inputs[0].shape.clone())))
    }

    tract_onnx::tract_core::as_op!();
}

/// Replaces `data` (rows of `len` values) by each row's running sums, in place: value `i` becomes
/// the sum of values `0..=i` (`0..i` when `exclusive`), counted from the row's end when `reverse`.
pub(crate) fn running_sums(data: &mut [f32], len: usize, exclusive: bool, reverse: bool) {
    let mut blocks = data.chunks_exact_mut(len * SCAN_ROWS);
    for block in &mut blocks {
        scan_rows::<SCAN_ROWS>(block, len, exclusive, reverse);
    }
    for row in blocks.into_remainder().chunks_exact_mut(len) {
        scan_rows::<1>(row, len, exclusive, reverse);
    }
}

/// [`running_sums`] of `ROWS` rows of `len` values side by side, one chain of additions each.
fn scan_rows<const ROWS: usize>(block: &mut [f32], len: usize, exclusive: bool, reverse: bool) {
    let mut sums = [0.0f32; ROWS];
    for i in 0..len {
        let at = if reverse { len - 1 - i } else { i };
        for (r, sum) in sums.iter_mut().enumerate() {
            let value = &mut block[r * len + at];
            let before = *sum;
            *sum += *value;
            *value = if exclusive { before } else { *sum };
        }
    }
}

/// One run of adjacent axes of a reduction's input, all reduced or all kept.
#[derive(Debug, Clone, Copy, Hash, PartialEq, Eq)]
pub struct AxisGroup {
    pub size: usize,
    pub reduced: bool,
}

/// `Reduce<Sum>` or `Reduce<Mean>` of a contiguous f32 tensor over any set of axes, the input's
/// axes merged into [`AxisGroup`]s. The output keeps tract's shape (reduced axes of size 1).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct BlockReduce {
    pub groups: TVec<AxisGroup>,
    pub mean: bool,
    pub output_shape: TVec<usize>,
}

impl BlockReduce {
    /// The op for an input of `shape` reduced over `axes` (a mean when `mean`, else a sum), or
    /// `None` when every axis is kept or reduced (nothing for the groups to do).
    pub fn new(shape: &[usize], axes: &[usize], mean: bool) -> Option<BlockReduce> {
        let mut groups: TVec<AxisGroup> = tvec![];
        for (axis, &size) in shape.iter().enumerate() {
            if size == 1 {
                continue; // a unit axis changes no index, reduced or not
            }
            let reduced = axes.contains(&axis);
            match groups.last_mut() {
                Some(last) if last.reduced == reduced => last.size *= size,
                _ => groups.push(AxisGroup { size, reduced }),
            }
        }
        if groups.len() < 2 {
            return None;
        }
        let mut output_shape: TVec<usize> = shape.into();
        for &axis in axes {
            output_shape[axis] = 1;
        }
        Some(BlockReduce {
            groups,
            mean,
            output_shape,
        })
    }
}

impl Op for BlockReduce {
    fn name(&self) -> StaticName {
        "BlockReduce".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let groups: Vec<String> = self
            .groups
            .iter()
            .map(|g| format!("{}{}", g.size, if g.reduced { "r" } else { "" }))
            .collect();
        let what = if self.mean { "mean" } else { "sum" };
        Ok(vec![format!("{what} over [{}]", groups.join(", "))])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl EvalOp for BlockReduce {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let view = input.try_as_plain_ram()?;
        let x = view.as_slice::<f32>()?;
        let in_len: usize = self.groups.iter().map(|g| g.size).product();
        ensure!(
            x.len() == in_len,
            "input has {} values, not {in_len}",
            x.len()
        );
        let mut output = Tensor::zero::<f32>(&self.output_shape)?;
        {
            let mut out_view = output.try_as_plain_ram_mut()?;
            let out = out_view.as_slice_mut::<f32>()?;
            accumulate(&self.groups, x, out);
            if self.mean {
                // tract's own normalisation, the same f32 factor
                let norm = out.len() as f32 / x.len() as f32;
                out.iter_mut().for_each(|v| *v *= norm);
            }
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for BlockReduce {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&*self.output_shape)))
    }

    tract_onnx::tract_core::as_op!();
}

/// Adds `x` (the groups' sizes, row-major) into `out` (the kept groups' sizes): every value to the
/// output value at its kept coordinates. The two innermost groups run as one flat loop, so no call
/// is made per few values.
fn accumulate(groups: &[AxisGroup], x: &[f32], out: &mut [f32]) {
    match groups {
        [] => {}
        [only] => {
            if only.reduced {
                out[0] += x.iter().sum::<f32>();
            } else {
                out.iter_mut().zip(x).for_each(|(o, v)| *o += *v);
            }
        }
        [kept, reduced] if !kept.reduced => {
            // out[j] += the `reduced.size` values of row j; pairs (a 2×2 block's rows) unrolled
            if reduced.size == 2 {
                for (o, pair) in out.iter_mut().zip(x.chunks_exact(2)) {
                    *o += pair[0] + pair[1];
                }
            } else {
                for (o, row) in out.iter_mut().zip(x.chunks_exact(reduced.size)) {
                    *o += row.iter().sum::<f32>();
                }
            }
        }
        [reduced, kept] => {
            // out += every row of `kept.size` values
            debug_assert!(reduced.reduced && !kept.reduced);
            for row in x.chunks_exact(kept.size) {
                out.iter_mut().zip(row).for_each(|(o, v)| *o += *v);
            }
        }
        [first, rest @ ..] => {
            let chunk = x.len() / first.size;
            if first.reduced {
                for part in x.chunks_exact(chunk) {
                    accumulate(rest, part, out);
                }
            } else {
                let out_chunk = out.len() / first.size;
                for (part, out_part) in x.chunks_exact(chunk).zip(out.chunks_exact_mut(out_chunk)) {
                    accumulate(rest, part, out_part);
                }
            }
        }
    }
}

/// `Concat` of f32 tensors whose pieces are short: for each of `outer` indices, input `i`
/// contributes `pieces[i]` consecutive values (its axis length times the axes after it).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct ShortConcat {
    pub pieces: TVec<usize>,
    pub outer: usize,
    pub output_shape: TVec<usize>,
}

impl Op for ShortConcat {
    fn name(&self) -> StaticName {
        "ShortConcat".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{} × pieces {:?}",
            self.outer,
            self.pieces.as_slice()
        )])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl EvalOp for ShortConcat {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == self.pieces.len(),
            "{} inputs, not {}",
            inputs.len(),
            self.pieces.len()
        );
        let views: Vec<_> = inputs
            .iter()
            .map(|x| x.try_as_plain_ram())
            .collect::<TractResult<_>>()?;
        let mut xs: Vec<&[f32]> = Vec::with_capacity(views.len());
        for (view, &piece) in views.iter().zip(&self.pieces) {
            let x = view.as_slice::<f32>()?;
            ensure!(
                x.len() == piece * self.outer,
                "input has {} values, not {}",
                x.len(),
                piece * self.outer
            );
            xs.push(x);
        }
        let mut output = Tensor::zero::<f32>(&self.output_shape)?;
        {
            let mut view = output.try_as_plain_ram_mut()?;
            interleave(&xs, &self.pieces, view.as_slice_mut::<f32>()?);
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for ShortConcat {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&*self.output_shape)))
    }

    tract_onnx::tract_core::as_op!();
}

/// Writes the inputs' pieces side by side into `out`: row `o` of `out` is piece `o` of every input,
/// in input order. Pieces of one value (an interleave) are written without a copy call each.
fn interleave(xs: &[&[f32]], pieces: &[usize], out: &mut [f32]) {
    let row: usize = pieces.iter().sum();
    if let ([1, 1], [a, b]) = (pieces, xs) {
        // the bilinear upsampling's even and odd outputs
        for ((o, a), b) in out.chunks_exact_mut(2).zip(a.iter()).zip(b.iter()) {
            o[0] = *a;
            o[1] = *b;
        }
        return;
    }
    if pieces.iter().all(|&p| p == 1) {
        for (i, x) in xs.iter().enumerate() {
            for (o, v) in out[i..].iter_mut().step_by(row).zip(x.iter()) {
                *o = *v;
            }
        }
        return;
    }
    for (o, out_row) in out.chunks_exact_mut(row).enumerate() {
        let mut at = 0;
        for (x, &piece) in xs.iter().zip(pieces) {
            out_row[at..at + piece].copy_from_slice(&x[o * piece..(o + 1) * piece]);
            at += piece;
        }
    }
}

/// The concrete shape of an f32 outlet, or `None`.
fn f32_shape(model: &TypedModel, outlet: OutletId) -> Option<TVec<usize>> {
    let fact = model.outlet_fact(outlet).ok()?;
    if fact.datum_type != f32::datum_type() || fact.konst.is_some() {
        return None;
    }
    fact.shape.as_concrete().map(|s| s.into())
}

/// The op to put in `node`'s place, where it is one of the three and tract's loop is the slow one.
fn replacement(model: &TypedModel, node: &TypedNode) -> Option<Box<dyn TypedOp>> {
    if let Some(cumsum) = node.op_as::<CumSum>() {
        let shape = f32_shape(model, node.inputs[0])?;
        let inner: usize = shape[cumsum.axis + 1..].iter().product();
        let len = shape[cumsum.axis];
        // tract adds whole rows of `inner` values: fast unless a row is a value or a few
        return (inner == 1 && len > 1).then(|| {
            Box::new(RowRunningSum {
                len,
                exclusive: cumsum.exclusive,
                reverse: cumsum.reverse,
            }) as Box<dyn TypedOp>
        });
    }
    if let Some(reduce) = node.op_as::<Reduce>() {
        let mean = match reduce.reducer {
            Reducer::Mean => true,
            Reducer::Sum => false,
            _ => return None,
        };
        let shape = f32_shape(model, node.inputs[0])?;
        let axes = &reduce.axes;
        // tract's fast paths: one reduced axis that is the last, or only the leading axes
        let last_only = axes.as_slice() == [shape.len() - 1];
        let leading = axes.iter().enumerate().all(|(i, &a)| a == i);
        if last_only || leading {
            return None;
        }
        return BlockReduce::new(&shape, axes, mean).map(|op| Box::new(op) as Box<dyn TypedOp>);
    }
    if let Some(concat) = node.op_as::<TypedConcat>() {
        let shapes: Vec<TVec<usize>> = node
            .inputs
            .iter()
            .map(|&i| f32_shape(model, i))
            .collect::<Option<_>>()?;
        let output_shape = f32_shape(model, OutletId::new(node.id, 0))?;
        let axis = concat.axis;
        let pieces: TVec<usize> = shapes.iter().map(|s| s[axis..].iter().product()).collect();
        let outer: usize = output_shape[..axis].iter().product();
        let short = pieces.iter().all(|&p| p > 0 && p <= SHORT_PIECE);
        return (short && shapes.len() > 1).then(|| {
            Box::new(ShortConcat {
                pieces,
                outer,
                output_shape,
            }) as Box<dyn TypedOp>
        });
    }
    None
}

/// Replaces, in a decluttered f32 `model`, every `CumSum` along a last axis, `Reduce<Sum>` or
/// `Reduce<Mean>` over interior axes and `Concat` of short pieces by the ops above; returns how
/// many nodes were replaced.
pub(crate) fn use_narrow_axis_ops(model: &mut TypedModel) -> TractResult<usize> {
    crate::optimize::replace_nodes(model, |model, node| {
        Ok(replacement(model, node).map(|op| (node.inputs.iter().copied().collect(), op)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::direct_conv::{max_abs_difference, test_values};

    /// Runs `op` on one f32 input of `shape` (or several) in a one-node tract model and returns
    /// the output's values: how tract's own op and the replacement are both evaluated.
    fn run_model(
        inputs: &[(TVec<usize>, Vec<f32>)],
        wire: impl FnOnce(&mut TypedModel, &[OutletId]) -> TractResult<OutletId>,
        replace: bool,
    ) -> (Vec<f32>, Vec<usize>, usize) {
        let mut model = TypedModel::default();
        let sources: Vec<OutletId> = inputs
            .iter()
            .enumerate()
            .map(|(i, (shape, _))| {
                model
                    .add_source(format!("x{i}"), f32::fact(&**shape))
                    .unwrap()
            })
            .collect();
        let output = wire(&mut model, &sources).unwrap();
        model.select_output_outlets(&[output]).unwrap();
        let replaced = if replace {
            use_narrow_axis_ops(&mut model).unwrap()
        } else {
            0
        };
        let plan = model.into_runnable().unwrap();
        let values: TVec<TValue> = inputs
            .iter()
            .map(|(shape, data)| Tensor::from_shape(shape, data).unwrap().into_tvalue())
            .collect();
        let out = plan.run(values).unwrap().remove(0);
        let shape = out.shape().to_vec();
        let data = out
            .try_as_plain_ram()
            .unwrap()
            .as_slice::<f32>()
            .unwrap()
            .to_vec();
        (data, shape, replaced)
    }

    /// Both evaluations of one model: tract's op, then the replacement (which must have happened
    /// `expect` times); the shapes equal, the values within `tolerance`.
    fn check(
        inputs: &[(TVec<usize>, Vec<f32>)],
        wire: impl Fn(&mut TypedModel, &[OutletId]) -> TractResult<OutletId>,
        expect: usize,
        tolerance: f32,
    ) {
        let (want, want_shape, _) = run_model(inputs, &wire, false);
        let (got, got_shape, replaced) = run_model(inputs, &wire, true);
        assert_eq!(replaced, expect, "replacements");
        assert_eq!(got_shape, want_shape);
        let diff = max_abs_difference(&got, &want);
        assert!(diff <= tolerance, "max difference {diff}");
    }

    fn input(shape: &[usize], seed: u32) -> (TVec<usize>, Vec<f32>) {
        let len = shape.iter().product();
        (shape.into(), test_values(len, seed))
    }

    #[test]
    fn running_sums_equal_tracts_cumsum_along_the_last_axis() {
        // blocks of eight rows and a remainder, every mode, a single-row tensor
        for shape in [
            &[1usize, 12, 5, 9][..],
            &[3, 7],
            &[1, 1, 1, 30],
            &[2, 1, 4, 2],
        ] {
            for (exclusive, reverse) in [(false, false), (true, false), (false, true), (true, true)]
            {
                let axis = shape.len() - 1;
                check(
                    &[input(shape, 7)],
                    |model, x| {
                        let op = CumSum {
                            axis,
                            exclusive,
                            reverse,
                        };
                        Ok(model.wire_node("cumsum", op, x)?[0])
                    },
                    1,
                    1e-6,
                );
            }
        }
    }

    #[test]
    fn running_sums_along_other_axes_stay_tracts() {
        check(
            &[input(&[1, 4, 6, 5], 3)],
            |model, x| {
                let op = CumSum {
                    axis: 2,
                    exclusive: false,
                    reverse: false,
                };
                Ok(model.wire_node("cumsum", op, x)?[0])
            },
            0,
            0.0,
        );
    }

    #[test]
    fn block_means_and_sums_equal_tracts_reduce() {
        let cases: [(&[usize], &[usize]); 6] = [
            // the fast guided filter's 2×2 block mean
            (&[1, 3, 8, 2, 6, 2], &[3, 5]),
            // one interior axis, a channel mean, the first and last axes together
            (&[2, 5, 4, 3], &[1]),
            (&[1, 6, 4, 4], &[1]),
            (&[3, 4, 5], &[0, 2]),
            // unit axes among the reduced and kept ones
            (&[1, 2, 1, 3, 1, 4], &[2, 3]),
            (&[4, 3, 2, 5], &[1, 2]),
        ];
        for (shape, axes) in cases {
            for reducer in [Reducer::Mean, Reducer::Sum] {
                check(
                    &[input(shape, 11)],
                    |model, x| {
                        let op = Reduce {
                            axes: axes.into(),
                            reducer,
                        };
                        Ok(model.wire_node("reduce", op, x)?[0])
                    },
                    1,
                    1e-5,
                );
            }
        }
    }

    #[test]
    fn reductions_tract_runs_fast_stay_tracts() {
        for (shape, axes) in [(&[2usize, 3, 4][..], &[2usize][..]), (&[2, 3, 4], &[0, 1])] {
            check(
                &[input(shape, 5)],
                |model, x| {
                    let op = Reduce {
                        axes: axes.into(),
                        reducer: Reducer::Mean,
                    };
                    Ok(model.wire_node("reduce", op, x)?[0])
                },
                0,
                0.0,
            );
        }
    }

    #[test]
    fn short_concats_equal_tracts_concat() {
        // the bilinear upsampling's interleave, uneven pieces, three inputs, an interior axis
        let cases: [(usize, &[&[usize]]); 4] = [
            (4, &[&[1, 6, 5, 7, 1], &[1, 6, 5, 7, 1]]),
            (3, &[&[2, 3, 5, 1], &[2, 3, 5, 3], &[2, 3, 5, 2]]),
            (1, &[&[2, 1, 4], &[2, 3, 4]]),
            (2, &[&[3, 2, 2, 2], &[3, 2, 1, 2]]),
        ];
        for (axis, shapes) in cases {
            let inputs: Vec<_> = shapes
                .iter()
                .enumerate()
                .map(|(i, s)| input(s, 20 + i as u32))
                .collect();
            check(
                &inputs,
                |model, x| Ok(model.wire_node("concat", TypedConcat { axis }, x)?[0]),
                1,
                0.0,
            );
        }
    }

    #[test]
    fn concats_of_long_pieces_stay_tracts() {
        check(
            &[input(&[1, 2, 8, 8], 1), input(&[1, 3, 8, 8], 2)],
            |model, x| Ok(model.wire_node("concat", TypedConcat { axis: 1 }, x)?[0]),
            0,
            0.0,
        );
    }
}
