//! Encoded frames (JPEG, PNG bytes) to arrays with the core's decoder, the one the service runs.
//!
//! A camera recording of JPEG files decoded here gives the pixels `derain-server` sees for the
//! same bytes, size limits and refusals included.

use derain_core::rgb::into_rgb;
use derain_core::{decode_frame, decode_image as core_decode_image, Contract};
use numpy::PyArray3;
use pyo3::prelude::*;

use crate::arrays::rgb_to_array;
use crate::engines::limits;
use crate::errors::to_py_err;

/// Decodes PNG or JPEG bytes to an HxWx3 uint8 RGB array (grey and RGBA converted).
#[pyfunction]
#[pyo3(signature = (data, max_pixels = None))]
pub(crate) fn decode_image<'py>(
    py: Python<'py>,
    data: &[u8],
    max_pixels: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let limits = limits(max_pixels.as_ref())?;
    let rgb = py
        .detach(|| core_decode_image(data, &limits).map(into_rgb))
        .map_err(|err| to_py_err(py, err))?;
    Ok(rgb_to_array(py, rgb))
}

/// PNG or JPEG bytes to the contract's prepared 256x256 frame, the way the service takes a frame
/// in: a JPEG's columns (or rows) outside the centre square are not decoded at all, and the
/// square is cropped and resized once. The pixels equal `prepare_frame(decode_image(data))`.
#[pyfunction]
#[pyo3(signature = (data, max_pixels = None))]
pub(crate) fn decode_and_prepare<'py>(
    py: Python<'py>,
    data: &[u8],
    max_pixels: Option<Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let limits = limits(max_pixels.as_ref())?;
    let contract = Contract::default_derain();
    let prepared = py
        .detach(|| {
            decode_frame(data, &limits)
                .and_then(|image| contract.prepare_frame_with_limits(&image, &limits))
        })
        .map_err(|err| to_py_err(py, err))?;
    Ok(rgb_to_array(py, prepared))
}
