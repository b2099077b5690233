//! numpy arrays <-> the core's image and tensor types.
//!
//! Frames cross as uint8 HxW / HxWxC arrays (C = 1, 3 or 4), the layout OpenCV, PIL and
//! matplotlib share once a BGR frame is flipped to RGB. Results go back as arrays that own the
//! core's buffers, so nothing is copied on the way out.

use image::{DynamicImage, GrayImage, RgbImage, RgbaImage};
use numpy::ndarray::{Array3, ArrayD, IxDyn};
use numpy::{PyArray3, PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::prelude::*;

use derain_core::Limits;

use crate::errors::{invalid_input, to_py_err};

/// Reads a uint8 frame array into an image the core accepts (grey, RGB or RGBA), refused over
/// `limits`' pixel count before a byte is copied (a broadcast view can claim gigabytes that
/// numpy never allocated).
///
/// The pixels are copied here, while the GIL is held, so that inference can then run detached
/// without another Python thread mutating the buffer under it.
pub(crate) fn image_from_array(
    frame: &Bound<'_, PyAny>,
    limits: &Limits,
) -> PyResult<DynamicImage> {
    let array = checked_array(frame, "frame")?;
    let shape = array.shape().to_vec();
    let (height, width, channels) = match shape.as_slice() {
        [h, w] => (*h, *w, 1),
        [h, w, c] if matches!(c, 1 | 3 | 4) => (*h, *w, *c),
        _ => {
            return Err(invalid_input(format!(
                "frame must be an HxW, HxWx1, HxWx3 (RGB) or HxWx4 (RGBA) uint8 array; got shape {shape:?}"
            )))
        }
    };
    let too_big = || invalid_input(format!("frame of shape {shape:?} is too large"));
    let width = u32::try_from(width).map_err(|_| too_big())?;
    let height = u32::try_from(height).map_err(|_| too_big())?;
    limits
        .check_pixels(width, height)
        .map_err(|err| to_py_err(frame.py(), err))?;
    let pixels = row_major(&array.cast::<PyArrayDyn<u8>>()?.readonly());
    let wrong_size = || {
        invalid_input(format!(
            "frame of shape {shape:?} has an inconsistent buffer"
        ))
    };
    Ok(match channels {
        1 => DynamicImage::ImageLuma8(
            GrayImage::from_raw(width, height, pixels).ok_or_else(wrong_size)?,
        ),
        3 => DynamicImage::ImageRgb8(
            RgbImage::from_raw(width, height, pixels).ok_or_else(wrong_size)?,
        ),
        _ => DynamicImage::ImageRgba8(
            RgbaImage::from_raw(width, height, pixels).ok_or_else(wrong_size)?,
        ),
    })
}

/// Reads a float32 array of exactly `expected` shape (batch axis optional) as a flat vector.
pub(crate) fn tensor_from_array(
    tensor: &Bound<'_, PyAny>,
    expected: &[usize],
) -> PyResult<Vec<f32>> {
    let untyped = tensor.cast::<PyUntypedArray>().map_err(|_| {
        invalid_input(format!(
            "tensor must be a numpy float32 array of shape {expected:?}; got {}",
            type_name(tensor)
        ))
    })?;
    let shape = untyped.shape().to_vec();
    let unbatched = expected.first() == Some(&1) && shape.as_slice() == &expected[1..];
    if shape.as_slice() != expected && !unbatched {
        return Err(invalid_input(format!(
            "tensor must have shape {expected:?} (or {:?}); got {shape:?}",
            &expected[1..]
        )));
    }
    let typed = untyped.cast::<PyArrayDyn<f32>>().map_err(|_| {
        invalid_input(format!(
            "tensor must be float32; got dtype {}",
            untyped.dtype()
        ))
    })?;
    // A float32 view at an odd byte offset (np.frombuffer(..., offset=1)) cannot be read in place:
    // numpy copies it into a fresh, aligned buffer first.
    let aligned: bool = typed.getattr("flags")?.getattr("aligned")?.extract()?;
    let typed = if aligned {
        typed.clone()
    } else {
        typed.call_method0("copy")?.cast_into::<PyArrayDyn<f32>>()?
    };
    let readonly = typed.readonly();
    Ok(row_major(&readonly))
}

/// An RGB image as an HxWx3 uint8 array that takes over the image's buffer.
pub(crate) fn rgb_to_array<'py>(py: Python<'py>, image: RgbImage) -> Bound<'py, PyArray3<u8>> {
    let (width, height) = (image.width() as usize, image.height() as usize);
    let array = Array3::from_shape_vec((height, width, 3), image.into_raw())
        // An RgbImage's buffer is exactly width*height*3 by construction.
        .expect("RgbImage buffer matches its dimensions");
    PyArray3::from_owned_array(py, array)
}

/// A flat tensor as an array of `shape`, taking over the vector.
pub(crate) fn tensor_to_array<'py>(
    py: Python<'py>,
    values: Vec<f32>,
    shape: &[usize],
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let count = values.len();
    let array = ArrayD::from_shape_vec(IxDyn(shape), values).map_err(|_| {
        invalid_input(format!(
            "the engine returned {count} values, not the shape {shape:?}"
        ))
    })?;
    Ok(PyArrayDyn::from_owned_array(py, array))
}

fn checked_array<'a, 'py>(
    frame: &'a Bound<'py, PyAny>,
    what: &str,
) -> PyResult<&'a Bound<'py, PyUntypedArray>> {
    let array = frame.cast::<PyUntypedArray>().map_err(|_| {
        invalid_input(format!(
            "{what} must be a numpy uint8 array (HxW or HxWxC); got {}",
            type_name(frame)
        ))
    })?;
    if array.cast::<PyArrayDyn<u8>>().is_err() {
        return Err(invalid_input(format!(
            "{what} must have dtype uint8; got {} (convert with np.clip(x * 255, 0, 255).astype(np.uint8) \
             for [0, 1] floats)",
            array.dtype()
        )));
    }
    Ok(array)
}

/// The values of an aligned array in row-major (C) order: at once from a C-ordered buffer, else
/// gathered element by element (a crop, a BGR->RGB flip, a transposed or Fortran-ordered array,
/// whose buffer numpy also calls contiguous but holds column by column).
fn row_major<T: numpy::Element + Copy>(array: &numpy::PyReadonlyArrayDyn<'_, T>) -> Vec<T> {
    match array.as_slice() {
        Ok(values) if array.is_c_contiguous() => values.to_vec(),
        _ => array.as_array().iter().copied().collect(),
    }
}

fn type_name(value: &Bound<'_, PyAny>) -> String {
    value
        .get_type()
        .name()
        .map(|name| name.to_string())
        .unwrap_or_else(|_| "an unknown type".to_owned())
}
