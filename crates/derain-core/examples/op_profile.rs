//! Prints where a model's time goes, op by op, in the optimised tract plan.
//!
//! `cargo run --release -p derain-core --example op_profile -- MODEL.onnx [derain|steering] [RUNS]`
//!
//! With `DERAIN_PROFILE_NODES=1` it lists every node in plan order instead of totals per op, and
//! for each matrix product its m, k, n, the kernel tract chose and the GFLOP/s it reached.
//! `DERAIN_TRACT_DEFAULTS=1` profiles tract's own lowering instead of the crate's default plan.

use derain_core::profile::{node_profile, op_profile};
use derain_core::{ContractKind, LoadOptions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args
        .next()
        .ok_or("usage: op_profile MODEL.onnx [derain|steering] [RUNS]")?;
    let kind = match args.next().as_deref() {
        None | Some("derain") => ContractKind::Derain,
        Some("steering") => ContractKind::Steering,
        Some(other) => return Err(format!("unknown kind {other:?}").into()),
    };
    let runs: usize = args.next().map(|r| r.parse()).transpose()?.unwrap_or(10);
    // DERAIN_TRACT_DEFAULTS=1 profiles tract's own lowering, the baseline of `optimize.rs`;
    // DERAIN_NO_SUBPIXEL=1, DERAIN_NO_IM2COL=1, DERAIN_NO_DIRECT_CONV=1 or
    // DERAIN_NO_NARROW_AXIS_OPS=1, DERAIN_NO_EXPORTED_PATTERNS=1 turn off one of the
    // crate's choices;
    // DERAIN_MIN_PHASE_CHANNELS=N moves the sub-pixel rewrite's threshold (1: every layer).
    let flag = |name: &str| std::env::var_os(name).is_some();
    let options = if flag("DERAIN_TRACT_DEFAULTS") {
        LoadOptions::tract_defaults()
    } else {
        let defaults = LoadOptions::default();
        let min_phase_channels = std::env::var("DERAIN_MIN_PHASE_CHANNELS")
            .ok()
            .map(|v| v.parse())
            .transpose()?
            .unwrap_or(defaults.subpixel_min_phase_channels);
        LoadOptions {
            subpixel_conv_transpose: !flag("DERAIN_NO_SUBPIXEL"),
            subpixel_min_phase_channels: min_phase_channels,
            prefer_im2col: !flag("DERAIN_NO_IM2COL"),
            direct_strided_conv: defaults.direct_strided_conv,
            narrow_axis_ops: defaults.narrow_axis_ops,
            exported_patterns: defaults.exported_patterns,
            direct_lanes: defaults.direct_lanes,
        }
    };
    println!("kernels: {}", derain_core::apply_kernel_policy());
    println!("direct ops' vectors: {}", derain_core::VectorWidth::host());
    if std::env::var_os("DERAIN_PROFILE_NODES").is_some() {
        let nodes = node_profile(&path, kind, &options, runs)?;
        let total: f64 = nodes.iter().map(|n| n.per_run.as_secs_f64()).sum();
        println!("{path}: {:.2} ms per run over {runs} runs", total * 1e3);
        for node in nodes {
            let ms = node.per_run.as_secs_f64() * 1e3;
            println!("{ms:8.3} ms  {:<22} {}", node.op, node.name);
            if let Some(product) = node.detail.iter().find(|d| d.starts_with("Mult: m:")) {
                let gflops = matmul_flops(product).map(|f| f / node.per_run.as_secs_f64() / 1e9);
                let rate = gflops
                    .map(|g| format!("{g:6.1} GFLOP/s  "))
                    .unwrap_or_default();
                println!("             {rate}{product}");
            }
        }
        return Ok(());
    }
    let ops = op_profile(&path, kind, &options, runs)?;
    let total: f64 = ops.iter().map(|o| o.per_run.as_secs_f64()).sum();
    println!("{path}: {:.2} ms per run over {runs} runs", total * 1e3);
    for op in ops {
        let ms = op.per_run.as_secs_f64() * 1e3;
        println!(
            "{ms:8.3} ms {:5.1}%  {:3} x {}",
            100.0 * ms / (total * 1e3),
            op.nodes,
            op.op
        );
    }
    Ok(())
}

/// 2·m·k·n of tract's "Mult: m:M k:K n:N with ..." description, when all three are numbers.
fn matmul_flops(description: &str) -> Option<f64> {
    let dim = |key: &str| -> Option<f64> {
        let rest = description.split(key).nth(1)?;
        rest.split_whitespace().next()?.parse().ok()
    };
    Some(2.0 * dim("m:")? * dim("k:")? * dim("n:")?)
}
