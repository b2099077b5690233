//! Bounded inference workers, off the async runtime.
//!
//! Decoding, the networks and encoding are all CPU-bound; on the async executor they would stall
//! every connection on that thread. So each frame becomes a job for one of `workers` plain OS
//! threads. One bounded queue holds the jobs no worker is free for: a full queue is answered at
//! once (503) by [`Pool::try_submit`], or waited on by [`Pool::submit`] for streams that apply
//! their own back-pressure. An HTTP request is admitted before its body is read
//! ([`Pool::admit_upload`]): at most [`Pool::upload_capacity`] bodies (twice the workers and the
//! queue, room to receive the next frames while these run) are held at once, and the next is
//! answered 503 without reading it. Memory for HTTP frames therefore stays bounded by
//! `upload capacity × max-body` however many connections arrive; a WebSocket stream holds at
//! most its window of frames (`2 × workers`).
//!
//! A job goes straight to the worker that became idle last (a stack, not a line). Below full
//! load, as with one camera or one sequential client, the same worker then takes every frame and
//! finds its plan's buffers and the weights still in its caches. Taking turns, as workers did
//! when they queued for one receiver, cost each frame 0.6 ms more network time with two workers
//! (the worker's work 17.41 ms against the core's 16.82 in `derain-loadgen --overhead-rounds 6`,
//! and 16.42 against 16.54 with one worker; 2-core AMD EPYC family 25, 1280×720 JPEGs).

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{mpsc as std_mpsc, Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use axum::body::Bytes;
use derain_core::{decode_frame, decode_image, Limits, Pipeline, PipelineOutput};
use image::DynamicImage;
use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore, TryAcquireError};

use crate::error::ApiError;
use crate::frame::{FrameResult, FrameTimings, Output, OutputSize, WindowUse};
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

    /// One frame alone with the derained image at the frame's own size
    /// ([`Pipeline::run_full`]); an engine that derains only the square refuses it.
    fn run_full(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
        let _ = frame;
        Err(derain_core::Error::InvalidInput {
            reason: "this engine derains only the contract's square".to_owned(),
        })
    }
}

impl Engine for Pipeline {
    fn run(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
        Pipeline::run(self, frame)
    }

    fn frames(&self) -> usize {
        Pipeline::frames(self)
    }

    fn run_full(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
        Pipeline::run_full(self, frame)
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
    output: Output,
    enqueued: Instant,
    reply: oneshot::Sender<Reply>,
    /// The frame's place in its stream (a temporal model's history), if it belongs to one.
    turn: Option<Turn>,
}

/// A job waiting in the queue, holding its place there until a worker takes it.
struct Waiting {
    job: Job,
    _room: OwnedSemaphorePermit,
}

/// What the submitters and the workers share.
struct Dispatch {
    state: Mutex<DispatchState>,
    /// One permit per free place in the queue: `try_submit` takes one or refuses, `submit`
    /// waits for one; a job handed straight to a worker gives its permit back at once.
    room: Arc<Semaphore>,
    /// One permit per HTTP request body the server may hold ([`Pool::admit_upload`]).
    uploads: Arc<Semaphore>,
}

#[derive(Default)]
struct DispatchState {
    /// Jobs no worker was free for, oldest first. Never holds a job while a worker is idle.
    queue: VecDeque<Waiting>,
    /// One sender per idle worker, the most recently idle last.
    idle: Vec<std_mpsc::Sender<Job>>,
    /// The pool was dropped: workers finish the queue and exit.
    closed: bool,
}

impl Dispatch {
    fn state(&self) -> MutexGuard<'_, DispatchState> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

/// The inference workers and their queue. Dropping the pool lets the workers finish the queued
/// jobs and exit.
pub struct Pool {
    dispatch: Arc<Dispatch>,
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
        let dispatch = Arc::new(Dispatch {
            state: Mutex::new(DispatchState::default()),
            room: Arc::new(Semaphore::new(queue)),
            uploads: Arc::new(Semaphore::new(upload_capacity(workers, queue))),
        });
        let limits = Arc::new(limits);
        for index in 0..workers {
            let worker = Worker {
                engine: Arc::clone(&engine),
                limits: Arc::clone(&limits),
                metrics: Arc::clone(&metrics),
                dispatch: Arc::clone(&dispatch),
            };
            std::thread::Builder::new()
                .name(format!("derain-worker-{index}"))
                .spawn(move || worker.run())?;
        }
        Ok(Pool {
            dispatch,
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

    /// How many HTTP request bodies may be received, queued or processed at once.
    pub fn upload_capacity(&self) -> usize {
        upload_capacity(self.workers, self.queue)
    }

    /// A place for one HTTP request's body, taken before a byte of it is read and held until
    /// its response is complete; refused at once (503) when every place is taken.
    pub fn admit_upload(&self) -> Result<OwnedSemaphorePermit, ApiError> {
        match Arc::clone(&self.dispatch.uploads).try_acquire_owned() {
            Ok(permit) => Ok(permit),
            // Counted with the route's 503s (`http_requests_total`), not as a full queue.
            Err(TryAcquireError::NoPermits) => Err(ApiError::TooManyUploads {
                limit: self.upload_capacity(),
            }),
            Err(TryAcquireError::Closed) => Err(ApiError::ShuttingDown),
        }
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
        self.dispatch.state().queue.len()
    }

    /// Workers waiting for a frame now.
    pub fn idle_workers(&self) -> usize {
        self.dispatch.state().idle.len()
    }

    /// Queues a frame, or refuses it at once when the queue is full. With `history`, the frame
    /// is the next of that stream (its place is taken as it enters the queue).
    pub fn try_submit(
        &self,
        frame: Bytes,
        output: impl Into<Output>,
        history: Option<&Arc<SharedHistory>>,
    ) -> Result<Ticket, ApiError> {
        match Arc::clone(&self.dispatch.room).try_acquire_owned() {
            Ok(room) => self.send(room, frame, output.into(), history),
            Err(TryAcquireError::NoPermits) => {
                self.metrics.queue_rejected.inc();
                Err(ApiError::Overloaded {
                    workers: self.workers,
                    queue: self.queue,
                })
            }
            Err(TryAcquireError::Closed) => Err(ApiError::ShuttingDown),
        }
    }

    /// Queues a frame, waiting for room. For callers that bound their own number of frames in
    /// flight (a stream, the later frames of a multi-frame request), so waiting cannot pile up.
    /// Cancel-safe: dropping the future before it resolves queues nothing.
    pub async fn submit(
        &self,
        frame: Bytes,
        output: impl Into<Output>,
        history: Option<&Arc<SharedHistory>>,
    ) -> Result<Ticket, ApiError> {
        let output = output.into();
        let room = Arc::clone(&self.dispatch.room)
            .acquire_owned()
            .await
            .map_err(|_| ApiError::ShuttingDown)?;
        self.send(room, frame, output, history)
    }

    /// Hands the job to the most recently idle worker, or queues it (holding `room`) when every
    /// worker is busy. The stream's turn is issued under the dispatch lock, so turns follow the
    /// order in which workers get the jobs (what lets a worker wait for earlier turns).
    fn send(
        &self,
        room: OwnedSemaphorePermit,
        frame: Bytes,
        output: Output,
        history: Option<&Arc<SharedHistory>>,
    ) -> Result<Ticket, ApiError> {
        let (reply, receiver) = oneshot::channel();
        let mut state = self.dispatch.state();
        if state.closed {
            return Err(ApiError::ShuttingDown);
        }
        let mut job = Job {
            frame,
            output,
            enqueued: Instant::now(),
            reply,
            turn: history.map(SharedHistory::issue),
        };
        while let Some(worker) = state.idle.pop() {
            match worker.send(job) {
                Ok(()) => return Ok(Ticket(receiver)),
                // A worker that has exited (it panicked outside a job): try the next one.
                Err(std_mpsc::SendError(returned)) => job = returned,
            }
        }
        self.metrics.queue_depth.inc();
        state.queue.push_back(Waiting { job, _room: room });
        Ok(Ticket(receiver))
    }
}

/// Twice what the workers and the queue hold: while those frames run, as many more can arrive.
fn upload_capacity(workers: usize, queue: usize) -> usize {
    2 * (workers + queue)
}

impl Drop for Pool {
    fn drop(&mut self) {
        let mut state = self.dispatch.state();
        state.closed = true;
        // Idle workers wake to an empty inbox and exit; busy ones finish the queue first.
        state.idle.clear();
        self.dispatch.room.close();
        self.dispatch.uploads.close();
    }
}

struct Worker {
    engine: Arc<dyn Engine>,
    limits: Arc<Limits>,
    metrics: Arc<Metrics>,
    dispatch: Arc<Dispatch>,
}

impl Worker {
    fn run(self) {
        while let Some(mut job) = self.next_job() {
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

    /// The oldest queued job, or else the next one handed to this worker once it is idle; None
    /// when the pool is dropped and the queue is empty.
    fn next_job(&self) -> Option<Job> {
        loop {
            let inbox = {
                let mut state = self.dispatch.state();
                if let Some(waiting) = state.queue.pop_front() {
                    self.metrics.queue_depth.dec();
                    // Dropping `waiting`'s permit frees its place in the queue.
                    return Some(waiting.job);
                }
                if state.closed {
                    return None;
                }
                let (sender, inbox) = std_mpsc::channel();
                state.idle.push(sender);
                inbox
            };
            // Err: the pool was dropped while this worker was idle; look at the queue again.
            if let Ok(job) = inbox.recv() {
                return Some(job);
            }
        }
    }

    fn process(&self, job: &Job, turn: Option<Turn>, queue: std::time::Duration) -> Reply {
        let started = Instant::now();
        let full = job.output.size == OutputSize::Full;
        // only the square is read unless the whole frame is asked for
        let frame = if full {
            decode_image(&job.frame, &self.limits)?
        } else {
            decode_frame(&job.frame, &self.limits)?
        };
        let decode = started.elapsed();

        let inference_started = Instant::now();
        let (output, window) = match turn {
            // Only a temporal model's stream takes turns, and the routes refuse it the whole
            // frame (`check_size`): a turn's frame is always the square.
            Some(turn) => {
                let (output, frames) = self.engine.run_in_stream(&frame, turn)?;
                let reset = output.history_reset;
                (output, Some(WindowUse::History { frames, reset }))
            }
            None if full => (self.engine.run_full(&frame)?, None),
            None => {
                let repeated = (self.engine.frames() > 1).then_some(WindowUse::Repeated);
                (self.engine.run(&frame)?, repeated)
            }
        };
        self.metrics
            .observe_stage("inference", inference_started.elapsed());

        let encode_started = Instant::now();
        let image = job.output.format.encode(&output.derained)?;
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
            format: job.output.format,
            width: output.derained.width(),
            height: output.derained.height(),
            steering_derained_deg: output.steering_derained_deg,
            steering_raw_deg: output.steering_raw_deg,
            timings,
            window,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Condvar;
    use std::time::Duration;

    use derain_core::image::{codecs::png::PngEncoder, ExtendedColorType, ImageEncoder};

    use super::*;
    use crate::frame::ImageFormat;

    /// Answers every frame with itself, once `open`, and records which worker ran it.
    #[derive(Default)]
    struct Recorder {
        /// Frames that reached the engine (ran or waiting for the gate).
        entered: std::sync::atomic::AtomicUsize,
        open: Mutex<bool>,
        opened: Condvar,
        threads: Mutex<Vec<String>>,
    }

    impl Recorder {
        fn gated() -> Arc<Recorder> {
            Arc::new(Recorder::default())
        }

        fn open() -> Arc<Recorder> {
            let recorder = Recorder::gated();
            recorder.let_through();
            recorder
        }

        fn let_through(&self) {
            *self.open.lock().unwrap() = true;
            self.opened.notify_all();
        }

        fn entered(&self) -> usize {
            self.entered.load(std::sync::atomic::Ordering::SeqCst)
        }

        fn threads(&self) -> Vec<String> {
            self.threads.lock().unwrap().clone()
        }
    }

    impl Engine for Recorder {
        fn run(&self, frame: &DynamicImage) -> derain_core::Result<PipelineOutput> {
            self.entered
                .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let mut open = self.open.lock().unwrap();
            while !*open {
                open = self.opened.wait(open).unwrap();
            }
            drop(open);
            let thread = std::thread::current().name().unwrap_or("?").to_owned();
            self.threads.lock().unwrap().push(thread);
            Ok(PipelineOutput {
                derained: frame.to_rgb8(),
                steering_derained_deg: 0.0,
                steering_raw_deg: 0.0,
                timings: Default::default(),
                history_reset: None,
            })
        }
    }

    fn frame() -> Bytes {
        let mut png = Vec::new();
        PngEncoder::new(&mut png)
            .write_image(&[90; 8 * 8 * 3], 8, 8, ExtendedColorType::Rgb8)
            .unwrap();
        Bytes::from(png)
    }

    fn pool(engine: &Arc<Recorder>, workers: usize, queue: usize) -> Pool {
        let metrics = Arc::new(Metrics::new().unwrap());
        Pool::start(engine.clone(), Limits::default(), workers, queue, metrics).unwrap()
    }

    async fn until(mut condition: impl FnMut() -> bool) {
        let waited = tokio::time::timeout(Duration::from_secs(20), async {
            while !condition() {
                tokio::time::sleep(Duration::from_millis(2)).await;
            }
        })
        .await;
        assert!(waited.is_ok(), "condition not reached");
    }

    #[tokio::test]
    async fn one_client_at_a_time_keeps_to_the_worker_idle_last() {
        let engine = Recorder::open();
        let pool = pool(&engine, 3, 4);
        for _ in 0..8 {
            // As a sequential client does: the next frame comes after the reply, with the
            // worker back among the idle ones.
            until(|| pool.idle_workers() == 3).await;
            let ticket = pool.try_submit(frame(), ImageFormat::Png, None).unwrap();
            ticket.result().await.unwrap();
        }
        let threads = engine.threads();
        assert_eq!(threads.len(), 8);
        assert!(
            threads.iter().all(|thread| *thread == threads[0]),
            "frames taken in turns: {threads:?}"
        );
    }

    #[tokio::test]
    async fn busy_workers_queue_frames_until_the_queue_is_full() {
        let engine = Recorder::gated();
        let pool = pool(&engine, 2, 2);
        let running: Vec<_> = (0..2)
            .map(|_| pool.try_submit(frame(), ImageFormat::Png, None).unwrap())
            .collect();
        until(|| engine.entered() == 2).await;
        let queued: Vec<_> = (0..2)
            .map(|_| pool.try_submit(frame(), ImageFormat::Png, None).unwrap())
            .collect();
        assert_eq!(pool.queue_depth(), 2);
        let refused = pool.try_submit(frame(), ImageFormat::Png, None);
        assert!(matches!(refused, Err(ApiError::Overloaded { .. })));

        // A stream's frame waits for room instead, and gets in once a worker takes a frame.
        let waiting = pool.submit(frame(), ImageFormat::Png, None);
        engine.let_through();
        let waited = waiting.await.unwrap();
        for ticket in running.into_iter().chain(queued).chain([waited]) {
            ticket.result().await.unwrap();
        }
        assert_eq!(engine.threads().len(), 5);
        assert_eq!(pool.queue_depth(), 0);
    }

    /// One worker held at the gate by a first frame (returned), room for four more.
    async fn one_busy_worker() -> (Arc<Recorder>, Pool, Ticket) {
        let engine = Recorder::gated();
        let pool = pool(&engine, 1, 4);
        let first = pool.try_submit(frame(), ImageFormat::Png, None).unwrap();
        until(|| engine.entered() == 1).await;
        (engine, pool, first)
    }

    #[tokio::test]
    async fn dropping_the_pool_finishes_the_queued_frames_and_stops_the_workers() {
        let (engine, pool, first) = one_busy_worker().await;
        let queued: Vec<_> = (0..3)
            .map(|_| pool.try_submit(frame(), ImageFormat::Png, None).unwrap())
            .collect();
        drop(pool);
        engine.let_through();
        for ticket in std::iter::once(first).chain(queued) {
            ticket.result().await.unwrap();
        }
        // The worker's handle on the engine goes with its thread.
        until(|| Arc::strong_count(&engine) == 1).await;
    }

    #[tokio::test]
    async fn a_frame_whose_client_left_is_skipped() {
        let (engine, pool, first) = one_busy_worker().await;
        drop(pool.try_submit(frame(), ImageFormat::Png, None).unwrap());
        let last = pool.try_submit(frame(), ImageFormat::Png, None).unwrap();
        engine.let_through();
        first.result().await.unwrap();
        last.result().await.unwrap();
        assert_eq!(engine.threads().len(), 2, "the abandoned frame never ran");
    }
}
