//! One processed frame as the HTTP layer sees it: the encoded derained image, both steering
//! angles and where the time went.

use std::time::Duration;

use axum::body::Bytes;
use derain_core::encode::{encode_jpeg, encode_png, JPEG_QUALITY};
use derain_core::HistoryReset;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::error::ApiError;

/// The encoding of the derained image sent back.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg,
}

impl ImageFormat {
    pub fn content_type(self) -> &'static str {
        match self {
            ImageFormat::Png => "image/png",
            ImageFormat::Jpeg => "image/jpeg",
        }
    }

    /// Encodes the derained frame with the core's encoders (`derain_core::encode`: PNG at the
    /// fast compression level, JPEG at quality 90).
    pub fn encode(self, image: &RgbImage) -> Result<Bytes, ApiError> {
        let result = match self {
            ImageFormat::Png => encode_png(image),
            ImageFormat::Jpeg => encode_jpeg(image, JPEG_QUALITY),
        };
        let bytes = result.map_err(|err| ApiError::Internal {
            reason: format!(
                "encoding the derained frame as {}: {err}",
                self.content_type()
            ),
        })?;
        Ok(Bytes::from(bytes))
    }
}

/// How much of the camera frame the derained image covers (the `size` query of `/derain` and
/// `/stream`, and `derain-loadgen --output`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum OutputSize {
    /// The contract's centre square at its size (256×256 for the shipped models): what the
    /// networks see and return.
    #[default]
    Square,
    /// The whole frame at its own size (`derain_core::Derainer::derain_full`).
    Full,
}

/// What a frame's reply holds: the derained image's encoding and size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Output {
    pub format: ImageFormat,
    pub size: OutputSize,
}

impl From<ImageFormat> for Output {
    fn from(format: ImageFormat) -> Output {
        Output {
            format,
            size: OutputSize::Square,
        }
    }
}

/// Where one frame's time went, from entering the queue to the encoded reply.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameTimings {
    pub queue: Duration,
    pub decode: Duration,
    pub preprocess: Duration,
    pub derain: Duration,
    pub steer_derained: Duration,
    pub steer_raw: Duration,
    pub encode: Duration,
}

/// The stages' names in order, as metrics, `Server-Timing` and JSON use them.
const STAGE_NAMES: [&str; 7] = [
    "queue",
    "decode",
    "preprocess",
    "derain",
    "steer_derained",
    "steer_raw",
    "encode",
];

impl FrameTimings {
    /// The stages' durations in [`STAGE_NAMES`]' order: the one place that lists the fields.
    fn durations_mut(&mut self) -> [&mut Duration; 7] {
        [
            &mut self.queue,
            &mut self.decode,
            &mut self.preprocess,
            &mut self.derain,
            &mut self.steer_derained,
            &mut self.steer_raw,
            &mut self.encode,
        ]
    }

    /// The stages in order, with the names used in metrics, `Server-Timing` and JSON.
    pub fn stages(&self) -> [(&'static str, Duration); 7] {
        let mut copy = *self;
        let durations = copy.durations_mut().map(|duration| *duration);
        std::array::from_fn(|i| (STAGE_NAMES[i], durations[i]))
    }

    /// The timings back from a [`FrameTimings::server_timing`] value (what a client such as
    /// `derain-loadgen` reads); None unless every stage is there once with a duration in ms.
    pub fn from_server_timing(value: &str) -> Option<FrameTimings> {
        let mut timings = FrameTimings::default();
        let mut seen = [false; 7];
        for metric in value.split(',') {
            let mut params = metric.split(';');
            let name = params.next()?.trim();
            let ms = params
                .find_map(|param| param.trim().strip_prefix("dur="))?
                .parse::<f64>()
                .ok()
                .filter(|ms| ms.is_finite() && *ms >= 0.0)?;
            let stage = STAGE_NAMES.iter().position(|stage| *stage == name)?;
            if std::mem::replace(&mut seen[stage], true) {
                return None;
            }
            *timings.durations_mut()[stage] = Duration::from_secs_f64(ms / 1e3);
        }
        seen.iter().all(|&seen| seen).then_some(timings)
    }

    /// The `Server-Timing` header value (milliseconds), readable in browser dev tools and curl.
    pub fn server_timing(&self) -> String {
        self.stages()
            .iter()
            .map(|(name, duration)| format!("{name};dur={:.3}", duration.as_secs_f64() * 1e3))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Stage times in milliseconds for JSON replies.
    pub fn as_millis(&self) -> TimingsMs {
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        TimingsMs {
            queue: ms(self.queue),
            decode: ms(self.decode),
            preprocess: ms(self.preprocess),
            derain: ms(self.derain),
            steer_derained: ms(self.steer_derained),
            steer_raw: ms(self.steer_raw),
            encode: ms(self.encode),
        }
    }
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct TimingsMs {
    pub queue: f64,
    pub decode: f64,
    pub preprocess: f64,
    pub derain: f64,
    pub steer_derained: f64,
    pub steer_raw: f64,
    pub encode: f64,
}

/// A frame through the pipeline, ready to send.
#[derive(Debug, Clone)]
pub struct FrameResult {
    pub image: Bytes,
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
    pub steering_derained_deg: f32,
    pub steering_raw_deg: f32,
    pub timings: FrameTimings,
    /// What a temporal model was given besides the frame; `None` for a single-frame model.
    pub window: Option<WindowUse>,
}

/// How a temporal model's window was made for a frame. JSON: `{"kind": "repeated"}` or
/// `{"kind": "history", "frames": N, "reset": null | why}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum WindowUse {
    /// A frame on its own (a single-frame request): repeated as the whole window.
    Repeated,
    /// The frame and those before it in its stream; `frames` distinct ones (fewer than the
    /// window at a stream's start), and whether the stream started over at this frame.
    History {
        frames: usize,
        reset: Option<HistoryReset>,
    },
}

impl WindowUse {
    /// The `x-window` header value: `repeated`, or `history; frames=N[; reset=why]`.
    pub fn header_value(&self) -> String {
        match self {
            WindowUse::Repeated => "repeated".to_owned(),
            WindowUse::History { frames, reset } => match reset {
                Some(reset) => format!("history; frames={frames}; reset={reset}"),
                None => format!("history; frames={frames}"),
            },
        }
    }
}

/// The JSON form of a result (`Accept: application/json`, NDJSON lines, WebSocket messages).
#[derive(Debug, Serialize)]
pub struct FrameSummary {
    pub steering_derained_deg: f32,
    pub steering_raw_deg: f32,
    pub width: u32,
    pub height: u32,
    pub timings_ms: TimingsMs,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub window: Option<WindowUse>,
}

impl FrameResult {
    pub fn summary(&self) -> FrameSummary {
        FrameSummary {
            steering_derained_deg: self.steering_derained_deg,
            steering_raw_deg: self.steering_raw_deg,
            width: self.width,
            height: self.height,
            timings_ms: self.timings.as_millis(),
            window: self.window,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encodes_decodable_png_and_jpeg() {
        let image = RgbImage::from_fn(32, 16, |x, y| image::Rgb([x as u8 * 8, y as u8 * 16, 128]));
        for format in [ImageFormat::Png, ImageFormat::Jpeg] {
            let bytes = format.encode(&image).unwrap();
            let decoded = image::load_from_memory(&bytes).unwrap();
            assert_eq!((decoded.width(), decoded.height()), (32, 16));
        }
        let png = image::load_from_memory(&ImageFormat::Png.encode(&image).unwrap()).unwrap();
        assert_eq!(png.to_rgb8(), image, "PNG is lossless");
    }

    #[test]
    fn server_timing_lists_every_stage() {
        let timings = FrameTimings {
            derain: Duration::from_micros(41_500),
            ..FrameTimings::default()
        };
        let header = timings.server_timing();
        assert!(header.starts_with("queue;dur=0.000, decode;dur=0.000"));
        assert!(header.contains("derain;dur=41.500"));
        assert_eq!(header.split(", ").count(), 7);
    }

    #[test]
    fn a_server_timing_value_reads_back_to_its_timings() {
        let timings = FrameTimings {
            queue: Duration::from_micros(30),
            decode: Duration::from_micros(2_100),
            derain: Duration::from_micros(9_000),
            encode: Duration::from_micros(450),
            ..FrameTimings::default()
        };
        let back = FrameTimings::from_server_timing(&timings.server_timing()).unwrap();
        for ((name, want), (_, got)) in timings.stages().into_iter().zip(back.stages()) {
            let off = want.as_secs_f64() - got.as_secs_f64();
            assert!(off.abs() < 1e-9, "{name}: {want:?} read back as {got:?}");
        }
        for bad in [
            "",
            "derain;dur=9",
            "queue;dur=0.1, encode;dur=x",
            "queue;dur=-1, encode;dur=0.5",
            "queue;dur=0.1, queue;dur=0.1, decode;dur=1, preprocess;dur=1, derain;dur=1, steer_derained;dur=1, encode;dur=1",
        ] {
            assert!(FrameTimings::from_server_timing(bad).is_none(), "{bad:?}");
        }
    }
}
