//! Bounded inference workers, off the async runtime.
//!
//! Decoding, the networks and encoding are all CPU-bound; on the async executor they would stall
//! every connection on that thread. So each frame becomes a job on one bounded channel drained by
//! `workers` plain OS threads. The channel's capacity is the only queue: a full queue is answered
//! at once (503) by [`Pool::try_submit`], or waited on by [`Pool::submit`] for streams that apply
//! their own back-pressure. Memory therefore stays bounded by `queue × max-body` however many
//! connections arrive, because the limit lives in one shared channel rather than per connection.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use axum::body::Bytes;
use derain_core::{decode_frame, Limits, Pipeline, PipelineOutput};
use image::DynamicImage;
use tokio::sync::{mpsc, oneshot};

use crate::error::ApiError;
use crate::frame::{FrameResult, FrameTimings, ImageFormat, WindowUse};
use crate::history::{SharedHistory, Turn};
use crate::metrics::Metrics;

/// What a worker runs on a decoded frame. The server runs the core's [`Pipeline`]; tests wrap it
/// to hold a worker busy at a chosen moment.
pub trait Engine: Send + Sync + 'static {
    /// One frame alone (a temporal model sees it repeated as its window).
    fn run(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput>;

    /// How many consecutive frames the deraining model reads (1: a single-frame model).
    fn frames(&self) -> usize {
        1
    }

    /// One frame of a stream whose place in the stream's order is `turn`: prepare it, take the
    /// window ending at it, derain. An engine without a history gives the turn up and runs the
    /// frame alone. Returns the output and the distinct frames its window held.
    fn run_in_stream(
        &self,
        frame: &DynamicImage,
        turn: Turn,
    ) -> derain_core::Result<(PipelineOutput, usize)> {
        drop(turn);
        self.run(frame).map(|output| (output, 1))
    }
}

impl Engine for Pipeline {
    fn run(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
        Pipeline::run(self, frame)
    }

    fn frames(&self) -> usize {
        Pipeline::frames(self)
    }

    fn run_in_stream(
        &self,
        frame: &DynamicImage,
        turn: Turn,
    ) -> derain_core::Result<(PipelineOutput, usize)> {
        let started = Instant::now();
        // A frame that cannot be prepared drops its turn here: it never enters the history.
        let prepared = self.derainer().prepare(frame)?;
        let preprocess = started.elapsed();
        let window = turn.take(prepared, (frame.width(), frame.height()));
        let mut output = self.run_window(&window.frames.iter().collect::<Vec<_>>())?;
        output.timings.preprocess = preprocess;
        output.history_reset = window.reset;
        Ok((output, window.history_frames))
    }
}

type Reply = Result<FrameResult, ApiError>;

struct Job {
    frame: Bytes,
    format: ImageFormat,
    enqueued: Instant,
    reply: oneshot::Sender<Reply>,
    /// The frame's place in its stream (a temporal model's history), if it belongs to one.
    turn: Option<Turn>,
}

/// The inference workers and their queue. Dropping the pool lets the workers finish the queued
/// jobs and exit.
pub struct Pool {
    sender: mpsc::Sender<Job>,
    workers: usize,
    queue: usize,
    frames: usize,
    metrics: Arc<Metrics>,
}

/// A submitted frame; await [`Ticket::result`] for its outcome. Dropping the ticket cancels the
/// job if no worker has started it yet.
pub struct Ticket(oneshot::Receiver<Reply>);

impl Ticket {
    pub async fn result(self) -> Reply {
        self.0.await.unwrap_or_else(|_| {
            Err(ApiError::Internal {
                reason: "the inference worker stopped before answering".to_owned(),
            })
        })
    }
}

impl Pool {
    /// Starts `workers` threads sharing `engine`, with room for `queue` waiting frames.
    pub fn start(
        engine: Arc<dyn Engine>,
        limits: Limits,
        workers: usize,
        queue: usize,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Pool> {
        let workers = workers.max(1);
        let queue = queue.max(1);
        let frames = engine.frames().max(1);
        let (sender, receiver) = mpsc::channel::<Job>(queue);
        let receiver = Arc::new(Mutex::new(receiver));
        let limits = Arc::new(limits);
        for index in 0..workers {
            let worker = Worker {
                engine: Arc::clone(&engine),
                limits: Arc::clone(&limits),
                metrics: Arc::clone(&metrics),
                receiver: Arc::clone(&receiver),
            };
            std::thread::Builder::new()
                .name(format!("derain-worker-{index}"))
                .spawn(move || worker.run())?;
        }
        Ok(Pool {
            sender,
            workers,
            queue,
            frames,
            metrics,
        })
    }

    pub fn workers(&self) -> usize {
        self.workers
    }

    /// How many frames one stream or multi-frame request keeps in flight: enough to keep every
    /// worker busy while finished frames are being sent, few enough that one client cannot fill
    /// the queue alone when the queue is larger.
    pub fn stream_window(&self) -> usize {
        2 * self.workers
    }

    pub fn queue_capacity(&self) -> usize {
        self.queue
    }

    /// How many consecutive frames the deraining model reads (K > 1: a temporal model).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// A history for one stream's frames when the model is temporal; `None` for a single-frame
    /// model, whose frames need none.
    pub fn new_history(&self) -> Option<Arc<SharedHistory>> {
        (self.frames > 1).then(|| SharedHistory::new(self.frames))
    }

    /// Frames waiting for a worker now.
    pub fn queue_depth(&self) -> usize {
        self.queue - self.sender.capacity()
    }

    /// Queues a frame, or refuses it at once when the queue is full. With `history`, the frame
    /// is the next of that stream (its place is taken as it enters the queue).
    pub fn try_submit(
        &self,
        frame: Bytes,
        format: ImageFormat,
        history: Option<&Arc<SharedHistory>>,
    ) -> Result<Ticket, ApiError> {
        match self.sender.try_reserve() {
            Ok(permit) => Ok(self.send(permit, frame, format, history)),
            Err(mpsc::error::TrySendError::Full(())) => {
                self.metrics.queue_rejected.inc();
                Err(ApiError::Overloaded {
                    workers: self.workers,
                    queue: self.queue,
                })
            }
            Err(mpsc::error::TrySendError::Closed(())) => Err(ApiError::ShuttingDown),
        }
    }

    /// Queues a frame, waiting for room. For callers that bound their own number of frames in
    /// flight (a stream, the later frames of a multi-frame request), so waiting cannot pile up.
    /// Cancel-safe: dropping the future before it resolves queues nothing.
    pub async fn submit(
        &self,
        frame: Bytes,
        format: ImageFormat,
        history: Option<&Arc<SharedHistory>>,
    ) -> Result<Ticket, ApiError> {
        let permit = self
            .sender
            .reserve()
            .await
            .map_err(|_| ApiError::ShuttingDown)?;
        Ok(self.send(permit, frame, format, history))
    }

    /// Sends into a reserved slot; counting before the send keeps the gauge from dipping below
    /// zero when a worker takes the job at once. The stream's turn is issued here, with the
    /// slot in hand, so turns follow queue order (what lets a worker wait for earlier turns).
    fn send(
        &self,
        permit: mpsc::Permit<'_, Job>,
        frame: Bytes,
        format: ImageFormat,
        history: Option<&Arc<SharedHistory>>,
    ) -> Ticket {
        let (reply, receiver) = oneshot::channel();
        let job = Job {
            frame,
            format,
            enqueued: Instant::now(),
            reply,
            turn: history.map(SharedHistory::issue),
        };
        self.metrics.queue_depth.inc();
        permit.send(job);
        Ticket(receiver)
    }
}

struct Worker {
    engine: Arc<dyn Engine>,
    limits: Arc<Limits>,
    metrics: Arc<Metrics>,
    receiver: Arc<Mutex<mpsc::Receiver<Job>>>,
}

impl Worker {
    fn run(self) {
        loop {
            // Only the idle worker waiting for the next job holds the lock; the others are busy
            // or queued behind it, so the lock costs nothing.
            let job = self
                .receiver
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .blocking_recv();
            let Some(mut job) = job else { return };
            self.metrics.queue_depth.dec();
            if job.reply.is_closed() {
                // The client went away (disconnect, timeout, a dropped stale frame): skip the work
                // (dropping the job gives its stream turn up).
                continue;
            }
            let queue = job.enqueued.elapsed();
            self.metrics.observe_stage("queue", queue);
            let turn = job.turn.take();
            let outcome = catch_unwind(AssertUnwindSafe(|| self.process(&job, turn, queue)))
                .unwrap_or_else(|_| {
                    Err(ApiError::Internal {
                        reason: "the inference worker panicked on this frame".to_owned(),
                    })
                });
            // A closed receiver means the client gave up meanwhile; nothing to tell.
            let _ = job.reply.send(outcome);
        }
    }

    fn process(&self, job: &Job, turn: Option<Turn>, queue: std::time::Duration) -> Reply {
        let started = Instant::now();
        let frame = decode_frame(&job.frame, &self.limits)?;
        let decode = started.elapsed();

        let inference_started = Instant::now();
        let (output, window) = match turn {
            Some(turn) => {
                let (output, frames) = self.engine.run_in_stream(&frame, turn)?;
                let reset = output.history_reset;
                (output, Some(WindowUse::History { frames, reset }))
            }
            None => {
                let repeated = (self.engine.frames() > 1).then_some(WindowUse::Repeated);
                (self.engine.run(&frame)?, repeated)
            }
        };
        self.metrics
            .observe_stage("inference", inference_started.elapsed());

        let encode_started = Instant::now();
        let image = job.format.encode(&output.derained)?;
        let encode = encode_started.elapsed();

        let timings = FrameTimings {
            queue,
            decode,
            preprocess: output.timings.preprocess,
            derain: output.timings.derain,
            steer_derained: output.timings.steer_derained,
            steer_raw: output.timings.steer_raw,
            encode,
        };
        for (stage, duration) in timings.stages().into_iter().skip(1) {
            self.metrics.observe_stage(stage, duration);
        }
        Ok(FrameResult {
            image,
            format: job.format,
            width: output.derained.width(),
            height: output.derained.height(),
            steering_derained_deg: output.steering_derained_deg,
            steering_raw_deg: output.steering_raw_deg,
            timings,
            window,
        })
    }
}
