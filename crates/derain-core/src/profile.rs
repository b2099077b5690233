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

/// The time one node of the optimised plan took, per run.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeTime {
    /// The node's name in the plan (derived from the ONNX node it came from).
    pub name: String,
    pub op: String,
    pub per_run: Duration,
    /// What tract says about the node (`TypedOp::info`): for a matrix product, its m, k, n and
    /// the kernel its cost model chose on this CPU, which is what differs between CPU families.
    pub detail: Vec<String>,
}

/// Profiles the optimised plan of a model of `kind` at `path` over `runs` runs on a constant
/// input; the result is grouped by op and sorted by time, most first.
pub fn op_profile(
    path: impl AsRef<Path>,
    kind: ContractKind,
    options: &LoadOptions,
    runs: usize,
) -> Result<Vec<OpTime>> {
    let mut totals: HashMap<String, (usize, Duration)> = HashMap::new();
    for node in node_profile(path, kind, options, runs)? {
        let entry = totals.entry(node.op).or_default();
        entry.0 += 1;
        entry.1 += node.per_run;
    }
    let mut ops: Vec<OpTime> = totals
        .into_iter()
        .map(|(op, (nodes, per_run))| OpTime { op, nodes, per_run })
        .collect();
    ops.sort_by_key(|op| std::cmp::Reverse(op.per_run));
    Ok(ops)
}

/// Like [`op_profile`], node by node, in plan order: which layer of the network the time is in.
pub fn node_profile(
    path: impl AsRef<Path>,
    kind: ContractKind,
    options: &LoadOptions,
    runs: usize,
) -> Result<Vec<NodeTime>> {
    let model = LoadedModel::load_with(path.as_ref(), kind, options)?;
    let contract = model.contract();
    let input = Tensor::from_shape(&contract.input.shape, &vec![0.5f32; contract.input_len()])
        .map_err(|e| inference(&model, e))?;
    let runs = runs.max(1);
    let plan = model.plan();
    // Plan order is stable across runs, so node i of every run is the same node.
    let mut totals: Vec<NodeTime> = Vec::new();
    for run in 0..=runs {
        let mut state = plan.spawn().map_err(|e| inference(&model, e))?;
        let mut seen = Vec::new();
        state
            .run_plan_with_eval(
                tvec!(input.clone().into_tvalue()),
                |session, op_state, node, inputs| {
                    let started = Instant::now();
                    let out = tract_onnx::tract_core::plan::eval(session, op_state, node, inputs);
                    seen.push((
                        node.name.clone(),
                        node.op().name().to_string(),
                        started.elapsed(),
                    ));
                    out
                },
            )
            .map_err(|e| inference(&model, e))?;
        if run == 0 {
            // Warm-up (first-touch allocations) only names the nodes.
            totals = seen
                .into_iter()
                .map(|(name, op, _)| NodeTime {
                    detail: plan
                        .model()
                        .nodes()
                        .iter()
                        .find(|node| node.name == name)
                        .and_then(|node| node.op().info().ok())
                        .unwrap_or_default(),
                    name,
                    op,
                    per_run: Duration::ZERO,
                })
                .collect();
            continue;
        }
        for (total, (_, _, elapsed)) in totals.iter_mut().zip(seen) {
            total.per_run += elapsed;
        }
    }
    for total in &mut totals {
        total.per_run /= runs as u32;
    }
    Ok(totals)
}

fn inference(model: &LoadedModel, e: TractError) -> Error {
    Error::Inference {
        model: model.info().name.clone(),
        reason: format!("{e:#}"),
    }
}
