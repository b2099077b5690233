//! The frames before: what a temporal deraining model reads besides the current frame.
//!
//! A camera is a stream, and a temporal model derains frame `n` from frames `n-K+1 ..= n`. A
//! [`FrameHistory`] keeps one stream's last prepared frames and makes each window the way the
//! model was trained: oldest first, and at the start of a stream (or after a reset) the first
//! frame repeated where no earlier one exists. It never mixes streams: keep one per camera
//! connection.

use std::collections::VecDeque;
use std::fmt;

use image::RgbImage;

/// Why a history started over before taking a frame (serialised as its `as_str` name).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HistoryReset {
    /// The camera's frame size changed: another camera, or a new resolution, so the frames
    /// kept show another view.
    SizeChanged,
    /// The frame is numbered at or before the last one taken: not the next moment of the stream.
    OutOfOrder,
}

impl HistoryReset {
    pub fn as_str(self) -> &'static str {
        match self {
            HistoryReset::SizeChanged => "size_changed",
            HistoryReset::OutOfOrder => "out_of_order",
        }
    }
}

impl fmt::Display for HistoryReset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One stream's last `frames` prepared frames.
///
/// ```
/// use derain_core::{FrameHistory, HistoryReset};
/// use derain_core::image::{Rgb, RgbImage};
///
/// let mut history = FrameHistory::new(3);
/// let frame = |v| RgbImage::from_pixel(4, 4, Rgb([v, v, v]));
/// history.push(frame(1), (640, 480), Some(0));
/// // The stream's first frame fills the window on its own.
/// assert_eq!(history.window().iter().map(|f| f[(0, 0)][0]).collect::<Vec<_>>(), [1, 1, 1]);
/// history.push(frame(2), (640, 480), Some(1));
/// history.push(frame(3), (640, 480), Some(2));
/// history.push(frame(4), (640, 480), Some(3));
/// assert_eq!(history.window().iter().map(|f| f[(0, 0)][0]).collect::<Vec<_>>(), [2, 3, 4]);
/// // Another camera size starts over.
/// assert_eq!(history.push(frame(9), (1280, 720), Some(4)), Some(HistoryReset::SizeChanged));
/// assert_eq!(history.len(), 1);
/// ```
#[derive(Debug, Clone)]
pub struct FrameHistory {
    frames: usize,
    kept: VecDeque<RgbImage>,
    source_size: Option<(u32, u32)>,
    last_number: Option<u64>,
}

impl FrameHistory {
    /// A history for a model reading `frames` consecutive frames (at least 1).
    pub fn new(frames: usize) -> FrameHistory {
        let frames = frames.max(1);
        FrameHistory {
            frames,
            kept: VecDeque::with_capacity(frames),
            source_size: None,
            last_number: None,
        }
    }

    /// The window length this history makes.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Frames of the stream held now (at most [`FrameHistory::frames`]).
    pub fn len(&self) -> usize {
        self.kept.len()
    }

    pub fn is_empty(&self) -> bool {
        self.kept.is_empty()
    }

    /// Forgets the stream: the next frame starts a new one.
    pub fn reset(&mut self) {
        self.kept.clear();
        self.source_size = None;
        self.last_number = None;
    }

    /// Takes the stream's next prepared frame, made from a camera frame of `source_size`
    /// (width, height). `number`, when the caller has one, is the frame's position in the
    /// stream: gaps are fine (dropped frames), but a number at or before the last one starts
    /// the history over, as does a new source size. Returns why it started over, if it did.
    pub fn push(
        &mut self,
        frame: RgbImage,
        source_size: (u32, u32),
        number: Option<u64>,
    ) -> Option<HistoryReset> {
        let reset = if self.source_size.is_some_and(|size| size != source_size) {
            Some(HistoryReset::SizeChanged)
        } else if matches!((self.last_number, number), (Some(last), Some(n)) if n <= last) {
            Some(HistoryReset::OutOfOrder)
        } else {
            None
        };
        if reset.is_some() {
            self.reset();
        }
        if self.kept.len() == self.frames {
            self.kept.pop_front();
        }
        self.kept.push_back(frame);
        self.source_size = Some(source_size);
        self.last_number = number.or(self.last_number.map(|n| n + 1));
        reset
    }

    /// The window ending at the newest frame, oldest first, [`FrameHistory::frames`] long: the
    /// oldest frame held repeats where the stream is younger than the window. Empty before the
    /// first frame.
    pub fn window(&self) -> Vec<&RgbImage> {
        let Some(oldest) = self.kept.front() else {
            return Vec::new();
        };
        let missing = self.frames - self.kept.len();
        std::iter::repeat_n(oldest, missing)
            .chain(self.kept.iter())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    fn frame(value: u8) -> RgbImage {
        RgbImage::from_pixel(2, 2, Rgb([value, 0, 0]))
    }

    fn values(history: &FrameHistory) -> Vec<u8> {
        history.window().iter().map(|f| f[(0, 0)][0]).collect()
    }

    #[test]
    fn a_window_slides_oldest_first_and_pads_a_young_stream_with_its_first_frame() {
        let mut history = FrameHistory::new(3);
        assert!(history.window().is_empty());
        assert_eq!(history.push(frame(1), (8, 8), None), None);
        assert_eq!(values(&history), [1, 1, 1]);
        history.push(frame(2), (8, 8), None);
        assert_eq!(values(&history), [1, 1, 2]);
        for v in 3..=5 {
            history.push(frame(v), (8, 8), None);
        }
        assert_eq!(values(&history), [3, 4, 5]);
        assert_eq!(history.len(), 3);
    }

    #[test]
    fn gaps_keep_the_order_but_frames_out_of_order_or_of_another_size_start_over() {
        let mut history = FrameHistory::new(2);
        history.push(frame(1), (8, 8), Some(0));
        // frame 1 was dropped (a `latest` stream): frame 2 still follows frame 0
        assert_eq!(history.push(frame(3), (8, 8), Some(2)), None);
        assert_eq!(values(&history), [1, 3]);
        assert_eq!(
            history.push(frame(4), (8, 8), Some(2)),
            Some(HistoryReset::OutOfOrder)
        );
        assert_eq!(values(&history), [4, 4]);
        assert_eq!(
            history.push(frame(5), (9, 8), Some(3)),
            Some(HistoryReset::SizeChanged)
        );
        assert_eq!(values(&history), [5, 5]);
        history.reset();
        assert!(history.is_empty());
        assert_eq!(history.push(frame(6), (8, 8), Some(0)), None);
    }

    #[test]
    fn a_single_frame_history_holds_the_current_frame_only() {
        let mut history = FrameHistory::new(0); // clamped to one
        history.push(frame(1), (8, 8), None);
        history.push(frame(2), (8, 8), None);
        assert_eq!(values(&history), [2]);
    }
}
