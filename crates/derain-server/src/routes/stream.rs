//! `GET /stream`: a WebSocket live feed.
//!
//! Binary messages in are frames, numbered from 0 in arrival order. For each processed frame
//! the server sends a JSON text message (frame number, both angles, latency, frames dropped so
//! far) and then the derained image as a binary message, in frame order. A frame that fails
//! gets a JSON text message with an `error` object instead, and the stream goes on.
//!
//! With a temporal model, the connection keeps one history (its frames in order, see
//! [`crate::history`]): each derained frame is made with the frames before it that were
//! derained; frames the `latest` policy drops never enter it, so its order holds. The text
//! message then says what the window held (`window`).
//!
//! A stream holds one of `--max-streams` places, so a client that stops talking must not keep
//! it. The server pings every half `--timeout`; at a ping, a stream whose client it is waiting on
//! and from which nothing, not even a pong, has come for `--timeout` is closed (1008), so a
//! silent client goes within one and a half timeouts. Like a POST's body, each message must so
//! arrive within `--timeout` (a browser cannot answer a ping in the middle of one). A result
//! the client does not take within `--timeout` drops the connection. A message over
//! `--max-body` is answered with a 413 `body_too_large` failure and the stream closes (1009).
//!
//! Up to [`Pool::stream_window`](crate::pool::Pool::stream_window) frames of one stream are in
//! the workers at once, so one stream uses every core. Beyond that, the policy decides:
//! `latest` keeps only the newest waiting frame and drops (counts and reports) older ones, so a
//! live feed never falls behind; `all` stops reading the socket until a frame finishes, so TCP
//! slows the sender down and no frame is lost.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::rejection::QueryRejection;
use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::response::{IntoResponse, Response};
use futures_util::stream::FuturesOrdered;
use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};

use crate::app::AppState;
use crate::error::{ApiError, ErrorDetail};
use crate::frame::{FrameResult, ImageFormat, Output, OutputSize, TimingsMs, WindowUse};
use crate::routes::derain::check_size;

/// WebSocket close code 1001: the server is going away.
const CLOSE_GOING_AWAY: u16 = 1001;
/// 1008: the client broke the stream's rules (here: silent past the timeout).
const CLOSE_POLICY_VIOLATION: u16 = 1008;
/// 1009: a message too big to process.
const CLOSE_MESSAGE_TOO_BIG: u16 = 1009;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Policy {
    #[default]
    Latest,
    All,
}

#[derive(Debug, Clone, Copy, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StreamFormat {
    #[default]
    Png,
    Jpeg,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    #[serde(default)]
    policy: Policy,
    #[serde(default)]
    format: StreamFormat,
    #[serde(default)]
    size: OutputSize,
}

pub async fn stream(
    State(state): State<AppState>,
    query: Result<Query<StreamQuery>, QueryRejection>,
    upgrade: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let query = match query {
        Ok(Query(query)) => query,
        Err(rejection) => {
            return ApiError::BadQuery {
                reason: format!(
                    "{} (policy is latest or all, format is png or jpeg, size is square or full)",
                    rejection.body_text()
                ),
            }
            .into_response()
        }
    };
    if let Err(refused) = check_size(query.size, state.pool.frames()) {
        return refused.into_response();
    }
    let upgrade = match upgrade {
        Ok(upgrade) => upgrade,
        Err(rejection) => {
            return ApiError::UpgradeRequired {
                reason: rejection.body_text(),
            }
            .into_response()
        }
    };
    if state.is_draining() {
        return ApiError::ShuttingDown.into_response();
    }
    // A place among the streams, taken before the upgrade and held until the stream ends: each
    // open stream may hold its window of frames, so their number bounds the memory streams take.
    let Ok(slot) = Arc::clone(&state.stream_slots).try_acquire_owned() else {
        return ApiError::TooManyStreams {
            limit: state.max_streams,
        }
        .into_response();
    };
    let output = Output {
        format: match query.format {
            StreamFormat::Png => ImageFormat::Png,
            StreamFormat::Jpeg => ImageFormat::Jpeg,
        },
        size: query.size,
    };
    upgrade
        .max_message_size(state.max_body)
        .max_frame_size(state.max_body)
        .on_upgrade(move |socket| async move {
            run(socket, state, query.policy, output).await;
            drop(slot);
        })
}

/// The text message sent before each derained image.
#[derive(Serialize)]
struct FrameMessage {
    frame: u64,
    steering_derained_deg: f32,
    steering_raw_deg: f32,
    /// From the frame's arrival to its result being sent, in milliseconds.
    latency_ms: f64,
    /// Frames this stream has dropped so far (`latest` policy).
    dropped: u64,
    timings_ms: TimingsMs,
    /// A temporal model's window: the distinct frames it held, and any reset.
    #[serde(skip_serializing_if = "Option::is_none")]
    window: Option<WindowUse>,
}

/// The text message sent instead, when a frame fails or a message is not a frame.
#[derive(Serialize)]
struct FailureMessage {
    #[serde(skip_serializing_if = "Option::is_none")]
    frame: Option<u64>,
    status: u16,
    dropped: u64,
    error: ErrorDetail,
}

struct Waiting {
    number: u64,
    arrived: Instant,
    bytes: Bytes,
}

struct Done {
    number: u64,
    arrived: Instant,
    result: Result<FrameResult, ApiError>,
}

async fn run(socket: WebSocket, state: AppState, policy: Policy, output: Output) {
    let _open = state.open_stream();
    let (mut socket_sink, mut source) = socket.split();
    let window = state.pool.stream_window();
    let history = state.pool.new_history();
    let mut waiting: VecDeque<Waiting> = VecDeque::new();
    let mut in_flight = FuturesOrdered::new();
    let mut next_number = 0u64;
    let mut dropped = 0u64;
    let mut reading = true;
    let mut draining = false;
    let shutdown = state.drained();
    tokio::pin!(shutdown);
    // When the client was last heard from, counting only the time the server waits on it.
    let mut heard = Instant::now();
    // never a zero period (`interval_at` panics on one), whatever `--timeout` is
    let ping_every = (state.timeout / 2).max(std::time::Duration::from_millis(1));
    let mut pings = tokio::time::interval_at(tokio::time::Instant::now() + ping_every, ping_every);
    pings.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let sink = &mut TimedSink {
        sink: &mut socket_sink,
        timeout: state.timeout,
    };

    loop {
        if !reading && waiting.is_empty() && in_flight.is_empty() {
            break;
        }
        let room = in_flight.len() < window;
        let can_read = reading
            && match policy {
                Policy::Latest => true,
                // Stop reading (TCP back-pressure) once the window and one spare frame are full.
                Policy::All => waiting.len() + in_flight.len() < window + 1,
            };
        let next_bytes = waiting.front().filter(|_| room).map(|w| w.bytes.clone());
        let submit = {
            let pool = &state.pool;
            let history = history.as_ref();
            async move {
                match next_bytes {
                    Some(bytes) => pool.submit(bytes, output, history).await,
                    None => std::future::pending().await,
                }
            }
        };

        tokio::select! {
            // Finished frames first: delivering results is what keeps latency down.
            biased;
            Some(done) = in_flight.next(), if !in_flight.is_empty() => {
                if send_result(sink, done, dropped).await.is_err() {
                    return;
                }
            }
            submitted = submit => {
                let Some(frame) = waiting.pop_front() else { continue };
                match submitted {
                    Ok(ticket) => in_flight.push_back(async move {
                        Done { number: frame.number, arrived: frame.arrived, result: ticket.result().await }
                    }),
                    Err(err) => {
                        let done = Done { number: frame.number, arrived: frame.arrived, result: Err(err) };
                        if send_result(sink, done, dropped).await.is_err() {
                            return;
                        }
                    }
                }
            }
            message = source.next(), if can_read => match message.inspect(|_| heard = Instant::now()) {
                Some(Ok(Message::Binary(bytes))) => {
                    state.metrics.stream_frames.inc();
                    if policy == Policy::Latest && !waiting.is_empty() {
                        // A newer frame makes the waiting one stale: drop it rather than fall behind.
                        dropped += waiting.len() as u64;
                        state.metrics.stream_dropped.inc_by(waiting.len() as u64);
                        waiting.clear();
                    }
                    waiting.push_back(Waiting { number: next_number, arrived: Instant::now(), bytes });
                    next_number += 1;
                }
                Some(Ok(Message::Text(_))) => {
                    if send_failure(sink, None, &ApiError::TextMessage, dropped).await.is_err() {
                        return;
                    }
                }
                // Pings are answered by the WebSocket layer itself.
                Some(Ok(Message::Ping(_) | Message::Pong(_))) => {}
                // The client closed: the layer has queued the reply, which closing sends.
                Some(Ok(Message::Close(_))) => {
                    sink.close().await;
                    return;
                }
                Some(Err(err)) if is_message_too_long(&err) => {
                    let err = ApiError::MessageTooLarge { limit: state.max_body };
                    let _ = send_failure(sink, None, &err, dropped).await;
                    sink.close_with(CLOSE_MESSAGE_TOO_BIG, "message too big").await;
                    return;
                }
                // The client vanished or broke the protocol: nobody is left to receive results.
                Some(Err(_)) | None => return,
            },
            _ = pings.tick() => {
                if !can_read {
                    // The server, not the client, is what the stream waits on.
                    heard = Instant::now();
                } else if heard.elapsed() >= state.timeout {
                    let reason = format!("nothing received for {:?}", state.timeout);
                    sink.close_with(CLOSE_POLICY_VIOLATION, &reason).await;
                    return;
                }
                if sink.send(Message::Ping(Bytes::new())).await.is_err() {
                    return;
                }
            }
            () = &mut shutdown, if !draining => {
                // Stop taking frames, finish the ones already received, then say goodbye.
                draining = true;
                reading = false;
            }
        }
    }
    if draining {
        sink.close_with(CLOSE_GOING_AWAY, "server shutting down")
            .await;
    }
}

/// The sending half of a stream, where every send gives up after the timeout: a client that
/// takes no results must not hold its place (and its finished frames) forever.
struct TimedSink<'a> {
    sink: &'a mut futures_util::stream::SplitSink<WebSocket, Message>,
    timeout: std::time::Duration,
}

impl TimedSink<'_> {
    async fn send(&mut self, message: Message) -> Result<(), axum::Error> {
        match tokio::time::timeout(self.timeout, self.sink.send(message)).await {
            Ok(sent) => sent,
            Err(_) => Err(axum::Error::new(
                "the client took no message within the timeout",
            )),
        }
    }

    /// Sends the close frame (best effort: the stream ends either way).
    async fn close_with(&mut self, code: u16, reason: &str) {
        let close = Message::Close(Some(CloseFrame {
            code,
            reason: reason.into(),
        }));
        let _ = self.send(close).await;
    }

    /// Flushes what the WebSocket layer queued (the reply to the client's close) and closes.
    async fn close(&mut self) {
        let _ = tokio::time::timeout(self.timeout, self.sink.close()).await;
    }
}

/// Whether a read failed because the message is over `--max-body` (the WebSocket layer's
/// capacity limit), which the client is told about, unlike a vanished peer.
fn is_message_too_long(err: &axum::Error) -> bool {
    use tokio_tungstenite::tungstenite::error::{CapacityError, Error as WsError};
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(err);
    while let Some(e) = source {
        if let Some(WsError::Capacity(CapacityError::MessageTooLong { .. })) =
            e.downcast_ref::<WsError>()
        {
            return true;
        }
        source = e.source();
    }
    false
}

async fn send_result(
    sink: &mut TimedSink<'_>,
    done: Done,
    dropped: u64,
) -> Result<(), axum::Error> {
    match done.result {
        Ok(result) => {
            let message = FrameMessage {
                frame: done.number,
                steering_derained_deg: result.steering_derained_deg,
                steering_raw_deg: result.steering_raw_deg,
                latency_ms: done.arrived.elapsed().as_secs_f64() * 1e3,
                dropped,
                timings_ms: result.timings.as_millis(),
                window: result.window,
            };
            let text = serde_json::to_string(&message).unwrap_or_default();
            sink.send(Message::Text(text.into())).await?;
            sink.send(Message::Binary(result.image)).await
        }
        Err(err) => send_failure(sink, Some(done.number), &err, dropped).await,
    }
}

async fn send_failure(
    sink: &mut TimedSink<'_>,
    frame: Option<u64>,
    err: &ApiError,
    dropped: u64,
) -> Result<(), axum::Error> {
    let message = FailureMessage {
        frame,
        status: err.status_and_code().0.as_u16(),
        dropped,
        error: err.body().error,
    };
    let text = serde_json::to_string(&message).unwrap_or_default();
    sink.send(Message::Text(text.into())).await
}
