//! The live page and its sample clip: served at / and /demo, and gone with `--no-page`.

mod common;

use axum::body::Body;
use axum::http::{header, Request, StatusCode};
use common::{models_json, pipeline, settings};
use derain_server::{app, AppState, Settings};
use http_body_util::BodyExt;
use tower::ServiceExt;

fn state(page: bool) -> AppState {
    AppState::new(pipeline(), models_json(), Settings { page, ..settings() }).unwrap()
}

async fn get(state: &AppState, uri: &str) -> (StatusCode, String, Vec<u8>) {
    let response = app(state.clone())
        .oneshot(Request::get(uri).body(Body::empty()).unwrap())
        .await
        .unwrap();
    let status = response.status();
    let content_type = response
        .headers()
        .get(header::CONTENT_TYPE)
        .map(|v| v.to_str().unwrap().to_owned())
        .unwrap_or_default();
    let body = response.into_body().collect().await.unwrap().to_bytes();
    (status, content_type, body.to_vec())
}

#[tokio::test]
async fn the_page_is_served_at_root_and_demo() {
    let state = state(true);
    for uri in ["/", "/demo"] {
        let (status, content_type, body) = get(&state, uri).await;
        assert_eq!(status, StatusCode::OK, "{uri}");
        assert!(content_type.starts_with("text/html"), "{content_type}");
        let html = String::from_utf8(body).unwrap();
        assert!(html.contains("/stream?policy=") && html.contains("steer-derained"));
        assert!(
            !html.contains("http://") && !html.contains("https://"),
            "no CDN: the page is self-contained"
        );
    }
}

#[tokio::test]
async fn the_sample_clip_is_listed_and_every_frame_decodes() {
    let state = state(true);
    let (status, _, body) = get(&state, "/demo/sample.json").await;
    assert_eq!(status, StatusCode::OK);
    let manifest: serde_json::Value = serde_json::from_slice(&body).unwrap();
    let frames = manifest["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 24);
    assert!(manifest["fps"].as_u64().unwrap() > 0);
    for url in frames {
        let (status, content_type, jpeg) = get(&state, url.as_str().unwrap()).await;
        assert_eq!(
            (status, content_type.as_str()),
            (StatusCode::OK, "image/jpeg")
        );
        let image = derain_core::image::load_from_memory(&jpeg).unwrap();
        assert!(
            image.width().min(image.height()) >= 256,
            "the contract's smallest frame"
        );
    }
    // past the clip, not a number, and a name that is not UTF-8: the same JSON 404
    for uri in [
        "/demo/sample/24.jpg",
        "/demo/sample/x.jpg",
        "/demo/sample/%FF.jpg",
    ] {
        let (status, content_type, body) = get(&state, uri).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert!(content_type.starts_with("application/json"), "{uri}");
        let error: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(error["error"]["code"], "not_found", "{uri}");
    }
}

#[tokio::test]
async fn no_page_leaves_only_the_api() {
    let state = state(false);
    for uri in ["/", "/demo", "/demo/sample.json", "/demo/sample/0.jpg"] {
        let (status, content_type, _) = get(&state, uri).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert!(
            content_type.starts_with("application/json"),
            "{content_type}"
        );
    }
    assert_eq!(get(&state, "/healthz").await.0, StatusCode::OK);
}
