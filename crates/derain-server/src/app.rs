//! The route table, the state every handler shares, and serving with graceful shutdown.

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::serve::ListenerExt;
use axum::Router;
use derain_core::Limits;
use tokio::net::TcpListener;
use tokio::sync::{watch, Semaphore};
use tower_http::trace::TraceLayer;

use crate::error::ApiError;
use crate::metrics::Metrics;
use crate::pool::{Engine, Pool};
use crate::routes;

/// How long shutdown waits for open WebSocket streams to flush their in-flight frames.
const STREAM_DRAIN_GRACE: Duration = Duration::from_secs(10);

/// The server's knobs (the CLI's flags, minus the model paths).
#[derive(Debug, Clone)]
pub struct Settings {
    pub workers: usize,
    pub queue: usize,
    pub max_body: usize,
    pub limits: Limits,
    pub timeout: Duration,
    /// WebSocket streams open at once; the next upgrade is answered 503 (`--max-streams`).
    pub max_streams: usize,
    /// Serve the live page at `/` and `/demo` (off with `--no-page`).
    pub page: bool,
}

/// What every handler sees. Cheap to clone.
#[derive(Clone)]
pub struct AppState(Arc<Shared>);

pub struct Shared {
    pub pool: Pool,
    pub metrics: Arc<Metrics>,
    /// `GET /models`: what the loaded models say about themselves.
    pub models: serde_json::Value,
    pub max_body: usize,
    pub timeout: Duration,
    pub page: bool,
    pub max_streams: usize,
    /// One permit per stream that may open (`max_streams`), held for its lifetime.
    pub stream_slots: Arc<Semaphore>,
    draining: watch::Sender<bool>,
    open_streams: watch::Sender<usize>,
}

impl std::ops::Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl AppState {
    /// Starts the worker pool over `engine`.
    pub fn new(
        engine: Arc<dyn Engine>,
        models: serde_json::Value,
        settings: Settings,
    ) -> anyhow::Result<AppState> {
        // Every deadline is `now + timeout`: bounded here, it can never overflow an `Instant`.
        anyhow::ensure!(
            !settings.timeout.is_zero() && settings.timeout <= crate::seconds::MAX,
            "the request timeout must be above 0 and at most a day, got {:?}",
            settings.timeout
        );
        anyhow::ensure!(
            settings.max_streams > 0,
            "at least one stream must be allowed (max_streams is 0)"
        );
        let metrics = Arc::new(Metrics::new()?);
        let pool = Pool::start(
            engine,
            settings.limits,
            settings.workers,
            settings.queue,
            Arc::clone(&metrics),
        )?;
        Ok(AppState(Arc::new(Shared {
            pool,
            metrics,
            models,
            max_body: settings.max_body,
            timeout: settings.timeout,
            page: settings.page,
            max_streams: settings.max_streams,
            stream_slots: Arc::new(Semaphore::new(settings.max_streams)),
            draining: watch::channel(false).0,
            open_streams: watch::channel(0).0,
        })))
    }

    /// Whether graceful shutdown has begun (readiness turns false, streams wind down).
    pub fn is_draining(&self) -> bool {
        *self.draining.borrow()
    }

    /// Resolves once shutdown begins; streams select on it to stop reading and flush.
    pub fn drained(&self) -> impl Future<Output = ()> + Send + 'static {
        let mut receiver = self.draining.subscribe();
        async move {
            // An error means the state is gone, which is shutdown too.
            let _ = receiver.wait_for(|draining| *draining).await;
        }
    }

    fn begin_draining(&self) {
        self.draining.send_replace(true);
    }

    /// Counts an open WebSocket stream until the guard drops.
    pub fn open_stream(&self) -> StreamGuard {
        self.open_streams.send_modify(|open| *open += 1);
        self.metrics.streams_active.inc();
        StreamGuard(self.clone())
    }

    async fn wait_for_streams(&self, grace: Duration) {
        let mut open = self.open_streams.subscribe();
        let _ = tokio::time::timeout(grace, open.wait_for(|open| *open == 0)).await;
    }
}

/// Held by a stream handler for its lifetime.
pub struct StreamGuard(AppState);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.open_streams.send_modify(|open| *open -= 1);
        self.0.metrics.streams_active.dec();
    }
}

/// The route table.
/// `GET /models`: what the loaded models say about themselves, and the window a stream feeds
/// the deraining model (`frames`: 1, or K for a temporal model).
pub fn models_json(pipeline: &derain_core::Pipeline) -> serde_json::Value {
    serde_json::json!({
        "derain": pipeline.derainer().info(),
        "steering": pipeline.steerer().info(),
        "frames": pipeline.frames(),
    })
}

pub fn app(state: AppState) -> Router {
    let mut router = Router::new();
    if state.page {
        router = router
            .route("/", get(routes::page::page))
            .route("/demo", get(routes::page::page))
            .route("/demo/sample.json", get(routes::page::sample_manifest))
            .route("/demo/sample/{name}", get(routes::page::sample_frame));
    }
    router
        .route("/derain", post(routes::derain::derain))
        .route("/stream", get(routes::stream::stream))
        .route("/healthz", get(routes::ops::healthz))
        .route("/readyz", get(routes::ops::readyz))
        .route("/metrics", get(routes::ops::metrics))
        .route("/models", get(routes::ops::models))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // Multipart bodies are limited by this; single-frame bodies are read with the same limit
        // by the handler, which answers with a JSON 413 instead of axum's plain-text one.
        .layer(DefaultBodyLimit::max(state.max_body))
        .layer(middleware::from_fn_with_state(
            state.clone(),
            record_request,
        ))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}

/// Serves `state` on `listener` until `signal` resolves, then stops accepting, lets in-flight
/// requests finish and gives open streams a grace period to flush.
pub async fn serve(
    listener: TcpListener,
    state: AppState,
    signal: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let draining = state.clone();
    // Replies go out as soon as they are written: Nagle's algorithm would hold a reply's last
    // segment back until the client acknowledges the ones before it.
    let listener = listener.tap_io(|stream| {
        if let Err(err) = stream.set_nodelay(true) {
            tracing::warn!("cannot set TCP_NODELAY on a connection: {err}");
        }
    });
    axum::serve(listener, app(state.clone()))
        .with_graceful_shutdown(async move {
            signal.await;
            tracing::info!("shutting down: finishing in-flight requests");
            draining.begin_draining();
        })
        .await?;
    state.wait_for_streams(STREAM_DRAIN_GRACE).await;
    Ok(())
}

async fn record_request(
    State(state): State<AppState>,
    matched: Option<MatchedPath>,
    request: Request,
    next: Next,
) -> Response {
    // Unmatched paths share one label so scanners cannot blow up the metric's cardinality.
    let route = matched.map_or_else(|| "unmatched".to_owned(), |m| m.as_str().to_owned());
    let method = request.method().clone();
    let started = Instant::now();
    let response = next.run(request).await;
    state
        .metrics
        .http_requests
        .with_label_values(&[route.as_str(), method.as_str(), response.status().as_str()])
        .inc();
    state
        .metrics
        .http_duration
        .with_label_values(&[route.as_str()])
        .observe(started.elapsed().as_secs_f64());
    response
}

async fn not_found(request: Request) -> Response {
    ApiError::NotFound {
        path: request.uri().path().to_owned(),
    }
    .into_response()
}

async fn method_not_allowed() -> Response {
    ApiError::MethodNotAllowed.into_response()
}
