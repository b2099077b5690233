//! Loading and checking one ONNX model: its contract from `metadata_props`, its graph against the
//! contract, and one optimised tract plan with a concrete input shape.
//!
//! The shape is always made concrete from the contract before optimisation: tract 0.23 plans a
//! symbolic batch dimension several times slower.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;
use tract_onnx::pb;
use tract_onnx::prelude::*;

use crate::contract::{Contract, ContractKind, CONTRACT_KEY, PROVENANCE_KEY};
use crate::error::{Error, Result};

/// What a loaded model is, for logs, `GET /models` and the Python side.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInfo {
    /// The file stem, e.g. `derain` for `models/derain.onnx`.
    pub name: String,
    pub path: PathBuf,
    pub kind: ContractKind,
    pub input_name: String,
    pub input_shape: Vec<usize>,
    pub output_name: String,
    pub output_shape: Vec<usize>,
    pub contract: Contract,
    /// The `derain.provenance` JSON; `null` when the model has none, a string when it is not
    /// JSON (shown as is rather than refusing a model over free-form metadata).
    pub provenance: serde_json::Value,
}

/// Choices in how a model is turned into a plan; the defaults are the fast, tested ones (see
/// `optimize.rs` for what each does and what it was measured to gain). Every combination
/// computes the same outputs; turning one off is for measuring it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadOptions {
    /// Rewrite eligible `ConvTranspose` nodes as one convolution over all output phases.
    pub subpixel_conv_transpose: bool,
    /// The fewest output channels (phases × Cout) a rewritten `ConvTranspose` may have: below it
    /// the node keeps tract's own lowering (see `optimize.rs`).
    pub subpixel_min_phase_channels: usize,
    /// Lower convolutions to im2col and a matrix product, lazily packed for 2×2 kernels too,
    /// rather than tract's direct spatial convolution.
    pub prefer_im2col: bool,
    /// Run the 4×4 stride-2 convolutions that fit them with this crate's direct, register-blocked
    /// loops instead of tract's lowering: the encoder's (`strided_conv.rs`, not im2col and a
    /// matrix product) and the few-channel output layer's transposed one
    /// (`strided_conv_transpose.rs`, not a product and a scatter-add), and every other
    /// convolution with a kernel larger than one pixel with its output channels in the vector
    /// lanes (`lane_conv.rs`: PilotNet's, not im2col and a product), and the 1×1 skip mixes over
    /// wide maps (`pointwise_conv.rs`, not a packed product), each with the ReLU after it in its
    /// loop (`direct_conv::fuse_relus`). On by default; a
    /// deployer (or a benchmark measuring it) turns it off with `DERAIN_NO_DIRECT_CONV=1`.
    pub direct_strided_conv: bool,
    /// Run the running sums along a last axis, the sums and means over interior axes and the
    /// concatenations of short pieces (the guided output's box means, block means and
    /// interleaves) with this crate's row-wise loops (`narrow_axis_ops.rs`) instead of tract's
    /// element-wise ones. On by default; `DERAIN_NO_NARROW_AXIS_OPS=1` turns it off.
    pub narrow_axis_ops: bool,
    /// Compute each box sum and each 2× bilinear upsampling the guided output exports as slices,
    /// concatenations and arithmetic as one op: a pass of window sums (`window_sum.rs`) or of
    /// blends (`bilinear_upsample.rs`). On by default; `DERAIN_NO_EXPORTED_PATTERNS=1` turns it
    /// off.
    pub exported_patterns: bool,
    /// Output channels (or, in the 1×1 loop, pixels) per vector in the direct ops' loops, which
    /// their weights are laid out for: 16, 512-bit AVX-512, on a CPU that has it, else 8, 256-bit
    /// AVX2 ([`crate::VectorWidth::host`]; `DERAIN_DIRECT_AVX512=0` makes it 8). 16 on a CPU
    /// without AVX-512 runs the sixteen-lane loops on two AVX2 registers per vector: slower, and
    /// what the parity tests do to check those loops' layouts on every x86-64 host. Other values
    /// leave the convolutions to tract.
    pub direct_lanes: usize,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            subpixel_conv_transpose: true,
            subpixel_min_phase_channels: crate::optimize::MIN_PHASE_CHANNELS,
            prefer_im2col: true,
            direct_strided_conv: std::env::var_os("DERAIN_NO_DIRECT_CONV").is_none(),
            narrow_axis_ops: std::env::var_os("DERAIN_NO_NARROW_AXIS_OPS").is_none(),
            exported_patterns: std::env::var_os("DERAIN_NO_EXPORTED_PATTERNS").is_none(),
            direct_lanes: crate::VectorWidth::host().lanes(),
        }
    }
}

impl LoadOptions {
    /// tract's own lowering, with none of this crate's choices: the baseline they are measured
    /// against.
    pub fn tract_defaults() -> Self {
        LoadOptions {
            subpixel_conv_transpose: false,
            prefer_im2col: false,
            direct_strided_conv: false,
            narrow_axis_ops: false,
            exported_patterns: false,
            ..LoadOptions::default()
        }
    }
}

/// A checked model and its plan. The plan is immutable and shared; every run spawns its own
/// state, so one `LoadedModel` serves any number of threads.
#[derive(Debug, Clone)]
pub(crate) struct LoadedModel {
    info: ModelInfo,
    plan: Arc<TypedRunnableModel>,
}

impl LoadedModel {
    /// Loads `path` for the role `expected` (a derainer needs a derain model, and so on).
    pub(crate) fn load(path: &Path, expected: ContractKind) -> Result<LoadedModel> {
        Self::load_with(path, expected, &LoadOptions::default())
    }

    pub(crate) fn load_with(
        path: &Path,
        expected: ContractKind,
        options: &LoadOptions,
    ) -> Result<LoadedModel> {
        // Before tract plans anything in this process: which of its matrix kernels run here.
        crate::kernels::apply_kernel_policy();
        let bytes = read_model_file(path)?;
        let framework = tract_onnx::onnx();
        let mut proto = framework
            .proto_model_for_read(&mut bytes.as_slice())
            .map_err(|e| not_onnx(path, format!("not an ONNX protobuf ({e})")))?;
        // Protobuf decoding is lenient (an empty file decodes to an empty message), so insist on
        // the parts a model must have before reading its metadata.
        let Some(graph) = proto.graph.as_ref().filter(|g| !g.node.is_empty()) else {
            return Err(not_onnx(path, "it holds no graph".into()));
        };

        let contract_json =
            metadata(&proto, CONTRACT_KEY).ok_or_else(|| Error::MissingContract {
                path: path.to_path_buf(),
            })?;
        let contract = Contract::from_json(contract_json).map_err(|e| e.with_origin(path))?;
        if contract.kind != expected {
            return Err(Error::WrongModelKind {
                path: path.to_path_buf(),
                expected,
                actual: contract.kind,
            });
        }
        check_graph_against_contract(path, graph, &contract)?;

        let provenance = match metadata(&proto, PROVENANCE_KEY) {
            None => serde_json::Value::Null,
            Some(raw) => serde_json::from_str(raw)
                .unwrap_or_else(|_| serde_json::Value::String(raw.to_string())),
        };

        // tract has a few `unimplemented!`s for exotic tensor types; a hostile file must not take
        // the process down, so a panic while rewriting or planning the graph becomes a refusal.
        let plan = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if options.subpixel_conv_transpose {
                let direct_wide =
                    options.direct_strided_conv && crate::direct_conv::host_has_avx2_fma();
                crate::optimize::rewrite_conv_transposes(
                    &mut proto,
                    options.subpixel_min_phase_channels,
                    direct_wide,
                );
            }
            let model_dir = path.parent().and_then(|p| p.to_str());
            let parsed = framework
                .parse(&proto, model_dir)
                .map_err(|e| not_onnx(path, format!("tract cannot read the graph: {e:#}")))?;
            if !parsed.unresolved_inputs.is_empty() {
                return Err(not_onnx(
                    path,
                    format!("unresolved graph inputs {:?}", parsed.unresolved_inputs),
                ));
            }
            build_plan(path, parsed.model, &contract, options)
        }))
        .unwrap_or_else(|panic| {
            Err(not_onnx(
                path,
                format!("tract failed on the graph: {}", panic_message(&*panic)),
            ))
        })?;

        let info = ModelInfo {
            name: path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            path: path.to_path_buf(),
            kind: contract.kind,
            input_name: contract.input.name.clone(),
            input_shape: contract.input.shape.clone(),
            output_name: contract.output.name.clone(),
            output_shape: contract.output.shape.clone(),
            contract,
            provenance,
        };
        Ok(LoadedModel { info, plan })
    }

    pub(crate) fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub(crate) fn contract(&self) -> &Contract {
        &self.info.contract
    }

    pub(crate) fn plan(&self) -> &Arc<TypedRunnableModel> {
        &self.plan
    }

    /// Runs the network on one input tensor (the contract's shape, flattened).
    pub(crate) fn run(&self, input: &[f32]) -> Result<Vec<f32>> {
        let contract = &self.info.contract;
        if input.len() != contract.input_len() {
            return Err(Error::invalid_input(format!(
                "{} takes {} values (shape {:?}), got {}",
                self.info.name,
                contract.input_len(),
                contract.input.shape,
                input.len()
            )));
        }
        let failed = |e: TractError| Error::Inference {
            model: self.info.name.clone(),
            reason: format!("{e:#}"),
        };
        let tensor = Tensor::from_shape(&contract.input.shape, input).map_err(failed)?;
        // tract panics where an allocation's layout is impossible or an op meets a case it does
        // not implement; one frame's failure must not unwind through the caller's thread.
        let outputs = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.plan.run(tvec!(tensor.into_tvalue()))
        }))
        .map_err(|panic| Error::Inference {
            model: self.info.name.clone(),
            reason: format!("tract failed on this input: {}", panic_message(&*panic)),
        })?
        .map_err(failed)?;
        let output = outputs.first().ok_or_else(|| Error::Inference {
            model: self.info.name.clone(),
            reason: "the network returned no output".into(),
        })?;
        let values = output
            .try_as_plain_ram()
            .and_then(|view| view.as_slice::<f32>().map(|s| s.to_vec()))
            .map_err(failed)?;
        if values.len() != contract.output_len() {
            return Err(Error::Inference {
                model: self.info.name.clone(),
                reason: format!(
                    "the network returned {} values, the contract promises shape {:?}",
                    values.len(),
                    contract.output.shape
                ),
            });
        }
        Ok(values)
    }
}

fn read_model_file(path: &Path) -> Result<Vec<u8>> {
    // A FIFO or a device would block or never end; only a regular file (or a link to one) is a
    // model file.
    if std::fs::metadata(path).is_ok_and(|meta| !meta.is_file()) {
        return Err(Error::ModelUnreadable {
            path: path.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "not a regular file (a folder, pipe or device)",
            ),
        });
    }
    std::fs::read(path).map_err(|source| match source.kind() {
        std::io::ErrorKind::NotFound => Error::ModelNotFound {
            path: path.to_path_buf(),
        },
        _ => Error::ModelUnreadable {
            path: path.to_path_buf(),
            source,
        },
    })
}

/// The text a panic carried, for an error that replaces it.
fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<String>()
        .cloned()
        .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "unknown panic".into())
}

fn not_onnx(path: &Path, reason: String) -> Error {
    Error::NotOnnx {
        path: path.to_path_buf(),
        reason,
    }
}

fn mismatch(path: &Path, reason: String) -> Error {
    Error::ContractMismatch {
        path: path.to_path_buf(),
        reason,
    }
}

fn metadata<'a>(proto: &'a pb::ModelProto, key: &str) -> Option<&'a str> {
    proto
        .metadata_props
        .iter()
        .find(|entry| entry.key == key)
        .map(|entry| entry.value.as_str())
}

/// ONNX's code for float32 in `TensorProto.DataType`.
const ONNX_FLOAT: i32 = 1;

/// Compares the graph's declared input and output with the contract, so a model exported with
/// one contract and a different graph is refused with the difference spelled out. Symbolic
/// dimensions (a dynamic batch) are accepted: the contract's concrete shape replaces them.
fn check_graph_against_contract(
    path: &Path,
    graph: &pb::GraphProto,
    contract: &Contract,
) -> Result<()> {
    let initializers: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !initializers.contains(i.name.as_str()))
        .collect();
    let [input] = inputs.as_slice() else {
        return Err(mismatch(
            path,
            format!(
                "the contract describes one input, the graph has {} ({:?})",
                inputs.len(),
                inputs.iter().map(|i| i.name.as_str()).collect::<Vec<_>>()
            ),
        ));
    };
    check_value(
        path,
        "input",
        input,
        &contract.input.name,
        &contract.input.shape,
    )?;

    let Some(output) = graph.output.iter().find(|o| o.name == contract.output.name) else {
        return Err(mismatch(
            path,
            format!(
                "the contract's output {:?} is not among the graph's outputs {:?}",
                contract.output.name,
                graph
                    .output
                    .iter()
                    .map(|o| o.name.as_str())
                    .collect::<Vec<_>>()
            ),
        ));
    };
    check_value(
        path,
        "output",
        output,
        &contract.output.name,
        &contract.output.shape,
    )
}

fn check_value(
    path: &Path,
    role: &str,
    value: &pb::ValueInfoProto,
    name: &str,
    shape: &[usize],
) -> Result<()> {
    if value.name != name {
        return Err(mismatch(
            path,
            format!(
                "the graph's {role} is named {:?}, the contract says {name:?}",
                value.name
            ),
        ));
    }
    let Some(pb::type_proto::Value::TensorType(tensor)) =
        value.r#type.as_ref().and_then(|t| t.value.as_ref())
    else {
        // No declared type: tract's shape inference will check it after the input is fixed.
        return Ok(());
    };
    if tensor.elem_type != ONNX_FLOAT {
        return Err(mismatch(
            path,
            format!(
                "the graph's {role} {name:?} has ONNX element type {}, the contract needs float32 (1)",
                tensor.elem_type
            ),
        ));
    }
    let Some(declared) = tensor.shape.as_ref() else {
        return Ok(());
    };
    use pb::tensor_shape_proto::dimension::Value as Dim;
    let declared_text: Vec<String> = declared
        .dim
        .iter()
        .map(|d| match &d.value {
            Some(Dim::DimValue(v)) => v.to_string(),
            Some(Dim::DimParam(p)) => p.clone(),
            None => "?".into(),
        })
        .collect();
    let agrees = declared.dim.len() == shape.len()
        && declared
            .dim
            .iter()
            .zip(shape)
            .all(|(d, &want)| match &d.value {
                Some(Dim::DimValue(v)) => *v == want as i64,
                _ => true,
            });
    if !agrees {
        return Err(mismatch(
            path,
            format!(
                "the graph's {role} {name:?} has shape [{}], the contract says {shape:?}",
                declared_text.join(", ")
            ),
        ));
    }
    Ok(())
}

/// Refuses a typed graph (its input fixed to the contract's shape) in which some tensor holds
/// more than [`crate::contract::MAX_TENSOR_VALUES`] values, each allocated on every frame, or
/// whose size is still unknown: with the input fixed, only a shape computed from the data (a
/// `NonZero`, a `Range` or `Tile` fed from values) stays symbolic, and it could be any size
/// when the first frame arrives, past what a failed allocation's abort would let us refuse.
fn check_tensor_sizes(path: &Path, typed: &TypedModel) -> Result<()> {
    for node in typed.nodes() {
        for output in &node.outputs {
            let shape = output.fact.shape.as_concrete();
            if shape.is_some_and(crate::contract::fits_in_a_tensor) {
                continue;
            }
            let reason = match shape {
                Some(shape) => format!(
                    "node `{}` makes a tensor of shape {shape:?}: {}",
                    node.name,
                    crate::contract::TENSOR_LIMIT_TEXT
                ),
                None => format!(
                    "node `{}` makes a tensor whose shape {:?} depends on the frame's values, so \
                     its size is unknown until it runs",
                    node.name, output.fact.shape
                ),
            };
            return Err(mismatch(path, reason));
        }
    }
    Ok(())
}

/// Fixes the input to the contract's concrete shape, checks the inferred output shape and the
/// size of every tensor, and optimises.
fn build_plan(
    path: &Path,
    model: InferenceModel,
    contract: &Contract,
    options: &LoadOptions,
) -> Result<Arc<TypedRunnableModel>> {
    let tract_failed = |stage: &str, e: TractError| not_onnx(path, format!("{stage}: {e:#}"));
    let mut model = model
        .with_input_fact(0, f32::fact(contract.input.shape.clone()).into())
        .map_err(|e| tract_failed("cannot fix the input shape", e))?;
    model
        .select_outputs_by_name([contract.output.name.as_str()])
        .map_err(|e| tract_failed("cannot select the contract's output", e))?;
    let typed = model
        .into_typed()
        .map_err(|e| tract_failed("shape inference failed", e))?;
    check_tensor_sizes(path, &typed)?;
    let fact = typed
        .output_fact(0)
        .map_err(|e| tract_failed("no output", e))?;
    let inferred: Option<Vec<usize>> = fact.shape.as_concrete().map(|s| s.to_vec());
    if inferred.as_deref() != Some(contract.output.shape.as_slice())
        || fact.datum_type != f32::datum_type()
    {
        return Err(mismatch(
            path,
            format!(
                "for the input shape {:?} the graph computes a {:?} output of shape {:?}, the \
                 contract says float32 {:?}",
                contract.input.shape, fact.datum_type, fact.shape, contract.output.shape
            ),
        ));
    }
    crate::optimize::optimize(typed, options).map_err(|e| tract_failed("optimisation failed", e))
}
