//! Shared helpers: the core's tiny fixture models, a server on an ephemeral 127.0.0.1 port, an
//! engine that can hold its workers busy on demand, and frames made on the fly.
#![allow(dead_code)] // each test binary uses a different subset

pub mod socket;

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::Duration;

use derain_core::image::{DynamicImage, ImageFormat, Rgb, RgbImage};
use derain_core::{Derainer, Limits, Pipeline, PipelineOutput, Steerer};
use derain_server::{AppState, Engine, Settings};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// A guard against a hang, never a speed assertion: generous enough for a loaded 2-core box.
pub const PATIENCE: Duration = Duration::from_secs(60);

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../derain-core/tests/fixtures")
        .join(name)
}

/// The fixture pipeline, loaded once per test binary (tract optimisation is the slow part).
pub fn pipeline() -> Arc<Pipeline> {
    static PIPELINE: OnceLock<Arc<Pipeline>> = OnceLock::new();
    PIPELINE
        .get_or_init(|| {
            let derainer = Derainer::load(fixture("derain_net.onnx"), Limits::default()).unwrap();
            let steerer = Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap();
            Arc::new(Pipeline::new(derainer, steerer).unwrap())
        })
        .clone()
}

/// The temporal fixture (a window of 3 frames) with the fixture PilotNet.
pub fn temporal_pipeline() -> Arc<Pipeline> {
    static PIPELINE: OnceLock<Arc<Pipeline>> = OnceLock::new();
    PIPELINE
        .get_or_init(|| {
            let derainer =
                Derainer::load(fixture("derain_temporal.onnx"), Limits::default()).unwrap();
            let steerer = Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap();
            Arc::new(Pipeline::new(derainer, steerer).unwrap())
        })
        .clone()
}

pub fn models_json() -> serde_json::Value {
    derain_server::app::models_json(&pipeline())
}

pub fn settings() -> Settings {
    Settings {
        workers: 2,
        queue: 8,
        max_body: 4 * 1024 * 1024,
        limits: Limits::default(),
        timeout: Duration::from_secs(30),
        max_streams: 16,
        page: true,
    }
}

/// Runs the real pipeline, but only once the gate is open; counts who is waiting at it. Lets a
/// test hold every worker busy at a moment it chooses, so overload and shutdown are exact.
pub struct Gate {
    inner: Arc<Pipeline>,
    state: Mutex<GateState>,
    changed: Condvar,
}

struct GateState {
    open: bool,
    entered: usize,
}

impl Gate {
    pub fn closed() -> Arc<Gate> {
        Arc::new(Gate {
            inner: pipeline(),
            state: Mutex::new(GateState {
                open: false,
                entered: 0,
            }),
            changed: Condvar::new(),
        })
    }

    pub fn open(&self) {
        self.state.lock().unwrap().open = true;
        self.changed.notify_all();
    }

    pub fn entered(&self) -> usize {
        self.state.lock().unwrap().entered
    }

    /// Waits until `count` frames have reached the gate.
    pub async fn wait_entered(&self, count: usize) {
        eventually(|| async { self.entered() >= count }).await;
    }
}

impl Engine for Gate {
    fn run(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
        let mut state = self.state.lock().unwrap();
        state.entered += 1;
        self.changed.notify_all();
        while !state.open {
            state = self.changed.wait(state).unwrap();
        }
        drop(state);
        self.inner.run(frame)
    }
}

/// Polls `condition` until it holds, panicking after [`PATIENCE`].
pub async fn eventually<F, Fut>(mut condition: F)
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    let waited = tokio::time::timeout(PATIENCE, async {
        while !condition().await {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
    .await;
    assert!(waited.is_ok(), "condition not reached within {PATIENCE:?}");
}

/// A server on 127.0.0.1 with an ephemeral port, stopped by [`TestServer::shutdown`] or drop.
pub struct TestServer {
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<std::io::Result<()>>>,
}

impl TestServer {
    pub async fn start(engine: Arc<dyn Engine>, settings: Settings) -> TestServer {
        TestServer::start_with_models(engine, models_json(), settings).await
    }

    /// The temporal fixture pipeline with the default test settings.
    pub async fn temporal() -> TestServer {
        let models = derain_server::app::models_json(&temporal_pipeline());
        TestServer::start_with_models(temporal_pipeline(), models, settings()).await
    }

    pub async fn start_with_models(
        engine: Arc<dyn Engine>,
        models: serde_json::Value,
        settings: Settings,
    ) -> TestServer {
        let state = AppState::new(engine, models, settings).unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(derain_server::serve(listener, state, async move {
            let _ = stopped.await;
        }));
        TestServer {
            addr,
            stop: Some(stop),
            task: Some(task),
        }
    }

    /// The plain pipeline with the default test settings.
    pub async fn plain() -> TestServer {
        TestServer::start(pipeline(), settings()).await
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Sends the shutdown signal without waiting.
    pub fn signal_shutdown(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// Waits for the server to stop (after [`TestServer::signal_shutdown`]).
    pub async fn stopped(&mut self) -> std::io::Result<()> {
        let task = self.task.take().expect("server task");
        tokio::time::timeout(PATIENCE, task)
            .await
            .expect("server did not stop")
            .expect("server task panicked")
    }

    /// The `/metrics` text.
    pub async fn metrics(&self) -> String {
        reqwest::get(self.url("/metrics"))
            .await
            .unwrap()
            .text()
            .await
            .unwrap()
    }

    /// The JSON body of a GET (e.g. `/models`, `/healthz`).
    pub async fn get_json(&self, path: &str) -> serde_json::Value {
        reqwest::get(self.url(path))
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }

    /// The value of one unlabelled (or fully labelled) sample line in `/metrics`.
    pub async fn metric(&self, sample: &str) -> f64 {
        metric_value(&self.metrics().await, sample)
    }
}

pub fn metric_value(text: &str, sample: &str) -> f64 {
    text.lines()
        .find_map(|line| {
            let (name, value) = line.rsplit_once(' ')?;
            (name == sample).then(|| value.parse().ok()).flatten()
        })
        .unwrap_or(0.0)
}

impl Drop for TestServer {
    fn drop(&mut self) {
        self.signal_shutdown();
    }
}

/// A `width`×`height` frame whose content depends on `seed`, so different frames give
/// different angles and an out-of-order delivery would show.
pub fn frame(width: u32, height: u32, seed: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        let stripe = (x + y * (seed % 7 + 1) + seed * 13) % 61 < 20;
        if stripe {
            Rgb([230, 230, 235])
        } else {
            Rgb([
                (x * (seed + 3) % 256) as u8,
                (y * 2 % 256) as u8,
                (seed * 37 % 256) as u8,
            ])
        }
    })
}

pub fn encode(image: &RgbImage, format: ImageFormat) -> Vec<u8> {
    let mut bytes = Vec::new();
    image
        .write_to(&mut Cursor::new(&mut bytes), format)
        .unwrap();
    bytes
}

pub fn png(width: u32, height: u32, seed: u32) -> Vec<u8> {
    encode(&frame(width, height, seed), ImageFormat::Png)
}

/// What the core itself answers for these bytes: the reference the server must match exactly.
pub fn expected(bytes: &[u8]) -> PipelineOutput {
    let image = derain_core::decode_image(bytes, &Limits::default()).unwrap();
    pipeline().run(&image).unwrap()
}

/// Asserts that a JSON result (an NDJSON line, a JSON response, a WebSocket message) carries
/// exactly the core's two steering angles.
pub fn assert_angles(json: &serde_json::Value, want: &PipelineOutput) {
    assert_eq!(
        json["steering_derained_deg"].as_f64().unwrap() as f32,
        want.steering_derained_deg,
        "{json}"
    );
    assert_eq!(
        json["steering_raw_deg"].as_f64().unwrap() as f32,
        want.steering_raw_deg,
        "{json}"
    );
}

/// A valid, tiny PNG whose header declares `width`×`height` pixels (a decompression bomb when
/// huge): signature, an IHDR with a correct CRC, one empty IDAT and IEND.
pub fn png_declaring(width: u32, height: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let mut crc = crc32fast::Hasher::new();
        crc.update(kind);
        crc.update(data);
        out.extend_from_slice(&crc.finalize().to_be_bytes());
    }
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB, deflate, no filter, no interlace
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(
        &mut png,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut png, b"IEND", &[]);
    png
}
