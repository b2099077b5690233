//! Reading, on a typed tract graph before its declutter, the patterns `python/derain/models/guided.py`
//! exports in ONNX's plain operators: a `Concat` of slices of one tensor along one axis (as the
//! position each output position reads), a product by a scalar constant. `window_sum.rs` and
//! `bilinear_upsample.rs` build on them.
//!
//! Before the declutter an ONNX `Slice` with constant bounds is a `StridedSlice` whose bounds are
//! `Const` inputs, a scalar constant a `Const` of the operand's rank with every axis 1.
//!
//! [`eval_along_axis`] is the evaluation both ops share: one f32 input, the work done along one
//! axis.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Slice, StridedSlice, TypedConcat};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::math::Mul;

/// One input of a `Concat`: positions `start .. start + len` of `source` along the axis, or `len`
/// zeros (a slice of it multiplied by a constant zero).
pub(crate) struct Piece {
    pub source: Option<OutletId>,
    pub start: usize,
    pub len: usize,
}

/// The positions a `Slice` or single-axis `StridedSlice` of `outlet` takes along `axis`, and
/// what it slices.
pub(crate) fn slice_along(
    model: &TypedModel,
    outlet: OutletId,
    axis: usize,
) -> Option<(OutletId, usize)> {
    let node = model.node(outlet.node);
    let source = *node.inputs.first()?;
    let input = model
        .outlet_fact(source)
        .ok()?
        .shape
        .as_concrete()?
        .to_vec();
    let output = model
        .outlet_fact(outlet)
        .ok()?
        .shape
        .as_concrete()?
        .to_vec();
    let others_kept =
        input.len() == output.len() && (0..input.len()).all(|d| d == axis || input[d] == output[d]);
    if !others_kept {
        return None;
    }
    if let Some(slice) = node.op_as::<Slice>() {
        let start = slice.start.to_usize().ok()?;
        return (slice.axis == axis).then_some((source, start));
    }
    let strided = node.op_as::<StridedSlice>()?;
    let plain = strided.optional_axes_input == Some(3)
        && strided.optional_steps_input.is_none()
        && strided.begin_mask == 0
        && strided.end_mask == 0
        && strided.shrink_axis_mask == 0
        && node.inputs.len() == 4;
    if !plain {
        return None;
    }
    let constant = |i: usize| -> Option<i64> {
        let fact = model.outlet_fact(node.inputs[i]).ok()?;
        let tensor = fact.konst.as_ref()?.cast_to::<i64>().ok()?;
        let values = tensor.try_as_plain_ram().ok()?;
        match values.as_slice::<i64>().ok()? {
            [v] => Some(*v),
            _ => None,
        }
    };
    let rank = input.len() as i64;
    let sliced_axis = constant(3)?;
    if sliced_axis.rem_euclid(rank) != axis as i64 {
        return None;
    }
    let n = input[axis] as i64;
    let begin = constant(1)?;
    let begin = if begin < 0 { begin + n } else { begin };
    (0..n).contains(&begin).then_some((source, begin as usize))
}

/// Whether `outlet` is a constant of zeros.
pub(crate) fn is_zeros(model: &TypedModel, outlet: OutletId) -> bool {
    let Ok(fact) = model.outlet_fact(outlet) else {
        return false;
    };
    let Some(tensor) = fact.konst.as_ref() else {
        return false;
    };
    tensor
        .try_as_plain_ram()
        .ok()
        .and_then(|t| {
            t.as_slice::<f32>()
                .ok()
                .map(|v| v.iter().all(|&x| x == 0.0))
        })
        .unwrap_or(false)
}

/// The `Concat` input `outlet` as a [`Piece`], or `None` where it is neither form.
pub(crate) fn piece(model: &TypedModel, outlet: OutletId, axis: usize) -> Option<Piece> {
    let len = *model
        .outlet_fact(outlet)
        .ok()?
        .shape
        .as_concrete()?
        .get(axis)?;
    let node = model.node(outlet.node);
    if let Some(bin) = node.op_as::<TypedBinOp>() {
        if !bin.0.is::<Mul>() || node.inputs.len() != 2 {
            return None;
        }
        let (a, b) = (node.inputs[0], node.inputs[1]);
        let sliced = if is_zeros(model, b) {
            a
        } else if is_zeros(model, a) {
            b
        } else {
            return None;
        };
        // zeros of the piece's own shape: the product broadcasts nothing onto the slice
        let same_shape =
            model.outlet_fact(sliced).ok()?.shape == model.outlet_fact(outlet).ok()?.shape;
        return (same_shape && slice_along(model, sliced, axis).is_some()).then_some(Piece {
            source: None,
            start: 0,
            len,
        });
    }
    let (running, start) = slice_along(model, outlet, axis)?;
    Some(Piece {
        source: Some(running),
        start,
        len,
    })
}

/// A `Concat` along `axis` of [`Piece`]s, as the position of the source each output position
/// reads (`None`: zero), and the one source they all slice.
pub(crate) fn concat_positions(
    model: &TypedModel,
    outlet: OutletId,
    axis: usize,
) -> Option<(Vec<Option<usize>>, OutletId)> {
    let node = model.node(outlet.node);
    let concat = node.op_as::<TypedConcat>()?;
    if concat.axis != axis || outlet.slot != 0 {
        return None;
    }
    let mut positions = Vec::new();
    let mut running = None;
    for &input in &node.inputs {
        let piece = piece(model, input, axis)?;
        if let Some(source) = piece.source {
            if *running.get_or_insert(source) != source {
                return None;
            }
            positions.extend((piece.start..piece.start + piece.len).map(Some));
        } else {
            positions.extend(std::iter::repeat_n(None, piece.len));
        }
    }
    Some((positions, running?))
}

/// The value of `outlet` where it is an f32 constant of one value broadcast as a scalar (every
/// axis 1).
pub(crate) fn scalar_constant(model: &TypedModel, outlet: OutletId) -> Option<f32> {
    let fact = model.outlet_fact(outlet).ok()?;
    let tensor = fact.konst.as_ref()?;
    if tensor.shape().iter().any(|&d| d != 1) {
        return None;
    }
    let values = tensor.try_as_plain_ram().ok()?;
    match values.as_slice::<f32>().ok()? {
        [v] => Some(*v),
        _ => None,
    }
}

/// Where `outlet` is `operand · c` (either order) with `c` a [`scalar_constant`] and the product
/// of the operand's shape: the operand and `c`.
pub(crate) fn scaled(model: &TypedModel, outlet: OutletId) -> Option<(OutletId, f32)> {
    let node = model.node(outlet.node);
    let bin = node.op_as::<TypedBinOp>()?;
    if !bin.0.is::<Mul>() || node.inputs.len() != 2 {
        return None;
    }
    let (a, b) = (node.inputs[0], node.inputs[1]);
    let (operand, c) = match (scalar_constant(model, a), scalar_constant(model, b)) {
        (None, Some(c)) => (a, c),
        (Some(c), None) => (b, c),
        _ => return None,
    };
    let same_shape =
        model.outlet_fact(operand).ok()?.shape == model.outlet_fact(outlet).ok()?.shape;
    same_shape.then_some((operand, c))
}

/// Evaluates an op along `axis` of its one f32 input: `kernel(x, out, len, inner)` with `len` the
/// axis's size and `inner` the values per position along it, into an output of `output_len(len)`
/// positions along the axis.
///
/// `kernel` must write every value of `out`: the output is not zeroed first (a pass over the whole
/// map, measurable beside these ops' one pass).
pub(crate) fn eval_along_axis(
    inputs: TVec<TValue>,
    axis: usize,
    output_len: impl FnOnce(usize) -> usize,
    kernel: impl FnOnce(&[f32], &mut [f32], usize, usize),
) -> TractResult<TVec<TValue>> {
    let input = args_1!(inputs);
    let shape = input.shape().to_vec();
    ensure!(axis < shape.len(), "axis {axis} of {shape:?}");
    let len = shape[axis];
    let inner: usize = shape[axis + 1..].iter().product();
    let mut output_shape = shape;
    output_shape[axis] = output_len(len);
    let view = input.try_as_plain_ram()?;
    let x = view.as_slice::<f32>()?;
    // SAFETY: the kernel writes every value before anything reads it (this function's contract).
    let mut output = unsafe { Tensor::uninitialized::<f32>(&output_shape)? };
    {
        let mut out_view = output.try_as_plain_ram_mut()?;
        kernel(x, out_view.as_slice_mut::<f32>()?, len, inner);
    }
    Ok(tvec!(output.into_tvalue()))
}

/// The axes of an op working along `axis` of its one input: every other axis maps to itself (a
/// `Slice` along it may move above the op), `axis` is the op's own on each side.
pub(crate) fn along_axis_mapping(axis: usize, rank: usize) -> TractResult<AxesMapping> {
    let mut letters = 'a'..;
    let mut axes = tvec!();
    for ix in 0..rank {
        let mut letter = || letters.next().unwrap_or('?');
        if ix == axis {
            axes.push(Axis::new(letter(), 1, 1).input(0, ix));
            axes.push(Axis::new(letter(), 1, 1).output(0, ix));
        } else {
            axes.push(Axis::new(letter(), 1, 1).input(0, ix).output(0, ix));
        }
    }
    AxesMapping::new(1, 1, axes)
}

/// The `TypedOp` methods of an op along `self.axis` of its one input: its axes
/// ([`along_axis_mapping`]), and a slice along any other axis as the op on the sliced input (the
/// guided filter's channel `Split`s move above it, and no copy of its whole output is made to
/// split it).
macro_rules! along_axis_hooks {
    () => {
        fn axes_mapping(
            &self,
            inputs: &[&TypedFact],
            _outputs: &[&TypedFact],
        ) -> TractResult<AxesMapping> {
            $crate::exported_patterns::along_axis_mapping(self.axis, inputs[0].rank())
        }

        fn slice(
            &self,
            patch: &mut TypedModelPatch,
            _model: &TypedModel,
            node: &TypedNode,
            prefix: &str,
            inputs: &[OutletId],
            output_axis: usize,
            _start: &TDim,
            _end: &TDim,
        ) -> TractResult<Option<TVec<OutletId>>> {
            if output_axis == self.axis {
                return Ok(None);
            }
            patch.wire_node(prefix, &node.op, inputs).map(Some)
        }
    };
}
pub(crate) use along_axis_hooks;

#[cfg(test)]
pub(crate) mod test_graphs {
    //! What the two ops' tests build: the exporter's slices and the values of a plan's output.
    use super::*;

    /// `source[begin..end]` along `axis` as an ONNX `Slice` with constant bounds is before tract's
    /// declutter: a `StridedSlice` with `Const` begin, end and axes.
    pub(crate) fn onnx_slice(
        model: &mut TypedModel,
        source: OutletId,
        axis: usize,
        (begin, end): (i64, i64),
    ) -> TractResult<OutletId> {
        let name = model.unique_name("slice").into_owned();
        let b = model.add_const(format!("{name}.begin"), tensor1(&[begin]))?;
        let e = model.add_const(format!("{name}.end"), tensor1(&[end]))?;
        let axes = model.add_const(format!("{name}.axes"), tensor1(&[axis as i64]))?;
        let op = StridedSlice {
            optional_axes_input: Some(3),
            optional_steps_input: None,
            begin_mask: 0,
            end_mask: 0,
            shrink_axis_mask: 0,
        };
        Ok(model.wire_node(name, op, &[source, b, e, axes])?[0])
    }

    /// Plans `model` (one f32 input of `shape`) with tract's optimiser and returns its output's
    /// values for the crate's test values.
    pub(crate) fn run_plan(model: TypedModel, shape: &[usize], seed: u32) -> Vec<f32> {
        let plan = model.into_optimized().unwrap().into_runnable().unwrap();
        let values = crate::direct_conv::test_values(shape.iter().product(), seed);
        let input = Tensor::from_shape(shape, &values).unwrap().into_tvalue();
        let out = plan.run(tvec!(input)).unwrap().remove(0);
        let out = out.try_as_plain_ram().unwrap();
        out.as_slice::<f32>().unwrap().to_vec()
    }
}
