//! `derain-server --model models/derain.onnx`: load the models, then serve until SIGINT/SIGTERM.

use std::io::IsTerminal;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use derain_core::{Derainer, Limits, Pipeline, Steerer};
use derain_server::{serve, AppState, Settings};
use tracing_subscriber::EnvFilter;

/// An HTTP service that derains camera frames and steers on them, on the CPU.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Args {
    /// The deraining ONNX model (with a derain.contract in its metadata).
    #[arg(long)]
    model: PathBuf,
    /// The steering (PilotNet) ONNX model [default: pilotnet.onnx beside --model].
    #[arg(long)]
    steering_model: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Inference worker threads [default: the number of cores].
    #[arg(long, value_parser = clap::value_parser!(u16).range(1..))]
    workers: Option<u16>,
    /// Frames that may wait for a worker; beyond this, requests get 503 with Retry-After.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..))]
    queue: u16,
    /// Largest request body in bytes (and largest WebSocket message).
    #[arg(long, default_value_t = derain_server::DEFAULT_MAX_BODY)]
    max_body: usize,
    /// Largest image in pixels (width × height), checked before decoding.
    #[arg(long, default_value_t = Limits::DEFAULT_MAX_PIXELS)]
    max_pixels: u64,
    /// Seconds a request may take (reading its body: 408 past it; processing: 503); at most a
    /// day. On /stream: a message must arrive, and a result be taken, within it; pings go every
    /// half of it, and a client silent for it is closed (1008).
    #[arg(long, default_value = "30", value_parser = derain_server::seconds::parse)]
    timeout: Duration,
    /// WebSocket streams open at once; the next gets 503 before its upgrade. Each may hold its
    /// window (2 per worker) of frames of up to --max-body bytes.
    #[arg(long, default_value_t = 16, value_parser = clap::value_parser!(u16).range(1..))]
    max_streams: u16,
    /// Do not serve the live page at / and /demo (API only).
    #[arg(long)]
    no_page: bool,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    // Logs go to stderr, colourless unless a person is watching.
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .init();
    // (A zero --timeout is refused with the state, by `AppState::new`.)
    let args = Args::parse();

    let limits = Limits {
        max_pixels: args.max_pixels,
        max_bytes: args.max_body,
    };
    let steering_model = args
        .steering_model
        .clone()
        .unwrap_or_else(|| args.model.with_file_name("pilotnet.onnx"));
    // Models load before the port opens: a bad model is a start-up failure, never a 500 later.
    let derainer = Derainer::load(&args.model, limits).context("loading the deraining model")?;
    let steerer = Steerer::load(&steering_model, limits).context("loading the steering model")?;
    let pipeline = Pipeline::new(derainer, steerer)?;
    let models = derain_server::app::models_json(&pipeline);

    let workers = args.workers.map_or_else(
        || std::thread::available_parallelism().map_or(1, |n| n.get()),
        usize::from,
    );
    let settings = Settings {
        workers,
        queue: usize::from(args.queue),
        max_body: args.max_body,
        limits,
        timeout: args.timeout,
        max_streams: usize::from(args.max_streams),
        page: !args.no_page,
    };
    let state = AppState::new(Arc::new(pipeline), models, settings)?;
    let shutdown = shutdown_signal()?;
    let listener = tokio::net::TcpListener::bind(args.addr)
        .await
        .with_context(|| format!("binding {}", args.addr))?;
    tracing::info!(
        addr = %listener.local_addr()?,
        workers,
        queue = args.queue,
        kernels = %derain_core::apply_kernel_policy(),
        direct_vectors = %derain_core::VectorWidth::host(),
        "derain-server listening"
    );
    serve(listener, state, shutdown).await?;
    tracing::info!("derain-server stopped");
    Ok(())
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM (what `docker stop` and systemd send). The listeners
/// are registered when this is called, before the port opens: a SIGTERM that arrives right after
/// the "listening" line must shut the server down gracefully, not kill it with the default action.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut interrupt = signal(SignalKind::interrupt()).context("listening for SIGINT")?;
        let mut terminate = signal(SignalKind::terminate()).context("listening for SIGTERM")?;
        Ok(async move {
            tokio::select! {
                _ = interrupt.recv() => {}
                _ = terminate.recv() => {}
            }
        })
    }
    #[cfg(not(unix))]
    {
        Ok(async {
            if let Err(err) = tokio::signal::ctrl_c().await {
                tracing::error!(%err, "cannot listen for Ctrl-C");
                std::future::pending::<()>().await;
            }
        })
    }
}
