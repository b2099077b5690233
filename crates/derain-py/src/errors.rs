//! The core's errors as Python exceptions.
//!
//! Python code reacts to *what* went wrong by class (a bad model file, a bad frame) rather than by
//! parsing messages, so each core [`ErrorKind`] maps to one class here, and the stable
//! snake_case kind travels along as the exception's `kind` attribute. `DerainError` derives from
//! `RuntimeError` so that generic handlers (the `derain` CLI's among them) still catch it.

use derain_core::{Error, ErrorKind};
use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::PyErr;

pyo3::create_exception!(
    derain,
    DerainError,
    PyRuntimeError,
    "Base class of every error raised by the derain engine; `kind` holds the stable error kind."
);
pyo3::create_exception!(
    derain,
    ModelError,
    DerainError,
    "A model file was refused: missing, unreadable, not ONNX, or the wrong kind for its role."
);
pyo3::create_exception!(
    derain,
    ContractError,
    ModelError,
    "A model's derain.contract is missing, malformed, or disagrees with its graph."
);
pyo3::create_exception!(
    derain,
    InputError,
    DerainError,
    "A frame or tensor handed to the engine has the wrong type, shape or size."
);
pyo3::create_exception!(
    derain,
    ImageError,
    InputError,
    "An image was refused: too small for the crop, too many pixels, corrupt, or an unsupported format."
);
pyo3::create_exception!(
    derain,
    InferenceError,
    DerainError,
    "The network failed while running (tract reported an error)."
);

/// Turns a core error into the Python exception of its class, with the core's message.
pub(crate) fn to_py_err(py: Python<'_>, err: Error) -> PyErr {
    let kind = err.kind();
    let message = err.to_string();
    let py_err = match kind {
        ErrorKind::MissingContract | ErrorKind::MalformedContract | ErrorKind::ContractMismatch => {
            ContractError::new_err(message)
        }
        ErrorKind::ModelNotFound
        | ErrorKind::ModelUnreadable
        | ErrorKind::NotOnnx
        | ErrorKind::WrongModelKind => ModelError::new_err(message),
        ErrorKind::ImageTooSmall
        | ErrorKind::ImageTooLarge
        | ErrorKind::EncodedTooLarge
        | ErrorKind::CorruptImage
        | ErrorKind::UnsupportedFormat => ImageError::new_err(message),
        ErrorKind::InvalidInput => InputError::new_err(message),
        ErrorKind::Inference => InferenceError::new_err(message),
        // The core's ErrorKind is non-exhaustive: a kind added later still arrives as a
        // DerainError carrying its stable name rather than as a panic.
        _ => DerainError::new_err(message),
    };
    with_kind(py, py_err, kind.as_str())
}

/// A binding-side refusal (a numpy array the core's types cannot represent), in the same classes
/// and with the same `kind` spelling as the core's own `invalid_input`.
pub(crate) fn invalid_input(message: String) -> PyErr {
    Python::attach(|py| {
        with_kind(
            py,
            InputError::new_err(message),
            ErrorKind::InvalidInput.as_str(),
        )
    })
}

fn with_kind(py: Python<'_>, err: PyErr, kind: &'static str) -> PyErr {
    // Setting an attribute on a fresh exception instance cannot fail in practice; if it ever
    // does, the exception is still raised, only without `kind`.
    let _ = err.value(py).setattr("kind", kind);
    err
}

/// Adds the exception classes to the module, so Python can `except derain.ImageError`.
pub(crate) fn register(module: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = module.py();
    module.add("DerainError", py.get_type::<DerainError>())?;
    module.add("ModelError", py.get_type::<ModelError>())?;
    module.add("ContractError", py.get_type::<ContractError>())?;
    module.add("InputError", py.get_type::<InputError>())?;
    module.add("ImageError", py.get_type::<ImageError>())?;
    module.add("InferenceError", py.get_type::<InferenceError>())?;
    Ok(())
}
