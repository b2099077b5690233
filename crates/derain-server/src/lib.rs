//! `derain-server`: HTTP and WebSocket access to the derain core.
//!
//! This crate only translates HTTP to core calls and back; decoding, limits and preprocessing
//! live in `derain-core`. The binary (`main.rs`) parses flags, loads the models and calls
//! [`app::serve`]; integration tests build the same [`app::AppState`] around the tiny fixture
//! models and serve it on an ephemeral port.

pub mod app;
pub mod error;
pub mod frame;
pub mod history;
pub mod metrics;
pub mod negotiate;
pub mod pool;
pub mod routes;
pub mod seconds;

pub use app::{app, serve, AppState, Settings};
pub use error::ApiError;
pub use pool::Engine;

/// The largest request body (and WebSocket message) by default (`--max-body`), 16 MiB.
pub const DEFAULT_MAX_BODY: usize = 16 * 1024 * 1024;
