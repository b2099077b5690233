//! Prints where a model's time goes, op by op, in the optimised tract plan.
//!
//! `cargo run --release -p derain-core --example op_profile -- MODEL.onnx [derain|steering] [RUNS]`

use derain_core::profile::op_profile;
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
    // DERAIN_SUBPIXEL=1 profiles the optional ConvTranspose rewrite, for comparison.
    let options = LoadOptions {
        subpixel_conv_transpose: std::env::var_os("DERAIN_SUBPIXEL").is_some(),
    };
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
