//! The steering role: a camera frame in, the steering-wheel angle out.

use std::path::Path;

use image::{DynamicImage, RgbImage};

use crate::contract::{Contract, ContractKind};
use crate::error::{Error, Result};
use crate::image_io::Limits;
use crate::model::{LoadOptions, LoadedModel, ModelInfo};

/// A loaded PilotNet steering model. `Send + Sync`, a fresh state per call, like
/// [`crate::Derainer`].
///
/// ```no_run
/// use derain_core::{Limits, Steerer};
///
/// let steerer = Steerer::load("models/pilotnet.onnx", Limits::default())?;
/// let frame = image::open("frame.png").expect("a test frame");
/// let degrees = steerer.steer(&frame)?; // positive = turning right
/// println!("steering wheel at {degrees:.1} degrees");
/// # Ok::<(), derain_core::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct Steerer {
    model: LoadedModel,
    limits: Limits,
}

impl Steerer {
    /// Loads and checks a steering model; a deraining model here is refused as the wrong kind.
    pub fn load(path: impl AsRef<Path>, limits: Limits) -> Result<Steerer> {
        let model = LoadedModel::load(path.as_ref(), ContractKind::Steering)?;
        Ok(Steerer { model, limits })
    }

    /// [`Steerer::load`] with non-default plan choices (for measuring them).
    pub fn load_with(
        path: impl AsRef<Path>,
        limits: Limits,
        options: &LoadOptions,
    ) -> Result<Steerer> {
        let model = LoadedModel::load_with(path.as_ref(), ContractKind::Steering, options)?;
        Ok(Steerer { model, limits })
    }

    /// The steering-wheel angle in degrees for any RGB, RGBA or grey frame.
    pub fn steer(&self, image: &DynamicImage) -> Result<f32> {
        let frame = self
            .contract()
            .prepare_frame_with_limits(image, &self.limits)?;
        self.steer_frame(&frame)
    }

    /// The angle for a frame already at the contract's frame size (e.g. a derained frame).
    pub fn steer_frame(&self, frame: &RgbImage) -> Result<f32> {
        let input = self.contract().steering_input(frame)?;
        let output = self.model.run(&input)?;
        output.first().copied().ok_or_else(|| Error::Inference {
            model: self.info().name.clone(),
            reason: "the steering network returned no value".into(),
        })
    }

    /// Runs the raw network on a YUV input tensor (for parity tests).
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
