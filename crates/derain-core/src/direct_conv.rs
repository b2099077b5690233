//! What the crate's direct convolution ops (`strided_conv.rs`, `strided_conv_transpose.rs`,
//! `lane_conv.rs`) share:
//! their constant weights, laid out once when the plan is made, the evaluation wrapper around
//! their loops, and the CPU check for their AVX2 + FMA paths.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::nn::DataFormat;

/// A direct op's kernel in the layout its loop reads, and one bias per output channel.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub(crate) struct ConstantWeights {
    weights: Arc<Tensor>,
    bias: Arc<Tensor>,
}

impl ConstantWeights {
    /// From a constant `kernel` of `kernel_len` values, laid out by `layout`, and a `bias` of
    /// `oc` values, one value (every channel) or none (zero).
    pub(crate) fn new(
        kernel: &Tensor,
        bias: &Tensor,
        kernel_len: usize,
        oc: usize,
        layout: impl FnOnce(&[f32]) -> Vec<f32>,
    ) -> TractResult<Self> {
        let kernel = kernel.cast_to::<f32>()?;
        let bias = bias.cast_to::<f32>()?;
        let kernel = kernel.try_as_plain_ram()?;
        let bias = bias.try_as_plain_ram()?;
        let (kernel, bias) = (kernel.as_slice::<f32>()?, bias.as_slice::<f32>()?);
        ensure!(
            kernel.len() == kernel_len,
            "kernel has {} values, not {kernel_len}",
            kernel.len()
        );
        let bias: Vec<f32> = match bias.len() {
            0 => vec![0.0; oc],
            1 => vec![bias[0]; oc],
            n if n == oc => bias.to_vec(),
            n => bail!("bias has {n} values for {oc} output channels"),
        };
        let weights = layout(kernel);
        Ok(ConstantWeights {
            weights: Arc::new(Tensor::from_shape(&[weights.len()], &weights)?),
            bias: Arc::new(Tensor::from_shape(&[oc], &bias)?),
        })
    }

    /// Evaluates a direct op: its one input (checked to hold `input_len` values) and these
    /// weights through `run(input, weights, bias, output)` into a zeroed `output_shape` tensor.
    pub(crate) fn eval(
        &self,
        inputs: TVec<TValue>,
        input_len: usize,
        output_shape: &[usize],
        run: impl FnOnce(&[f32], &[f32], &[f32], &mut [f32]),
    ) -> TractResult<TVec<TValue>> {
        self.eval_many(inputs, &[input_len], output_shape, |xs, w, b, out| {
            run(xs[0], w, b, out)
        })
    }

    /// [`Self::eval`] for an op with several inputs, `input_lens[i]` values in input `i`.
    pub(crate) fn eval_many(
        &self,
        inputs: TVec<TValue>,
        input_lens: &[usize],
        output_shape: &[usize],
        run: impl FnOnce(&[&[f32]], &[f32], &[f32], &mut [f32]),
    ) -> TractResult<TVec<TValue>> {
        ensure!(
            inputs.len() == input_lens.len(),
            "{} inputs, not {}",
            inputs.len(),
            input_lens.len()
        );
        let cast: Vec<_> = inputs
            .iter()
            .map(|x| x.cast_to::<f32>())
            .collect::<TractResult<_>>()?;
        let views: Vec<_> = cast
            .iter()
            .map(|x| x.try_as_plain_ram())
            .collect::<TractResult<_>>()?;
        let mut xs: Vec<&[f32]> = Vec::with_capacity(views.len());
        for (view, &len) in views.iter().zip(input_lens) {
            let x = view.as_slice::<f32>()?;
            ensure!(x.len() == len, "input has {} values, not {len}", x.len());
            xs.push(x);
        }
        let weights = self.weights.try_as_plain_ram()?;
        let bias = self.bias.try_as_plain_ram()?;
        let mut output = Tensor::zero::<f32>(output_shape)?;
        {
            let mut view = output.try_as_plain_ram_mut()?;
            let out = view.as_slice_mut::<f32>()?;
            run(
                &xs,
                weights.as_slice::<f32>()?,
                bias.as_slice::<f32>()?,
                out,
            );
        }
        Ok(tvec!(output.into_tvalue()))
    }

    /// The laid-out kernel (for tests).
    #[cfg(test)]
    pub(crate) fn weights(&self) -> Vec<f32> {
        let view = self.weights.try_as_plain_ram().expect("plain weights");
        view.as_slice::<f32>().expect("f32 weights").to_vec()
    }
}

/// Replaces every node of a decluttered `model` for which `eligible` gives a shape and whose
/// inputs 1 and 2 (kernel, bias) are constants by the op `make(shape, kernel, bias)` reading input
/// 0 alone; returns how many nodes were replaced.
pub(crate) fn replace_with_direct_ops<S, O: TypedOp>(
    model: &mut TypedModel,
    eligible: impl Fn(&TypedModel, &TypedNode) -> Option<S>,
    make: impl Fn(S, &Tensor, &Tensor) -> TractResult<O>,
) -> TractResult<usize> {
    let reading_input_0 = |model: &TypedModel, node: &TypedNode| {
        eligible(model, node).map(|shape| (shape, tvec![node.inputs[0]]))
    };
    replace_with_ops_reading(model, reading_input_0, make)
}

/// [`replace_with_direct_ops`] where `eligible` also says which outlets the new op reads (a
/// `Concat`'s inputs instead of its output, say).
pub(crate) fn replace_with_ops_reading<S, O: TypedOp>(
    model: &mut TypedModel,
    eligible: impl Fn(&TypedModel, &TypedNode) -> Option<(S, TVec<OutletId>)>,
    make: impl Fn(S, &Tensor, &Tensor) -> TractResult<O>,
) -> TractResult<usize> {
    let mut replaced = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some((shape, inputs)) = eligible(model, node) else {
            continue;
        };
        let konst = |i: usize| constant(model, node.inputs[i]);
        let (Some(kernel), Some(bias)) = (konst(1)?, konst(2)?) else {
            continue;
        };
        let op = make(shape, &kernel, &bias)?;
        let patch = TypedModelPatch::replace_single_op(model, node, &inputs, op)?;
        patch.apply(model)?;
        replaced += 1;
    }
    Ok(replaced)
}

/// The constant value at `outlet`, looking through a `Cast` (before the declutter folds it, the
/// ONNX importer's bias arrives through one; [`ConstantWeights`] casts to f32 itself).
fn constant(model: &TypedModel, outlet: OutletId) -> TractResult<Option<Arc<Tensor>>> {
    let fact = model.outlet_fact(outlet)?;
    if let Some(konst) = &fact.konst {
        return Ok(Some(konst.clone()));
    }
    let node = model.node(outlet.node);
    if node.op_is::<tract_onnx::tract_core::ops::cast::Cast>() && node.inputs.len() == 1 {
        return Ok(model.outlet_fact(node.inputs[0])?.konst.clone());
    }
    Ok(None)
}

/// What every direct op asks of a tract `Conv` node: f32 input `[1, c_in, h, w]` (batch 1, NCHW,
/// concrete), one group, an OIHW kernel of `[oc, c_in, kernel...]` as input 1 and a bias as input
/// 2, no dilation, no quantisation. Returns the op and `[c_in, h, w]`; each op checks its kernel,
/// strides and padding itself.
pub(crate) fn plain_conv<'a>(
    model: &TypedModel,
    node: &'a TypedNode,
) -> Option<(&'a Conv, [usize; 3])> {
    let conv = node.op_as::<Conv>()?;
    let spec = &conv.pool_spec;
    if conv.q_params.is_some()
        || conv.group != 1
        || conv.kernel_fmt != KernelFormat::OIHW
        || spec.data_format != DataFormat::NCHW
        || node.inputs.len() != 3
        || spec.dilations().iter().any(|&d| d != 1)
    {
        return None;
    }
    let [c_in, h, w] = batch_one_f32_map(model, node.inputs[0])?;
    let kernel = model.outlet_fact(node.inputs[1]).ok()?;
    let mut kernel_shape = vec![conv.output_channels(), c_in];
    kernel_shape.extend(spec.kernel_shape.iter().copied());
    let fits = c_in == spec.input_channels && kernel.shape.as_concrete() == Some(&kernel_shape[..]);
    fits.then_some((conv, [c_in, h, w]))
}

/// `[c, h, w]` of the map at `outlet` where it is an f32 `[1, c, h, w]` of concrete shape, the only
/// input the direct ops read.
pub(crate) fn batch_one_f32_map(model: &TypedModel, outlet: OutletId) -> Option<[usize; 3]> {
    let fact = model.outlet_fact(outlet).ok()?;
    if fact.datum_type != f32::datum_type() {
        return None;
    }
    let &[1, c, h, w] = fact.shape.as_concrete()? else {
        return None;
    };
    Some([c, h, w])
}

/// Whether this CPU has AVX2 and FMA, the features the ops' fast loops are compiled for.
pub(crate) fn host_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The largest absolute difference between two outputs of the same length: the ops' tests
/// compare every loop with its definition by it.
#[cfg(test)]
pub(crate) fn max_abs_difference(got: &[f32], want: &[f32]) -> f32 {
    assert_eq!(got.len(), want.len(), "outputs of different lengths");
    got.iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max)
}

/// `n` values in [-1, 1] from a small xorshift generator seeded by `seed`: the ops' tests need
/// varied numbers, not a random crate's stream.
#[cfg(test)]
pub(crate) fn test_values(n: usize, seed: u32) -> Vec<f32> {
    let mut state = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            (state % 2001) as f32 / 1000.0 - 1.0
        })
        .collect()
}
