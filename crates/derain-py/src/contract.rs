//! The preprocessing contract's functions, over the core's default contracts.
//!
//! Training code calls these per sample inside DataLoader workers, so each one copies its input
//! out of numpy while attached, runs the core detached (other threads keep going), and keeps no
//! state between calls: nothing to break across a fork.

use derain_core::{Contract, ContractKind, Limits};
use numpy::{PyArray3, PyArrayDyn};
use pyo3::prelude::*;

use crate::arrays::{image_from_array, rgb_to_array, tensor_from_array, tensor_to_array};
use crate::errors::{invalid_input, to_py_err};

/// The canonical contract of a `"derain"` or `"steering"` model as the JSON the exporter writes;
/// `frames` > 1 makes a temporal derain model's (a window of that many frames).
#[pyfunction]
#[pyo3(signature = (kind, frames = 1))]
pub(crate) fn default_contract_json(kind: &str, frames: u32) -> PyResult<String> {
    let single = default_contract(kind)?;
    let contract = match (single.kind, frames) {
        (_, 1) => single,
        (_, 0) => {
            return Err(invalid_input(
                "frames must be at least 1 (the current frame)".to_owned(),
            ))
        }
        // an argument out of range (frames past the largest window), not a model's bad contract
        (ContractKind::Derain, _) => Contract::default_derain_window(frames)
            .map_err(|err| invalid_input(format!("frames {frames}: {err}")))?,
        (ContractKind::Steering, _) => {
            return Err(invalid_input(format!(
                "frames {frames}: only a derain model reads a window of frames"
            )))
        }
    };
    Ok(contract.to_json())
}

/// Parses and validates contract JSON, returning its canonical form (so Python can check a
/// model's metadata with the core's own rules).
#[pyfunction]
pub(crate) fn validate_contract_json(py: Python<'_>, json: &str) -> PyResult<String> {
    Contract::from_json(json)
        .map(|contract| contract.to_json())
        .map_err(|err| to_py_err(py, err))
}

/// Centre crop and resize of any uint8 frame to the contract's square RGB frame.
#[pyfunction]
pub(crate) fn prepare_frame<'py>(
    py: Python<'py>,
    frame: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let image = image_from_array(frame, &Limits::default())?;
    let contract = Contract::default_derain();
    let prepared = py
        .detach(|| contract.prepare_frame(&image))
        .map_err(|err| to_py_err(py, err))?;
    Ok(rgb_to_array(py, prepared))
}

/// PilotNet's YUV input, (3, 66, 200) float32, for a prepared 256x256 RGB frame.
#[pyfunction]
pub(crate) fn steering_input<'py>(
    py: Python<'py>,
    frame256: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let contract = Contract::default_steering();
    let frame = prepared_rgb(frame256)?;
    let values = py
        .detach(|| contract.steering_input(&frame))
        .map_err(|err| to_py_err(py, err))?;
    tensor_to_array(py, values, &contract.input.shape[1..])
}

/// The deraining network's input, (3, 256, 256) float32 in [0, 1], for a prepared frame.
#[pyfunction]
pub(crate) fn frame_tensor<'py>(
    py: Python<'py>,
    frame256: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let contract = Contract::default_derain();
    let frame = prepared_rgb(frame256)?;
    let values = py
        .detach(|| contract.frame_tensor(&frame))
        .map_err(|err| to_py_err(py, err))?;
    tensor_to_array(py, values, &contract.input.shape[1..])
}

/// The deraining network's output as the contract's 8-bit frame.
#[pyfunction]
pub(crate) fn output_to_image<'py>(
    py: Python<'py>,
    output: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let contract = Contract::default_derain();
    let values = tensor_from_array(output, &contract.output.shape)?;
    let image = py
        .detach(|| contract.output_to_image(&values))
        .map_err(|err| to_py_err(py, err))?;
    Ok(rgb_to_array(py, image))
}

fn default_contract(kind: &str) -> PyResult<Contract> {
    match kind {
        "derain" => Ok(Contract::default_derain()),
        "steering" => Ok(Contract::default_steering()),
        other => Err(invalid_input(format!(
            "unknown contract kind {other:?}; expected \"derain\" or \"steering\""
        ))),
    }
}

/// A prepared frame must already be RGB: the contract's later steps take the square frame only.
fn prepared_rgb(frame: &Bound<'_, PyAny>) -> PyResult<image::RgbImage> {
    match image_from_array(frame, &Limits::default())? {
        image::DynamicImage::ImageRgb8(rgb) => Ok(rgb),
        other => Err(invalid_input(format!(
            "a prepared frame must be (256, 256, 3) uint8 RGB (use prepare_frame first); got {}x{} with {} channel(s)",
            other.height(),
            other.width(),
            other.color().channel_count()
        ))),
    }
}
