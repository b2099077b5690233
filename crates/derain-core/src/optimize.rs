//! How a checked, typed graph becomes the plan we run.
//!
//! Kept apart from loading so the graph rewrites that make tract fast on our networks live in
//! one place, with the measurements that justify them.

use tract_onnx::prelude::*;

/// Declutters and optimises `model` for a single-threaded CPU run.
pub(crate) fn optimize(model: TypedModel) -> TractResult<TypedModel> {
    model.into_optimized()
}
