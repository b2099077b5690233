//! The engine computes what PyTorch and onnxruntime compute, on the real architectures (tiny
//! random-initialised fixtures made by tests/fixtures/make_fixtures.py).

mod common;

use common::{fixture, manifest, max_abs_diff, read_f32, Fixture};
use derain_core::{decode_image, Derainer, Limits, LoadOptions, Steerer};

fn prepared(file: &str, contract: &derain_core::Contract) -> derain_core::image::RgbImage {
    let bytes = std::fs::read(fixture(file)).unwrap();
    let image = decode_image(&bytes, &Limits::default()).unwrap();
    contract.prepare_frame(&image).unwrap()
}

fn network_input(entry: &Fixture, contract: &derain_core::Contract) -> Vec<f32> {
    if let Some(window) = &entry.window {
        let frames: Vec<_> = window.iter().map(|f| prepared(f, contract)).collect();
        return contract
            .window_tensor(&frames.iter().collect::<Vec<_>>())
            .unwrap();
    }
    match (&entry.frame, &entry.input) {
        (Some(frame), _) => {
            let bytes = std::fs::read(fixture(frame)).unwrap();
            let image = decode_image(&bytes, &Limits::default()).unwrap();
            let frame = contract.prepare_frame(&image).unwrap();
            contract.frame_tensor(&frame).unwrap()
        }
        (None, Some(input)) => read_f32(input),
        (None, None) => panic!("{} has no input", entry.name),
    }
}

fn check(entry: &Fixture, tolerance: f32, options: &LoadOptions) {
    let path = fixture(&entry.model);
    let (contract, output) = match entry.kind.as_str() {
        "derain" => {
            let derainer = Derainer::load_with(&path, Limits::default(), options).unwrap();
            let input = network_input(entry, derainer.contract());
            (
                derainer.contract().clone(),
                derainer.run_tensor(&input).unwrap(),
            )
        }
        "steering" => {
            let steerer = Steerer::load_with(&path, Limits::default(), options).unwrap();
            let input = network_input(entry, steerer.contract());
            (
                steerer.contract().clone(),
                steerer.run_tensor(&input).unwrap(),
            )
        }
        other => panic!("unknown fixture kind {other}"),
    };
    assert_eq!(contract.input.shape, entry.input_shape);
    assert_eq!(contract.output.shape, entry.output_shape);
    for (reference, file) in [
        ("torch", &entry.outputs.torch),
        ("onnxruntime", &entry.outputs.onnxruntime),
    ] {
        let expected = read_f32(file);
        let diff = max_abs_diff(&output, &expected);
        assert!(
            diff <= tolerance,
            "{}: tract ({options:?}) differs from {reference} by {diff:e} (tolerance {tolerance:e})",
            entry.name
        );
    }
}

#[test]
fn every_fixture_matches_torch_and_onnxruntime() {
    let manifest = manifest();
    let names: Vec<&str> = manifest.fixtures.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "derain_net",
            "prenet",
            "pilotnet",
            "derain_residual",
            "derain_temporal",
            "derain_temporal_gates",
            "derain_guided",
            "derain_guided_fast"
        ]
    );
    for entry in &manifest.fixtures {
        check(entry, manifest.tolerance, &LoadOptions::default());
    }
}

/// Every lowering choice, alone, together (the default, above) or none (tract's own), still
/// computes what PyTorch and onnxruntime compute.
#[test]
fn every_lowering_matches_torch_and_onnxruntime() {
    let manifest = manifest();
    for options in [
        LoadOptions::tract_defaults(),
        LoadOptions {
            prefer_im2col: false,
            ..LoadOptions::default()
        },
        LoadOptions {
            subpixel_conv_transpose: false,
            ..LoadOptions::default()
        },
        LoadOptions {
            direct_strided_conv: false,
            ..LoadOptions::default()
        },
        LoadOptions {
            narrow_axis_ops: false,
            ..LoadOptions::default()
        },
        LoadOptions {
            exported_patterns: false,
            ..LoadOptions::default()
        },
        // every ConvTranspose rewritten, the 3-channel output layer too
        LoadOptions {
            subpixel_min_phase_channels: 1,
            ..LoadOptions::default()
        },
        // the direct ops' loops in both vector widths, whatever this CPU's default: AVX2's eight
        // lanes, and AVX-512's sixteen (on a CPU without it, two AVX2 registers per vector)
        LoadOptions {
            direct_lanes: 8,
            ..LoadOptions::default()
        },
        LoadOptions {
            direct_lanes: 16,
            ..LoadOptions::default()
        },
    ] {
        for entry in &manifest.fixtures {
            check(entry, manifest.tolerance, &options);
        }
    }
}

/// The whole frame path (decode, contract, network, 8-bit conversion) lands within one grey
/// level of PyTorch's output converted the same way.
#[test]
fn derained_frames_are_within_one_grey_level_of_torch() {
    let manifest = manifest();
    for entry in manifest.fixtures.iter().filter(|f| f.kind == "derain") {
        let derainer = Derainer::load(fixture(&entry.model), Limits::default()).unwrap();
        let derained = match (&entry.window, &entry.frame) {
            (Some(window), _) => {
                let frames: Vec<_> = window
                    .iter()
                    .map(|f| prepared(f, derainer.contract()))
                    .collect();
                derainer
                    .derain_window(&frames.iter().collect::<Vec<_>>())
                    .unwrap()
            }
            (None, Some(frame)) => {
                let bytes = std::fs::read(fixture(frame)).unwrap();
                derainer
                    .derain(&decode_image(&bytes, &Limits::default()).unwrap())
                    .unwrap()
            }
            (None, None) => panic!("{} has no frame", entry.name),
        };
        let torch = derainer
            .contract()
            .output_to_image(&read_f32(&entry.outputs.torch))
            .unwrap();
        let worst = derained
            .as_raw()
            .iter()
            .zip(torch.as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(worst <= 1, "{}: {worst} grey levels from torch", entry.name);
    }
}

#[test]
fn model_info_reports_the_contract_and_provenance() {
    let derainer = Derainer::load(fixture("derain_net.onnx"), Limits::default()).unwrap();
    let info = derainer.info();
    assert_eq!(info.name, "derain_net");
    assert_eq!(info.input_name, "rainy");
    assert_eq!(info.input_shape, [1, 3, 256, 256]);
    assert_eq!(info.output_name, "derained");
    assert_eq!(info.contract, derain_core::Contract::default_derain());
    assert_eq!(info.provenance["model"], "derain_net");
    assert_eq!(info.provenance["arch"]["width"], 4);
    let json = serde_json::to_value(info).unwrap();
    assert_eq!(json["kind"], "derain");
}

#[test]
fn one_plan_serves_many_threads_with_identical_results() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Derainer>();
    assert_send_sync::<Steerer>();
    assert_send_sync::<derain_core::Pipeline>();

    let steerer =
        std::sync::Arc::new(Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap());
    let input = read_f32("pilotnet_input.f32");
    let alone = steerer.run_tensor(&input).unwrap();
    let handles: Vec<_> = (0..4)
        .map(|_| {
            let steerer = steerer.clone();
            let input = input.clone();
            std::thread::spawn(move || {
                (0..3)
                    .map(|_| steerer.run_tensor(&input).unwrap())
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    for handle in handles {
        for out in handle.join().unwrap() {
            assert_eq!(out, alone);
        }
    }
}

#[test]
fn the_contract_files_the_fixture_script_embeds_are_the_cores_defaults() {
    for (file, contract) in [
        (
            "contracts/derain.json",
            derain_core::Contract::default_derain(),
        ),
        (
            "contracts/steering.json",
            derain_core::Contract::default_steering(),
        ),
        (
            "contracts/derain_temporal.json",
            derain_core::Contract::default_derain_window(3).unwrap(),
        ),
    ] {
        let text = std::fs::read_to_string(fixture(file)).unwrap();
        assert_eq!(
            text.trim_end(),
            contract.to_json(),
            "{file} drifted from the core"
        );
    }
}

/// The default plan's rewrites compute what tract's own lowering does.
#[test]
fn the_conv_transpose_rewrite_changes_nothing_but_speed() {
    let fast = Derainer::load(fixture("derain_net.onnx"), Limits::default()).unwrap();
    let plain = Derainer::load_with(
        fixture("derain_net.onnx"),
        Limits::default(),
        &LoadOptions::tract_defaults(),
    )
    .unwrap();
    let input: Vec<f32> = (0..3 * 256 * 256)
        .map(|i| ((i * 7919) % 1000) as f32 / 1000.0)
        .collect();
    let diff = max_abs_diff(
        &fast.run_tensor(&input).unwrap(),
        &plain.run_tensor(&input).unwrap(),
    );
    assert!(diff <= 1e-5, "rewrite moved the output by {diff:e}");
}

/// The encoder's 4×4 stride-2 layers and PilotNet's convolutions run in the lane loop (the
/// strided loop where the CPU has no AVX2 + FMA), the decoder's upsamplers (output channels in
/// eights) and the 3-channel output layer in the crate's direct transposed loops, tract's lowering
/// everywhere else; `every_lowering_matches_torch_and_onnxruntime`
/// checks both compute the same.
#[test]
fn the_direct_strided_convolutions_are_in_the_plan_where_they_fit() {
    let nodes_in =
        |model: &str, kind: derain_core::ContractKind, options: &LoadOptions, op: &str| {
            derain_core::profile::node_profile(fixture(model), kind, options, 1)
                .unwrap()
                .into_iter()
                .filter(|node| node.op == op)
                .count()
        };
    let direct_nodes = |options: &LoadOptions, op: &str| {
        nodes_in(
            "derain_net.onnx",
            derain_core::ContractKind::Derain,
            options,
            op,
        )
    };
    let off = LoadOptions {
        direct_strided_conv: false,
        ..LoadOptions::default()
    };
    assert_eq!(direct_nodes(&off, "DirectStridedConv4x4"), 0);
    // the transposed and lane loops need AVX2 + FMA; elsewhere tract's lowering stays, and the
    // encoder's 4×4 stride-2 layers go to the portable strided loop
    if !(cfg!(target_arch = "x86_64") && avx2_fma()) {
        assert!(direct_nodes(&LoadOptions::default(), "DirectStridedConv4x4") >= 1);
    } else {
        // the encoder's 4×4 stride-2 layers (and the code layer) in the lane loop
        assert_eq!(
            direct_nodes(&LoadOptions::default(), "DirectStridedConv4x4"),
            0
        );
        assert!(direct_nodes(&LoadOptions::default(), "LaneConv") >= 2);
        assert_eq!(direct_nodes(&off, "LaneConv"), 0);
        // the output layer and the decoder's upsamplers with output channels in eights
        let op = "DirectStridedConvTranspose4x4";
        assert!(direct_nodes(&LoadOptions::default(), op) >= 2);
        assert_eq!(direct_nodes(&off, op), 0);
        // PilotNet's five convolutions (5×5 stride 2 and 3×3)
        let lane_nodes = |options: &LoadOptions| {
            let steering = derain_core::ContractKind::Steering;
            nodes_in("pilotnet.onnx", steering, options, "LaneConv")
        };
        assert_eq!(lane_nodes(&LoadOptions::default()), 5);
        assert_eq!(lane_nodes(&off), 0);
        // and the ReLU after each of them is in its loop, not a node of its own
        let steering = derain_core::ContractKind::Steering;
        let relus = nodes_in(
            "pilotnet.onnx",
            steering,
            &LoadOptions::default(),
            "OptMaxByScalar",
        );
        assert_eq!(relus, 0);
        // the skip mix over the 128² map, its Concat absorbed
        assert!(direct_nodes(&LoadOptions::default(), "PointwiseConv") >= 1);
        assert_eq!(direct_nodes(&off, "PointwiseConv"), 0);
    }
}

/// With sixteen lanes per vector (AVX-512's default, asked for here on any CPU with AVX2 + FMA)
/// the same convolutions run in the direct loops, laid out for sixteen lanes where they can be:
/// every lane and 1×1 loop, the decoder's upsamplers with channels in sixteens (the 3-channel
/// output layer keeps its eight pixels per vector); `every_lowering_matches_torch_and_onnxruntime`
/// checks they compute what PyTorch and onnxruntime do.
#[test]
fn sixteen_lanes_lay_out_the_same_direct_ops() {
    if !(cfg!(target_arch = "x86_64") && avx2_fma()) {
        return;
    }
    let sixteen = LoadOptions {
        direct_lanes: 16,
        ..LoadOptions::default()
    };
    let direct = |model: &str, kind: derain_core::ContractKind| {
        derain_core::profile::node_profile(fixture(model), kind, &sixteen, 1)
            .unwrap()
            .into_iter()
            .filter(|node| {
                node.op.starts_with("LaneConv")
                    || node.op.contains("Pointwise")
                    || node.op.contains("Transpose4x4")
            })
            .map(|node| (node.op, node.detail.join(" ")))
            .collect::<Vec<_>>()
    };
    let derain = direct("derain_net.onnx", derain_core::ContractKind::Derain);
    let count = |op: &str, lanes: &str| {
        derain
            .iter()
            .filter(|(o, d)| o == op && d.contains(lanes))
            .count()
    };
    assert!(count("LaneConv", "16 lanes") >= 2, "{derain:?}");
    assert!(count("PointwiseConv", "16 lanes") >= 1, "{derain:?}");
    let op = "DirectStridedConvTranspose4x4";
    assert!(count(op, "16 lanes") >= 1, "{derain:?}");
    assert_eq!(
        count(op, "16 lanes") + count(op, " 8 lanes"),
        derain.iter().filter(|(o, _)| o == op).count()
    );
    assert_eq!(count("LaneConv", " 8 lanes"), 0);
    let steering = direct("pilotnet.onnx", derain_core::ContractKind::Steering);
    assert_eq!(steering.len(), 5, "{steering:?}");
    assert!(
        steering.iter().all(|(_, d)| d.contains("16 lanes")),
        "{steering:?}"
    );
    // 24 and 36 channels: one and two blocks of sixteen, the rest in pixel lanes
    let tails: Vec<bool> = steering
        .iter()
        .map(|(_, d)| d.contains("channels in pixel lanes"))
        .collect();
    assert_eq!(tails, [true, true, false, false, false], "{steering:?}");
}

/// The fast guided output's running sums along the rows, its 2×2 block means and its bilinear
/// interleave run in the crate's row-wise loops (`narrow_axis_ops.rs`), and only with the option
/// on; `every_lowering_matches_torch_and_onnxruntime` checks both plans compute the same.
#[test]
fn the_guided_outputs_narrow_axis_ops_are_in_the_plan() {
    let count = |options: &LoadOptions, op: &str| {
        let kind = derain_core::ContractKind::Derain;
        derain_core::profile::node_profile(fixture("derain_guided_fast.onnx"), kind, options, 1)
            .unwrap()
            .into_iter()
            .filter(|node| node.op == op)
            .count()
    };
    // the box sums as the exporter wrote them (running sums), not as window sums
    let on = LoadOptions {
        exported_patterns: false,
        ..LoadOptions::default()
    };
    let off = LoadOptions {
        narrow_axis_ops: false,
        ..on
    };
    // the guide's and the correction's block means; the box sums along the rows, twice
    for (op, at_least) in [("BlockReduce", 2), ("RowRunningSum", 2), ("ShortConcat", 1)] {
        assert!(count(&on, op) >= at_least, "{op}");
        assert_eq!(count(&off, op), 0, "{op}");
    }
    assert_eq!(count(&on, "Reduce<Mean>"), 0);
    assert_eq!(count(&off, "Reduce<Mean>"), 2);
    // with the exported patterns taken as single ops, the block means stay row-wise
    assert!(count(&LoadOptions::default(), "BlockReduce") >= 2);
}

/// The fast guided output's four box sums (two box means, along the rows and the columns) are
/// `WindowSum`s with the option on, none of their running sums left, and each axis of its bilinear
/// upsampling an `Upsample2` (tract moves the filter's channel `Split`s above them, so each runs
/// once per channel group: at least once per sum and axis); with it off they stay running sums,
/// slices and concatenations.
#[test]
fn the_guided_outputs_exported_patterns_are_single_ops_in_the_plan() {
    let ops = |options: &LoadOptions| -> Vec<String> {
        let kind = derain_core::ContractKind::Derain;
        derain_core::profile::node_profile(fixture("derain_guided_fast.onnx"), kind, options, 1)
            .unwrap()
            .into_iter()
            .map(|node| node.op)
            .collect()
    };
    let count = |ops: &[String], op: &str| ops.iter().filter(|o| o.as_str() == op).count();
    let on = ops(&LoadOptions::default());
    assert!(count(&on, "WindowSum") >= 4);
    assert_eq!(count(&on, "RowRunningSum") + count(&on, "CumSum"), 0);
    assert!(count(&on, "Upsample2") >= 2);
    let off = ops(&LoadOptions {
        exported_patterns: false,
        ..LoadOptions::default()
    });
    assert_eq!(count(&off, "WindowSum") + count(&off, "Upsample2"), 0);
    assert_eq!(count(&off, "RowRunningSum") + count(&off, "CumSum"), 4);
}

fn avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
