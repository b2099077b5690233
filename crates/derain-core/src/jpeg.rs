//! JPEG frames through libjpeg-turbo (the `libjpeg-turbo` feature, on by default).
//!
//! A camera sends JPEG, and decoding a 1280x720 frame was the larger half of a frame's way in
//! (crates/derain-core/README.md, "frame path"). libjpeg-turbo's SIMD Huffman and IDCT paths decode
//! it about 1.4x faster than the `image` crate's pure-Rust decoder on one core, and it is the
//! decoder Pillow uses, so a JPEG decoded here for the service gives the same pixels as the one the
//! Python side reads for training (`derain.data`, through Pillow; a test holds the two together).
//!
//! The header is read first and the pixel limit checked before the output buffer is allocated,
//! as for every other format ([`crate::decode_image`]). Colour spaces libjpeg-turbo cannot turn
//! into RGB (CMYK, YCCK) and sample precisions other than 8 bits are left to the `image` crate's
//! decoder, which the caller falls back to when this returns `Ok(None)`.

use std::cell::RefCell;

use image::{DynamicImage, GrayImage, RgbImage};
use turbojpeg::{Colorspace, Decompressor, Image, PixelFormat};

use crate::error::{Error, Result};
use crate::image_io::Limits;

/// Most scans a progressive JPEG may have. A camera's progressive file has about ten; a file
/// with thousands of tiny scans is a known way to make a decoder spend seconds on a few
/// kilobytes, so libjpeg-turbo stops at this many.
const MAX_SCANS: u32 = 256;

thread_local! {
    // One decompressor per thread: frames arrive per worker, and a handle is reusable.
    static DECOMPRESSOR: RefCell<Option<Decompressor>> = const { RefCell::new(None) };
}

/// Decodes `bytes` (already known to be a JPEG) with libjpeg-turbo; `Ok(None)` when the file is
/// a kind it leaves to the `image` crate (see the module doc).
pub(crate) fn decode_jpeg(bytes: &[u8], limits: &Limits) -> Result<Option<DynamicImage>> {
    DECOMPRESSOR.with(|cell| {
        let mut slot = cell.borrow_mut();
        let decompressor = match slot.as_mut() {
            Some(decompressor) => decompressor,
            None => slot.insert(new_decompressor()?),
        };
        decode_with(decompressor, bytes, limits)
    })
}

fn new_decompressor() -> Result<Decompressor> {
    let mut decompressor = Decompressor::new().map_err(corrupt)?;
    decompressor.set_scan_limit(MAX_SCANS).map_err(corrupt)?;
    Ok(decompressor)
}

fn decode_with(
    decompressor: &mut Decompressor,
    bytes: &[u8],
    limits: &Limits,
) -> Result<Option<DynamicImage>> {
    let header = decompressor.read_header(bytes).map_err(corrupt)?;
    let (width, height) = (header.width, header.height);
    let (width_u32, height_u32) = (dimension(width)?, dimension(height)?);
    limits.check_header(width_u32, height_u32)?;
    let format = match header.colorspace {
        Colorspace::Gray => PixelFormat::GRAY,
        Colorspace::RGB | Colorspace::YCbCr => PixelFormat::RGB,
        // CMYK and YCCK: libjpeg-turbo decodes them only to CMYK.
        _ => return Ok(None),
    };
    let channels = format.size();
    let mut pixels = vec![0u8; width * height * channels];
    let output = Image {
        pixels: pixels.as_mut_slice(),
        width,
        pitch: width * channels,
        height,
        format,
    };
    match decompressor.decompress(bytes, output) {
        Ok(()) => {}
        // 12- and 16-bit samples: the 8-bit entry point refuses them; the fallback reports it.
        Err(err) if err.to_string().contains("precision") => return Ok(None),
        Err(err) => return Err(corrupt(err)),
    }
    let image = if format == PixelFormat::GRAY {
        GrayImage::from_raw(width_u32, height_u32, pixels).map(DynamicImage::ImageLuma8)
    } else {
        RgbImage::from_raw(width_u32, height_u32, pixels).map(DynamicImage::ImageRgb8)
    };
    // The buffer was sized from the same width and height, so this cannot be short.
    image.map(Some).ok_or_else(|| Error::CorruptImage {
        reason: "the decoded pixels do not fill the image".into(),
    })
}

fn dimension(value: usize) -> Result<u32> {
    u32::try_from(value).map_err(|_| Error::CorruptImage {
        reason: format!("the header declares a side of {value} pixels"),
    })
}

fn corrupt(err: turbojpeg::Error) -> Error {
    Error::CorruptImage {
        reason: format!("JPEG: {err}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode_image;
    use crate::error::ErrorKind;
    use crate::resize::tests::differences;
    use image::codecs::jpeg::JpegEncoder;
    use image::Rgb;

    fn camera_like(width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            let edge = if (x / 13 + y / 11) % 2 == 0 { 60 } else { 0 };
            Rgb([
                (40 + x % 151) as u8,
                (30 + (y * 3) % 181 + edge).min(255) as u8,
                (200 - (x + y) % 97) as u8,
            ])
        })
    }

    fn jpeg(image: &DynamicImage, quality: u8) -> Vec<u8> {
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, quality)
            .encode_image(image)
            .unwrap();
        bytes
    }

    /// The `image` crate's own decoder, the one this replaces (and falls back to).
    fn image_crate_decode(bytes: &[u8]) -> DynamicImage {
        image::load_from_memory_with_format(bytes, image::ImageFormat::Jpeg).unwrap()
    }

    /// Two conforming decoders differ only in rounding (IDCT, chroma upsampling): within a few
    /// levels at a sharp edge, far below one level on average.
    #[test]
    fn matches_the_image_crates_decoder_within_rounding() {
        let source = DynamicImage::ImageRgb8(camera_like(203, 117));
        for quality in [60, 90, 100] {
            let bytes = jpeg(&source, quality);
            let ours = decode_image(&bytes, &Limits::default()).unwrap().to_rgb8();
            let theirs = image_crate_decode(&bytes).to_rgb8();
            let (max, mean) = differences(&ours, &theirs);
            assert!(
                max <= 8 && mean < 0.75,
                "quality {quality}: max {max}, mean {mean}"
            );
        }
    }

    #[test]
    fn grey_jpeg_stays_grey() {
        let grey = DynamicImage::ImageRgb8(camera_like(64, 48)).to_luma8();
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode(grey.as_raw(), 64, 48, image::ExtendedColorType::L8)
            .unwrap();
        let back = decode_image(&bytes, &Limits::default()).unwrap();
        assert!(
            matches!(back, DynamicImage::ImageLuma8(_)),
            "{:?}",
            back.color()
        );
        assert_eq!((back.width(), back.height()), (64, 48));
    }

    #[test]
    fn refuses_oversized_and_truncated_jpegs_before_or_while_decoding() {
        let bytes = jpeg(&DynamicImage::ImageRgb8(camera_like(64, 64)), 90);
        let few_pixels = Limits {
            max_pixels: 64 * 63,
            ..Limits::default()
        };
        let err = decode_jpeg(&bytes, &few_pixels).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ImageTooLarge);
        for cut in [40, bytes.len() / 2] {
            let err = decode_image(&bytes[..cut], &Limits::default()).unwrap_err();
            assert_eq!(err.kind(), ErrorKind::CorruptImage, "cut at {cut}: {err}");
        }
    }
}
