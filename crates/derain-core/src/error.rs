//! One error type for the crate.
//!
//! Callers outside Rust (the HTTP server, the Python bindings) must react to *what* went wrong
//! without parsing messages, so every variant maps to a stable [`ErrorKind`] whose
//! [`ErrorKind::as_str`] spelling never changes. The messages themselves are for people: each
//! names the file or the image and the problem.

use std::path::PathBuf;

use crate::contract::ContractKind;

/// The crate's result type.
pub type Result<T> = std::result::Result<T, Error>;

/// Everything that can go wrong between a model file or an image and a result.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// The model path does not exist.
    #[error("model file not found: {}", path.display())]
    ModelNotFound { path: PathBuf },

    /// The model path exists but could not be read (a directory, no permission, an I/O error).
    #[error("cannot read model file {}: {source}", path.display())]
    ModelUnreadable {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The bytes are not an ONNX model tract can parse.
    #[error("{} is not a usable ONNX model: {reason}", path.display())]
    NotOnnx { path: PathBuf, reason: String },

    /// The ONNX model carries no `derain.contract` entry in its `metadata_props`.
    #[error(
        "{} has no `derain.contract` in its ONNX metadata_props (export it with derain's exporter, \
         which records how frames become the network's input)",
        path.display()
    )]
    MissingContract { path: PathBuf },

    /// The contract JSON is invalid: not JSON, an unknown version or kind, or a bad field.
    #[error("malformed derain.contract{}: {reason}", origin_suffix(.origin))]
    MalformedContract {
        /// The model file the contract came from, when it came from one.
        origin: Option<PathBuf>,
        reason: String,
    },

    /// The ONNX graph disagrees with its own contract (input/output name, shape or count).
    #[error("{}: the graph disagrees with its derain.contract: {reason}", path.display())]
    ContractMismatch { path: PathBuf, reason: String },

    /// A model of the wrong kind was given for a role, e.g. a steering model as the derainer.
    #[error("{} is a {actual} model, but a {expected} model is needed here", path.display())]
    WrongModelKind {
        path: PathBuf,
        expected: ContractKind,
        actual: ContractKind,
    },

    /// The image's short side is smaller than the contract's frame, so the crop cannot be made
    /// without inventing pixels.
    #[error(
        "image of {width}x{height} is too small: its short side must be at least {min_side} pixels"
    )]
    ImageTooSmall {
        width: u32,
        height: u32,
        min_side: u32,
    },

    /// The image has more pixels than the configured limit (checked from the header, before
    /// decoding, so a decompression bomb never allocates).
    #[error(
        "image of {width}x{height} ({} pixels) exceeds the limit of {max_pixels} pixels",
        u64::from(*width) * u64::from(*height)
    )]
    ImageTooLarge {
        width: u32,
        height: u32,
        max_pixels: u64,
    },

    /// The encoded image is larger than the configured byte limit.
    #[error("encoded image of {bytes} bytes exceeds the limit of {max_bytes} bytes")]
    EncodedTooLarge { bytes: usize, max_bytes: usize },

    /// The bytes look like a PNG or JPEG but cannot be decoded (corrupt or truncated).
    #[error("corrupt or truncated image: {reason}")]
    CorruptImage { reason: String },

    /// The bytes are not a PNG or JPEG.
    #[error("unsupported image format: {reason} (PNG and JPEG are accepted)")]
    UnsupportedFormat { reason: String },

    /// A caller-made value (a tensor or a frame) does not have the size the contract requires.
    #[error("invalid input: {reason}")]
    InvalidInput { reason: String },

    /// tract failed while running the network.
    #[error("inference failed in {model}: {reason}")]
    Inference { model: String, reason: String },
}

fn origin_suffix(origin: &Option<PathBuf>) -> String {
    match origin {
        Some(path) => format!(" in {}", path.display()),
        None => String::new(),
    }
}

/// A stable, data-free classification of an [`Error`], for mapping to HTTP statuses and Python
/// exception classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ErrorKind {
    ModelNotFound,
    ModelUnreadable,
    NotOnnx,
    MissingContract,
    MalformedContract,
    ContractMismatch,
    WrongModelKind,
    ImageTooSmall,
    ImageTooLarge,
    EncodedTooLarge,
    CorruptImage,
    UnsupportedFormat,
    InvalidInput,
    Inference,
}

impl ErrorKind {
    /// A snake_case name that never changes (used in JSON error bodies and logs).
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorKind::ModelNotFound => "model_not_found",
            ErrorKind::ModelUnreadable => "model_unreadable",
            ErrorKind::NotOnnx => "not_onnx",
            ErrorKind::MissingContract => "missing_contract",
            ErrorKind::MalformedContract => "malformed_contract",
            ErrorKind::ContractMismatch => "contract_mismatch",
            ErrorKind::WrongModelKind => "wrong_model_kind",
            ErrorKind::ImageTooSmall => "image_too_small",
            ErrorKind::ImageTooLarge => "image_too_large",
            ErrorKind::EncodedTooLarge => "encoded_too_large",
            ErrorKind::CorruptImage => "corrupt_image",
            ErrorKind::UnsupportedFormat => "unsupported_format",
            ErrorKind::InvalidInput => "invalid_input",
            ErrorKind::Inference => "inference",
        }
    }

    /// Whether the error is about a model file (raised at load time) rather than about one input.
    pub fn is_model_error(self) -> bool {
        matches!(
            self,
            ErrorKind::ModelNotFound
                | ErrorKind::ModelUnreadable
                | ErrorKind::NotOnnx
                | ErrorKind::MissingContract
                | ErrorKind::MalformedContract
                | ErrorKind::ContractMismatch
                | ErrorKind::WrongModelKind
        )
    }
}

impl std::fmt::Display for ErrorKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Error {
    /// The stable classification of this error.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Error::ModelNotFound { .. } => ErrorKind::ModelNotFound,
            Error::ModelUnreadable { .. } => ErrorKind::ModelUnreadable,
            Error::NotOnnx { .. } => ErrorKind::NotOnnx,
            Error::MissingContract { .. } => ErrorKind::MissingContract,
            Error::MalformedContract { .. } => ErrorKind::MalformedContract,
            Error::ContractMismatch { .. } => ErrorKind::ContractMismatch,
            Error::WrongModelKind { .. } => ErrorKind::WrongModelKind,
            Error::ImageTooSmall { .. } => ErrorKind::ImageTooSmall,
            Error::ImageTooLarge { .. } => ErrorKind::ImageTooLarge,
            Error::EncodedTooLarge { .. } => ErrorKind::EncodedTooLarge,
            Error::CorruptImage { .. } => ErrorKind::CorruptImage,
            Error::UnsupportedFormat { .. } => ErrorKind::UnsupportedFormat,
            Error::InvalidInput { .. } => ErrorKind::InvalidInput,
            Error::Inference { .. } => ErrorKind::Inference,
        }
    }

    pub(crate) fn malformed(reason: impl Into<String>) -> Error {
        Error::MalformedContract {
            origin: None,
            reason: reason.into(),
        }
    }

    pub(crate) fn invalid_input(reason: impl Into<String>) -> Error {
        Error::InvalidInput {
            reason: reason.into(),
        }
    }

    /// Attaches the model file a contract error came from, so the message names it.
    pub(crate) fn with_origin(self, path: &std::path::Path) -> Error {
        match self {
            Error::MalformedContract {
                origin: None,
                reason,
            } => Error::MalformedContract {
                origin: Some(path.to_path_buf()),
                reason,
            },
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_name_the_file_and_the_problem() {
        let err = Error::ModelNotFound {
            path: PathBuf::from("models/nope.onnx"),
        };
        assert_eq!(err.to_string(), "model file not found: models/nope.onnx");
        assert_eq!(err.kind().as_str(), "model_not_found");
        assert!(err.kind().is_model_error());

        let err = Error::malformed("unknown version 7").with_origin(std::path::Path::new("m.onnx"));
        assert_eq!(
            err.to_string(),
            "malformed derain.contract in m.onnx: unknown version 7"
        );

        let err = Error::ImageTooLarge {
            width: 10_000,
            height: 10_000,
            max_pixels: 1_000,
        };
        assert!(err.to_string().contains("100000000 pixels"));
        assert!(!err.kind().is_model_error());
    }
}
