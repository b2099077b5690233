//! `GET /stream` over a real WebSocket on 127.0.0.1: every frame answered in order under
//! `all`, stale frames dropped and reported under `latest`, bad frames answered with an error
//! message while the stream goes on, and shutdown flushing what was received.

mod common;

use common::socket::*;
use common::*;
use derain_server::Settings;
use futures_util::{SinkExt, StreamExt};
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;

#[tokio::test]
async fn policy_all_answers_every_frame_in_order() {
    let server = TestServer::plain().await;
    let mut socket = connect(&server, "?policy=all").await;
    let frames: Vec<Vec<u8>> = (0..8).map(|seed| png(256, 256, 30 + seed)).collect();
    // Send them all before reading anything: several are in the workers at once.
    for frame in &frames {
        socket.send(Message::binary(frame.clone())).await.unwrap();
    }
    for (number, frame) in frames.iter().enumerate() {
        let want = expected(frame);
        let message = next_json(&mut socket).await;
        assert_eq!(message["frame"], number, "{message}");
        assert_eq!(message["dropped"], 0);
        assert_angles(&message, &want);
        assert!(message["latency_ms"].as_f64().unwrap() > 0.0);
        assert_eq!(next_image(&mut socket).await, want.derained);
    }
    socket.close(None).await.unwrap();
}

#[tokio::test]
async fn size_full_streams_the_whole_frames() {
    let server = TestServer::plain().await;
    let mut socket = connect(&server, "?policy=all&size=full").await;
    let frame_bytes = png(384, 288, 9);
    socket
        .send(Message::binary(frame_bytes.clone()))
        .await
        .unwrap();
    let image = derain_core::decode_image(&frame_bytes, &derain_core::Limits::default()).unwrap();
    let message = next_json(&mut socket).await;
    assert_angles(&message, &expected(&frame_bytes));
    assert_eq!(
        next_image(&mut socket).await,
        pipeline().derainer().derain_full(&image).unwrap()
    );
    socket.close(None).await.unwrap();
}

#[tokio::test]
async fn bad_frames_get_an_error_message_and_the_stream_goes_on() {
    let server = TestServer::plain().await;
    let mut socket = connect(&server, "?policy=all&format=jpeg").await;
    // One at a time: a refused text message is answered at once, a frame when a worker is done.
    socket
        .send(Message::binary(b"not an image".to_vec()))
        .await
        .unwrap();
    let failure = next_json(&mut socket).await;
    assert_eq!(failure["frame"], 0);
    assert_eq!(failure["status"], 415);
    assert_eq!(failure["error"]["code"], "unsupported_format");

    socket.send(Message::text("hello")).await.unwrap();
    let text_refused = next_json(&mut socket).await;
    assert!(text_refused.get("frame").is_none());
    assert_eq!(text_refused["error"]["code"], "unsupported_media_type");
    let says = text_refused["error"]["message"].as_str().unwrap();
    assert!(says.contains("one binary message"), "{says}");

    socket
        .send(Message::binary(png(256, 256, 1)))
        .await
        .unwrap();
    let result = next_json(&mut socket).await;
    assert_eq!(result["frame"], 1);
    match next_message(&mut socket).await {
        Message::Binary(bytes) => assert!(bytes.starts_with(&[0xff, 0xd8]), "a JPEG"),
        other => panic!("expected the derained JPEG, got {other:?}"),
    }
}

#[tokio::test]
async fn policy_latest_drops_stale_frames_and_says_so() {
    let gate = Gate::closed();
    let server = TestServer::start(
        gate.clone(),
        Settings {
            workers: 1,
            ..settings()
        },
    )
    .await;
    let mut socket = connect(&server, "?policy=latest").await;
    // One worker: the stream keeps two frames in flight (0 runs, 1 waits in the queue); of the
    // frames arriving meanwhile only the newest is kept.
    for seed in 0..6 {
        socket
            .send(Message::binary(png(256, 256, seed)))
            .await
            .unwrap();
    }
    gate.wait_entered(1).await;
    eventually(|| async { server.metric("derain_stream_frames_total").await >= 6.0 }).await;
    gate.open();

    let mut numbers = Vec::new();
    let mut last_dropped = 0;
    for _ in 0..3 {
        let message = next_json(&mut socket).await;
        numbers.push(message["frame"].as_u64().unwrap());
        last_dropped = message["dropped"].as_u64().unwrap();
        next_image(&mut socket).await;
    }
    assert_eq!(numbers, [0, 1, 5], "the two in flight, then the newest");
    assert_eq!(last_dropped, 3, "frames 2, 3 and 4 were overtaken");
    assert_eq!(
        server.metric("derain_stream_dropped_frames_total").await,
        3.0
    );
}

#[tokio::test]
async fn streams_past_the_limit_are_refused_before_the_upgrade() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            max_streams: 2,
            ..settings()
        },
    )
    .await;
    let first = connect(&server, "?policy=all").await;
    let _second = connect(&server, "?policy=all").await;
    let url = format!("ws://{}/stream", server.addr);
    match tokio_tungstenite::connect_async(url.as_str()).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(response)) => {
            assert_eq!(response.status(), 503);
            let body: Value = serde_json::from_slice(response.body().as_deref().unwrap()).unwrap();
            assert_eq!(body["error"]["code"], "overloaded", "{body}");
        }
        other => panic!("a third stream was not refused: {:?}", other.map(|_| ())),
    }
    // one closes: its place is free for the next
    drop(first);
    eventually(|| async { tokio_tungstenite::connect_async(url.as_str()).await.is_ok() }).await;
}

#[tokio::test]
async fn a_message_over_the_body_limit_is_answered_then_the_stream_closes() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            max_body: 100_000,
            ..settings()
        },
    )
    .await;
    let mut socket = connect(&server, "?policy=all").await;
    socket
        .send(Message::binary(vec![0u8; 150_000]))
        .await
        .unwrap();
    let failure = next_json(&mut socket).await;
    assert_eq!(failure["status"], 413, "{failure}");
    assert_eq!(failure["error"]["code"], "body_too_large");
    assert!(
        failure.get("frame").is_none(),
        "not a numbered frame: {failure}"
    );
    match next_message(&mut socket).await {
        Message::Close(Some(close)) => assert_eq!(u16::from(close.code), 1009),
        other => panic!("expected a close frame with 1009, got {other:?}"),
    }
}

#[tokio::test]
async fn a_client_closing_the_stream_gets_the_closing_handshake_back() {
    let server = TestServer::plain().await;
    let mut socket = connect(&server, "?policy=all").await;
    socket.close(None).await.unwrap();
    // The server's answer to the close, not a connection dropped without one.
    let reply = tokio::time::timeout(PATIENCE, socket.next())
        .await
        .expect("no reply to the close");
    assert!(
        matches!(reply, Some(Ok(Message::Close(_))) | None),
        "{reply:?}"
    );
    assert!(socket.next().await.is_none());
}

/// A client that sends nothing, not even an answer to a ping, loses its place after the
/// timeout; one that answers the server's pings keeps its stream however long it is idle.
#[tokio::test]
async fn a_silent_client_loses_its_place_and_an_idle_one_keeps_it() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            max_streams: 2,
            // short, but ten times what a polled client needs to answer a ping on a busy host
            timeout: std::time::Duration::from_secs(1),
            ..settings()
        },
    )
    .await;
    // Never polled: it answers no ping.
    let _silent = connect(&server, "?policy=all").await;
    // Polled (it answers the pings) but sending no frame for several timeouts.
    let mut idle = connect(&server, "?policy=all").await;
    let url = format!("ws://{}/stream", server.addr);
    let idle_reader = tokio::spawn(async move {
        let mut pings = 0;
        while pings < 4 {
            match idle.next().await {
                Some(Ok(Message::Ping(_))) => pings += 1,
                other => panic!("the idle stream ended or sent {other:?}"),
            }
        }
        idle
    });
    // the silent one's place comes free
    eventually(|| async { tokio_tungstenite::connect_async(url.as_str()).await.is_ok() }).await;
    let mut idle = idle_reader.await.unwrap();
    idle.send(Message::binary(png(256, 256, 3))).await.unwrap();
    let result = next_json(&mut idle).await;
    assert_eq!(result["frame"], 0, "{result}");
}

#[tokio::test]
async fn bad_queries_and_plain_gets_are_refused() {
    let server = TestServer::plain().await;
    let response = reqwest::get(server.url("/stream?policy=sometimes"))
        .await
        .unwrap();
    assert_eq!(response.status(), 400);
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "bad_query");

    let response = reqwest::get(server.url("/stream")).await.unwrap();
    assert_eq!(response.status(), 426);
    assert_eq!(response.headers()["upgrade"], "websocket");
    assert_eq!(response.headers()["sec-websocket-version"], "13");
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], "upgrade_required");
}

#[tokio::test]
async fn shutdown_flushes_received_frames_then_closes_with_1001() {
    let gate = Gate::closed();
    let mut server = TestServer::start(gate.clone(), settings()).await;
    let mut socket = connect(&server, "?policy=all").await;
    for seed in 0..2 {
        socket
            .send(Message::binary(png(256, 256, seed)))
            .await
            .unwrap();
    }
    gate.wait_entered(2).await;
    server.signal_shutdown();
    let addr = server.addr;
    eventually(|| async move { tokio::net::TcpStream::connect(addr).await.is_err() }).await;
    gate.open();

    for number in 0..2 {
        assert_eq!(next_json(&mut socket).await["frame"], number);
        next_image(&mut socket).await;
    }
    match next_message(&mut socket).await {
        Message::Close(Some(frame)) => assert_eq!(u16::from(frame.code), 1001),
        other => panic!("expected a close frame, got {other:?}"),
    }
    server.stopped().await.unwrap();
}
