//! The preprocessing contract (docs/contract.md): how a camera frame becomes a network's input and
//! how its output becomes pixels.
//!
//! This is the only definition in the project. Training, export, evaluation (through the Python
//! bindings) and the service all call the functions below, so a frame is cropped, resized and
//! converted the same way everywhere, and a model file carries the exact recipe it was trained
//! with.
//!
//! ```
//! use derain_core::Contract;
//! use image::{DynamicImage, RgbImage};
//!
//! let contract = Contract::default_derain();
//! // A 640x480 camera frame is centre-cropped to 480x480, then resized to 256x256.
//! let camera = DynamicImage::ImageRgb8(RgbImage::from_pixel(640, 480, image::Rgb([255, 0, 0])));
//! let frame = contract.prepare_frame(&camera)?;
//! assert_eq!(frame.dimensions(), (256, 256));
//! let input = contract.frame_tensor(&frame)?;
//! assert_eq!(input.len(), 3 * 256 * 256);
//! assert_eq!(input[0], 1.0); // red plane first, value / 255
//! // The contract round-trips through the JSON stored in the ONNX metadata.
//! assert_eq!(Contract::from_json(&contract.to_json())?, contract);
//! # Ok::<(), derain_core::Error>(())
//! ```

use image::imageops::FilterType;
use image::{DynamicImage, RgbImage};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::image_io::Limits;
use crate::resize::{resize, CropBox};
use crate::rgb::rgb_crop;

/// The only contract version this build reads and writes.
pub const CONTRACT_VERSION: u32 = 1;

/// The `metadata_props` key holding the contract JSON.
pub const CONTRACT_KEY: &str = "derain.contract";

/// The `metadata_props` key holding the provenance JSON.
pub const PROVENANCE_KEY: &str = "derain.provenance";

/// A model's preprocessing contract, as stored (JSON) under `derain.contract`.
///
/// Only [`Contract::from_json`] and the `default_*` constructors make contracts that have been
/// validated; a contract built field by field should be checked with [`Contract::validate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Contract {
    pub version: u32,
    pub kind: ContractKind,
    pub frame: FrameSpec,
    /// The road region of the prepared frame fed to a steering model; steering models only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road_crop: Option<RoadCrop>,
    /// How many consecutive prepared frames a derain model reads (the temporal variant: the
    /// current frame and the `frames - 1` before it, channel-stacked oldest first, so
    /// `input.shape` is `[1, 3 * frames, size, size]`). Absent (1) for single-frame models.
    #[serde(default = "one_frame", skip_serializing_if = "is_one_frame")]
    pub frames: u32,
    pub input: InputSpec,
    pub output: OutputSpec,
}

/// The largest window a contract may ask for.
pub const MAX_FRAMES: u32 = 16;

/// The most values one tensor of a model may hold: 2^26 floats, 256 MiB. Every frame allocates
/// the contract's input and output tensors (and tract copies them), so a deployer's model that
/// declares a larger one would abort the process on its first frame, or at every frame take
/// gigabytes per worker; it is refused at load instead ([`Contract::validate`] for the contract's
/// tensors, the model loader for every tensor of the planned graph). A 4096×4096 RGB frame (50 M
/// values), a 16-frame window at 1024×1024 and a 64-channel map at 1024×1024 all fit.
pub const MAX_TENSOR_VALUES: usize = 1 << 26;

/// What [`MAX_TENSOR_VALUES`] is, in the words every refusal of a tensor over it uses.
pub(crate) const TENSOR_LIMIT_TEXT: &str =
    "more than 2^26 values (256 MiB of float32), the most one tensor may hold";

fn one_frame() -> u32 {
    1
}

fn is_one_frame(frames: &u32) -> bool {
    *frames == 1
}

/// What a model does, which decides the role it may play.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ContractKind {
    /// Rainy frame in, derained frame out.
    Derain,
    /// Frame in, steering-wheel angle out.
    Steering,
}

impl ContractKind {
    pub fn as_str(self) -> &'static str {
        match self {
            ContractKind::Derain => "derain",
            ContractKind::Steering => "steering",
        }
    }
}

impl std::fmt::Display for ContractKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// How any camera frame becomes the square frame both models see.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameSpec {
    pub crop: CropMode,
    /// Side of the square frame, in pixels.
    pub size: u32,
    pub filter: ResizeFilter,
}

/// How the square is cut out of a frame of another aspect ratio.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CropMode {
    /// The largest centred square: side `min(w, h)`, `left = (w - side) / 2`,
    /// `top = (h - side) / 2` (integer division).
    CenterSquare,
}

/// The resampling filter; part of the contract because a network learns its blur.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeFilter {
    /// Separable triangle (bilinear), widened when downscaling so it antialiases.
    Triangle,
    CatmullRom,
    Lanczos3,
    Nearest,
}

impl ResizeFilter {
    /// The `image` crate's filter of the same name: the reference resampling (see `resize`).
    pub(crate) fn filter_type(self) -> FilterType {
        match self {
            ResizeFilter::Triangle => FilterType::Triangle,
            ResizeFilter::CatmullRom => FilterType::CatmullRom,
            ResizeFilter::Lanczos3 => FilterType::Lanczos3,
            ResizeFilter::Nearest => FilterType::Nearest,
        }
    }
}

/// The road ahead within the prepared frame: rows `top..top+height`, columns `left..left+width`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoadCrop {
    pub top: u32,
    pub left: u32,
    pub height: u32,
    pub width: u32,
}

/// Memory layout of a tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Layout {
    #[serde(rename = "NCHW")]
    Nchw,
}

/// Colour space of a tensor's channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ColorSpace {
    /// Channels R, G, B.
    Rgb,
    /// Full-range BT.601 (JFIF) Y, U, V on 0..255 values.
    YuvBt601,
}

/// How 8-bit pixels become the network's input tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InputSpec {
    /// The ONNX graph input's name.
    pub name: String,
    pub shape: Vec<usize>,
    pub layout: Layout,
    pub color: ColorSpace,
    /// Pixel value 0 maps to `range[0]`, 255 to `range[1]` (RGB inputs).
    pub range: [f32; 2],
    /// The filter of the road-crop resize (steering models only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter: Option<ResizeFilter>,
}

/// What the network's output means.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputSpec {
    /// The ONNX graph output's name.
    pub name: String,
    pub shape: Vec<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<Layout>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub color: Option<ColorSpace>,
    /// The values that map to 0 and 255 (image outputs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub range: Option<[f32; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub to_u8: Option<ToU8>,
    /// The physical unit of a scalar output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub unit: Option<String>,
}

/// How an image output's floats become 8-bit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToU8 {
    /// `round(clamp(y, lo, hi) scaled to 0..255)`, halves away from zero.
    ClampRound,
}

/// The frame both default contracts use.
const DEFAULT_FRAME: FrameSpec = FrameSpec {
    crop: CropMode::CenterSquare,
    size: 256,
    filter: ResizeFilter::Triangle,
};

impl Contract {
    /// The canonical contract of a deraining model (docs/contract.md).
    pub fn default_derain() -> Contract {
        let size = DEFAULT_FRAME.size as usize;
        Contract {
            version: CONTRACT_VERSION,
            kind: ContractKind::Derain,
            frame: DEFAULT_FRAME,
            road_crop: None,
            frames: 1,
            input: InputSpec {
                name: "rainy".into(),
                shape: vec![1, 3, size, size],
                layout: Layout::Nchw,
                color: ColorSpace::Rgb,
                range: [0.0, 1.0],
                filter: None,
            },
            output: OutputSpec {
                name: "derained".into(),
                shape: vec![1, 3, size, size],
                layout: Some(Layout::Nchw),
                color: Some(ColorSpace::Rgb),
                range: Some([0.0, 1.0]),
                to_u8: Some(ToU8::ClampRound),
                unit: None,
            },
        }
    }

    /// The canonical contract of a temporal deraining model reading `frames` consecutive frames
    /// (the current one last); `frames = 1` is [`Contract::default_derain`].
    pub fn default_derain_window(frames: u32) -> Result<Contract> {
        let mut contract = Contract::default_derain();
        let size = contract.frame.size as usize;
        contract.frames = frames;
        contract.input.shape = vec![1, 3 * frames as usize, size, size];
        contract.validate()?;
        Ok(contract)
    }

    /// The canonical contract of a PilotNet steering model (docs/contract.md).
    pub fn default_steering() -> Contract {
        Contract {
            version: CONTRACT_VERSION,
            kind: ContractKind::Steering,
            frame: DEFAULT_FRAME,
            road_crop: Some(RoadCrop {
                top: 100,
                left: 0,
                height: 128,
                width: 256,
            }),
            frames: 1,
            input: InputSpec {
                name: "yuv".into(),
                shape: vec![1, 3, 66, 200],
                layout: Layout::Nchw,
                color: ColorSpace::YuvBt601,
                range: [0.0, 255.0],
                filter: Some(ResizeFilter::Triangle),
            },
            output: OutputSpec {
                name: "steering_wheel_deg".into(),
                shape: vec![1, 1],
                layout: None,
                color: None,
                range: None,
                to_u8: None,
                unit: Some("steering_wheel_deg".into()),
            },
        }
    }

    /// Parses and validates the JSON stored under `derain.contract`.
    ///
    /// The version and kind are read first, so a contract from a newer exporter is refused as
    /// "unknown version" rather than with a confusing field error.
    pub fn from_json(json: &str) -> Result<Contract> {
        let value: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| Error::malformed(format!("not valid JSON: {e}")))?;
        let object = value
            .as_object()
            .ok_or_else(|| Error::malformed("expected a JSON object"))?;
        match object.get("version") {
            None => return Err(Error::malformed("missing field `version`")),
            Some(v) if v.as_u64() == Some(u64::from(CONTRACT_VERSION)) => {}
            Some(v) => {
                return Err(Error::malformed(format!(
                    "unknown version {v} (this build reads version {CONTRACT_VERSION})"
                )))
            }
        }
        match object.get("kind").and_then(|k| k.as_str()) {
            Some("derain") | Some("steering") => {}
            Some(other) => {
                return Err(Error::malformed(format!(
                    "unknown kind {other:?} (expected \"derain\" or \"steering\")"
                )))
            }
            None => return Err(Error::malformed("missing or non-string field `kind`")),
        }
        let contract: Contract =
            serde_json::from_value(value).map_err(|e| Error::malformed(e.to_string()))?;
        contract.validate()?;
        Ok(contract)
    }

    /// The compact JSON form stored in ONNX metadata.
    pub fn to_json(&self) -> String {
        // Serialising plain structs of strings, numbers and enums cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }

    /// Checks that the fields are consistent with each other and with what the code below can
    /// apply, so a bad contract is refused at load time instead of failing on the first frame.
    pub fn validate(&self) -> Result<()> {
        if self.version != CONTRACT_VERSION {
            return Err(Error::malformed(format!(
                "unknown version {} (this build reads version {CONTRACT_VERSION})",
                self.version
            )));
        }
        let size = self.frame.size;
        if !(1..=16_384).contains(&size) {
            return Err(Error::malformed(format!(
                "frame.size {size} is outside 1..=16384"
            )));
        }
        if self.input.name.is_empty() || self.output.name.is_empty() {
            return Err(Error::malformed(
                "input.name and output.name must not be empty",
            ));
        }
        if !(1..=MAX_FRAMES).contains(&self.frames) {
            return Err(Error::malformed(format!(
                "frames {} is outside 1..={MAX_FRAMES}",
                self.frames
            )));
        }
        if self.frames != 1 && self.kind != ContractKind::Derain {
            return Err(Error::malformed(
                "frames > 1 belongs to temporal derain models; a steering model reads one frame",
            ));
        }
        let input_hw = window_hw(&self.input.shape, self.frames, "input.shape")?;
        check_tensor_size(&self.input.shape, "input.shape")?;
        check_tensor_size(&self.output.shape, "output.shape")?;
        if !is_usable_range(self.input.range) {
            return Err(Error::malformed(format!(
                "input.range {:?} must be two finite numbers, low < high, a finite span apart",
                self.input.range
            )));
        }
        match self.kind {
            ContractKind::Derain => self.validate_derain(input_hw),
            ContractKind::Steering => self.validate_steering(),
        }
    }

    fn validate_derain(&self, input_hw: (usize, usize)) -> Result<()> {
        let size = self.frame.size as usize;
        if self.road_crop.is_some() {
            return Err(Error::malformed(
                "road_crop belongs to steering models, not to a derain model",
            ));
        }
        if input_hw != (size, size) {
            return Err(Error::malformed(format!(
                "input.shape {:?} must be [1, {}, {size}, {size}] for frame.size {size}",
                self.input.shape,
                3 * self.frames
            )));
        }
        if self.input.color != ColorSpace::Rgb {
            return Err(Error::malformed(
                "a derain model's input.color must be \"rgb\"",
            ));
        }
        if self.input.filter.is_some() {
            return Err(Error::malformed(
                "input.filter is the steering road-crop filter; a derain model has none",
            ));
        }
        nchw_hw(&self.output.shape, "output.shape")?;
        if self.output.color.unwrap_or(ColorSpace::Rgb) != ColorSpace::Rgb {
            return Err(Error::malformed(
                "a derain model's output.color must be \"rgb\"",
            ));
        }
        let Some([lo, hi]) = self.output.range else {
            return Err(Error::malformed("a derain model needs output.range"));
        };
        if !is_usable_range([lo, hi]) {
            return Err(Error::malformed(format!(
                "output.range [{lo}, {hi}] must be two finite numbers, low < high, a finite span \
                 apart"
            )));
        }
        if self.output.to_u8.is_none() {
            return Err(Error::malformed("a derain model needs output.to_u8"));
        }
        Ok(())
    }

    fn validate_steering(&self) -> Result<()> {
        let size = self.frame.size;
        let Some(crop) = self.road_crop else {
            return Err(Error::malformed("a steering model needs road_crop"));
        };
        let fits =
            |start: u32, len: u32| len > 0 && start.checked_add(len).is_some_and(|end| end <= size);
        if !fits(crop.top, crop.height) || !fits(crop.left, crop.width) {
            return Err(Error::malformed(format!(
                "road_crop {crop:?} must be non-empty and lie inside the {size}x{size} frame"
            )));
        }
        if self.input.color != ColorSpace::YuvBt601 {
            return Err(Error::malformed(
                "a steering model's input.color must be \"yuv_bt601\"",
            ));
        }
        if self.input.range != [0.0, 255.0] {
            return Err(Error::malformed(format!(
                "a steering model's input.range must be [0.0, 255.0] (YUV on 8-bit values), not {:?}",
                self.input.range
            )));
        }
        if self.output.shape.is_empty() || self.output.shape.iter().any(|&d| d != 1) {
            return Err(Error::malformed(format!(
                "a steering model's output.shape must hold one value, not {:?}",
                self.output.shape
            )));
        }
        Ok(())
    }

    /// The number of floats the network takes.
    pub fn input_len(&self) -> usize {
        self.input.shape.iter().product()
    }

    /// The number of floats the network returns.
    pub fn output_len(&self) -> usize {
        self.output.shape.iter().product()
    }

    /// Turns any RGB, RGBA or grey frame into the contract's square RGB frame: centre crop,
    /// then resize. Refuses frames over [`Limits::default`]'s pixel limit; see
    /// [`Contract::prepare_frame_with_limits`].
    pub fn prepare_frame(&self, image: &DynamicImage) -> Result<RgbImage> {
        self.prepare_frame_with_limits(image, &Limits::default())
    }

    /// [`Contract::prepare_frame`] with a caller's pixel limit.
    ///
    /// A frame whose short side is below `frame.size` is refused rather than upscaled: the
    /// network was trained on downscaled camera frames, and upscaling would invent detail it
    /// never saw.
    pub fn prepare_frame_with_limits(
        &self,
        image: &DynamicImage,
        limits: &Limits,
    ) -> Result<RgbImage> {
        let (width, height) = (image.width(), image.height());
        limits.check_pixels(width, height)?;
        let size = self.frame.size;
        let side = width.min(height);
        if side < size {
            return Err(Error::ImageTooSmall {
                width,
                height,
                min_side: size,
            });
        }
        let crop = CropBox::centre_square(width, height);
        match image {
            // An RGB frame (every JPEG) goes straight in: no conversion, one copy of the square.
            DynamicImage::ImageRgb8(rgb) => resize(rgb, crop, size, size, self.frame.filter),
            // Other layouts convert only the pixels the crop keeps.
            other => {
                let square = rgb_crop(other, crop);
                resize(
                    &square,
                    CropBox::whole(&square),
                    size,
                    size,
                    self.frame.filter,
                )
            }
        }
    }

    /// The network input for a prepared frame: float32, `range[0] + (range[1] - range[0]) *
    /// value / 255`, planar R, G, B (NCHW, batch 1).
    pub fn frame_tensor(&self, frame: &RgbImage) -> Result<Vec<f32>> {
        self.check_frame(frame)?;
        let [lo, hi] = self.input.range;
        let scale = hi - lo;
        let plane = (frame.width() * frame.height()) as usize;
        let mut tensor = vec![0.0f32; 3 * plane];
        let (r, rest) = tensor.split_at_mut(plane);
        let (g, b) = rest.split_at_mut(plane);
        for (i, px) in frame.pixels().enumerate() {
            r[i] = lo + scale * (f32::from(px[0]) / 255.0);
            g[i] = lo + scale * (f32::from(px[1]) / 255.0);
            b[i] = lo + scale * (f32::from(px[2]) / 255.0);
        }
        Ok(tensor)
    }

    /// The network input for a window of prepared frames, oldest first: each frame's
    /// [`Contract::frame_tensor`], concatenated (channel-stacked, NCHW batch 1). The window must
    /// hold exactly `frames` frames.
    pub fn window_tensor(&self, window: &[&RgbImage]) -> Result<Vec<f32>> {
        if window.len() != self.frames as usize {
            return Err(Error::invalid_input(format!(
                "this model reads windows of {} consecutive frames, got {}",
                self.frames,
                window.len()
            )));
        }
        let mut tensor = Vec::with_capacity(self.input_len());
        for frame in window {
            tensor.extend(self.frame_tensor(frame)?);
        }
        Ok(tensor)
    }

    /// The 8-bit RGB image of a derain network's output: clamped to `output.range`, scaled to
    /// 0..255 and rounded.
    pub fn output_to_image(&self, output: &[f32]) -> Result<RgbImage> {
        let (height, width) = nchw_hw(&self.output.shape, "output.shape")?;
        let plane = height * width;
        if output.len() != 3 * plane {
            return Err(Error::invalid_input(format!(
                "an output of {} values cannot be an image of shape {:?}",
                output.len(),
                self.output.shape
            )));
        }
        let [lo, hi] = self.output.range.unwrap_or([0.0, 1.0]);
        let to_u8 = |y: f32| -> u8 {
            // NaN becomes 0 through the saturating cast.
            let unit = (y.clamp(lo, hi) - lo) / (hi - lo);
            (unit * 255.0).round() as u8
        };
        let (r, rest) = output.split_at(plane);
        let (g, b) = rest.split_at(plane);
        let mut raw = Vec::with_capacity(3 * plane);
        for i in 0..plane {
            raw.extend_from_slice(&[to_u8(r[i]), to_u8(g[i]), to_u8(b[i])]);
        }
        RgbImage::from_raw(width as u32, height as u32, raw)
            .ok_or_else(|| Error::invalid_input("output image buffer has the wrong size"))
    }

    /// The steering network's input for a prepared frame: the road crop, resized in 8-bit to the
    /// input's width × height, converted to full-range BT.601 YUV on 0..255 values, planar.
    pub fn steering_input(&self, frame: &RgbImage) -> Result<Vec<f32>> {
        let Some(crop) = self.road_crop else {
            return Err(Error::invalid_input(format!(
                "a {} contract has no road crop; steering_input needs a steering contract",
                self.kind
            )));
        };
        self.check_frame(frame)?;
        let (height, width) = nchw_hw(&self.input.shape, "input.shape")?;
        let road = CropBox {
            left: crop.left,
            top: crop.top,
            width: crop.width,
            height: crop.height,
        };
        let filter = self.input.filter.unwrap_or(ResizeFilter::Triangle);
        let resized = resize(frame, road, width as u32, height as u32, filter)?;
        let plane = width * height;
        let mut tensor = vec![0.0f32; 3 * plane];
        let (y_plane, rest) = tensor.split_at_mut(plane);
        let (u_plane, v_plane) = rest.split_at_mut(plane);
        for (i, px) in resized.pixels().enumerate() {
            let (r, g, b) = (f32::from(px[0]), f32::from(px[1]), f32::from(px[2]));
            y_plane[i] = 0.299 * r + 0.587 * g + 0.114 * b;
            u_plane[i] = -0.168736 * r - 0.331264 * g + 0.5 * b + 128.0;
            v_plane[i] = 0.5 * r - 0.418688 * g - 0.081312 * b + 128.0;
        }
        Ok(tensor)
    }

    fn check_frame(&self, frame: &RgbImage) -> Result<()> {
        let size = self.frame.size;
        if frame.dimensions() != (size, size) {
            return Err(Error::invalid_input(format!(
                "a prepared frame must be {size}x{size}, got {}x{} (use prepare_frame first)",
                frame.width(),
                frame.height()
            )));
        }
        Ok(())
    }
}

/// The (height, width) of a `[1, 3 * frames, H, W]` shape (a window of `frames` RGB frames).
fn window_hw(shape: &[usize], frames: u32, field: &str) -> Result<(usize, usize)> {
    let channels = 3 * frames as usize;
    match shape {
        [1, c, h, w] if *c == channels && *h > 0 && *w > 0 => Ok((*h, *w)),
        _ => Err(Error::malformed(format!(
            "{field} {shape:?} must be [1, {channels}, H, W] with H, W > 0 for frames {frames}"
        ))),
    }
}

/// Whether a tensor of `shape` holds at most [`MAX_TENSOR_VALUES`] values (counted without
/// overflowing).
pub(crate) fn fits_in_a_tensor(shape: &[usize]) -> bool {
    let values = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
    values.is_some_and(|n| n <= MAX_TENSOR_VALUES)
}

fn check_tensor_size(shape: &[usize], field: &str) -> Result<()> {
    if fits_in_a_tensor(shape) {
        return Ok(());
    }
    Err(Error::malformed(format!(
        "{field} {shape:?} holds {TENSOR_LIMIT_TEXT}"
    )))
}

/// Whether `[low, high]` can scale values: both finite, in order, and `high - low` finite too
/// (`[-3e38, 3e38]` is two finite numbers whose span is infinite, which would make every input
/// NaN and every output black).
fn is_usable_range([lo, hi]: [f32; 2]) -> bool {
    lo.is_finite() && hi.is_finite() && lo < hi && (hi - lo).is_finite()
}

/// The (height, width) of a `[1, 3, H, W]` shape.
fn nchw_hw(shape: &[usize], field: &str) -> Result<(usize, usize)> {
    match shape {
        [1, 3, h, w] if *h > 0 && *w > 0 => Ok((*h, *w)),
        _ => Err(Error::malformed(format!(
            "{field} {shape:?} must be [1, 3, H, W] with H, W > 0"
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;
    use image::{GrayImage, Luma, Rgb, Rgba, RgbaImage};

    fn malformed_reason(json: &str) -> String {
        match Contract::from_json(json) {
            Err(Error::MalformedContract { reason, .. }) => reason,
            other => panic!("expected a malformed contract, got {other:?}"),
        }
    }

    #[test]
    fn defaults_match_the_documented_json() {
        let documented_derain = r#"{
          "version": 1, "kind": "derain",
          "frame": {"crop": "center_square", "size": 256, "filter": "triangle"},
          "input": {"name": "rainy", "shape": [1, 3, 256, 256], "layout": "NCHW", "color": "rgb",
                    "range": [0.0, 1.0]},
          "output": {"name": "derained", "shape": [1, 3, 256, 256], "layout": "NCHW", "color": "rgb",
                     "range": [0.0, 1.0], "to_u8": "clamp_round"}
        }"#;
        assert_eq!(
            Contract::from_json(documented_derain).unwrap(),
            Contract::default_derain()
        );
        let documented_steering = r#"{
          "version": 1, "kind": "steering",
          "frame": {"crop": "center_square", "size": 256, "filter": "triangle"},
          "road_crop": {"top": 100, "left": 0, "height": 128, "width": 256},
          "input": {"name": "yuv", "shape": [1, 3, 66, 200], "layout": "NCHW", "color": "yuv_bt601",
                    "range": [0.0, 255.0], "filter": "triangle"},
          "output": {"name": "steering_wheel_deg", "shape": [1, 1], "unit": "steering_wheel_deg"}
        }"#;
        assert_eq!(
            Contract::from_json(documented_steering).unwrap(),
            Contract::default_steering()
        );
    }

    #[test]
    fn json_round_trips() {
        for contract in [Contract::default_derain(), Contract::default_steering()] {
            let json = contract.to_json();
            assert_eq!(Contract::from_json(&json).unwrap(), contract);
        }
        assert!(Contract::default_derain()
            .to_json()
            .starts_with(r#"{"version":1,"kind":"derain","frame":"#));
    }

    #[test]
    fn refuses_malformed_contracts_saying_why() {
        assert!(malformed_reason("{not json").contains("not valid JSON"));
        assert!(malformed_reason("[1, 2]").contains("JSON object"));
        assert!(malformed_reason(r#"{"kind": "derain"}"#).contains("version"));
        let v2 = Contract::default_derain()
            .to_json()
            .replace(r#""version":1"#, r#""version":2"#);
        assert!(malformed_reason(&v2).contains("unknown version 2"));
        let odd = Contract::default_derain()
            .to_json()
            .replace(r#""derain""#, r#""segment""#);
        assert!(malformed_reason(&odd).contains("unknown kind \"segment\""));
        let typo = Contract::default_derain()
            .to_json()
            .replace("\"range\"", "\"rnage\"");
        assert!(malformed_reason(&typo).contains("rnage"));
        let bad_filter = Contract::default_derain()
            .to_json()
            .replace("triangle", "bicubicish");
        assert!(malformed_reason(&bad_filter).contains("bicubicish"));
        let bad_shape =
            Contract::default_derain()
                .to_json()
                .replacen("[1,3,256,256]", "[1,3,128,128]", 1);
        assert!(malformed_reason(&bad_shape).contains("input.shape"));

        let mut no_crop = Contract::default_steering();
        no_crop.road_crop = None;
        assert!(malformed_reason(&no_crop.to_json()).contains("road_crop"));
        let mut outside = Contract::default_steering();
        outside.road_crop = Some(RoadCrop {
            top: 200,
            left: 0,
            height: 128,
            width: 256,
        });
        assert!(malformed_reason(&outside.to_json()).contains("inside"));
        let mut two_outputs = Contract::default_steering();
        two_outputs.output.shape = vec![1, 2];
        assert!(malformed_reason(&two_outputs.to_json()).contains("one value"));
        let mut rgb_steering = Contract::default_steering();
        rgb_steering.input.color = ColorSpace::Rgb;
        assert!(malformed_reason(&rgb_steering.to_json()).contains("yuv_bt601"));
        let mut no_range = Contract::default_derain();
        no_range.output.range = None;
        assert!(malformed_reason(&no_range.to_json()).contains("output.range"));
        let mut crop_on_derain = Contract::default_derain();
        crop_on_derain.road_crop = Contract::default_steering().road_crop;
        assert!(malformed_reason(&crop_on_derain.to_json()).contains("road_crop"));
    }

    /// A deployer's model declares its tensors; one past what a frame can afford to allocate
    /// (or whose value count overflows) is refused when the model loads, not on its first frame.
    #[test]
    fn refuses_tensors_too_large_to_allocate_per_frame() {
        let mut huge_output = Contract::default_derain();
        huge_output.output.shape = vec![1, 3, 256_000, 256_000];
        assert!(malformed_reason(&huge_output.to_json()).contains(TENSOR_LIMIT_TEXT));
        let mut huge_steering_input = Contract::default_steering();
        huge_steering_input.input.shape = vec![1, 3, 16_384, 16_384];
        assert!(malformed_reason(&huge_steering_input.to_json()).contains("input.shape"));
        // A 16-frame window of the largest frames a pixel limit of 36 M lets through: 6.9 GB.
        let mut huge_window = Contract::default_derain();
        huge_window.frame.size = 6000;
        huge_window.frames = 16;
        huge_window.input.shape = vec![1, 48, 6000, 6000];
        huge_window.output.shape = vec![1, 3, 6000, 6000];
        assert!(malformed_reason(&huge_window.to_json()).contains("input.shape"));
        // A value count past usize wraps to 1 in a plain product.
        let mut wrapping = Contract::default_steering();
        wrapping.output.shape = vec![3, 12_297_829_382_473_034_411];
        assert!(malformed_reason(&wrapping.to_json()).contains("output.shape"));
        let mut ones = Contract::default_steering();
        ones.output.shape = vec![1, 1, 1];
        assert!(ones.validate().is_ok());
        // The largest the limit allows still loads: a 4096x4096 frame.
        let mut large = Contract::default_derain();
        large.frame.size = 4096;
        large.input.shape = vec![1, 3, 4096, 4096];
        large.output.shape = vec![1, 3, 4096, 4096];
        assert!(large.validate().is_ok());
    }

    #[test]
    fn the_tensor_limit_is_the_one_its_refusals_name() {
        assert_eq!(MAX_TENSOR_VALUES, 1 << 26);
        assert_eq!(MAX_TENSOR_VALUES * std::mem::size_of::<f32>(), 256 << 20);
        assert!(TENSOR_LIMIT_TEXT.contains("2^26") && TENSOR_LIMIT_TEXT.contains("256 MiB"));
    }

    /// Two finite ends whose difference is not finite would scale every input to NaN and every
    /// output to black.
    #[test]
    fn refuses_ranges_whose_span_overflows() {
        let mut input = Contract::default_derain();
        input.input.range = [-3e38, 3e38];
        assert!(malformed_reason(&input.to_json()).contains("input.range"));
        let mut output = Contract::default_derain();
        output.output.range = Some([-3e38, 3e38]);
        assert!(malformed_reason(&output.to_json()).contains("output.range"));
        let mut wide = Contract::default_derain();
        wide.input.range = [-1e38, 1e38];
        assert!(wide.validate().is_ok());
    }

    #[test]
    fn center_crop_takes_the_middle_square() {
        let contract = Contract::default_derain();
        // A 768x256 frame: the middle third is white, the sides black; the crop is exact.
        let frame = RgbImage::from_fn(768, 256, |x, _| {
            if (256..512).contains(&x) {
                Rgb([255, 255, 255])
            } else {
                Rgb([0, 0, 0])
            }
        });
        let out = contract
            .prepare_frame(&DynamicImage::ImageRgb8(frame))
            .unwrap();
        assert!(out.pixels().all(|p| p.0 == [255, 255, 255]));

        // Odd margins: left = (301 - 256) / 2 = 22 (integer division); column 22 is marked.
        let frame = RgbImage::from_fn(301, 256, |x, _| Rgb([(x == 22) as u8 * 200, 0, 0]));
        let out = contract
            .prepare_frame(&DynamicImage::ImageRgb8(frame))
            .unwrap();
        assert_eq!(out.get_pixel(0, 10).0, [200, 0, 0]);
        assert_eq!(out.get_pixel(1, 10).0, [0, 0, 0]);
    }

    #[test]
    fn resize_is_a_triangle_filter_that_keeps_flat_colours() {
        let contract = Contract::default_derain();
        let flat = RgbImage::from_pixel(1024, 600, Rgb([10, 128, 250]));
        let out = contract
            .prepare_frame(&DynamicImage::ImageRgb8(flat))
            .unwrap();
        assert_eq!(out.dimensions(), (256, 256));
        assert!(out.pixels().all(|p| p.0 == [10, 128, 250]));
        // A 2x downscale of a one-pixel checkerboard averages to mid grey (antialiased), where
        // point sampling would keep black or white.
        let checker = RgbImage::from_fn(512, 512, |x, y| {
            if (x + y) % 2 == 0 {
                Rgb([255; 3])
            } else {
                Rgb([0; 3])
            }
        });
        let out = contract
            .prepare_frame(&DynamicImage::ImageRgb8(checker))
            .unwrap();
        let centre = out.get_pixel(128, 128).0[0];
        assert!((120..=135).contains(&centre), "got {centre}");
    }

    #[test]
    fn grey_and_rgba_frames_become_rgb() {
        let contract = Contract::default_derain();
        let grey = DynamicImage::ImageLuma8(GrayImage::from_pixel(300, 300, Luma([77])));
        let out = contract.prepare_frame(&grey).unwrap();
        assert_eq!(out.get_pixel(5, 5).0, [77, 77, 77]);
        let rgba = DynamicImage::ImageRgba8(RgbaImage::from_pixel(256, 400, Rgba([1, 2, 3, 0])));
        let out = contract.prepare_frame(&rgba).unwrap();
        assert_eq!(out.get_pixel(5, 5).0, [1, 2, 3]);
    }

    #[test]
    fn refuses_frames_too_small_or_too_large() {
        let contract = Contract::default_derain();
        let small = DynamicImage::ImageRgb8(RgbImage::new(800, 255));
        let err = contract.prepare_frame(&small).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ImageTooSmall);
        assert!(err.to_string().contains("800x255"));
        let limits = Limits {
            max_pixels: 256 * 300,
            ..Limits::default()
        };
        let big = DynamicImage::ImageRgb8(RgbImage::new(256, 301));
        let err = contract
            .prepare_frame_with_limits(&big, &limits)
            .unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ImageTooLarge);
    }

    #[test]
    fn frame_tensor_is_planar_rgb_over_255() {
        let contract = Contract::default_derain();
        let mut frame = RgbImage::new(256, 256);
        frame.put_pixel(1, 0, Rgb([255, 51, 0]));
        let t = contract.frame_tensor(&frame).unwrap();
        let plane = 256 * 256;
        assert_eq!(t[1], 1.0);
        assert_eq!(t[plane + 1], 0.2);
        assert_eq!(t[2 * plane + 1], 0.0);
        assert_eq!(t[0], 0.0);
        let err = contract.frame_tensor(&RgbImage::new(255, 256)).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidInput);
    }

    #[test]
    fn output_clamps_and_rounds() {
        let contract = Contract::default_derain();
        let plane = 256 * 256;
        let mut out = vec![0.5f32; 3 * plane];
        out[0] = -0.3; // clamped to 0
        out[1] = 1.7; // clamped to 255
        out[2] = 0.5 / 255.0 + 1e-6; // rounds up to 1
        out[3] = f32::NAN;
        let img = contract.output_to_image(&out).unwrap();
        assert_eq!(img.get_pixel(0, 0).0, [0, 128, 128]);
        assert_eq!(img.get_pixel(1, 0).0[0], 255);
        assert_eq!(img.get_pixel(2, 0).0[0], 1);
        assert_eq!(img.get_pixel(3, 0).0[0], 0);
        let err = contract.output_to_image(&out[1..]).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::InvalidInput);
    }

    #[test]
    fn output_inverts_input_for_every_grey_level() {
        let contract = Contract::default_derain();
        let frame = RgbImage::from_fn(256, 256, |x, y| {
            let v = ((x + 256 * y) % 256) as u8;
            Rgb([v, 255 - v, v / 2])
        });
        let t = contract.frame_tensor(&frame).unwrap();
        assert_eq!(contract.output_to_image(&t).unwrap(), frame);
    }

    #[test]
    fn steering_input_crops_the_road_and_converts_to_yuv() {
        let contract = Contract::default_steering();
        // Sky (rows < 100) red, road (rows 100..228) grey 100, bonnet (rows >= 228) blue.
        let frame = RgbImage::from_fn(256, 256, |_, y| match y {
            0..=99 => Rgb([255, 0, 0]),
            100..=227 => Rgb([100, 100, 100]),
            _ => Rgb([0, 0, 255]),
        });
        let t = contract.steering_input(&frame).unwrap();
        let plane = 66 * 200;
        assert_eq!(t.len(), 3 * plane);
        // Grey: Y equals the grey level; U and V are neutral (128).
        for i in [0, plane / 2, plane - 1] {
            assert!((t[i] - 100.0).abs() < 1e-3, "Y {}", t[i]);
            assert!((t[plane + i] - 128.0).abs() < 1e-3, "U {}", t[plane + i]);
            assert!(
                (t[2 * plane + i] - 128.0).abs() < 1e-3,
                "V {}",
                t[2 * plane + i]
            );
        }
        // Pure colours: the JFIF coefficients.
        let red = RgbImage::from_pixel(256, 256, Rgb([255, 0, 0]));
        let t = contract.steering_input(&red).unwrap();
        assert!((t[0] - 76.245).abs() < 1e-3);
        assert!((t[plane] - (128.0 - 43.02768)).abs() < 1e-3);
        assert!((t[2 * plane] - 255.5).abs() < 1e-3);

        assert_eq!(
            contract
                .steering_input(&RgbImage::new(200, 66))
                .unwrap_err()
                .kind(),
            ErrorKind::InvalidInput
        );
        assert_eq!(
            Contract::default_derain()
                .steering_input(&frame)
                .unwrap_err()
                .kind(),
            ErrorKind::InvalidInput
        );
    }

    #[test]
    fn a_temporal_contract_reads_a_window_oldest_first() {
        let contract = Contract::default_derain_window(3).unwrap();
        assert_eq!(contract.frames, 3);
        assert_eq!(contract.input.shape, [1, 9, 256, 256]);
        assert_eq!(contract.output.shape, [1, 3, 256, 256]);
        // `frames` travels in the JSON, and a single-frame contract's JSON stays as it was
        let json = contract.to_json();
        assert!(json.contains(r#""frames":3"#), "{json}");
        assert_eq!(Contract::from_json(&json).unwrap(), contract);
        assert!(!Contract::default_derain().to_json().contains("frames"));
        assert_eq!(
            Contract::default_derain_window(1).unwrap(),
            Contract::default_derain()
        );

        let frame = |v: u8| RgbImage::from_pixel(256, 256, Rgb([v, 0, 0]));
        let (a, b, c) = (frame(0), frame(51), frame(255));
        let tensor = contract.window_tensor(&[&a, &b, &c]).unwrap();
        let plane = 256 * 256;
        assert_eq!(tensor.len(), 9 * plane);
        // red planes of the oldest, middle and current frame, in that order
        assert_eq!(
            [tensor[0], tensor[3 * plane], tensor[6 * plane]],
            [0.0, 0.2, 1.0]
        );
        let short = contract.window_tensor(&[&a, &b]).unwrap_err();
        assert_eq!(short.kind(), ErrorKind::InvalidInput);
        assert!(short.to_string().contains("windows of 3"), "{short}");
    }

    #[test]
    fn a_window_that_disagrees_with_its_shape_or_role_is_refused() {
        let mut json: serde_json::Value =
            serde_json::from_str(&Contract::default_derain_window(2).unwrap().to_json()).unwrap();
        json["input"]["shape"] = serde_json::json!([1, 3, 256, 256]);
        assert!(malformed_reason(&json.to_string()).contains("must be [1, 6, H, W]"));
        json["frames"] = serde_json::json!(0);
        assert!(malformed_reason(&json.to_string()).contains("frames 0 is outside"));
        let mut steering: serde_json::Value =
            serde_json::from_str(&Contract::default_steering().to_json()).unwrap();
        steering["frames"] = serde_json::json!(2);
        steering["input"]["shape"] = serde_json::json!([1, 6, 66, 200]);
        assert!(malformed_reason(&steering.to_string()).contains("steering model reads one frame"));
        assert!(Contract::default_derain_window(MAX_FRAMES + 1).is_err());
    }
}
