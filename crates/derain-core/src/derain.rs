//! The deraining role: a camera frame in, the derained 8-bit frame out.

use std::path::Path;

use image::{DynamicImage, RgbImage};

use crate::contract::{Contract, ContractKind};
use crate::error::{Error, Result};
use crate::full_frame::{self, FullFrame};
use crate::image_io::Limits;
use crate::model::{LoadOptions, LoadedModel, ModelInfo};
use crate::resize::resize;
use crate::rgb::rgb_frame;

/// A loaded deraining model (derain_net or PReNet).
///
/// One `Derainer` holds one optimised plan and is `Send + Sync`: share it (e.g. in an `Arc`)
/// across threads; every call runs with its own fresh state, and no call uses a global thread
/// pool, so throughput scales with the threads the caller chooses.
///
/// ```no_run
/// use derain_core::{Derainer, Limits};
///
/// let derainer = Derainer::load("models/derain.onnx", Limits::default())?;
/// let rainy = image::open("frame.png").expect("a test frame");
/// let clear = derainer.derain(&rainy)?; // 256x256 RGB
/// clear.save("clear.png").expect("writable");
/// # Ok::<(), derain_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Derainer {
    model: LoadedModel,
    limits: Limits,
}

impl Derainer {
    /// Loads and checks a deraining model; a steering model here is refused as the wrong kind.
    pub fn load(path: impl AsRef<Path>, limits: Limits) -> Result<Derainer> {
        let model = LoadedModel::load(path.as_ref(), ContractKind::Derain)?;
        Ok(Derainer { model, limits })
    }

    /// [`Derainer::load`] with non-default plan choices (for measuring them).
    pub fn load_with(
        path: impl AsRef<Path>,
        limits: Limits,
        options: &LoadOptions,
    ) -> Result<Derainer> {
        let model = LoadedModel::load_with(path.as_ref(), ContractKind::Derain, options)?;
        Ok(Derainer { model, limits })
    }

    /// Derains any RGB, RGBA or grey frame (centre-cropped and resized by the contract).
    pub fn derain(&self, image: &DynamicImage) -> Result<RgbImage> {
        let frame = self.prepare(image)?;
        self.derain_frame(&frame)
    }

    /// Derains a frame already prepared by [`Derainer::prepare`] (the contract's size).
    ///
    /// A temporal model (see [`Derainer::frames`]) gets the frame repeated as its whole window,
    /// what it saw at the start of every training sequence; use [`Derainer::derain_window`]
    /// (or a [`FrameHistory`](crate::FrameHistory)) to give it the frames before.
    pub fn derain_frame(&self, frame: &RgbImage) -> Result<RgbImage> {
        self.derain_window(&self.window_of_one(frame))
    }

    /// The window a frame on its own makes: the frame repeated [`Derainer::frames`] times (for a
    /// single-frame model, just the frame), as at the start of every training sequence.
    pub fn window_of_one<'a>(&self, frame: &'a RgbImage) -> Vec<&'a RgbImage> {
        vec![frame; self.frames()]
    }

    /// Derains the last frame of a window of consecutive prepared frames, oldest first; the
    /// window holds exactly [`Derainer::frames`] frames.
    pub fn derain_window(&self, window: &[&RgbImage]) -> Result<RgbImage> {
        let contract = self.contract();
        let output = self.model.run(&contract.window_tensor(window)?)?;
        contract.output_to_image(&output)
    }

    /// Derains a frame at its own size (RGB, RGBA or grey; short side at least the contract's
    /// frame size, pixels within the limit): every square of its short side through the network,
    /// the network's correction carried to the camera's pixels by a guided filter (see
    /// [`full_frame`](crate::full_frame)). A temporal model sees each square repeated as its
    /// window, as [`Derainer::derain_frame`] gives it.
    pub fn derain_full(&self, image: &DynamicImage) -> Result<RgbImage> {
        let (width, height) = (image.width(), image.height());
        self.limits.check_pixels(width, height)?;
        let frame = self.contract().frame;
        if width.min(height) < frame.size {
            return Err(Error::ImageTooSmall {
                width,
                height,
                min_side: frame.size,
            });
        }
        let rgb = rgb_frame(image);
        let mut full = FullFrame::new(width, height);
        for tile in full_frame::tiles(width, height) {
            let prepared = resize(&rgb, tile, frame.size, frame.size, frame.filter)?;
            let derained = self.derain_frame(&prepared)?;
            full.add(tile, &prepared, &derained)?;
        }
        full.finish(&rgb)
    }

    /// How many consecutive frames the model reads: 1, or K for a temporal model (the current
    /// frame and the K-1 before it).
    pub fn frames(&self) -> usize {
        self.contract().frames as usize
    }

    /// The contract's crop and resize under this derainer's limits.
    pub fn prepare(&self, image: &DynamicImage) -> Result<RgbImage> {
        self.contract()
            .prepare_frame_with_limits(image, &self.limits)
    }

    /// Runs the raw network: the contract's input tensor in, its output tensor out (for parity
    /// tests against onnxruntime and PyTorch).
    pub fn run_tensor(&self, input: &[f32]) -> Result<Vec<f32>> {
        self.model.run(input)
    }

    pub fn info(&self) -> &ModelInfo {
        self.model.info()
    }

    pub fn contract(&self) -> &Contract {
        self.model.contract()
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }
}
