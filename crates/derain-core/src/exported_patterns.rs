//! Reading, on a typed tract graph before its declutter, the patterns `python/derain/models/guided.py`
//! exports in ONNX's plain operators: a `Concat` of slices of one tensor along one axis (as the
//! position each output position reads), a product by a scalar constant. `window_sum.rs` and
//! `bilinear_upsample.rs` build on them.
//!
//! Before the declutter an ONNX `Slice` with constant bounds is a `StridedSlice` whose bounds are
//! `Const` inputs, a scalar constant a `Const` of the operand's rank with every axis 1.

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
        let (sliced, zero) = (node.inputs[0], node.inputs[1]);
        let (sliced, zero) = if is_zeros(model, zero) {
            (sliced, zero)
        } else {
            (zero, sliced)
        };
        // zeros of the piece's own shape: the product broadcasts nothing onto the slice
        let same_shape =
            model.outlet_fact(sliced).ok()?.shape == model.outlet_fact(outlet).ok()?.shape;
        return (is_zeros(model, zero) && same_shape && slice_along(model, sliced, axis).is_some())
            .then_some(Piece {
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
