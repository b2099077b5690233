//! Every refusal the engine promises, each with the error kind callers classify by and a message
//! naming the file or image and the problem.

mod common;

use common::{
    contract_of, fixture, floats, graph_model, ints, load_proto, node, temp_path, with_contract,
    write_proto,
};
use derain_core::image::{DynamicImage, RgbImage};
use derain_core::{decode_image, Contract, Derainer, Error, ErrorKind, Limits, Pipeline, Steerer};
use tract_onnx::pb;

fn derainer_error(path: &std::path::Path) -> Error {
    Derainer::load(path, Limits::default()).expect_err("the model must be refused")
}

#[test]
fn a_missing_model_file() {
    let err = derainer_error(std::path::Path::new("/no/such/derain.onnx"));
    assert_eq!(err.kind(), ErrorKind::ModelNotFound);
    assert!(err.to_string().contains("/no/such/derain.onnx"), "{err}");
}

#[test]
fn a_directory_instead_of_a_file() {
    let dir = temp_path("dir");
    std::fs::create_dir_all(&dir).unwrap();
    assert_eq!(derainer_error(&dir).kind(), ErrorKind::ModelUnreadable);
}

#[test]
fn files_that_are_not_onnx() {
    for (name, bytes) in [
        ("empty.onnx", Vec::new()),
        ("text.onnx", b"this is not a model\n".to_vec()),
        (
            "noise.onnx",
            (0..4096u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect(),
        ),
    ] {
        let path = temp_path(name);
        std::fs::write(&path, bytes).unwrap();
        let err = derainer_error(&path);
        assert_eq!(err.kind(), ErrorKind::NotOnnx, "{name}: {err}");
        assert!(err.to_string().contains(name), "{err}");
    }
    // A truncated real model.
    let bytes = std::fs::read(fixture("derain_net.onnx")).unwrap();
    let path = temp_path("truncated.onnx");
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    assert_eq!(derainer_error(&path).kind(), ErrorKind::NotOnnx);
}

#[test]
fn a_model_without_a_contract() {
    let err = derainer_error(&with_contract("derain_net.onnx", None));
    assert_eq!(err.kind(), ErrorKind::MissingContract);
    assert!(err.to_string().contains("derain.contract"), "{err}");
}

#[test]
fn malformed_contracts() {
    let good = contract_of("derain_net.onnx");
    for (bad, says) in [
        ("{\"version\": 1,".to_string(), "not valid JSON"),
        (
            good.replace("\"version\": 1", "\"version\": 3"),
            "unknown version 3",
        ),
        (
            good.replace("\"kind\": \"derain\"", "\"kind\": \"detect\""),
            "unknown kind",
        ),
        (good.replace("\"to_u8\"", "\"to_u9\""), "to_u9"),
    ] {
        assert_ne!(bad, good, "the edit for {says:?} did not apply");
        let err = derainer_error(&with_contract("derain_net.onnx", Some(&bad)));
        assert_eq!(err.kind(), ErrorKind::MalformedContract, "{err}");
        let message = err.to_string();
        assert!(
            message.contains(says) && message.contains("derain_net.onnx"),
            "{message}"
        );
    }
}

#[test]
fn a_contract_that_disagrees_with_the_graph() {
    // A valid contract for 128x128 frames on a graph built for 256x256.
    let mut small = Contract::default_derain();
    small.frame.size = 128;
    small.input.shape = vec![1, 3, 128, 128];
    small.output.shape = vec![1, 3, 128, 128];
    let err = derainer_error(&with_contract("derain_net.onnx", Some(&small.to_json())));
    assert_eq!(err.kind(), ErrorKind::ContractMismatch);
    assert!(err.to_string().contains("shape"), "{err}");

    let mut renamed = Contract::default_derain();
    renamed.input.name = "image".into();
    let err = derainer_error(&with_contract("derain_net.onnx", Some(&renamed.to_json())));
    assert_eq!(err.kind(), ErrorKind::ContractMismatch);
    assert!(err.to_string().contains("\"rainy\""), "{err}");

    let mut wrong_output = Contract::default_derain();
    wrong_output.output.name = "clean".into();
    let err = derainer_error(&with_contract(
        "derain_net.onnx",
        Some(&wrong_output.to_json()),
    ));
    assert_eq!(err.kind(), ErrorKind::ContractMismatch);

    // A graph declaring a symbolic input size and no output type passes the declared-shape check;
    // tract's own shape inference still catches a contract promising the wrong output shape.
    let mut proto = load_proto("prenet.onnx");
    let graph = proto.graph.as_mut().unwrap();
    use tract_onnx::pb::tensor_shape_proto::dimension::Value as Dim;
    for value in graph.input.iter_mut() {
        if let Some(tract_onnx::pb::type_proto::Value::TensorType(t)) =
            value.r#type.as_mut().and_then(|t| t.value.as_mut())
        {
            for (dim, name) in t
                .shape
                .as_mut()
                .unwrap()
                .dim
                .iter_mut()
                .zip(["n", "c", "h", "w"])
            {
                dim.value = Some(Dim::DimParam(name.into()));
            }
        }
    }
    for value in graph.output.iter_mut() {
        value.r#type = None;
    }
    let mut lying = Contract::from_json(&contract_of("prenet.onnx")).unwrap();
    lying.output.shape = vec![1, 3, 32, 32];
    proto.metadata_props.retain(|e| e.key != "derain.contract");
    proto
        .metadata_props
        .push(tract_onnx::pb::StringStringEntryProto {
            key: "derain.contract".into(),
            value: lying.to_json(),
        });
    let err = derainer_error(&write_proto(&proto, "untyped.onnx"));
    assert_eq!(err.kind(), ErrorKind::ContractMismatch, "{err}");
}

/// A transposed convolution whose weight claims negative dims: the loader's own rewrite of such
/// nodes read past the weights (and panicked, outside the guard around tract) before.
#[test]
fn a_transposed_convolution_whose_weight_dims_are_negative() {
    let contract = Contract::default_derain();
    let path = graph_model(
        "negative_dims.onnx",
        vec![node(
            "ConvTranspose",
            &["rainy", "w"],
            "derained",
            vec![ints("strides", &[2, 2]), ints("pads", &[1, 1, 1, 1])],
        )],
        vec![floats("w", &[-1, -1, 4, 4], &[1.0; 16])],
        &contract,
    );
    let err = derainer_error(&path);
    assert!(
        matches!(err.kind(), ErrorKind::NotOnnx | ErrorKind::ContractMismatch),
        "{err}"
    );
    let message = err.to_string();
    assert!(message.contains("negative_dims.onnx"), "{message}");
    // refused by the dims check and tract, not by the panic guard catching an out-of-bounds read
    assert!(!message.contains("tract failed on the graph"), "{message}");
}

/// A graph that, for the contract's small input, makes a tensor of 805 M values inside (a 64x
/// upscale and back): every frame would allocate 3.2 GB of it, so the load refuses it.
#[test]
fn a_graph_with_a_tensor_too_large_to_allocate_per_frame() {
    let contract = Contract::default_derain();
    let path = graph_model(
        "balloon.onnx",
        vec![
            node("Resize", &["rainy", "", "up"], "big", vec![]),
            node("Resize", &["big", "", "down"], "derained", vec![]),
        ],
        vec![
            floats("up", &[4], &[1.0, 1.0, 64.0, 64.0]),
            floats("down", &[4], &[1.0, 1.0, 1.0 / 64.0, 1.0 / 64.0]),
        ],
        &contract,
    );
    let err = derainer_error(&path);
    assert_eq!(err.kind(), ErrorKind::ContractMismatch, "{err}");
    let message = err.to_string();
    assert!(
        message.contains("balloon.onnx") && message.contains("[1, 3, 16384, 16384]"),
        "{message}"
    );
}

/// A tensor whose size only the frame's values decide (the positions of its non-zero values):
/// it could be any size when the first frame arrives, so the load refuses it.
#[test]
fn a_graph_with_a_tensor_whose_size_depends_on_the_frame() {
    let contract = Contract::default_derain();
    let int = |name: &str, value: i64| pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: value,
        ..Default::default()
    };
    let path = graph_model(
        "data_dependent.onnx",
        vec![
            node("NonZero", &["rainy"], "positions", vec![]),
            node("Size", &["positions"], "count", vec![]),
            node("Cast", &["count"], "count_f", vec![int("to", 1)]),
            node("Mul", &["count_f", "zero"], "nothing", vec![]),
            node("Add", &["rainy", "nothing"], "derained", vec![]),
        ],
        vec![floats("zero", &[], &[0.0])],
        &contract,
    );
    let err = derainer_error(&path);
    assert_eq!(err.kind(), ErrorKind::ContractMismatch, "{err}");
    assert!(
        err.to_string().contains("depends on the frame's values"),
        "{err}"
    );
}

/// A named pipe where the model should be: reading it would wait for a writer forever.
#[cfg(unix)]
#[test]
fn a_pipe_instead_of_a_model_file() {
    let path = temp_path("pipe.onnx");
    let made = std::process::Command::new("mkfifo").arg(&path).status();
    assert!(made.is_ok_and(|s| s.success()), "mkfifo");
    let (sender, receiver) = std::sync::mpsc::channel();
    let loading = path.clone();
    std::thread::spawn(move || sender.send(derainer_error(&loading).kind()));
    let kind = receiver
        .recv_timeout(std::time::Duration::from_secs(60))
        .expect("the load returned instead of waiting for a writer");
    assert_eq!(kind, ErrorKind::ModelUnreadable);
}

#[test]
fn a_model_of_the_wrong_kind_for_the_role() {
    let err = derainer_error(&fixture("pilotnet.onnx"));
    assert_eq!(err.kind(), ErrorKind::WrongModelKind);
    assert!(
        err.to_string()
            .contains("is a steering model, but a derain model"),
        "{err}"
    );
    let err = Steerer::load(fixture("derain_net.onnx"), Limits::default()).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::WrongModelKind);
}

#[test]
fn a_pipeline_whose_frames_do_not_fit_together() {
    // PReNet's fixture works on 64x64 frames; PilotNet reads 256x256 ones.
    let err = Pipeline::new(
        Derainer::load(fixture("prenet.onnx"), Limits::default()).unwrap(),
        Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap(),
    )
    .unwrap_err();
    assert_eq!(err.kind(), ErrorKind::ContractMismatch);
}

#[test]
fn images_too_small_too_large_corrupt_or_unsupported() {
    let limits = Limits {
        max_pixels: 300 * 300,
        ..Limits::default()
    };
    let derainer = Derainer::load(fixture("derain_net.onnx"), limits).unwrap();

    let small = DynamicImage::ImageRgb8(RgbImage::new(280, 200));
    let err = derainer.derain(&small).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::ImageTooSmall);
    assert!(err.to_string().contains("280x200"), "{err}");

    let large = DynamicImage::ImageRgb8(RgbImage::new(301, 300));
    assert_eq!(
        derainer.derain(&large).unwrap_err().kind(),
        ErrorKind::ImageTooLarge
    );

    let mut png = Vec::new();
    RgbImage::new(301, 300)
        .write_to(
            &mut std::io::Cursor::new(&mut png),
            derain_core::image::ImageFormat::Png,
        )
        .unwrap();
    assert_eq!(
        decode_image(&png, &limits).unwrap_err().kind(),
        ErrorKind::ImageTooLarge
    );
    let tight_bytes = Limits {
        max_bytes: png.len() - 1,
        ..Limits::default()
    };
    assert_eq!(
        decode_image(&png, &tight_bytes).unwrap_err().kind(),
        ErrorKind::EncodedTooLarge
    );
    assert_eq!(
        decode_image(&png[..png.len() - 20], &Limits::default())
            .unwrap_err()
            .kind(),
        ErrorKind::CorruptImage
    );
    assert_eq!(
        decode_image(b"BM\x00\x00not a bitmap", &Limits::default())
            .unwrap_err()
            .kind(),
        ErrorKind::UnsupportedFormat
    );
    assert_eq!(
        decode_image(b"<svg></svg>", &Limits::default())
            .unwrap_err()
            .kind(),
        ErrorKind::UnsupportedFormat
    );
}

#[test]
fn raw_tensors_of_the_wrong_length() {
    let steerer = Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap();
    let err = steerer.run_tensor(&[0.0; 10]).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::InvalidInput);
    assert!(err.to_string().contains("39600"), "{err}");
    let err = steerer.steer_frame(&RgbImage::new(200, 66)).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::InvalidInput);
}
