//! Shared helpers for the integration tests: the committed fixtures and model files rewritten on
//! the fly (a contract removed or altered) to exercise every refusal.
#![allow(dead_code)] // each test binary uses a different subset

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use prost::Message;
use serde::Deserialize;
use tract_onnx::pb;

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

#[derive(Debug, Deserialize)]
pub struct Manifest {
    pub tolerance: f32,
    pub fixtures: Vec<Fixture>,
}

#[derive(Debug, Deserialize)]
pub struct Fixture {
    pub name: String,
    pub kind: String,
    pub model: String,
    pub input_shape: Vec<usize>,
    pub output_shape: Vec<usize>,
    /// An 8-bit frame whose contract tensor is the input (derain models).
    pub frame: Option<String>,
    /// A raw float32 input (steering models).
    pub input: Option<String>,
    /// Frames whose contract tensors, channel-stacked oldest first, are the input (temporal
    /// derain models).
    #[serde(default)]
    pub window: Option<Vec<String>>,
    pub outputs: Outputs,
}

#[derive(Debug, Deserialize)]
pub struct Outputs {
    pub torch: String,
    pub onnxruntime: String,
}

pub fn manifest() -> Manifest {
    let text = std::fs::read_to_string(fixture("manifest.json")).expect("fixture manifest");
    serde_json::from_str(&text).expect("valid manifest")
}

pub fn read_f32(name: &str) -> Vec<f32> {
    let bytes = std::fs::read(fixture(name)).expect("fixture tensor");
    assert_eq!(bytes.len() % 4, 0, "{name} is not float32");
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A fresh file path under cargo's per-target temporary directory.
pub fn temp_path(name: &str) -> PathBuf {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "derain-core-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir.join(name)
}

pub fn load_proto(model: &str) -> pb::ModelProto {
    let bytes = std::fs::read(fixture(model)).expect("fixture model");
    pb::ModelProto::decode(bytes.as_slice()).expect("fixture is ONNX")
}

pub fn write_proto(proto: &pb::ModelProto, name: &str) -> PathBuf {
    let path = temp_path(name);
    std::fs::write(&path, proto.encode_to_vec()).expect("write model");
    path
}

/// A copy of a fixture model whose `derain.contract` is replaced (`Some`) or removed (`None`).
pub fn with_contract(model: &str, contract: Option<&str>) -> PathBuf {
    let mut proto = load_proto(model);
    proto.metadata_props.retain(|e| e.key != "derain.contract");
    if let Some(json) = contract {
        proto.metadata_props.push(pb::StringStringEntryProto {
            key: "derain.contract".into(),
            value: json.into(),
        });
    }
    write_proto(&proto, model)
}

pub fn contract_of(model: &str) -> String {
    load_proto(model)
        .metadata_props
        .iter()
        .find(|e| e.key == "derain.contract")
        .map(|e| e.value.clone())
        .expect("fixture has a contract")
}

/// A model file of `nodes` from the contract's input (declared with its shape) to its output
/// (undeclared: shape inference fills it in), for refusals no exported model shows.
pub fn graph_model(
    name: &str,
    nodes: Vec<pb::NodeProto>,
    initializer: Vec<pb::TensorProto>,
    contract: &derain_core::Contract,
) -> PathBuf {
    use pb::tensor_shape_proto::{dimension::Value as Dim, Dimension};
    let dims = contract.input.shape.iter().map(|&d| Dimension {
        value: Some(Dim::DimValue(d as i64)),
        ..Default::default()
    });
    let input = pb::ValueInfoProto {
        name: contract.input.name.clone(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: 1,
                shape: Some(pb::TensorShapeProto {
                    dim: dims.collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    };
    let output = pb::ValueInfoProto {
        name: contract.output.name.clone(),
        ..Default::default()
    };
    let graph = pb::GraphProto {
        name: name.into(),
        node: nodes,
        initializer,
        input: vec![input],
        output: vec![output],
        ..Default::default()
    };
    let proto = pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 13,
        }],
        graph: Some(graph),
        metadata_props: vec![pb::StringStringEntryProto {
            key: "derain.contract".into(),
            value: contract.to_json(),
        }],
        ..Default::default()
    };
    write_proto(&proto, name)
}

/// A graph node of the default ONNX domain.
pub fn node(
    op_type: &str,
    inputs: &[&str],
    output: &str,
    attribute: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op_type.into(),
        name: format!("{op_type} to {output}"),
        input: inputs.iter().map(|&i| i.into()).collect(),
        output: vec![output.into()],
        attribute,
        ..Default::default()
    }
}

/// An integer-list attribute (`strides`, `pads`, ...).
pub fn ints(name: &str, values: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: values.to_vec(),
        ..Default::default()
    }
}

/// A float32 initializer with the given (possibly nonsensical) dims.
pub fn floats(name: &str, dims: &[i64], values: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        data_type: 1,
        dims: dims.to_vec(),
        float_data: values.to_vec(),
        ..Default::default()
    }
}
