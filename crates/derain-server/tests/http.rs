//! `POST /derain` and the operations endpoints over real HTTP on 127.0.0.1: results equal the
//! core's own, every refusal has its status and JSON code, the queue limit holds across
//! connections, and shutdown lets an in-flight request finish.

mod common;

use std::time::Duration;

use base64::Engine as _;
use common::*;
use derain_core::image::ImageFormat;
use derain_server::Settings;
use reqwest::header::{ACCEPT, CONTENT_TYPE, RETRY_AFTER};
use reqwest::multipart::{Form, Part};
use reqwest::{Client, StatusCode};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

async fn post_frame(server: &TestServer, body: Vec<u8>, content_type: &str) -> reqwest::Response {
    Client::new()
        .post(server.url("/derain"))
        .header(CONTENT_TYPE, content_type)
        .body(body)
        .send()
        .await
        .unwrap()
}

/// Asserts the status and the JSON error code, and returns the message.
async fn assert_error(response: reqwest::Response, status: StatusCode, code: &str) -> String {
    assert_eq!(response.status(), status);
    assert_eq!(response.headers()[CONTENT_TYPE], "application/json");
    let body: Value = response.json().await.unwrap();
    assert_eq!(body["error"]["code"], code, "{body}");
    let message = body["error"]["message"].as_str().unwrap().to_owned();
    assert!(!message.is_empty());
    message
}

fn header_f32(response: &reqwest::Response, name: &str) -> f32 {
    response.headers()[name].to_str().unwrap().parse().unwrap()
}

fn frame_form(frames: &[Vec<u8>]) -> Form {
    frames.iter().fold(Form::new(), |form, bytes| {
        form.part(
            "frame",
            Part::bytes(bytes.clone())
                .file_name("frame.png")
                .mime_str("image/png")
                .unwrap(),
        )
    })
}

#[tokio::test]
async fn png_in_png_out_with_the_cores_angles() {
    let server = TestServer::plain().await;
    let body = png(400, 300, 1);
    let want = expected(&body);

    let response = post_frame(&server, body, "image/png").await;
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()[CONTENT_TYPE], "image/png");
    assert_eq!(
        header_f32(&response, "x-steering-derained-deg"),
        want.steering_derained_deg
    );
    assert_eq!(
        header_f32(&response, "x-steering-raw-deg"),
        want.steering_raw_deg
    );
    let timing = response.headers()["server-timing"]
        .to_str()
        .unwrap()
        .to_owned();
    assert!(timing.contains("derain;dur="), "{timing}");
    let image = derain_core::image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!(
        image.to_rgb8(),
        want.derained,
        "PNG carries the core's pixels exactly"
    );
}

/// A mono camera (IR, or a grey JPEG) is derained as its grey repeated in R, G and B: the square
/// and the whole frame are exactly what the core gives the RGB frame of those values.
#[tokio::test]
async fn a_grey_frame_is_derained_as_its_grey_in_every_channel() {
    use derain_core::image::{DynamicImage, GrayImage, Luma};
    let server = TestServer::plain().await;
    let grey = GrayImage::from_fn(400, 300, |x, y| Luma([((x * 7 + y * 3) % 251) as u8]));
    let as_rgb = DynamicImage::ImageLuma8(grey.clone()).to_rgb8();
    let mut body = Vec::new();
    DynamicImage::ImageLuma8(grey)
        .write_to(&mut std::io::Cursor::new(&mut body), ImageFormat::Png)
        .unwrap();
    let want = expected(&encode(&as_rgb, ImageFormat::Png));
    let full = (pipeline().derainer())
        .derain_full(&DynamicImage::ImageRgb8(as_rgb))
        .unwrap();
    for (query, pixels) in [("", want.derained), ("?size=full", full)] {
        let response = Client::new()
            .post(server.url(&format!("/derain{query}")))
            .header(CONTENT_TYPE, "image/png")
            .body(body.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), StatusCode::OK, "{query}");
        assert_eq!(
            header_f32(&response, "x-steering-raw-deg"),
            want.steering_raw_deg
        );
        let bytes = response.bytes().await.unwrap();
        let returned = derain_core::image::load_from_memory(&bytes).unwrap();
        assert_eq!(returned.to_rgb8(), pixels, "{query}");
    }
}

#[tokio::test]
async fn size_full_answers_the_whole_frame_at_its_own_size() {
    let server = TestServer::plain().await;
    let body = png(400, 300, 4);
    let want = expected(&body);
    let image = derain_core::decode_image(&body, &derain_core::Limits::default()).unwrap();
    let full = pipeline().derainer().derain_full(&image).unwrap();
    let response = Client::new()
        .post(server.url("/derain?size=full"))
        .header(CONTENT_TYPE, "image/png")
        .body(body.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    // the steering angles still read the contract's square, as without size=full
    assert_eq!(
        header_f32(&response, "x-steering-derained-deg"),
        want.steering_derained_deg
    );
    let returned = derain_core::image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!(
        returned.to_rgb8(),
        full,
        "the core's whole-frame pixels exactly"
    );

    // the default is the square; an unknown size or key is a bad query
    let response = Client::new()
        .post(server.url("/derain?size=square"))
        .body(body.clone())
        .send()
        .await
        .unwrap();
    let returned = derain_core::image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!(returned.to_rgb8(), want.derained);
    for query in ["?size=huge", "?sizes=full"] {
        let response = Client::new()
            .post(server.url(&format!("/derain{query}")))
            .body(body.clone())
            .send()
            .await
            .unwrap();
        let message = assert_error(response, StatusCode::BAD_REQUEST, "bad_query").await;
        assert!(message.contains("size is square or full"), "{message}");
    }
}

#[tokio::test]
async fn jpeg_in_and_out_and_untyped_bodies() {
    let server = TestServer::plain().await;
    let jpeg = encode(&frame(300, 260, 2), ImageFormat::Jpeg);
    let want = expected(&jpeg);
    let response = Client::new()
        .post(server.url("/derain"))
        .header(ACCEPT, "image/jpeg")
        .body(jpeg.clone()) // no Content-Type: the format comes from the bytes
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()[CONTENT_TYPE], "image/jpeg");
    assert_eq!(
        header_f32(&response, "x-steering-raw-deg"),
        want.steering_raw_deg
    );
    let image = derain_core::image::load_from_memory(&response.bytes().await.unwrap()).unwrap();
    assert_eq!((image.width(), image.height()), (256, 256));

    let response = post_frame(&server, jpeg, "application/octet-stream").await;
    assert_eq!(response.status(), StatusCode::OK);
}

#[tokio::test]
async fn json_form_has_angles_timings_and_the_image() {
    let server = TestServer::plain().await;
    let body = png(256, 256, 3);
    let want = expected(&body);
    let response = Client::new()
        .post(server.url("/derain"))
        .header(CONTENT_TYPE, "image/png")
        .header(ACCEPT, "application/json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let json: Value = response.json().await.unwrap();
    assert_eq!(json["frame"], 0);
    assert_angles(&json, &want);
    assert_eq!(
        (json["width"].as_u64(), json["height"].as_u64()),
        (Some(256), Some(256))
    );
    assert!(json["timings_ms"]["derain"].as_f64().unwrap() > 0.0);
    assert_eq!(json["image"]["content_type"], "image/png");
    let png_bytes = base64::engine::general_purpose::STANDARD
        .decode(json["image"]["base64"].as_str().unwrap())
        .unwrap();
    let image = derain_core::image::load_from_memory(&png_bytes).unwrap();
    assert_eq!(image.to_rgb8(), want.derained);
}

#[tokio::test]
async fn one_multipart_frame_is_answered_like_a_plain_body() {
    let server = TestServer::plain().await;
    let body = png(256, 300, 4);
    let want = expected(&body);
    let response = Client::new()
        .post(server.url("/derain"))
        .multipart(frame_form(&[body]))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()[CONTENT_TYPE], "image/png");
    assert_eq!(
        header_f32(&response, "x-steering-derained-deg"),
        want.steering_derained_deg
    );
}

#[tokio::test]
async fn several_frames_come_back_in_order_as_ndjson() {
    let server = TestServer::plain().await;
    let frames: Vec<Vec<u8>> = (0..6).map(|seed| png(256, 256, 10 + seed)).collect();
    let mut frames_with_a_bad_one = frames.clone();
    frames_with_a_bad_one[3] = b"not an image".to_vec();

    let response = Client::new()
        .post(server.url("/derain"))
        .header(ACCEPT, "application/x-ndjson")
        .multipart(frame_form(&frames_with_a_bad_one))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(response.headers()[CONTENT_TYPE], "application/x-ndjson");
    let text = response.text().await.unwrap();
    let lines: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 6);
    for (index, line) in lines.iter().enumerate() {
        assert_eq!(line["frame"], index);
        if index == 3 {
            assert_eq!(line["status"], 415);
            assert_eq!(line["error"]["code"], "unsupported_format");
            continue;
        }
        // Angles identify the frame: a reordering would pair them with the wrong index.
        let want = expected(&frames[index]);
        assert_angles(line, &want);
    }
}

#[tokio::test]
async fn several_frames_come_back_in_order_as_multipart_mixed() {
    let server = TestServer::plain().await;
    let frames: Vec<Vec<u8>> = (0..4).map(|seed| png(256, 256, 20 + seed)).collect();
    let response = Client::new()
        .post(server.url("/derain"))
        .multipart(frame_form(&frames))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    let content_type = response.headers()[CONTENT_TYPE]
        .to_str()
        .unwrap()
        .to_owned();
    let boundary = content_type
        .strip_prefix("multipart/mixed; boundary=")
        .expect(&content_type)
        .to_owned();
    let body = response.bytes().await.unwrap();
    let parts = split_multipart(&body, &boundary);
    assert_eq!(parts.len(), 4);
    for (index, (headers, image)) in parts.iter().enumerate() {
        let want = expected(&frames[index]);
        assert_eq!(headers["x-frame"], index.to_string());
        assert_eq!(headers["content-type"], "image/png");
        assert_eq!(
            headers["x-steering-raw-deg"],
            want.steering_raw_deg.to_string()
        );
        let decoded = derain_core::image::load_from_memory(image).unwrap();
        assert_eq!(decoded.to_rgb8(), want.derained);
    }
}

/// Splits a `multipart/mixed` body using each part's content-length (the bytes are binary).
fn split_multipart(
    body: &[u8],
    boundary: &str,
) -> Vec<(std::collections::HashMap<String, String>, Vec<u8>)> {
    let mut parts = Vec::new();
    let mut rest = body;
    let delimiter = format!("--{boundary}");
    loop {
        assert!(
            rest.starts_with(delimiter.as_bytes()),
            "expected a boundary"
        );
        rest = &rest[delimiter.len()..];
        if rest.starts_with(b"--") {
            return parts;
        }
        rest = rest.strip_prefix(b"\r\n").unwrap();
        let head_end = rest.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        let head = std::str::from_utf8(&rest[..head_end]).unwrap();
        let headers: std::collections::HashMap<String, String> = head
            .split("\r\n")
            .map(|line| {
                let (name, value) = line.split_once(": ").unwrap();
                (name.to_ascii_lowercase(), value.to_owned())
            })
            .collect();
        let length: usize = headers["content-length"].parse().unwrap();
        let start = head_end + 4;
        parts.push((headers, rest[start..start + length].to_vec()));
        rest = rest[start + length..].strip_prefix(b"\r\n").unwrap();
    }
}

#[tokio::test]
async fn refusals_have_status_and_json_code() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            max_body: 64 * 1024,
            ..settings()
        },
    )
    .await;

    // 413: a body over --max-body (announced by Content-Length).
    let too_big = vec![0u8; 100 * 1024];
    assert_error(
        post_frame(&server, too_big, "image/png").await,
        StatusCode::PAYLOAD_TOO_LARGE,
        "body_too_large",
    )
    .await;

    // 413: a decompression bomb: a few bytes declaring 100000x100000 pixels.
    let bomb = png_declaring(100_000, 100_000);
    assert!(bomb.len() < 100);
    let message = assert_error(
        post_frame(&server, bomb, "image/png").await,
        StatusCode::PAYLOAD_TOO_LARGE,
        "image_too_large",
    )
    .await;
    assert!(message.contains("100000x100000"), "{message}");

    // 415: a declared type that is not a frame, and bytes that are not an image.
    assert_error(
        post_frame(&server, b"hello".to_vec(), "text/plain").await,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
    )
    .await;
    assert_error(
        post_frame(&server, b"hello, not a png".to_vec(), "image/png").await,
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_format",
    )
    .await;

    // 400: a truncated PNG.
    let mut truncated = png(256, 256, 5);
    truncated.truncate(truncated.len() / 2);
    assert_error(
        post_frame(&server, truncated, "image/png").await,
        StatusCode::BAD_REQUEST,
        "corrupt_image",
    )
    .await;

    // 400: an empty body.
    assert_error(
        post_frame(&server, Vec::new(), "image/png").await,
        StatusCode::BAD_REQUEST,
        "missing_frame",
    )
    .await;

    // 422: smaller than the model's 256-pixel frame.
    assert_error(
        post_frame(&server, png(200, 100, 6), "image/png").await,
        StatusCode::UNPROCESSABLE_ENTITY,
        "image_too_small",
    )
    .await;

    // 406: nothing acceptable.
    let response = Client::new()
        .post(server.url("/derain"))
        .header(ACCEPT, "text/html")
        .body(png(256, 256, 7))
        .send()
        .await
        .unwrap();
    assert_error(response, StatusCode::NOT_ACCEPTABLE, "not_acceptable").await;

    // 404 and 405.
    assert_error(
        reqwest::get(server.url("/nope")).await.unwrap(),
        StatusCode::NOT_FOUND,
        "not_found",
    )
    .await;
    assert_error(
        reqwest::get(server.url("/derain")).await.unwrap(),
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
    )
    .await;
}

#[tokio::test]
async fn multipart_refusals() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            max_body: 64 * 1024,
            ..settings()
        },
    )
    .await;
    let send = |form: Form| {
        Client::new()
            .post(server.url("/derain"))
            .multipart(form)
            .send()
    };

    // 400: a part with the wrong name.
    let form = Form::new().part(
        "image",
        Part::bytes(png(256, 256, 1)).mime_str("image/png").unwrap(),
    );
    let message = assert_error(
        send(form).await.unwrap(),
        StatusCode::BAD_REQUEST,
        "unexpected_field",
    )
    .await;
    assert!(message.contains("\"image\""), "{message}");

    // 400: no frame at all.
    let form = Form::new();
    // (An empty form is only the closing delimiter, which multer calls an incomplete stream.)
    assert_error(
        send(form).await.unwrap(),
        StatusCode::BAD_REQUEST,
        "bad_multipart",
    )
    .await;

    // 415: a frame part declared as text.
    let form = Form::new().part("frame", Part::text("hello").mime_str("text/plain").unwrap());
    assert_error(
        send(form).await.unwrap(),
        StatusCode::UNSUPPORTED_MEDIA_TYPE,
        "unsupported_media_type",
    )
    .await;

    // 413: parts adding up to more than --max-body.
    let big = vec![7u8; 40 * 1024];
    let form = Form::new()
        .part(
            "frame",
            Part::bytes(big.clone()).mime_str("image/png").unwrap(),
        )
        .part("frame", Part::bytes(big).mime_str("image/png").unwrap());
    assert_error(
        send(form).await.unwrap(),
        StatusCode::PAYLOAD_TOO_LARGE,
        "body_too_large",
    )
    .await;

    // 400: a multipart body without its boundary parameter.
    let response = post_frame(&server, b"--x\r\n".to_vec(), "multipart/form-data").await;
    assert_error(response, StatusCode::BAD_REQUEST, "bad_multipart").await;
}

#[test]
fn a_timeout_of_zero_or_past_a_day_is_refused_when_the_state_is_made() {
    for timeout in [Duration::ZERO, Duration::from_secs(86_401), Duration::MAX] {
        let settings = Settings {
            timeout,
            ..settings()
        };
        let error = derain_server::AppState::new(pipeline(), models_json(), settings)
            .err()
            .unwrap_or_else(|| panic!("{timeout:?} was taken"));
        assert!(error.to_string().contains("timeout"), "{error}");
    }
}

#[tokio::test]
async fn a_body_that_stalls_gets_408() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            timeout: Duration::from_millis(300),
            ..settings()
        },
    )
    .await;
    let mut socket = tokio::net::TcpStream::connect(server.addr).await.unwrap();
    socket
        .write_all(b"POST /derain HTTP/1.1\r\nHost: test\r\nContent-Type: image/png\r\nContent-Length: 1000\r\n\r\n\x89PNG")
        .await
        .unwrap();
    // ...and never sends the other 996 bytes.
    let mut response = Vec::new();
    let mut buffer = [0u8; 1024];
    tokio::time::timeout(PATIENCE, async {
        while !response.windows(4).any(|w| w == b"\r\n\r\n") {
            let read = socket.read(&mut buffer).await.unwrap();
            assert!(read > 0, "connection closed without a response");
            response.extend_from_slice(&buffer[..read]);
        }
    })
    .await
    .expect("no response to a stalled body");
    let text = String::from_utf8_lossy(&response);
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
}

#[tokio::test]
async fn bodies_past_the_upload_capacity_are_refused_before_they_are_read() {
    let server = TestServer::start(
        pipeline(),
        Settings {
            workers: 1,
            queue: 1,
            ..settings()
        },
    )
    .await;
    // Room for 2 × (1 worker + 1 queued) = 4 bodies: four uploads send their headers and stall.
    let mut stalled = Vec::new();
    for _ in 0..4 {
        let mut socket = tokio::net::TcpStream::connect(server.addr).await.unwrap();
        socket
            .write_all(b"POST /derain HTTP/1.1\r\nHost: test\r\nContent-Type: image/png\r\nContent-Length: 100000\r\n\r\n\x89PNG")
            .await
            .unwrap();
        stalled.push(socket);
    }
    // Once the four are admitted, a fifth request is answered 503 at once, its body unread.
    eventually(|| async {
        let response = post_frame(&server, png(300, 300, 1), "image/png").await;
        if response.status() != StatusCode::SERVICE_UNAVAILABLE {
            return false;
        }
        let message = assert_error(response, StatusCode::SERVICE_UNAVAILABLE, "overloaded").await;
        assert!(message.contains("4 request bodies"), "{message}");
        true
    })
    .await;
    // The stalled clients hang up: their places are free again.
    drop(stalled);
    eventually(|| async {
        post_frame(&server, png(300, 300, 1), "image/png")
            .await
            .status()
            == StatusCode::OK
    })
    .await;
}

#[tokio::test]
async fn processing_past_the_timeout_gets_503() {
    let gate = Gate::closed();
    let server = TestServer::start(
        gate.clone(),
        Settings {
            timeout: Duration::from_millis(300),
            ..settings()
        },
    )
    .await;
    let response = post_frame(&server, png(256, 256, 1), "image/png").await;
    assert_eq!(response.headers()[RETRY_AFTER], "1");
    assert_error(
        response,
        StatusCode::SERVICE_UNAVAILABLE,
        "processing_timeout",
    )
    .await;
    gate.open();
}

#[tokio::test]
async fn a_full_queue_answers_503_across_many_connections() {
    const WORKERS: usize = 1;
    const QUEUE: usize = 2;
    const CLIENTS: usize = 12;
    let gate = Gate::closed();
    let server = TestServer::start(
        gate.clone(),
        Settings {
            workers: WORKERS,
            queue: QUEUE,
            ..settings()
        },
    )
    .await;
    let body = png(256, 256, 1);
    let send = |body: Vec<u8>| {
        // A fresh client per request: a separate TCP connection each.
        let url = server.url("/derain");
        tokio::spawn(async move {
            let response = Client::new()
                .post(url)
                .header(CONTENT_TYPE, "image/png")
                .body(body)
                .send()
                .await
                .unwrap();
            let status = response.status();
            let retry_after = response.headers().get(RETRY_AFTER).cloned();
            let json: Option<Value> = if status == StatusCode::SERVICE_UNAVAILABLE {
                Some(response.json().await.unwrap())
            } else {
                None
            };
            (status, retry_after, json)
        })
    };

    // One frame holds the only worker...
    let running = send(body.clone());
    gate.wait_entered(1).await;
    // ...then many connections at once: exactly QUEUE fit, the rest are refused.
    // (Past the upload admission's 2 × (WORKERS + QUEUE) places a request is refused before its
    // body is read, the others when they find the queue full: both are 503 `overloaded`.)
    let others: Vec<_> = (0..CLIENTS).map(|_| send(body.clone())).collect();
    eventually(|| async {
        others.iter().filter(|task| task.is_finished()).count() >= CLIENTS - QUEUE
    })
    .await;
    assert!(server.metric("derain_queue_rejected_total").await >= 1.0);
    assert_eq!(server.metric("derain_queue_depth").await, QUEUE as f64);
    gate.open();

    let mut ok = 0;
    let mut refused = 0;
    for task in std::iter::once(running).chain(others) {
        let (status, retry_after, json) = task.await.unwrap();
        match status {
            StatusCode::OK => ok += 1,
            StatusCode::SERVICE_UNAVAILABLE => {
                refused += 1;
                assert_eq!(retry_after.unwrap(), "1");
                assert_eq!(json.unwrap()["error"]["code"], "overloaded");
            }
            other => panic!("unexpected status {other}"),
        }
    }
    assert_eq!((ok, refused), (1 + QUEUE, CLIENTS - QUEUE));
    let metrics = server.metrics().await;
    assert_eq!(
        metric_value(
            &metrics,
            r#"derain_http_requests_total{method="POST",route="/derain",status="503"}"#
        ),
        (CLIENTS - QUEUE) as f64
    );
}

#[tokio::test]
async fn shutdown_finishes_the_request_in_flight() {
    let gate = Gate::closed();
    let mut server = TestServer::start(gate.clone(), settings()).await;
    let url = server.url("/derain");
    let body = png(256, 256, 9);
    let want = expected(&body);
    let in_flight = tokio::spawn(async move {
        Client::new()
            .post(url)
            .header(CONTENT_TYPE, "image/png")
            .body(body)
            .send()
            .await
            .unwrap()
    });
    gate.wait_entered(1).await;
    server.signal_shutdown();
    // Shutdown has begun once the listener refuses new connections.
    let addr = server.addr;
    eventually(|| async move { tokio::net::TcpStream::connect(addr).await.is_err() }).await;
    gate.open();

    let response = in_flight.await.unwrap();
    assert_eq!(response.status(), StatusCode::OK);
    assert_eq!(
        header_f32(&response, "x-steering-derained-deg"),
        want.steering_derained_deg
    );
    response.bytes().await.unwrap();
    server.stopped().await.unwrap();
}

#[tokio::test]
async fn operations_endpoints() {
    let server = TestServer::plain().await;
    let health = server.get_json("/healthz").await;
    assert_eq!(health["status"], "ok");

    let ready = reqwest::get(server.url("/readyz")).await.unwrap();
    assert_eq!(ready.status(), StatusCode::OK);
    let ready: Value = ready.json().await.unwrap();
    assert_eq!(ready["status"], "ready");
    assert_eq!(ready["workers"], 2);
    assert_eq!(ready["queue_capacity"], 8);
    // Nothing to do: both workers wait (they register as they start).
    eventually(|| async {
        let ready: Value = reqwest::get(server.url("/readyz"))
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        ready["idle_workers"] == 2
    })
    .await;

    let models = server.get_json("/models").await;
    assert_eq!(models["derain"]["kind"], "derain");
    assert_eq!(
        models["derain"]["input_shape"],
        serde_json::json!([1, 3, 256, 256])
    );
    assert_eq!(models["steering"]["kind"], "steering");
    assert_eq!(
        models["steering"]["input_shape"],
        serde_json::json!([1, 3, 66, 200])
    );
    assert_eq!(models["steering"]["contract"]["road_crop"]["top"], 100);

    post_frame(&server, png(256, 256, 1), "image/png")
        .await
        .bytes()
        .await
        .unwrap();
    post_frame(&server, b"junk".to_vec(), "image/png")
        .await
        .bytes()
        .await
        .unwrap();
    let response = reqwest::get(server.url("/metrics")).await.unwrap();
    assert!(response.headers()[CONTENT_TYPE]
        .to_str()
        .unwrap()
        .starts_with("text/plain"));
    let metrics = response.text().await.unwrap();
    for sample in [
        r#"derain_http_requests_total{method="POST",route="/derain",status="200"}"#,
        r#"derain_http_requests_total{method="POST",route="/derain",status="415"}"#,
        r#"derain_frame_stage_seconds_count{stage="derain"}"#,
        r#"derain_frame_stage_seconds_count{stage="inference"}"#,
    ] {
        assert_eq!(
            metric_value(&metrics, sample),
            1.0,
            "{sample} in\n{metrics}"
        );
    }
    for name in [
        "derain_queue_depth",
        "derain_stream_dropped_frames_total",
        "derain_streams_active",
    ] {
        assert!(metrics.lines().any(|l| l.starts_with(name)), "{name}");
    }
}
