//! One stream's frame history, shared by the workers that process its frames in parallel.
//!
//! A temporal model derains frame `n` from frames `n-K+1 ..= n`, but a stream keeps several of
//! its frames in the workers at once, so frame `n` may be prepared before frame `n-1` is. Each
//! queued frame therefore holds a [`Turn`]: its place in the stream's order, given out when the
//! frame enters the queue. A worker decodes and prepares its frame in parallel with the others,
//! then waits for the turns before its own, adds its frame to the core's
//! [`FrameHistory`] and takes its window, and runs the network in parallel again. A frame that is
//! never prepared (it failed to decode, or its client gave up) passes its turn on when dropped,
//! so one bad frame never stalls the stream and never enters its history. Frames a `latest`
//! stream drops are never queued, so they take no turn: the history keeps the order of the frames
//! that were derained.
//!
//! The wait is short and cannot deadlock: turns are given in queue order, the one queue is first
//! in first out, so every earlier turn is already in a worker (or dropped) when a later one
//! waits for it.

use std::collections::BTreeSet;
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

use derain_core::image::RgbImage;
use derain_core::{FrameHistory, HistoryReset};

/// The history of one WebSocket connection or one multi-frame request.
#[derive(Debug)]
pub struct SharedHistory {
    state: Mutex<State>,
    turn_passed: Condvar,
}

#[derive(Debug)]
struct State {
    history: FrameHistory,
    /// The next turn given out.
    issued: u64,
    /// The turn that may add its frame now.
    current: u64,
    /// Later turns already given up (their frames dropped), skipped when reached.
    given_up: BTreeSet<u64>,
}

impl State {
    fn pass(&mut self) {
        self.current += 1;
        while self.given_up.remove(&self.current) {
            self.current += 1;
        }
    }
}

impl SharedHistory {
    /// A history for a model reading `frames` consecutive frames.
    pub fn new(frames: usize) -> Arc<SharedHistory> {
        Arc::new(SharedHistory {
            state: Mutex::new(State {
                history: FrameHistory::new(frames),
                issued: 0,
                current: 0,
                given_up: BTreeSet::new(),
            }),
            turn_passed: Condvar::new(),
        })
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// The next place in the stream's order; call it when the frame is queued, in queue order.
    pub fn issue(self: &Arc<SharedHistory>) -> Turn {
        let mut state = self.lock();
        let number = state.issued;
        state.issued += 1;
        Turn {
            history: Some(Arc::clone(self)),
            number,
        }
    }

    /// Frames the history holds now.
    pub fn len(&self) -> usize {
        self.lock().history.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A queued frame's place in its stream's order. Dropping it unused gives the place up.
#[derive(Debug)]
pub struct Turn {
    history: Option<Arc<SharedHistory>>,
    number: u64,
}

/// What a frame's turn gave it: the window ending at it, oldest first, and whether the stream
/// started over at it.
pub struct Window {
    pub frames: Vec<RgbImage>,
    /// Distinct frames of the stream in the window (the rest repeat the oldest).
    pub history_frames: usize,
    pub reset: Option<HistoryReset>,
}

impl Turn {
    /// Waits for the frames queued before this one, adds `frame` (prepared from a camera frame
    /// of `source_size`) to the history and returns its window (copies: the lock is released
    /// before the network runs).
    pub fn take(mut self, frame: RgbImage, source_size: (u32, u32)) -> Window {
        let Some(shared) = self.history.take() else {
            unreachable!("a turn is taken once: `take` consumes it");
        };
        let mut state = shared.lock();
        while state.current != self.number {
            state = shared
                .turn_passed
                .wait(state)
                .unwrap_or_else(PoisonError::into_inner);
        }
        let reset = state.history.push(frame, source_size, Some(self.number));
        let frames: Vec<RgbImage> = state.history.window().into_iter().cloned().collect();
        let history_frames = state.history.len();
        state.pass();
        drop(state);
        shared.turn_passed.notify_all();
        Window {
            frames,
            history_frames,
            reset,
        }
    }

    pub fn number(&self) -> u64 {
        self.number
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        let Some(shared) = self.history.take() else {
            return; // taken
        };
        let mut state = shared.lock();
        if state.current == self.number {
            state.pass();
            drop(state);
            shared.turn_passed.notify_all();
        } else {
            state.given_up.insert(self.number);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use derain_core::image::Rgb;
    use std::time::Duration;

    fn frame(value: u8) -> RgbImage {
        RgbImage::from_pixel(2, 2, Rgb([value, 0, 0]))
    }

    fn values(window: &Window) -> Vec<u8> {
        window.frames.iter().map(|f| f[(0, 0)][0]).collect()
    }

    #[test]
    fn frames_enter_in_queue_order_whichever_worker_gets_there_first() {
        let history = SharedHistory::new(3);
        let (first, second, third) = (history.issue(), history.issue(), history.issue());
        // The third frame is ready first: it waits for the two before it.
        let late = std::thread::spawn(move || values(&third.take(frame(3), (8, 8))));
        std::thread::sleep(Duration::from_millis(30));
        assert!(!late.is_finished());
        let second = std::thread::spawn(move || values(&second.take(frame(2), (8, 8))));
        assert_eq!(values(&first.take(frame(1), (8, 8))), [1, 1, 1]);
        assert_eq!(second.join().unwrap(), [1, 1, 2]);
        assert_eq!(late.join().unwrap(), [1, 2, 3]);
    }

    #[test]
    fn a_frame_that_never_arrives_gives_its_turn_up_and_stays_out_of_the_history() {
        let history = SharedHistory::new(2);
        let (first, broken, third, fourth) = (
            history.issue(),
            history.issue(),
            history.issue(),
            history.issue(),
        );
        drop(broken); // e.g. it failed to decode, before the first was even taken
        let a = first.take(frame(1), (8, 8));
        assert_eq!(values(&a), [1, 1]);
        drop(third); // its turn now: passed on at once
        let b = fourth.take(frame(4), (8, 8));
        assert_eq!(values(&b), [1, 4]);
        assert_eq!((b.history_frames, b.reset), (2, None));
        assert_eq!(history.len(), 2);
    }

    #[test]
    fn a_new_camera_size_starts_the_history_over() {
        let history = SharedHistory::new(2);
        history.issue().take(frame(1), (640, 480));
        let w = history.issue().take(frame(2), (1280, 720));
        assert_eq!(values(&w), [2, 2]);
        assert_eq!(w.reset, Some(HistoryReset::SizeChanged));
    }

    #[test]
    fn two_streams_never_share_frames() {
        let (a, b) = (SharedHistory::new(2), SharedHistory::new(2));
        a.issue().take(frame(1), (8, 8));
        assert_eq!(values(&b.issue().take(frame(9), (8, 8))), [9, 9]);
        assert_eq!(values(&a.issue().take(frame(2), (8, 8))), [1, 2]);
    }
}
