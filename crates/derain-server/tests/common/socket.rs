//! A WebSocket client for `/stream`: connect, and read the next message of each kind, never
//! waiting longer than [`PATIENCE`](super::PATIENCE) (a guard against a hang).

use derain_core::image::RgbImage;
use futures_util::StreamExt;
use serde_json::Value;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::{connect_async, MaybeTlsStream, WebSocketStream};

use super::{TestServer, PATIENCE};

pub type Socket = WebSocketStream<MaybeTlsStream<tokio::net::TcpStream>>;

/// Opens `/stream` with `query` (e.g. `"?policy=all"`).
pub async fn connect(server: &TestServer, query: &str) -> Socket {
    let (socket, _) = connect_async(format!("ws://{}/stream{query}", server.addr))
        .await
        .unwrap();
    socket
}

/// The next data message (text, binary or close); the server's pings, which the client answers
/// by itself, are skipped.
pub async fn next_message(socket: &mut Socket) -> Message {
    loop {
        let message = tokio::time::timeout(PATIENCE, socket.next())
            .await
            .expect("no message from the server")
            .expect("stream ended")
            .unwrap();
        if !matches!(message, Message::Ping(_) | Message::Pong(_)) {
            return message;
        }
    }
}

pub async fn next_json(socket: &mut Socket) -> Value {
    match next_message(socket).await {
        Message::Text(text) => serde_json::from_str(&text).unwrap(),
        other => panic!("expected a text message, got {other:?}"),
    }
}

pub async fn next_image(socket: &mut Socket) -> RgbImage {
    match next_message(socket).await {
        Message::Binary(bytes) => derain_core::image::load_from_memory(&bytes)
            .unwrap()
            .to_rgb8(),
        other => panic!("expected a binary message, got {other:?}"),
    }
}
