//! `derain._native`: the Rust engine (derain-core) as a Python extension module.
//!
//! This crate only converts: numpy arrays to and from the core's image and tensor types, and the
//! core's errors to Python exception classes. Anything that decides *how* a frame is processed
//! lives in derain-core, so Python and the HTTP service cannot drift apart. The public face is
//! the `derain` package, which re-exports this module; `_native.pyi` documents it.

mod arrays;
mod contract;
mod decode;
mod engines;
mod errors;

use pyo3::prelude::*;

#[pymodule]
fn _native(module: &Bound<'_, PyModule>) -> PyResult<()> {
    errors::register(module)?;
    module.add_function(wrap_pyfunction!(contract::default_contract_json, module)?)?;
    module.add_function(wrap_pyfunction!(contract::validate_contract_json, module)?)?;
    module.add_function(wrap_pyfunction!(contract::prepare_frame, module)?)?;
    module.add_function(wrap_pyfunction!(contract::steering_input, module)?)?;
    module.add_function(wrap_pyfunction!(contract::frame_tensor, module)?)?;
    module.add_function(wrap_pyfunction!(contract::output_to_image, module)?)?;
    module.add_function(wrap_pyfunction!(decode::decode_image, module)?)?;
    module.add_function(wrap_pyfunction!(decode::decode_and_prepare, module)?)?;
    module.add_function(wrap_pyfunction!(engines::direct_vectors, module)?)?;
    module.add_function(wrap_pyfunction!(engines::tract_kernels, module)?)?;
    // the guided filter `Derainer.derain_full` carries the network's correction to the camera
    // frame with (the reports name it)
    module.add(
        "FULL_FRAME_GUIDE_RADIUS",
        derain_core::full_frame::GUIDE_RADIUS,
    )?;
    module.add("FULL_FRAME_GUIDE_EPS", derain_core::full_frame::GUIDE_EPS)?;
    module.add_class::<engines::PyDerainer>()?;
    module.add_class::<engines::PySteerer>()?;
    module.add_class::<engines::PyPipeline>()?;
    Ok(())
}
