//! Derain, then steer; and steer on the raw frame too, so a caller sees what deraining changed.

use std::time::{Duration, Instant};

use image::{DynamicImage, RgbImage};

use crate::derain::Derainer;
use crate::error::{Error, Result};
use crate::history::{FrameHistory, HistoryReset};
use crate::steer::Steerer;

/// A derainer and a steerer whose contracts fit together.
///
/// ```no_run
/// use derain_core::{Derainer, Limits, Pipeline, Steerer};
///
/// let pipeline = Pipeline::new(
///     Derainer::load("models/derain.onnx", Limits::default())?,
///     Steerer::load("models/pilotnet.onnx", Limits::default())?,
/// )?;
/// let out = pipeline.run(&image::open("rainy.png").expect("a test frame"))?;
/// println!(
///     "derained {:+.1} deg, raw {:+.1} deg, derain took {:?}",
///     out.steering_derained_deg, out.steering_raw_deg, out.timings.derain
/// );
/// # Ok::<(), derain_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Pipeline {
    derainer: Derainer,
    steerer: Steerer,
}

/// Everything one frame produces.
#[derive(Debug, Clone)]
pub struct PipelineOutput {
    pub derained: RgbImage,
    pub steering_derained_deg: f32,
    pub steering_raw_deg: f32,
    pub timings: Timings,
    /// Whether the stream's history started over at this frame ([`Pipeline::run_in_stream`]).
    pub history_reset: Option<HistoryReset>,
}

/// Where one frame's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Crop and resize of the raw frame (shared by both branches).
    pub preprocess: Duration,
    pub derain: Duration,
    pub steer_derained: Duration,
    pub steer_raw: Duration,
}

impl Timings {
    pub fn total(&self) -> Duration {
        self.preprocess + self.derain + self.steer_derained + self.steer_raw
    }
}

impl Pipeline {
    /// Pairs the models, refusing a pair whose frames differ: the raw frame is prepared once
    /// for both, and the derained frame must be exactly the frame the steerer expects.
    pub fn new(derainer: Derainer, steerer: Steerer) -> Result<Pipeline> {
        let derain = derainer.contract();
        let steer = steerer.contract();
        let mismatch = |reason: String| Error::ContractMismatch {
            path: steerer.info().path.clone(),
            reason,
        };
        if derain.frame != steer.frame {
            return Err(mismatch(format!(
                "the steering model's frame {:?} differs from the deraining model's {:?} ({})",
                steer.frame,
                derain.frame,
                derainer.info().path.display()
            )));
        }
        let size = steer.frame.size as usize;
        if derain.output.shape != [1, 3, size, size] {
            return Err(mismatch(format!(
                "the deraining model's output {:?} is not the {size}x{size} frame the steering \
                 model reads",
                derain.output.shape
            )));
        }
        Ok(Pipeline { derainer, steerer })
    }

    /// Derains the frame and steers on both the derained and the raw frame. A temporal model
    /// sees the frame alone (repeated as its window); streams use [`Pipeline::run_in_stream`].
    pub fn run(&self, image: &DynamicImage) -> Result<PipelineOutput> {
        let started = Instant::now();
        let frame = self.derainer.prepare(image)?;
        let preprocess = started.elapsed();
        let mut output = self.run_window(&self.derainer.window_of_one(&frame))?;
        output.timings.preprocess = preprocess;
        Ok(output)
    }

    /// [`Pipeline::run`] with the derained frame at the camera's own size
    /// ([`Derainer::derain_full`]); both steering angles still read the contract's centre square,
    /// derained as [`Pipeline::run`] derains it. `timings.derain` holds both derainings.
    pub fn run_full(&self, image: &DynamicImage) -> Result<PipelineOutput> {
        let mut output = self.run(image)?;
        let started = Instant::now();
        output.derained = self.derainer.derain_full(image)?;
        output.timings.derain += started.elapsed();
        Ok(output)
    }

    /// One frame of a stream: prepares it, adds it to the stream's `history` (see
    /// [`FrameHistory::push`] for `number`) and derains the window ending at it.
    pub fn run_in_stream(
        &self,
        image: &DynamicImage,
        history: &mut FrameHistory,
        number: Option<u64>,
    ) -> Result<PipelineOutput> {
        let started = Instant::now();
        let frame = self.derainer.prepare(image)?;
        let preprocess = started.elapsed();
        let reset = history.push(frame, (image.width(), image.height()), number);
        let mut output = self.run_window(&history.window())?;
        output.timings.preprocess = preprocess;
        output.history_reset = reset;
        Ok(output)
    }

    /// Derains the last of a window of prepared frames (oldest first, [`Pipeline::frames`] of
    /// them) and steers on it before and after; `timings.preprocess` is left at zero.
    pub fn run_window(&self, window: &[&RgbImage]) -> Result<PipelineOutput> {
        let Some(current) = window.last() else {
            return Err(Error::invalid_input(
                "an empty window holds no frame to derain",
            ));
        };
        let started = Instant::now();
        let derained = self.derainer.derain_window(window)?;
        let derained_at = Instant::now();
        let steering_derained_deg = self.steerer.steer_frame(&derained)?;
        let steered_derained = Instant::now();
        let steering_raw_deg = self.steerer.steer_frame(current)?;
        let steered_raw = Instant::now();
        Ok(PipelineOutput {
            derained,
            steering_derained_deg,
            steering_raw_deg,
            timings: Timings {
                preprocess: Duration::ZERO,
                derain: derained_at - started,
                steer_derained: steered_derained - derained_at,
                steer_raw: steered_raw - steered_derained,
            },
            history_reset: None,
        })
    }

    /// How many consecutive frames the deraining model reads (1, or K for a temporal model).
    pub fn frames(&self) -> usize {
        self.derainer.frames()
    }

    pub fn derainer(&self) -> &Derainer {
        &self.derainer
    }

    pub fn steerer(&self) -> &Steerer {
        &self.steerer
    }
}
