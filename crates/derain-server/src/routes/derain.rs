//! `POST /derain`: one frame, or several in one multipart request, streamed back in order.

use std::convert::Infallible;
use std::hash::{BuildHasher, Hasher};
use std::sync::Arc;

use axum::body::{Body, Bytes};
use axum::extract::multipart::MultipartError;
use axum::extract::rejection::QueryRejection;
use axum::extract::{FromRequest, Multipart, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use base64::Engine as _;
use futures_util::future::BoxFuture;
use futures_util::{stream, StreamExt};
use http_body_util::LengthLimitError;
use serde::{Deserialize, Serialize};
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::{timeout_at, Instant};

use crate::app::AppState;
use crate::error::{ApiError, ErrorDetail};
use crate::frame::{FrameResult, FrameSummary, ImageFormat, Output, OutputSize};
use crate::history::SharedHistory;
use crate::negotiate::{negotiate, Representation};
use crate::pool::Ticket;

pub const STEERING_DERAINED_HEADER: HeaderName = HeaderName::from_static("x-steering-derained-deg");
pub const STEERING_RAW_HEADER: HeaderName = HeaderName::from_static("x-steering-raw-deg");
pub const FRAME_HEADER: HeaderName = HeaderName::from_static("x-frame");
/// With a temporal model: how its window was made (`repeated` for a single frame, `history;
/// frames=N` for the frames of a multi-frame request, which are consecutive).
pub const WINDOW_HEADER: HeaderName = HeaderName::from_static("x-window");
const SERVER_TIMING: HeaderName = HeaderName::from_static("server-timing");

/// `POST /derain?size=square|full`: the derained image is the contract's centre square (the
/// default) or the whole frame at its own size.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DerainQuery {
    #[serde(default)]
    size: OutputSize,
}

pub async fn derain(
    State(state): State<AppState>,
    query: Result<Query<DerainQuery>, QueryRejection>,
    request: Request,
) -> Response {
    let size = match query {
        Ok(Query(query)) => query.size,
        Err(rejection) => {
            return ApiError::BadQuery {
                reason: format!("{} (size is square or full)", rejection.body_text()),
            }
            .into_response()
        }
    };
    match handle(state, size, request).await {
        Ok(response) => response,
        Err(err) => err.into_response(),
    }
}

/// Why the whole frame is refused in a temporal model's stream: each square would be derained
/// without the frames before it, which the model was trained to read.
pub const FULL_FRAME_OF_A_STREAM: &str =
    "size=full is for single-frame models: a temporal model derains the contract's square \
     from the frames before it (ask for size=square)";

/// The whole frame is refused for a temporal model (see [`FULL_FRAME_OF_A_STREAM`]).
pub fn check_size(size: OutputSize, frames: usize) -> Result<(), ApiError> {
    if size == OutputSize::Full && frames > 1 {
        return Err(ApiError::BadQuery {
            reason: FULL_FRAME_OF_A_STREAM.to_owned(),
        });
    }
    Ok(())
}

async fn handle(state: AppState, size: OutputSize, request: Request) -> Result<Response, ApiError> {
    // One deadline for the whole request: reading the body past it is the client's fault (408),
    // processing past it the server's (503).
    let deadline = Instant::now() + state.timeout;
    let accept = request
        .headers()
        .get(header::ACCEPT)
        .and_then(|value| value.to_str().ok())
        .map(str::to_owned);
    let representation = negotiate(accept.as_deref()).ok_or_else(|| ApiError::NotAcceptable {
        accept: accept.clone().unwrap_or_default(),
    })?;
    check_size(size, state.pool.frames())?;
    let content_type = essence(request.headers());
    // Admitted before its body is read; the place is held until the response is complete.
    let upload = state.pool.admit_upload()?;

    let frames = if content_type == "multipart/form-data" {
        let multipart = Multipart::from_request(request, &state)
            .await
            .map_err(|rejection| ApiError::BadMultipart {
                reason: rejection.body_text(),
            })?;
        within(deadline, &state, read_frames(multipart, state.max_body)).await?
    } else {
        check_frame_type(&content_type)?;
        if let Some(length) = content_length(request.headers()) {
            // Refused before reading a byte of it.
            if length > state.max_body as u64 {
                return Err(ApiError::BodyTooLarge {
                    limit: state.max_body,
                });
            }
        }
        let body = within(
            deadline,
            &state,
            read_body(request.into_body(), state.max_body),
        )
        .await?;
        if body.is_empty() {
            return Err(ApiError::MissingFrame);
        }
        vec![body]
    };

    let format = match representation {
        Representation::Jpeg => ImageFormat::Jpeg,
        Representation::Png | Representation::Json => ImageFormat::Png,
    };
    let output = Output { format, size };
    let mut frames = frames.into_iter();
    let Some(first) = frames.next() else {
        return Err(ApiError::MissingFrame);
    };
    if frames.as_slice().is_empty() {
        // A frame alone: a temporal model sees it repeated (and `x-window: repeated` says so).
        let ticket = state.pool.try_submit(first, output, None)?;
        let result = finish(ticket, deadline, &state).await?;
        drop(upload);
        return Ok(single_response(&result, representation));
    }
    // The frames of one request are consecutive frames of one stream.
    let history = state.pool.new_history();
    // The first frame is admitted (or refused with 503) before any response byte goes out.
    let first = state.pool.try_submit(first, output, history.as_ref())?;
    Ok(streamed_response(
        state,
        first,
        frames.collect(),
        history,
        representation,
        output,
        upload,
    ))
}

/// Awaits a ticket until `deadline`.
async fn finish(
    ticket: Ticket,
    deadline: Instant,
    state: &AppState,
) -> Result<FrameResult, ApiError> {
    timeout_at(deadline, ticket.result())
        .await
        .map_err(|_| ApiError::ProcessingTimeout {
            secs: state.timeout.as_secs_f64(),
        })?
}

async fn within<T>(
    deadline: Instant,
    state: &AppState,
    read: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    timeout_at(deadline, read)
        .await
        .map_err(|_| ApiError::RequestTimeout {
            secs: state.timeout.as_secs_f64(),
        })?
}

/// `type/subtype` of the Content-Type, lower-cased, without parameters; empty when absent.
fn essence(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|value| value.to_str().ok())
        .and_then(|value| value.split(';').next())
        .map(|value| value.trim().to_ascii_lowercase())
        .unwrap_or_default()
}

fn content_length(headers: &HeaderMap) -> Option<u64> {
    headers
        .get(header::CONTENT_LENGTH)?
        .to_str()
        .ok()?
        .parse()
        .ok()
}

/// A frame may be declared as PNG or JPEG, as opaque bytes, or not at all (the core reads the
/// format from the bytes); any other declared type is refused before reading the body.
fn check_frame_type(content_type: &str) -> Result<(), ApiError> {
    match content_type {
        "" | "image/png" | "image/jpeg" | "image/jpg" | "application/octet-stream" => Ok(()),
        other => Err(ApiError::UnsupportedMediaType {
            content_type: other.to_owned(),
        }),
    }
}

async fn read_body(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    axum::body::to_bytes(body, limit).await.map_err(|err| {
        let err = err.into_inner();
        if err.is::<LengthLimitError>() {
            ApiError::BodyTooLarge { limit }
        } else {
            ApiError::BadBody {
                reason: err.to_string(),
            }
        }
    })
}

/// Every part must be a `frame`; anything else is a client mistake worth naming.
async fn read_frames(mut multipart: Multipart, limit: usize) -> Result<Vec<Bytes>, ApiError> {
    let multipart_error = |err: MultipartError| {
        if err.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::BodyTooLarge { limit }
        } else {
            ApiError::BadMultipart {
                reason: err.body_text(),
            }
        }
    };
    let mut frames = Vec::new();
    while let Some(field) = multipart.next_field().await.map_err(multipart_error)? {
        if field.name() != Some("frame") {
            return Err(ApiError::UnexpectedField {
                name: field.name().unwrap_or_default().to_owned(),
            });
        }
        if let Some(content_type) = field.content_type() {
            let content_type = content_type.to_ascii_lowercase();
            check_frame_type(content_type.split(';').next().unwrap_or_default().trim())?;
        }
        let bytes = field.bytes().await.map_err(multipart_error)?;
        if bytes.is_empty() {
            return Err(ApiError::MissingFrame);
        }
        frames.push(bytes);
    }
    if frames.is_empty() {
        return Err(ApiError::MissingFrame);
    }
    Ok(frames)
}

/// The JSON form of one result: angles, timings and the image in base64.
#[derive(Serialize)]
struct JsonResult<'a> {
    frame: usize,
    #[serde(flatten)]
    summary: FrameSummary,
    image: JsonImage<'a>,
}

#[derive(Serialize)]
struct JsonImage<'a> {
    content_type: &'a str,
    base64: String,
}

/// An NDJSON line for a frame that failed: its index, HTTP status and the usual error object.
#[derive(Serialize)]
struct JsonFailure {
    frame: usize,
    status: u16,
    error: ErrorDetail,
}

fn json_result(frame: usize, result: &FrameResult) -> JsonResult<'_> {
    JsonResult {
        frame,
        summary: result.summary(),
        image: JsonImage {
            content_type: result.format.content_type(),
            base64: base64::engine::general_purpose::STANDARD.encode(&result.image),
        },
    }
}

fn result_headers(result: &FrameResult) -> Vec<(HeaderName, String)> {
    let mut headers = vec![
        (
            STEERING_DERAINED_HEADER,
            result.steering_derained_deg.to_string(),
        ),
        (STEERING_RAW_HEADER, result.steering_raw_deg.to_string()),
        (SERVER_TIMING, result.timings.server_timing()),
    ];
    if let Some(window) = &result.window {
        headers.push((WINDOW_HEADER, window.header_value()));
    }
    headers
}

fn single_response(result: &FrameResult, representation: Representation) -> Response {
    let mut response = match representation {
        Representation::Json => axum::Json(json_result(0, result)).into_response(),
        Representation::Png | Representation::Jpeg => (
            [(header::CONTENT_TYPE, result.format.content_type())],
            result.image.clone(),
        )
            .into_response(),
    };
    for (name, value) in result_headers(result) {
        if let Ok(value) = HeaderValue::from_str(&value) {
            response.headers_mut().insert(name, value);
        }
    }
    response
}

/// Several frames: processed `workers` at a time, sent in request order as each is ready, as
/// `multipart/mixed` (one part per frame) or NDJSON (one line per frame). A frame that fails
/// becomes an error part or line; the others still arrive.
fn streamed_response(
    state: AppState,
    first: Ticket,
    rest: Vec<Bytes>,
    history: Option<Arc<SharedHistory>>,
    representation: Representation,
    output: Output,
    upload: OwnedSemaphorePermit,
) -> Response {
    let timeout = state.timeout;
    let window = state.pool.stream_window();
    let first: BoxFuture<'static, _> = {
        let state = state.clone();
        Box::pin(async move { finish(first, Instant::now() + timeout, &state).await })
    };
    let rest = stream::iter(rest).map(move |frame| -> BoxFuture<'static, _> {
        let state = state.clone();
        let history = history.clone();
        Box::pin(async move {
            let ticket = state.pool.submit(frame, output, history.as_ref()).await?;
            finish(ticket, Instant::now() + timeout, &state).await
        })
    });
    // `buffered` runs up to `window` frames at once and yields them in request order.
    // The request's frames stay in `rest` until the last is sent: so does its upload place.
    let results = stream::iter([first])
        .chain(rest)
        .buffered(window)
        .enumerate()
        .map(move |item| {
            let _held = &upload;
            item
        });

    match representation {
        Representation::Json => {
            let lines = results.map(|(index, result)| {
                let mut line = match result {
                    Ok(result) => serde_json::to_vec(&json_result(index, &result)),
                    Err(err) => serde_json::to_vec(&failure(index, &err)),
                }
                .unwrap_or_default();
                line.push(b'\n');
                Ok::<Bytes, Infallible>(Bytes::from(line))
            });
            (
                [(header::CONTENT_TYPE, "application/x-ndjson")],
                Body::from_stream(lines),
            )
                .into_response()
        }
        Representation::Png | Representation::Jpeg => {
            let boundary = boundary();
            let closing = Bytes::from(format!("--{boundary}--\r\n"));
            let content_type = format!("multipart/mixed; boundary={boundary}");
            let parts = results
                .map(move |(index, result)| Ok::<Bytes, Infallible>(part(&boundary, index, result)))
                .chain(stream::once(async move { Ok(closing) }));
            (
                [(header::CONTENT_TYPE, content_type)],
                Body::from_stream(parts),
            )
                .into_response()
        }
    }
}

fn failure(index: usize, err: &ApiError) -> JsonFailure {
    let (status, _) = err.status_and_code();
    JsonFailure {
        frame: index,
        status: status.as_u16(),
        error: err.body().error,
    }
}

/// One `multipart/mixed` part: the image with its angles as part headers, or the error JSON.
fn part(boundary: &str, index: usize, result: Result<FrameResult, ApiError>) -> Bytes {
    let (content_type, extra, body) = match result {
        Ok(result) => {
            let extra: String = result_headers(&result)
                .iter()
                .map(|(name, value)| format!("{name}: {value}\r\n"))
                .collect();
            (result.format.content_type(), extra, result.image)
        }
        Err(err) => {
            let failure = failure(index, &err);
            let extra = format!("x-status: {}\r\n", failure.status);
            let body = serde_json::to_vec(&failure).unwrap_or_default();
            ("application/json", extra, Bytes::from(body))
        }
    };
    let mut part = format!(
        "--{boundary}\r\ncontent-type: {content_type}\r\n{FRAME_HEADER}: {index}\r\n{extra}content-length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    part.extend_from_slice(&body);
    part.extend_from_slice(b"\r\n");
    Bytes::from(part)
}

/// A boundary that cannot be guessed or collide with image bytes by accident (128 random bits
/// from the standard library's per-process random hasher keys).
fn boundary() -> String {
    let random = || {
        std::collections::hash_map::RandomState::new()
            .build_hasher()
            .finish()
    };
    format!("derain-{:016x}{:016x}", random(), random())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_types() {
        for ok in ["", "image/png", "image/jpeg", "application/octet-stream"] {
            assert!(check_frame_type(ok).is_ok(), "{ok}");
        }
        for refused in ["text/plain", "image/gif", "application/json"] {
            let err = check_frame_type(refused).unwrap_err();
            assert_eq!(err.status_and_code().0, StatusCode::UNSUPPORTED_MEDIA_TYPE);
        }
    }

    #[test]
    fn boundaries_differ() {
        assert_ne!(boundary(), boundary());
        assert!(boundary().len() > 32);
    }
}
