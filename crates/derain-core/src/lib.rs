//! The derain engine: a camera frame in, a rain-free frame and a steering angle out, on a plain
//! CPU, with tract.
//!
//! The HTTP server and the Python bindings are thin layers over this crate; the preprocessing
//! contract ([`Contract`]) is defined here once and read from every model's ONNX metadata.
//!
//! ```
//! use derain_core::{Contract, ErrorKind};
//! use image::{DynamicImage, RgbImage};
//!
//! let steering = Contract::default_steering();
//! let frame = steering.prepare_frame(&DynamicImage::ImageRgb8(RgbImage::new(400, 300)))?;
//! let yuv = steering.steering_input(&frame)?; // 1x3x66x200, what PilotNet reads
//! assert_eq!(yuv.len(), 3 * 66 * 200);
//!
//! let tiny = DynamicImage::ImageRgb8(RgbImage::new(100, 100));
//! let err = steering.prepare_frame(&tiny).unwrap_err();
//! assert_eq!(err.kind(), ErrorKind::ImageTooSmall);
//! # Ok::<(), derain_core::Error>(())
//! ```

mod bilinear_upsample;
pub mod contract;
mod derain;
mod direct_conv;
pub mod encode;
mod error;
mod exported_patterns;
pub mod full_frame;
mod history;
mod image_io;
#[cfg(feature = "libjpeg-turbo")]
mod jpeg;
mod kernels;
mod lane_conv;
mod model;
mod narrow_axis_ops;
mod optimize;
mod pipeline;
mod pointwise_conv;
pub mod profile;
pub mod resize;
pub mod rgb;
mod steer;
mod strided_conv;
mod strided_conv_transpose;
mod vector;
mod window_sum;

pub use contract::{Contract, ContractKind, FrameSpec, RoadCrop};
pub use derain::Derainer;
pub use error::{Error, ErrorKind, Result};
pub use history::{FrameHistory, HistoryReset};
pub use image_io::{decode_frame, decode_image, Limits};
pub use kernels::{apply_kernel_policy, KernelPolicy};
pub use model::{LoadOptions, ModelInfo};
pub use pipeline::{Pipeline, PipelineOutput, Timings};
pub use steer::Steerer;
pub use vector::VectorWidth;

/// Re-exported so callers name the same image types the API takes.
pub use image;
