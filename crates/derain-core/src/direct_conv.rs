//! What the crate's direct convolution ops (`strided_conv.rs`, `strided_conv_transpose.rs`,
//! `lane_conv.rs`, `pointwise_conv.rs`) share: the tract op itself ([`DirectOp`], one definition
//! of the name, description, evaluation and output fact, generic over the shape whose
//! [`DirectLoop`] each op's file implements), their constant weights, laid out once when the plan
//! is made, the activation their loops apply as they write (the `Relu` after them, fused by
//! [`fuse_relus`]), and the CPU check for their AVX2 + FMA paths.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::math::Max;
use tract_onnx::tract_core::ops::nn::DataFormat;

/// What a direct op does to each value as it writes it out: nothing, or the `Relu` that followed
/// it in the graph. Fused, the map is not read and written a second time by a node of its own
/// (PilotNet's five ReLUs were 2-3% of its time on the 2-core Zen 4).
#[derive(Debug, Clone, Copy, Default, Hash, PartialEq, Eq)]
pub enum Activation {
    #[default]
    Identity,
    Relu,
}

impl Activation {
    /// The lowest value written: 0 for the ReLU, −∞ otherwise (every value passes, NaN too).
    pub(crate) fn floor(self) -> f32 {
        match self {
            Activation::Identity => f32::NEG_INFINITY,
            Activation::Relu => 0.0,
        }
    }

    /// `x` raised to [`Self::floor`], NaN kept, as `max(floor, x)` does in the vector loops
    /// (`_mm256_max_ps` returns its second operand where either is NaN).
    #[inline(always)]
    pub(crate) fn apply(self, x: f32) -> f32 {
        let floor = self.floor();
        if x < floor {
            floor
        } else {
            x
        }
    }
}

/// A direct op's kernel in the layout its loop reads, and one bias per output channel (zero-extended
/// to whole vectors where a loop reads them so).
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub(crate) struct ConstantWeights {
    weights: Arc<Tensor>,
    bias: Arc<Tensor>,
    activation: Activation,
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
            activation: Activation::Identity,
        })
    }

    /// The same weights with the bias zero-extended to `len` values (a loop that reads whole
    /// vectors of output channels), done here at plan time rather than on every run.
    pub(crate) fn with_bias_padded_to(self, len: usize) -> TractResult<Self> {
        let bias = self.bias.try_as_plain_ram()?;
        let mut padded = bias.as_slice::<f32>()?.to_vec();
        ensure!(
            padded.len() <= len,
            "bias has {} values, more than {len}",
            padded.len()
        );
        padded.resize(len, 0.0);
        Ok(ConstantWeights {
            bias: Arc::new(Tensor::from_shape(&[len], &padded)?),
            ..self
        })
    }

    /// What the op's loop applies as it writes each value.
    pub(crate) fn activation(&self) -> Activation {
        self.activation
    }

    /// The same weights, written out through `activation`.
    pub(crate) fn with_activation(&self, activation: Activation) -> Self {
        ConstantWeights {
            activation,
            ..self.clone()
        }
    }

    /// Evaluates a direct op: its inputs (checked to hold `input_lens[i]` values each) and these
    /// weights through `run(inputs, weights, bias, output)` into a zeroed `output_shape` tensor.
    fn eval(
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
    crate::optimize::replace_nodes(model, |model, node| {
        let Some((shape, inputs)) = eligible(model, node) else {
            return Ok(None);
        };
        let konst = |i: usize| constant(model, node.inputs[i]);
        let (Some(kernel), Some(bias)) = (konst(1)?, konst(2)?) else {
            return Ok(None);
        };
        Ok(Some((inputs, make(shape, &kernel, &bias)?)))
    })
}

/// What one direct op's file defines: the shape of the convolutions it takes and its loop.
/// [`DirectOp`] is the tract op around it.
pub(crate) trait DirectLoop:
    std::fmt::Debug + Clone + std::hash::Hash + PartialEq + Eq + Send + Sync + 'static
{
    /// The op's name in plans and node profiles.
    const NAME: &'static str;
    /// The shape in words, for the plan's `info`.
    fn describe(&self) -> String;
    /// How many f32 values each input holds.
    fn input_lens(&self) -> TVec<usize>;
    /// The output, `[1, oc, h, w]`.
    fn output_shape(&self) -> [usize; 4];
    /// Whether the loop can write its values through `activation`.
    fn writes_through(&self, _activation: Activation) -> bool {
        true
    }
    /// The loop: the inputs, the weights as the op's layout wrote them, the bias, into `out`
    /// (zeroed, `output_shape`), each value written through `act`.
    fn run(&self, xs: &[&[f32]], weights: &[f32], bias: &[f32], act: Activation, out: &mut [f32]);
}

/// A direct convolution as a tract op: the shape `S` (and so its loop) with its constant weights.
/// Each op's file names its own (`LaneConv = DirectOp<LaneConvShape>`, ...) and its constructor.
#[derive(Debug, Clone, Hash, PartialEq, Eq)]
pub struct DirectOp<S> {
    pub shape: S,
    pub(crate) constants: ConstantWeights,
}

impl<S: DirectLoop> DirectOp<S> {
    /// What the loop applies as it writes each value.
    pub(crate) fn activation(&self) -> Activation {
        self.constants.activation()
    }

    /// This op writing through `activation`, or None where its loop cannot.
    pub(crate) fn with_activation(&self, activation: Activation) -> Option<Self> {
        self.shape.writes_through(activation).then(|| DirectOp {
            shape: self.shape.clone(),
            constants: self.constants.with_activation(activation),
        })
    }
}

impl<S: DirectLoop> Op for DirectOp<S> {
    fn name(&self) -> StaticName {
        S::NAME.into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![self.shape.describe()])
    }

    tract_onnx::tract_core::op_as_typed_op!();
}

impl<S: DirectLoop> EvalOp for DirectOp<S> {
    tract_onnx::tract_core::op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let act = self.activation();
        self.constants.eval(
            inputs,
            &self.shape.input_lens(),
            &self.shape.output_shape(),
            |xs, weights, bias, out| self.shape.run(xs, weights, bias, act, out),
        )
    }
}

impl<S: DirectLoop> TypedOp for DirectOp<S> {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.shape.output_shape())))
    }

    tract_onnx::tract_core::as_op!();
}

/// Fuses every ReLU that alone reads the output of a `DirectOp<S>` node of a decluttered `model`
/// into that node; returns how many. A ReLU is what tract's ONNX importer makes of `Relu`: `Max` with a
/// constant zero of the input's rank (its declutter keeps it as a `TypedBinOp`).
pub(crate) fn fuse_relus<S: DirectLoop>(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    // read once: a fusion moves only a ReLU's outlet among the outputs (to its fused node), and
    // neither is a candidate afterwards (a ReLU is no direct op; the fused node has an activation)
    let outputs = model.output_outlets()?.to_vec();
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(op) = node.op_as::<DirectOp<S>>() else {
            continue;
        };
        let outlet = OutletId::new(id, 0);
        let successors = &node.outputs[0].successors;
        if op.activation() != Activation::Identity
            || outputs.contains(&outlet)
            || successors.len() != 1
            || !is_relu_of(model, model.node(successors[0].node), outlet)?
        {
            continue;
        }
        let Some(fused_op) = op.with_activation(Activation::Relu) else {
            continue;
        };
        let relu = OutletId::new(successors[0].node, 0);
        let mut patch = TypedModelPatch::default();
        let inputs = patch.taps(model, &node.inputs)?;
        let wire = patch.wire_node(format!("{}.relu", node.name), fused_op, &inputs)?;
        patch.shunt_outside(model, relu, wire[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// Whether `node` is `max(x, 0)` of the map at `x`, with an output of the same shape.
fn is_relu_of(model: &TypedModel, node: &TypedNode, x: OutletId) -> TractResult<bool> {
    let Some(bin) = node.op_as::<TypedBinOp>() else {
        return Ok(false);
    };
    if !bin.0.is::<Max>() || node.inputs.len() != 2 {
        return Ok(false);
    }
    let other = match node.inputs.iter().position(|&i| i == x) {
        Some(0) => node.inputs[1],
        Some(1) => node.inputs[0],
        _ => return Ok(false),
    };
    let Some(zero) = constant(model, other)? else {
        return Ok(false);
    };
    let zero = zero.cast_to::<f32>()?;
    let zero = zero.try_as_plain_ram()?;
    let all_zero = zero.as_slice::<f32>()? == [0.0];
    let same_shape =
        model.outlet_fact(OutletId::new(node.id, 0))?.shape == model.outlet_fact(x)?.shape;
    Ok(all_zero && same_shape)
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
