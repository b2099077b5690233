//! Every way a request can fail, and the one table that turns each into an HTTP status and a
//! JSON body `{"error": {"code": "...", "message": "..."}}`.
//!
//! Clients branch on `code` (stable snake_case, documented in `openapi.yaml`), people read
//! `message`. Core errors keep the core's own code (`derain_core::ErrorKind::as_str`), so the
//! server and the Python bindings name a problem the same way.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use derain_core::ErrorKind;
use serde::Serialize;

/// Seconds a client is told to wait before retrying an overloaded server: about one frame's
/// worth of queue drain, rounded up to the header's whole-second resolution.
pub const RETRY_AFTER_SECS: u64 = 1;

/// A failed request: what went wrong, in terms the client can act on.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The core refused the frame (bad image, too many pixels, ...) or failed to run it.
    #[error(transparent)]
    Core(#[from] derain_core::Error),

    #[error("request body exceeds the limit of {limit} bytes")]
    BodyTooLarge { limit: usize },

    #[error("unsupported content type {content_type:?}: send image/png, image/jpeg or multipart/form-data with `frame` fields")]
    UnsupportedMediaType { content_type: String },

    /// A text message on `/stream`, where every frame is one binary message.
    #[error("a text message is not a frame: send each frame as one binary message holding a PNG or JPEG")]
    TextMessage,

    /// A `/stream` message over `--max-body`; the stream closes after saying so (code 1009).
    #[error("stream message exceeds the limit of {limit} bytes")]
    MessageTooLarge { limit: usize },

    #[error("none of the types in Accept ({accept:?}) can be produced: image/png, image/jpeg, application/json, application/x-ndjson and multipart/mixed are offered")]
    NotAcceptable { accept: String },

    #[error("unexpected multipart field {name:?}: every part must be named `frame`")]
    UnexpectedField { name: String },

    #[error("the request holds no frame: send a PNG or JPEG body, or multipart `frame` fields")]
    MissingFrame,

    #[error("could not read the request body: {reason}")]
    BadBody { reason: String },

    #[error("GET /stream is a WebSocket endpoint: {reason}")]
    UpgradeRequired { reason: String },

    #[error("malformed multipart body: {reason}")]
    BadMultipart { reason: String },

    #[error("invalid query: {reason}")]
    BadQuery { reason: String },

    #[error("the request body did not arrive within {secs:.1} s")]
    RequestTimeout { secs: f64 },

    #[error("the frame was not processed within {secs:.1} s; retry later")]
    ProcessingTimeout { secs: f64 },

    #[error("all {workers} inference workers are busy and the queue of {queue} frames is full; retry later")]
    Overloaded { workers: usize, queue: usize },

    #[error("{limit} request bodies are already being received or processed; retry later")]
    TooManyUploads { limit: usize },

    #[error(
        "all {limit} streams the server takes are open; retry later (the deployer's --max-streams)"
    )]
    TooManyStreams { limit: usize },

    #[error("the server is shutting down")]
    ShuttingDown,

    #[error("no route for {path}")]
    NotFound { path: String },

    #[error("method not allowed on this route")]
    MethodNotAllowed,

    #[error("internal error: {reason}")]
    Internal { reason: String },
}

impl ApiError {
    /// THE table: status and stable code for every error.
    pub fn status_and_code(&self) -> (StatusCode, &'static str) {
        match self {
            ApiError::Core(err) => core_status_and_code(err.kind()),
            ApiError::BodyTooLarge { .. } | ApiError::MessageTooLarge { .. } => {
                (StatusCode::PAYLOAD_TOO_LARGE, "body_too_large")
            }
            ApiError::UnsupportedMediaType { .. } | ApiError::TextMessage => {
                (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
            }
            ApiError::NotAcceptable { .. } => (StatusCode::NOT_ACCEPTABLE, "not_acceptable"),
            ApiError::UnexpectedField { .. } => (StatusCode::BAD_REQUEST, "unexpected_field"),
            ApiError::MissingFrame => (StatusCode::BAD_REQUEST, "missing_frame"),
            ApiError::BadMultipart { .. } => (StatusCode::BAD_REQUEST, "bad_multipart"),
            ApiError::BadBody { .. } => (StatusCode::BAD_REQUEST, "bad_body"),
            ApiError::UpgradeRequired { .. } => (StatusCode::UPGRADE_REQUIRED, "upgrade_required"),
            ApiError::BadQuery { .. } => (StatusCode::BAD_REQUEST, "bad_query"),
            ApiError::RequestTimeout { .. } => (StatusCode::REQUEST_TIMEOUT, "request_timeout"),
            ApiError::ProcessingTimeout { .. } => {
                (StatusCode::SERVICE_UNAVAILABLE, "processing_timeout")
            }
            ApiError::Overloaded { .. }
            | ApiError::TooManyUploads { .. }
            | ApiError::TooManyStreams { .. } => (StatusCode::SERVICE_UNAVAILABLE, "overloaded"),
            ApiError::ShuttingDown => (StatusCode::SERVICE_UNAVAILABLE, "shutting_down"),
            ApiError::NotFound { .. } => (StatusCode::NOT_FOUND, "not_found"),
            ApiError::MethodNotAllowed => (StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed"),
            ApiError::Internal { .. } => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
        }
    }

    /// The JSON body, also sent as a WebSocket text message when one stream frame fails.
    pub fn body(&self) -> ErrorBody {
        let (_, code) = self.status_and_code();
        ErrorBody {
            error: ErrorDetail {
                code,
                message: self.to_string(),
            },
        }
    }

    /// Whether retrying the same request later can succeed (the client did nothing wrong).
    fn is_retryable(&self) -> bool {
        matches!(
            self,
            ApiError::Overloaded { .. }
                | ApiError::TooManyUploads { .. }
                | ApiError::TooManyStreams { .. }
                | ApiError::ProcessingTimeout { .. }
                | ApiError::ShuttingDown
        )
    }
}

/// The part of the table for the core's errors: what the client sent decides the status.
fn core_status_and_code(kind: ErrorKind) -> (StatusCode, &'static str) {
    let status = match kind {
        ErrorKind::ImageTooLarge | ErrorKind::EncodedTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
        ErrorKind::UnsupportedFormat => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        ErrorKind::CorruptImage | ErrorKind::InvalidInput => StatusCode::BAD_REQUEST,
        ErrorKind::ImageTooSmall => StatusCode::UNPROCESSABLE_ENTITY,
        // Inference failures and model errors (which cannot reach a request: models load at
        // start-up) are the server's fault.
        _ => StatusCode::INTERNAL_SERVER_ERROR,
    };
    (status, kind.as_str())
}

/// `{"error": {"code": ..., "message": ...}}`
#[derive(Debug, Serialize)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize)]
pub struct ErrorDetail {
    pub code: &'static str,
    pub message: String,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, code) = self.status_and_code();
        if status.is_server_error() {
            tracing::warn!(code, error = %self, "request failed");
        } else {
            tracing::debug!(code, error = %self, "request refused");
        }
        let mut response = (status, axum::Json(self.body())).into_response();
        if self.is_retryable() {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(RETRY_AFTER_SECS));
        }
        if matches!(self, ApiError::UpgradeRequired { .. }) {
            // RFC 9110: a 426 names the protocol to upgrade to; RFC 6455: and the WebSocket
            // version the server speaks (a client sending another one learns it here).
            let headers = response.headers_mut();
            headers.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
            headers.insert(
                header::SEC_WEBSOCKET_VERSION,
                HeaderValue::from_static("13"),
            );
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overload_is_503_with_retry_after_and_a_json_body() {
        let response = ApiError::Overloaded {
            workers: 2,
            queue: 4,
        }
        .into_response();
        assert_eq!(response.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(response.headers()[header::RETRY_AFTER], "1");
        assert_eq!(response.headers()[header::CONTENT_TYPE], "application/json");
    }

    #[test]
    fn core_errors_keep_the_core_code_and_map_by_what_the_client_sent() {
        let err = ApiError::from(derain_core::Error::ImageTooLarge {
            width: 100_000,
            height: 100_000,
            max_pixels: 1_000,
        });
        assert_eq!(
            err.status_and_code(),
            (StatusCode::PAYLOAD_TOO_LARGE, "image_too_large")
        );
        let body = serde_json::to_value(err.body()).unwrap();
        assert_eq!(body["error"]["code"], "image_too_large");
        assert!(body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("exceeds the limit"));
    }

    #[test]
    fn client_mistakes_are_not_retryable() {
        let response = ApiError::MissingFrame.into_response();
        assert_eq!(response.status(), StatusCode::BAD_REQUEST);
        assert!(response.headers().get(header::RETRY_AFTER).is_none());
    }
}
