//! Operations: liveness, readiness, metrics and what models are loaded.

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use crate::app::AppState;
use crate::error::ApiError;

/// Alive: the process answers. Says nothing about the models (see `/readyz`).
pub async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

/// Ready to take frames: the models are loaded (the server only listens once they are) and
/// shutdown has not begun.
pub async fn readyz(State(state): State<AppState>) -> Response {
    if state.is_draining() {
        return ApiError::ShuttingDown.into_response();
    }
    Json(json!({
        "status": "ready",
        "workers": state.pool.workers(),
        "queue_capacity": state.pool.queue_capacity(),
        "queue_depth": state.pool.queue_depth(),
        "idle_workers": state.pool.idle_workers(),
    }))
    .into_response()
}

pub async fn metrics(State(state): State<AppState>) -> Response {
    match state.metrics.render() {
        Ok(text) => (
            [(
                header::CONTENT_TYPE,
                "text/plain; version=0.0.4; charset=utf-8",
            )],
            text,
        )
            .into_response(),
        Err(err) => ApiError::Internal {
            reason: format!("rendering metrics: {err}"),
        }
        .into_response(),
    }
}

pub async fn models(State(state): State<AppState>) -> Json<serde_json::Value> {
    Json(state.models.clone())
}
