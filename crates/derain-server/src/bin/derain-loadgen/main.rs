//! `derain-loadgen`: a bounded load generator for derain-server, in one run.
//!
//! Starts the server in-process on an ephemeral 127.0.0.1 port (real TCP, real HTTP and
//! WebSocket clients), then runs the same synthetic frames through:
//! the core directly (1 thread, and one thread per worker), sequential HTTP `POST /derain`,
//! 1/2/8 (see `--streams`) concurrent WebSocket streams, and 2/8 concurrent HTTP clients. Each
//! stage is bounded by `--frames` per client and `--stage-secs`. It prints frames/s, p50/p99
//! latency, errors, counted 503s and the process's resident memory after each stage.
//! `--soak-secs 300` then keeps `--soak-streams` streams busy and prints memory every 10 s.
//!
//! Frames: synthetic squares by default (`--size 256`), camera-sized ones (`--size 1280x720
//! --format jpeg`, what a camera sends), or real image files (`--frame FILE`, repeatable).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Parser;
use derain_core::image::codecs::jpeg::JpegEncoder;
use derain_core::image::{DynamicImage, ImageFormat, Rgb, RgbImage};
use derain_core::{decode_frame, decode_image, Derainer, Limits, Pipeline, Steerer};
use derain_server::frame::OutputSize;
use derain_server::{serve, AppState, Settings};
use futures_util::{SinkExt, StreamExt};
use tokio_tungstenite::tungstenite::Message;

mod overhead;

use overhead::{overhead_rounds, FrameBreakdown};

#[derive(Debug, Parser)]
#[command(about = "Load-test derain-server against the core, with the same frames")]
struct Args {
    #[arg(long)]
    model: PathBuf,
    /// [default: pilotnet.onnx beside --model]
    #[arg(long)]
    steering_model: Option<PathBuf>,
    /// Frames per client per stage.
    #[arg(long, default_value_t = 64, value_parser = count_up_to(10_000_000))]
    frames: usize,
    /// Upper bound on each stage's wall time, in seconds (at most a day).
    #[arg(long, default_value = "60", value_parser = derain_server::seconds::parse_positive)]
    stage_secs: Duration,
    /// Concurrent WebSocket streams to test, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,8", value_parser = count_up_to(MAX_CLIENTS))]
    streams: Vec<usize>,
    /// Concurrent HTTP clients to test, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,8", value_parser = count_up_to(MAX_CLIENTS))]
    http_clients: Vec<usize>,
    /// Size of the synthetic frames: a side (`256`, a square) or `WIDTHxHEIGHT` (`1280x720`).
    #[arg(long, default_value = "256", value_parser = parse_size)]
    size: (u32, u32),
    /// Encoding of the synthetic frames.
    #[arg(long, value_enum, default_value_t = FrameFormat::Png)]
    format: FrameFormat,
    /// The derained image each frame asks back: the contract's square, or the whole frame at its
    /// own size (the server's `size=full`; the core stages time `Pipeline::run_full`).
    #[arg(long, value_enum, default_value_t = OutputSize::Square)]
    output: OutputSize,
    /// Send these PNG or JPEG files (e.g. real camera frames) instead of synthetic frames (repeat).
    #[arg(long = "frame", value_name = "FILE")]
    frame_files: Vec<PathBuf>,
    /// Server workers [default: the number of cores].
    #[arg(long, value_parser = count_up_to(MAX_CLIENTS))]
    workers: Option<usize>,
    /// Frames that may wait for a worker (the server's `--queue`).
    #[arg(long, default_value_t = 16, value_parser = count_up_to(u64::from(u16::MAX)))]
    queue: usize,
    /// After the stages, keep streams busy this long, printing memory every 10 s (0: no soak).
    #[arg(long, default_value = "0", value_parser = derain_server::seconds::parse)]
    soak_secs: Duration,
    #[arg(long, default_value_t = 8, value_parser = count_up_to(MAX_CLIENTS))]
    soak_streams: usize,
    /// After the stages, this many rounds in which the core (one thread) and one sequential HTTP
    /// client take turns, `--frames` frames each: the sequential overhead from stages seconds
    /// apart instead of minutes, the best p50 of each beside the median of the rounds (0: off).
    #[arg(long, default_value_t = 0)]
    overhead_rounds: usize,
    /// Frames each WebSocket client keeps in flight (sent, result not yet read) [default: 2 per
    /// worker, the server's own per-stream window]. A camera sends at its frame rate and never
    /// far ahead, so latency is measured from a bounded window, not from a TCP backlog.
    #[arg(long, value_parser = count_up_to(MAX_CLIENTS))]
    window: Option<usize>,
}

/// The most streams, clients, worker threads or in-flight frames a flag asks for: far past what a
/// load test on one machine runs, and far inside what the channels and threads they become allow.
const MAX_CLIENTS: u64 = 1024;

/// The in-process server's `--max-body` (the server's default): a `--frame` file must fit in one
/// request.
const MAX_BODY: usize = derain_server::DEFAULT_MAX_BODY;

/// A count flag of 1 to `max` (clap's ranged parser, as derain-server's flags use). Zero made
/// stages print NaN rows (or the soak spin in a tight loop), and a huge one panicked creating a
/// channel or the server's threads; clap now says why.
fn count_up_to(max: u64) -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::new().range(1..=max)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum FrameFormat {
    Png,
    Jpeg,
}

impl FrameFormat {
    fn content_type(self) -> &'static str {
        match self {
            FrameFormat::Png => "image/png",
            FrameFormat::Jpeg => "image/jpeg",
        }
    }
}

/// One encoded frame as a client sends it.
#[derive(Debug, Clone)]
struct Frame {
    bytes: Vec<u8>,
    content_type: &'static str,
}

/// What every stage sends: the frames, taken in turn, and the derained image each asks back.
struct Workload {
    frames: Vec<Frame>,
    output: OutputSize,
}

impl Workload {
    /// The `i`-th frame to send (they repeat).
    fn frame(&self, i: usize) -> &Frame {
        &self.frames[i % self.frames.len()]
    }

    /// The `size` query the server reads, for `/derain?...` and `/stream?...`.
    fn size_query(&self) -> &'static str {
        match self.output {
            OutputSize::Square => "size=square",
            OutputSize::Full => "size=full",
        }
    }
}

/// `256` (a square) or `1280x720`.
fn parse_size(text: &str) -> Result<(u32, u32), String> {
    let parse = |part: &str| -> Result<u32, String> {
        match part.trim().parse::<u32>() {
            Ok(n) if (1..=8192).contains(&n) => Ok(n),
            _ => Err(format!(
                "{part:?} is not a side in pixels (1 to 8192); write a side like 256 or WIDTHxHEIGHT like 1280x720"
            )),
        }
    };
    match text.split_once(['x', 'X']) {
        Some((w, h)) => Ok((parse(w)?, parse(h)?)),
        None => parse(text).map(|side| (side, side)),
    }
}

/// What one client of a stage saw, or all of them added up.
#[derive(Debug, Default)]
struct Tally {
    /// One per frame answered.
    latencies: Vec<Duration>,
    errors: usize,
    refused_503: usize,
    /// HTTP frames only: where each answered frame's time went, from its `server-timing`.
    breakdowns: Vec<FrameBreakdown>,
}

impl Tally {
    fn add(&mut self, other: Tally) {
        self.latencies.extend(other.latencies);
        self.errors += other.errors;
        self.refused_503 += other.refused_503;
        self.breakdowns.extend(other.breakdowns);
    }

    /// Counts one HTTP POST sent at `t0`: its latency once the whole reply is read (and where
    /// its time went, from `server-timing`), a 503, or an error.
    async fn record(&mut self, sent: reqwest::Result<reqwest::Response>, t0: Instant) {
        match sent {
            Ok(response) if response.status().is_success() => {
                let server_timing = response
                    .headers()
                    .get("server-timing")
                    .and_then(|value| value.to_str().ok())
                    .map(str::to_owned);
                if response.bytes().await.is_ok() {
                    let latency = t0.elapsed();
                    self.latencies.push(latency);
                    self.breakdowns.extend(
                        server_timing.and_then(|timing| FrameBreakdown::parse(&timing, latency)),
                    );
                } else {
                    self.errors += 1;
                }
            }
            Ok(response) if response.status() == 503 => {
                self.refused_503 += 1;
                // Honour Retry-After loosely: back off one frame's time, not a second, so the
                // stage measures the server rather than the wait.
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Ok(_) | Err(_) => self.errors += 1,
        }
    }
}

/// One stage's measurements.
struct Stage {
    name: String,
    elapsed: Duration,
    tally: Tally,
}

impl Stage {
    /// The stage `name` that began at `started` and ends now, from its clients' tallies.
    fn finish(name: String, started: Instant, clients: Vec<Tally>) -> Stage {
        let mut tally = Tally::default();
        for client in clients {
            tally.add(client);
        }
        Stage {
            name,
            elapsed: started.elapsed(),
            tally,
        }
    }

    fn frames(&self) -> usize {
        self.tally.latencies.len()
    }

    fn fps(&self) -> f64 {
        self.frames() as f64 / self.elapsed.as_secs_f64()
    }

    fn percentile(&self, p: f64) -> f64 {
        if self.tally.latencies.is_empty() {
            return f64::NAN;
        }
        let mut sorted = self.tally.latencies.clone();
        sorted.sort();
        let index = ((sorted.len() - 1) as f64 * p).round() as usize;
        sorted[index].as_secs_f64() * 1e3
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(run(args))
}

async fn run(args: Args) -> anyhow::Result<()> {
    let steering_model = args
        .steering_model
        .clone()
        .unwrap_or_else(|| args.model.with_file_name("pilotnet.onnx"));
    let limits = Limits::default();
    let derainer = Derainer::load(&args.model, limits).context("loading the deraining model")?;
    let steerer = Steerer::load(&steering_model, limits).context("loading the steering model")?;
    let models = serde_json::json!({"derain": derainer.info(), "steering": steerer.info()});
    let pipeline = Arc::new(Pipeline::new(derainer, steerer)?);
    let workers = args
        .workers
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    let window = args.window.unwrap_or(2 * workers);
    let (frames, described) = if args.frame_files.is_empty() {
        let (width, height) = args.size;
        let frames = synthetic_frames(width, height, 16, args.format)?;
        (
            frames,
            format!("synthetic {width}x{height} {:?} frames", args.format).to_lowercase(),
        )
    } else {
        let frames = file_frames(&args.frame_files)?;
        let described = format!("{} frame file(s)", frames.len());
        (frames, described)
    };
    let frames = Arc::new(Workload {
        frames,
        output: args.output,
    });
    let stage_cap = args.stage_secs;
    println!(
        "derain-loadgen: model {}, {described} ({} derained back), {workers} workers, queue {}, {} frames per client, stages capped at {:.0} s, {window} frames in flight per stream",
        args.model.display(),
        frames.size_query(),
        args.queue,
        args.frames,
        args.stage_secs.as_secs_f64()
    );

    let mut stages = vec![
        core_stage(&pipeline, &frames, 1, args.frames, stage_cap).await?,
        core_stage(&pipeline, &frames, workers, args.frames, stage_cap).await?,
    ];
    print_rss("after the core stages");

    let settings = Settings {
        workers,
        queue: args.queue,
        max_body: MAX_BODY,
        limits,
        timeout: Duration::from_secs(30),
        // every stage's streams (and the soak's) open at once
        max_streams: args
            .streams
            .iter()
            .fold(args.soak_streams, |most, &n| most.max(n)),
        page: false,
    };
    let state = AppState::new(pipeline.clone(), models, settings)?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(serve(listener, state, async move {
        let _ = stopped.await;
    }));

    for &clients in &args.http_clients {
        stages.push(http_stage(addr, &frames, clients, args.frames, stage_cap).await?);
        print_rss(&format!("after http x{clients}"));
    }
    for &streams in &args.streams {
        stages.push(ws_stage(addr, &frames, streams, args.frames, window, stage_cap).await?);
        print_rss(&format!("after ws x{streams}"));
    }
    print_table(&stages, workers);
    if args.overhead_rounds > 0 {
        overhead_rounds(
            &pipeline,
            addr,
            &frames,
            args.frames,
            args.overhead_rounds,
            stage_cap,
        )
        .await?;
    }

    if !args.soak_secs.is_zero() {
        soak(addr, &frames, args.soak_streams, window, args.soak_secs).await?;
    }
    let _ = stop.send(());
    server.await??;
    Ok(())
}

/// Distinct frames (rain-like streaks over a gradient), encoded once up front.
fn synthetic_frames(
    width: u32,
    height: u32,
    count: u32,
    format: FrameFormat,
) -> anyhow::Result<Vec<Frame>> {
    (0..count)
        .map(|seed| {
            let image = RgbImage::from_fn(width, height, |x, y| {
                if (x * 3 + y * 7 + seed * 11) % 53 < 4 {
                    Rgb([220, 220, 230])
                } else {
                    Rgb([(x % 256) as u8, (y % 256) as u8, (seed * 16 % 256) as u8])
                }
            });
            let mut bytes = Vec::new();
            match format {
                FrameFormat::Png => DynamicImage::ImageRgb8(image)
                    .write_to(&mut std::io::Cursor::new(&mut bytes), ImageFormat::Png)?,
                // quality 90: a camera's usual setting
                FrameFormat::Jpeg => {
                    JpegEncoder::new_with_quality(&mut bytes, 90).encode_image(&image)?
                }
            }
            Ok(Frame {
                bytes,
                content_type: format.content_type(),
            })
        })
        .collect()
}

/// Image files sent as they are; each must be a PNG or JPEG the server accepts (checked here, so
/// a bad file fails the run up front rather than as a column of errors).
fn file_frames(paths: &[PathBuf]) -> anyhow::Result<Vec<Frame>> {
    paths
        .iter()
        .map(|path| {
            let bytes = std::fs::read(path)
                .with_context(|| format!("--frame {}: cannot read it", path.display()))?;
            if bytes.len() > MAX_BODY {
                bail!(
                    "--frame {}: {} bytes, over the {MAX_BODY} bytes a request to the server may hold",
                    path.display(),
                    bytes.len()
                );
            }
            let content_type = match derain_core::image::guess_format(&bytes) {
                Ok(ImageFormat::Png) => "image/png",
                Ok(ImageFormat::Jpeg) => "image/jpeg",
                _ => bail!("--frame {}: not a PNG or JPEG image", path.display()),
            };
            decode_image(&bytes, &Limits::default()).with_context(|| {
                format!("--frame {}: the server would refuse it", path.display())
            })?;
            Ok(Frame {
                bytes,
                content_type,
            })
        })
        .collect()
}

/// The core alone: decode + pipeline on `threads` OS threads, each sequential. The decode is the
/// server's own (`decode_frame`: a JPEG's centre square; `decode_image`, the whole frame, for
/// `--output full`), so the overhead rows compare equal work.
async fn core_stage(
    pipeline: &Arc<Pipeline>,
    frames: &Arc<Workload>,
    threads: usize,
    per_thread: usize,
    cap: Duration,
) -> anyhow::Result<Stage> {
    let started = Instant::now();
    let handles: Vec<_> = (0..threads)
        .map(|thread| {
            let pipeline = Arc::clone(pipeline);
            let frames = Arc::clone(frames);
            std::thread::spawn(move || -> anyhow::Result<Tally> {
                let mut latencies = Vec::new();
                for i in 0..per_thread {
                    if started.elapsed() > cap {
                        break;
                    }
                    let t0 = Instant::now();
                    let frame = frames.frame(i + thread);
                    match frames.output {
                        OutputSize::Square => {
                            pipeline.run(&decode_frame(&frame.bytes, &Limits::default())?)?
                        }
                        OutputSize::Full => {
                            pipeline.run_full(&decode_image(&frame.bytes, &Limits::default())?)?
                        }
                    };
                    latencies.push(t0.elapsed());
                }
                Ok(Tally {
                    latencies,
                    ..Tally::default()
                })
            })
        })
        .collect();
    let mut tallies = Vec::with_capacity(threads);
    for handle in handles {
        match handle.join() {
            Ok(result) => tallies.push(result?),
            Err(_) => bail!("a core thread panicked"),
        }
    }
    Ok(Stage::finish(
        format!("core, {threads} thread(s)"),
        started,
        tallies,
    ))
}

/// `clients` concurrent HTTP clients, each posting frames one after another (keep-alive).
async fn http_stage(
    addr: SocketAddr,
    frames: &Arc<Workload>,
    clients: usize,
    per_client: usize,
    cap: Duration,
) -> anyhow::Result<Stage> {
    let started = Instant::now();
    let url = format!("http://{addr}/derain?{}", frames.size_query());
    let tasks: Vec<_> = (0..clients)
        .map(|client_index| {
            let frames = Arc::clone(frames);
            let url = url.clone();
            tokio::spawn(async move {
                let client = reqwest::Client::new();
                let mut tally = Tally::default();
                for i in 0..per_client {
                    if started.elapsed() > cap {
                        break;
                    }
                    let t0 = Instant::now();
                    let frame = frames.frame(i + client_index);
                    let sent = client
                        .post(&url)
                        .header("content-type", frame.content_type)
                        .body(frame.bytes.clone())
                        .send()
                        .await;
                    tally.record(sent, t0).await;
                }
                tally
            })
        })
        .collect();
    let mut tallies = Vec::with_capacity(clients);
    for task in tasks {
        tallies.push(task.await?);
    }
    Ok(Stage::finish(
        format!("HTTP POST, {clients} client(s)"),
        started,
        tallies,
    ))
}

/// `streams` concurrent WebSocket streams (policy `all`), each keeping `window` frames in
/// flight while reading results; latency is send → result.
async fn ws_stage(
    addr: SocketAddr,
    frames: &Arc<Workload>,
    streams: usize,
    per_stream: usize,
    window: usize,
    cap: Duration,
) -> anyhow::Result<Stage> {
    let started = Instant::now();
    let tasks: Vec<_> = (0..streams)
        .map(|stream_index| {
            let frames = Arc::clone(frames);
            tokio::spawn(async move {
                run_ws_stream(addr, frames, stream_index, per_stream, window, started, cap).await
            })
        })
        .collect();
    let mut tallies = Vec::with_capacity(streams);
    for task in tasks {
        tallies.push(task.await??);
    }
    Ok(Stage::finish(
        format!("WebSocket, {streams} stream(s)"),
        started,
        tallies,
    ))
}

async fn run_ws_stream(
    addr: SocketAddr,
    frames: Arc<Workload>,
    offset: usize,
    count: usize,
    window: usize,
    started: Instant,
    cap: Duration,
) -> anyhow::Result<Tally> {
    let (socket, _) = tokio_tungstenite::connect_async(format!(
        "ws://{addr}/stream?policy=all&{}",
        frames.size_query()
    ))
    .await?;
    let (mut sink, mut source) = socket.split();
    // Send times of the frames whose results are still due, oldest first. Its capacity is the
    // window: the sender waits for a free slot before sending, and a slot frees when the
    // receiver reads a frame's result.
    let (sent_at, mut in_flight) = tokio::sync::mpsc::channel::<Instant>(window);
    let sender = tokio::spawn(async move {
        for i in 0..count {
            if started.elapsed() > cap {
                break;
            }
            // Fails once the receiver is done: nothing more will be read.
            let Ok(slot) = sent_at.reserve().await else {
                break;
            };
            slot.send(Instant::now());
            let frame = frames.frame(i + offset).bytes.clone();
            if sink.send(Message::binary(frame)).await.is_err() {
                break;
            }
        }
        sink
    });
    let mut tally = Tally::default();
    let mut expected = 0usize;
    while expected < count {
        let deadline = cap.saturating_sub(started.elapsed()) + Duration::from_secs(5);
        let Ok(Some(message)) = tokio::time::timeout(deadline, source.next()).await else {
            break;
        };
        match message? {
            Message::Text(text) => {
                let value: serde_json::Value = serde_json::from_str(&text)?;
                if value.get("error").is_some() {
                    tally.errors += 1;
                    expected += 1;
                    let _ = in_flight.try_recv();
                } else if value["frame"].as_u64() != Some(expected as u64) {
                    bail!(
                        "out of order: got frame {} expecting {expected}",
                        value["frame"]
                    );
                }
            }
            Message::Binary(_) => {
                if let Ok(sent) = in_flight.try_recv() {
                    tally.latencies.push(sent.elapsed());
                }
                expected += 1;
            }
            _ => {}
        }
        if started.elapsed() > cap && in_flight.is_empty() {
            break;
        }
    }
    // The sender may be waiting for a slot that no result will free; closing the channel
    // ends it.
    drop(in_flight);
    let mut sink = sender.await?;
    let _ = sink.send(Message::Close(None)).await;
    Ok(tally)
}

/// Keeps `streams` streams busy for `duration`, printing resident memory every 10 s.
async fn soak(
    addr: SocketAddr,
    frames: &Arc<Workload>,
    streams: usize,
    window: usize,
    duration: Duration,
) -> anyhow::Result<()> {
    println!(
        "\nsoak: {streams} streams for {:.0} s",
        duration.as_secs_f64()
    );
    let started = Instant::now();
    let mut total = 0usize;
    let mut errors = 0usize;
    print_rss("soak start");
    while started.elapsed() < duration {
        let round = Duration::from_secs(10).min(duration.saturating_sub(started.elapsed()));
        let stage = ws_stage(addr, frames, streams, usize::MAX / 2, window, round).await?;
        total += stage.frames();
        errors += stage.tally.errors;
        print_rss(&format!(
            "soak t={:>4.0} s, {:>6} frames, {:.1} frames/s this round",
            started.elapsed().as_secs_f64(),
            total,
            stage.fps()
        ));
    }
    println!("soak done: {total} frames, {errors} errors");
    Ok(())
}

fn print_table(stages: &[Stage], workers: usize) {
    let core_1 = stages.first().map(|core| core.percentile(0.5));
    let core_n_fps = stages.get(1).map(Stage::fps);
    println!(
        "\n| stage | frames | frames/s | p50 ms | p99 ms | errors | 503s | overhead vs core |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for stage in stages {
        // Sequential HTTP is compared with the core's one-thread latency; parallel stages with
        // the core's throughput on every worker.
        let overhead = if stage.name.starts_with("HTTP POST, 1 ") {
            core_1.map(|p50| format!("{:+.1}% (p50)", (stage.percentile(0.5) / p50 - 1.0) * 100.0))
        } else if stage.name.starts_with("core") {
            None
        } else {
            core_n_fps.map(|fps| format!("{:+.1}% (time/frame)", (fps / stage.fps() - 1.0) * 100.0))
        };
        println!(
            "| {} | {} | {:.1} | {:.1} | {:.1} | {} | {} | {} |",
            stage.name,
            stage.frames(),
            stage.fps(),
            stage.percentile(0.5),
            stage.percentile(0.99),
            stage.tally.errors,
            stage.tally.refused_503,
            overhead.unwrap_or_else(|| "-".to_owned())
        );
    }
    println!("(core with {workers} thread(s) is the throughput reference for the parallel stages)");
}

/// Resident memory of this process (server and clients together), from /proc on Linux.
fn print_rss(label: &str) {
    let rss = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find(|line| line.starts_with("VmRSS:"))
                .map(|line| line.trim_start_matches("VmRSS:").trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".to_owned());
    println!("  rss {label}: {rss}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_as_a_side_or_width_by_height() {
        assert_eq!(parse_size("256"), Ok((256, 256)));
        assert_eq!(parse_size("1280x720"), Ok((1280, 720)));
        assert_eq!(parse_size("640X360"), Ok((640, 360)));
        for bad in ["", "0", "x720", "1280x", "12.5", "99999"] {
            assert!(parse_size(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn camera_sized_jpeg_frames_are_what_the_server_accepts() {
        let contract = derain_core::Contract::default_derain();
        for format in [FrameFormat::Jpeg, FrameFormat::Png] {
            let frames = synthetic_frames(1280, 720, 2, format).unwrap();
            assert_eq!(frames.len(), 2);
            assert_ne!(frames[0].bytes, frames[1].bytes, "distinct frames");
            for frame in &frames {
                assert_eq!(frame.content_type, format.content_type());
                let image = decode_image(&frame.bytes, &Limits::default()).unwrap();
                assert_eq!((image.width(), image.height()), (1280, 720));
                let prepared = contract.prepare_frame(&image).unwrap();
                assert_eq!(prepared.dimensions(), (256, 256));
            }
        }
        let jpeg = &synthetic_frames(64, 64, 1, FrameFormat::Jpeg).unwrap()[0].bytes;
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8], "a JPEG starts with SOI");
    }

    #[test]
    fn the_output_queries_are_what_the_routes_read() {
        use axum::extract::Query;
        use axum::http::Uri;
        use derain_server::routes::{derain::DerainQuery, stream::StreamQuery};

        let uri = |text: String| -> Uri { text.parse().unwrap() };
        for output in [OutputSize::Square, OutputSize::Full] {
            let workload = Workload {
                frames: Vec::new(),
                output,
            };
            let query = workload.size_query();
            let post = uri(format!("/derain?{query}"));
            assert!(Query::<DerainQuery>::try_from_uri(&post).is_ok(), "{post}");
            let stream = uri(format!("/stream?policy=all&{query}"));
            assert!(
                Query::<StreamQuery>::try_from_uri(&stream).is_ok(),
                "{stream}"
            );
        }
        // the routes do refuse a size they do not know, so the check above can fail
        let unknown = uri("/derain?size=half".to_owned());
        assert!(Query::<DerainQuery>::try_from_uri(&unknown).is_err());
    }

    #[test]
    fn frame_files_are_checked_up_front() {
        let dir = std::env::temp_dir().join(format!("derain-loadgen-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("camera.jpg");
        std::fs::write(
            &good,
            &synthetic_frames(320, 240, 1, FrameFormat::Jpeg).unwrap()[0].bytes,
        )
        .unwrap();
        let frames = file_frames(std::slice::from_ref(&good)).unwrap();
        assert_eq!(frames[0].content_type, "image/jpeg");
        let text = dir.join("notes.txt");
        std::fs::write(&text, b"not an image").unwrap();
        let err = file_frames(&[good.clone(), text.clone()]).unwrap_err();
        assert!(
            format!("{err:#}").contains("notes.txt: not a PNG or JPEG image"),
            "{err:#}"
        );
        let missing = file_frames(&[dir.join("absent.png")]).unwrap_err();
        assert!(
            format!("{missing:#}").contains("cannot read it"),
            "{missing:#}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
