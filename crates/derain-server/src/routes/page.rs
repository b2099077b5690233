//! `GET /` and `/demo`: the live page, and the built-in sample clip it can play.
//!
//! The page (one HTML file with its CSS and JavaScript, embedded in the binary: no CDN, no build
//! step) opens `/stream`, sends frames from a video file, the webcam or the sample, and shows the
//! rainy input beside the derained output with both steering angles, frames/s, latency and the
//! frames the `latest` policy dropped. `--no-page` leaves these routes out (they answer 404).

use axum::extract::rejection::PathRejection;
use axum::extract::Path;
use axum::http::header;
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use serde_json::json;

use crate::error::ApiError;

const PAGE: &str = include_str!("../../assets/page.html");

/// Frames the sample plays per second (the recording's 10 Hz, every second frame shown at half).
const SAMPLE_FPS: u32 = 10;

/// A rainy stretch of the held-out test town (town05, heavy rain, every second frame of 60..106),
/// 384x288 JPEG, made from `derain data generate --preset cpu`.
const SAMPLE: [&[u8]; 24] = [
    include_bytes!("../../assets/sample/00.jpg"),
    include_bytes!("../../assets/sample/01.jpg"),
    include_bytes!("../../assets/sample/02.jpg"),
    include_bytes!("../../assets/sample/03.jpg"),
    include_bytes!("../../assets/sample/04.jpg"),
    include_bytes!("../../assets/sample/05.jpg"),
    include_bytes!("../../assets/sample/06.jpg"),
    include_bytes!("../../assets/sample/07.jpg"),
    include_bytes!("../../assets/sample/08.jpg"),
    include_bytes!("../../assets/sample/09.jpg"),
    include_bytes!("../../assets/sample/10.jpg"),
    include_bytes!("../../assets/sample/11.jpg"),
    include_bytes!("../../assets/sample/12.jpg"),
    include_bytes!("../../assets/sample/13.jpg"),
    include_bytes!("../../assets/sample/14.jpg"),
    include_bytes!("../../assets/sample/15.jpg"),
    include_bytes!("../../assets/sample/16.jpg"),
    include_bytes!("../../assets/sample/17.jpg"),
    include_bytes!("../../assets/sample/18.jpg"),
    include_bytes!("../../assets/sample/19.jpg"),
    include_bytes!("../../assets/sample/20.jpg"),
    include_bytes!("../../assets/sample/21.jpg"),
    include_bytes!("../../assets/sample/22.jpg"),
    include_bytes!("../../assets/sample/23.jpg"),
];

pub async fn page() -> Html<&'static str> {
    Html(PAGE)
}

/// `GET /demo/sample.json`: the sample's frame URLs and rate.
pub async fn sample_manifest() -> Json<serde_json::Value> {
    let frames: Vec<String> = (0..SAMPLE.len())
        .map(|i| format!("/demo/sample/{i}.jpg"))
        .collect();
    Json(json!({"fps": SAMPLE_FPS, "frames": frames, "source": "town05 heavy rain (generated)"}))
}

/// `GET /demo/sample/{n}.jpg`: one JPEG frame of the sample.
pub async fn sample_frame(name: Result<Path<String>, PathRejection>) -> Response {
    // A name axum cannot decode (not UTF-8 once percent-decoded) names no frame either: the
    // same JSON 404 instead of axum's plain-text 400.
    let Ok(Path(name)) = name else {
        return ApiError::NotFound {
            path: "/demo/sample/ (a name that is not UTF-8)".to_string(),
        }
        .into_response();
    };
    let frame = name
        .strip_suffix(".jpg")
        .and_then(|n| n.parse::<usize>().ok())
        .and_then(|n| SAMPLE.get(n));
    match frame {
        Some(bytes) => ([(header::CONTENT_TYPE, "image/jpeg")], *bytes).into_response(),
        None => ApiError::NotFound {
            path: format!("/demo/sample/{name}"),
        }
        .into_response(),
    }
}
