//! Where a model's time goes, op by op: the measurement behind the graph rewrites in
//! `optimize.rs` (issue 5's "look at tract's per-op profile").

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use tract_onnx::prelude::*;

use crate::contract::ContractKind;
use crate::error::{Error, Result};
use crate::model::{LoadOptions, LoadedModel};

/// The time one kind of op took, summed over its nodes, per run.
#[derive(Debug, Clone, PartialEq)]
pub struct OpTime {
    /// The op's name in the optimised plan (e.g. `Conv`, `OptMatMul`, `DeconvSum`).
    pub op: String,
    pub nodes: usize,
    pub per_run: Duration,
}

/// Profiles the optimised plan of a model of `kind` at `path` over `runs` runs on a constant
/// input; the result is sorted by time, most first.
pub fn op_profile(
    path: impl AsRef<Path>,
    kind: ContractKind,
    options: &LoadOptions,
    runs: usize,
) -> Result<Vec<OpTime>> {
    let model = LoadedModel::load_with(path.as_ref(), kind, options)?;
    let contract = model.contract();
    let input = Tensor::from_shape(&contract.input.shape, &vec![0.5f32; contract.input_len()])
        .map_err(|e| inference(&model, e))?;
    let mut totals: HashMap<String, (usize, Duration)> = HashMap::new();
    let runs = runs.max(1);
    let plan = model.plan();
    for run in 0..=runs {
        let mut state = plan.spawn().map_err(|e| inference(&model, e))?;
        let mut seen = Vec::new();
        state
            .run_plan_with_eval(
                tvec!(input.clone().into_tvalue()),
                |session, op_state, node, inputs| {
                    let started = Instant::now();
                    let out = tract_onnx::tract_core::plan::eval(session, op_state, node, inputs);
                    seen.push((node.op().name().to_string(), started.elapsed()));
                    out
                },
            )
            .map_err(|e| inference(&model, e))?;
        if run == 0 {
            continue; // warm-up: first-touch allocations
        }
        for (op, elapsed) in seen {
            let entry = totals.entry(op).or_default();
            entry.0 += 1;
            entry.1 += elapsed;
        }
    }
    let mut ops: Vec<OpTime> = totals
        .into_iter()
        .map(|(op, (count, total))| OpTime {
            op,
            nodes: count / runs,
            per_run: total / runs as u32,
        })
        .collect();
    ops.sort_by_key(|op| std::cmp::Reverse(op.per_run));
    Ok(ops)
}

fn inference(model: &LoadedModel, e: TractError) -> Error {
    Error::Inference {
        model: model.info().name.clone(),
        reason: format!("{e:#}"),
    }
}
