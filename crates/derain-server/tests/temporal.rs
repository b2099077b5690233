//! A temporal deraining model behind the server: each WebSocket connection and each
//! multi-frame request keeps its own history of frames, in order, while several of its frames
//! are in the workers at once; a single frame is derained alone and the reply says so.

mod common;

use common::socket::*;
use common::*;
use derain_core::image::{ImageFormat, RgbImage};
use derain_core::{decode_image, FrameHistory, Limits};
use futures_util::SinkExt;
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

/// The JSON message and the derained image of the next frame.
async fn next_result(socket: &mut Socket) -> (Value, RgbImage) {
    let json = next_json(socket).await;
    (json, next_image(socket).await)
}

/// What the core answers for these frames as one stream (its own history), frame by frame.
fn core_stream(frames: &[Vec<u8>]) -> Vec<derain_core::PipelineOutput> {
    let pipeline = temporal_pipeline();
    let mut history = FrameHistory::new(pipeline.frames());
    frames
        .iter()
        .map(|bytes| {
            let image = decode_image(bytes, &Limits::default()).unwrap();
            pipeline.run_in_stream(&image, &mut history, None).unwrap()
        })
        .collect()
}

#[tokio::test]
async fn a_stream_derains_each_frame_with_the_frames_before_it_in_order() {
    let server = TestServer::temporal().await;
    let models = server.get_json("/models").await;
    assert_eq!(models["frames"], 3);
    assert_eq!(models["derain"]["contract"]["frames"], 3);

    let frames: Vec<Vec<u8>> = (0..6).map(|seed| png(256, 256, 40 + seed)).collect();
    let want = core_stream(&frames);
    let mut socket = connect(&server, "?policy=all").await;
    // All sent before reading: two workers hold consecutive frames at once.
    for frame in &frames {
        socket.send(Message::binary(frame.clone())).await.unwrap();
    }
    for (number, want) in want.iter().enumerate() {
        let (json, image) = next_result(&mut socket).await;
        assert_eq!(json["frame"], number);
        assert_eq!(json["window"]["kind"], "history", "{json}");
        assert_eq!(json["window"]["frames"], (number + 1).min(3), "{json}");
        assert_eq!(json["window"]["reset"], Value::Null);
        assert_angles(&json, want);
        assert_eq!(
            image, want.derained,
            "frame {number} differs from the core's stream"
        );
    }
    // The history mattered: frame 3 alone (repeated) derains differently.
    let alone = expected_temporal_alone(&frames[3]);
    assert_ne!(alone.derained, want[3].derained);
    socket.close(None).await.unwrap();
}

fn expected_temporal_alone(bytes: &[u8]) -> derain_core::PipelineOutput {
    let image = decode_image(bytes, &Limits::default()).unwrap();
    temporal_pipeline().run(&image).unwrap()
}

#[tokio::test]
async fn two_connections_never_share_a_history_and_a_new_size_starts_one_over() {
    let server = TestServer::temporal().await;
    let (mut a, mut b) = (
        connect(&server, "?policy=all").await,
        connect(&server, "?policy=all").await,
    );
    for seed in 0..3 {
        a.send(Message::binary(png(256, 256, seed))).await.unwrap();
        next_result(&mut a).await;
    }
    // b's first frame sees only itself, however many frames a has sent
    b.send(Message::binary(png(256, 256, 9))).await.unwrap();
    let (json, image) = next_result(&mut b).await;
    assert_eq!(json["window"]["frames"], 1, "{json}");
    assert_eq!(image, expected_temporal_alone(&png(256, 256, 9)).derained);
    // a camera of another size on a: its history starts over
    a.send(Message::binary(png(384, 288, 5))).await.unwrap();
    let (json, image) = next_result(&mut a).await;
    assert_eq!(json["window"]["frames"], 1, "{json}");
    assert_eq!(json["window"]["reset"], "size_changed", "{json}");
    assert_eq!(image, expected_temporal_alone(&png(384, 288, 5)).derained);
    // a frame that fails to decode never enters the history
    a.send(Message::binary(b"not an image".to_vec()))
        .await
        .unwrap();
    let Message::Text(text) = next_message(&mut a).await else {
        panic!("expected the error message");
    };
    assert!(text.contains("unsupported_format"), "{text}");
    a.send(Message::binary(png(384, 288, 6))).await.unwrap();
    let (json, _) = next_result(&mut a).await;
    assert_eq!(json["window"]["frames"], 2, "{json}");
}

#[tokio::test]
async fn the_whole_frame_is_refused_for_a_temporal_model() {
    let server = TestServer::temporal().await;
    for path in ["/derain?size=full", "/stream?size=full"] {
        let request = reqwest::Client::new().request(
            if path.starts_with("/derain") {
                reqwest::Method::POST
            } else {
                reqwest::Method::GET
            },
            server.url(path),
        );
        let response = request.body(png(256, 256, 3)).send().await.unwrap();
        assert_eq!(response.status(), 400, "{path}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "bad_query", "{body}");
        assert!(
            body["error"]["message"]
                .as_str()
                .unwrap()
                .contains("single-frame models"),
            "{body}"
        );
    }
}

#[tokio::test]
async fn a_single_frame_post_is_derained_alone_and_says_so() {
    let server = TestServer::temporal().await;
    let body = png(256, 256, 3);
    let response = reqwest::Client::new()
        .post(server.url("/derain"))
        .body(body.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    assert_eq!(response.headers()["x-window"], "repeated");
    let bytes = response.bytes().await.unwrap();
    let image = derain_core::image::load_from_memory_with_format(&bytes, ImageFormat::Png)
        .unwrap()
        .to_rgb8();
    assert_eq!(image, expected_temporal_alone(&body).derained);
}

#[tokio::test]
async fn the_frames_of_one_request_are_consecutive() {
    let server = TestServer::temporal().await;
    let frames: Vec<Vec<u8>> = (0..4).map(|seed| png(256, 256, 60 + seed)).collect();
    let want = core_stream(&frames);
    let mut form = reqwest::multipart::Form::new();
    for frame in &frames {
        let part = reqwest::multipart::Part::bytes(frame.clone())
            .mime_str("image/png")
            .unwrap();
        form = form.part("frame", part);
    }
    let response = reqwest::Client::new()
        .post(server.url("/derain"))
        .header("accept", "application/json")
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let text = response.text().await.unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|line| serde_json::from_str(line).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    for (index, (line, want)) in lines.iter().zip(&want).enumerate() {
        assert_eq!(line["frame"], index);
        assert_eq!(line["window"]["frames"], (index + 1).min(3), "{line}");
        assert_angles(line, want);
    }
}
