//! Derained frames back to bytes: PNG (lossless) or JPEG, the way the service sends them.
//!
//! Two reasons this lives in the core rather than beside the HTTP handlers:
//! - One encoding for every caller: the server's replies and any tool that writes what the service
//!   would send.
//! - Speed in dev builds. The codecs are generic over their writer, so their code is compiled in
//!   the crate that names the writer type; at the server's dev opt-level 0 a 256x256 PNG took
//!   12.6-13 ms where the release build takes 0.7 ms (2-core AMD EPYC, AVX2). Here it is compiled
//!   at the core's opt-level 3 in every profile: the dev server's `server-timing` says
//!   encode 0.45-0.71 ms for a 256x256 PNG (2-core AMD EPYC family 25, AVX2, 2026-12-22), so
//!   dev-build measurements of the service (`derain-loadgen` from `cargo test`'s build) are no
//!   longer dominated by the encoder.

use image::codecs::jpeg::JpegEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ExtendedColorType, ImageEncoder, ImageResult, RgbImage};

/// JPEG quality for derained frames: visually lossless for the 256×256 output, a few times
/// smaller than PNG.
pub const JPEG_QUALITY: u8 = 90;

/// The frame as PNG, with fdeflate's fast compression and the Sub filter: a live feed cannot spend
/// more time squeezing bytes than the network spent deraining them (0.7 ms for a 256×256 frame,
/// 86 KB; the adaptive filter saves 4% of the bytes for 30% more time).
pub fn encode_png(image: &RgbImage) -> ImageResult<Vec<u8>> {
    let mut buffer = Vec::with_capacity(image.as_raw().len() / 2);
    write_rgb8(
        PngEncoder::new_with_quality(&mut buffer, CompressionType::Fast, FilterType::Sub),
        image,
    )?;
    Ok(buffer)
}

/// The frame as a baseline JPEG of `quality` (1-100; [`JPEG_QUALITY`] for the service's replies).
pub fn encode_jpeg(image: &RgbImage, quality: u8) -> ImageResult<Vec<u8>> {
    let mut buffer = Vec::with_capacity(image.as_raw().len() / 8);
    write_rgb8(JpegEncoder::new_with_quality(&mut buffer, quality), image)?;
    Ok(buffer)
}

fn write_rgb8(encoder: impl ImageEncoder, image: &RgbImage) -> ImageResult<()> {
    let (width, height) = image.dimensions();
    encoder.write_image(image.as_raw(), width, height, ExtendedColorType::Rgb8)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> RgbImage {
        RgbImage::from_fn(48, 32, |x, y| {
            image::Rgb([(x * 5) as u8, (y * 7) as u8, 128])
        })
    }

    #[test]
    fn png_round_trips_exactly() {
        let bytes = encode_png(&frame()).expect("encodes");
        let decoded = image::load_from_memory(&bytes).expect("decodes").to_rgb8();
        assert_eq!(decoded, frame(), "PNG is lossless");
    }

    #[test]
    fn jpeg_decodes_to_the_same_size_and_close_pixels() {
        let bytes = encode_jpeg(&frame(), JPEG_QUALITY).expect("encodes");
        assert_eq!(&bytes[..2], &[0xFF, 0xD8], "a JPEG start-of-image marker");
        let decoded = image::load_from_memory(&bytes).expect("decodes").to_rgb8();
        assert_eq!(decoded.dimensions(), (48, 32));
        let worst = decoded
            .as_raw()
            .iter()
            .zip(frame().as_raw())
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        assert!(
            worst < 24,
            "quality {JPEG_QUALITY} is close to the frame: worst {worst}"
        );
    }
}
