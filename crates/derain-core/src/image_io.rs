//! Decoding untrusted PNG/JPEG bytes without letting them exhaust memory.
//!
//! The pixel count is read from the image header and checked *before* any pixel buffer is
//! allocated, so a small file announcing a gigapixel image (a decompression bomb) is refused
//! cheaply; the decoder's own allocation limit backs that up.
//!
//! ```
//! use derain_core::{decode_image, Limits};
//!
//! let mut png = Vec::new();
//! image::RgbImage::new(320, 240)
//!     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
//!     .unwrap();
//! let frame = decode_image(&png, &Limits::default())?;
//! assert_eq!((frame.width(), frame.height()), (320, 240));
//!
//! let tight = Limits { max_pixels: 10_000, ..Limits::default() };
//! let err = decode_image(&png, &tight).unwrap_err();
//! assert_eq!(err.kind().as_str(), "image_too_large");
//! # Ok::<(), derain_core::Error>(())
//! ```

use std::io::Cursor;

use image::error::ImageError;
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};

use crate::error::{Error, Result};

/// Size limits for incoming images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Most pixels (width × height) an image may have.
    pub max_pixels: u64,
    /// Most bytes an encoded image may have.
    pub max_bytes: usize,
}

impl Limits {
    /// Room for an 8K UHD frame (7680×4320, 33.2 MP) with a margin; an RGBA8 buffer of this
    /// size is ~144 MiB, a bound a small server can afford per worker.
    pub const DEFAULT_MAX_PIXELS: u64 = 36_000_000;
    /// A losslessly compressed 8K frame fits.
    pub const DEFAULT_MAX_BYTES: usize = 64 * 1024 * 1024;

    /// A frame of `width × height` pixels, refused over the pixel limit: for callers that hold
    /// pixels from elsewhere (the bindings' numpy arrays) and must ask before copying them.
    pub fn check_pixels(&self, width: u32, height: u32) -> Result<()> {
        if u64::from(width) * u64::from(height) > self.max_pixels {
            return Err(Error::ImageTooLarge {
                width,
                height,
                max_pixels: self.max_pixels,
            });
        }
        Ok(())
    }

    /// A header's declared size, checked before any pixel buffer exists: over the pixel limit,
    /// or empty. Every decoder here calls it (`image` crate and libjpeg-turbo alike).
    pub(crate) fn check_header(&self, width: u32, height: u32) -> Result<()> {
        self.check_pixels(width, height)?;
        if width == 0 || height == 0 {
            return Err(Error::CorruptImage {
                reason: format!("the header declares an empty {width}x{height} image"),
            });
        }
        Ok(())
    }

    /// The decoder's allocation ceiling: the largest output buffer we accept (16-bit RGBA at the
    /// pixel limit) plus working room.
    fn max_alloc(&self) -> u64 {
        self.max_pixels
            .saturating_mul(8)
            .saturating_add(16 * 1024 * 1024)
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_pixels: Self::DEFAULT_MAX_PIXELS,
            max_bytes: Self::DEFAULT_MAX_BYTES,
        }
    }
}

/// Decodes a PNG or JPEG image, refusing anything over `limits` before decoding its pixels.
///
/// JPEG goes through libjpeg-turbo where the `libjpeg-turbo` feature is on (the default; see
/// `jpeg.rs`), everything else through the `image` crate.
///
/// The format is taken from the bytes (never from a file name or a content type), so a JPEG
/// sent as `image/png` still decodes and a text file is refused as unsupported.
pub fn decode_image(bytes: &[u8], limits: &Limits) -> Result<DynamicImage> {
    decode(bytes, limits, Wanted::Whole)
}

/// Decodes a camera frame for the contract ([`crate::Contract::prepare_frame`]): the same
/// checks and errors as [`decode_image`], and every pixel of the contract's centre square
/// ([`crate::resize::CropBox::centre_square`]) the same, but a JPEG's columns (or rows) well outside the
/// square may be left undecoded, black. What the service's frame path reads: on a 1280x720
/// camera JPEG it skips the inverse DCT and colour conversion of 40% of the frame.
pub fn decode_frame(bytes: &[u8], limits: &Limits) -> Result<DynamicImage> {
    decode(bytes, limits, Wanted::CentreSquare)
}

/// Which pixels a decode must produce (JPEG only; other formats always decode whole).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Wanted {
    /// Every pixel.
    Whole,
    /// The contract's centre square; pixels well outside it may be left black.
    CentreSquare,
}

#[cfg_attr(not(feature = "libjpeg-turbo"), allow(unused_variables))]
fn decode(bytes: &[u8], limits: &Limits, wanted: Wanted) -> Result<DynamicImage> {
    if bytes.len() > limits.max_bytes {
        return Err(Error::EncodedTooLarge {
            bytes: bytes.len(),
            max_bytes: limits.max_bytes,
        });
    }
    let reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| Error::CorruptImage {
            reason: e.to_string(),
        })?;
    match reader.format() {
        Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
        Some(other) => {
            return Err(Error::UnsupportedFormat {
                reason: format!("{other:?} images are not accepted"),
            })
        }
        None if bytes.is_empty() => {
            return Err(Error::UnsupportedFormat {
                reason: "the data is empty".into(),
            })
        }
        None => {
            return Err(Error::UnsupportedFormat {
                reason: "the data is not a recognised image".into(),
            })
        }
    }
    #[cfg(feature = "libjpeg-turbo")]
    if reader.format() == Some(ImageFormat::Jpeg) {
        if let Some(image) = crate::jpeg::decode_jpeg(bytes, limits, wanted)? {
            return Ok(image);
        }
    }
    let mut reader = reader;
    let mut image_limits = image::Limits::default();
    image_limits.max_alloc = Some(limits.max_alloc());
    reader.limits(image_limits);

    let decoder = reader.into_decoder().map_err(|e| classify(e, None))?;
    let (width, height) = decoder.dimensions();
    limits.check_header(width, height)?;
    DynamicImage::from_decoder(decoder).map_err(|e| classify(e, Some((width, height, limits))))
}

fn classify(err: ImageError, dims: Option<(u32, u32, &Limits)>) -> Error {
    match err {
        ImageError::Limits(_) => match dims {
            Some((width, height, limits)) => Error::ImageTooLarge {
                width,
                height,
                max_pixels: limits.max_pixels,
            },
            None => Error::CorruptImage {
                reason: format!("the decoder's memory limit was hit: {err}"),
            },
        },
        ImageError::Unsupported(e) => Error::UnsupportedFormat {
            reason: e.to_string(),
        },
        other => Error::CorruptImage {
            reason: other.to_string(),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::ErrorKind;
    use image::{ImageEncoder, Rgb, RgbImage};

    fn encode(image: &DynamicImage, format: ImageFormat) -> Vec<u8> {
        let mut out = Vec::new();
        image.write_to(&mut Cursor::new(&mut out), format).unwrap();
        out
    }

    fn kind_of(bytes: &[u8], limits: &Limits) -> ErrorKind {
        decode_image(bytes, limits).unwrap_err().kind()
    }

    #[test]
    fn decodes_png_and_jpeg_of_any_colour_type() {
        let rgb = DynamicImage::ImageRgb8(RgbImage::from_pixel(40, 30, Rgb([200, 100, 50])));
        for image in [
            rgb.clone(),
            DynamicImage::ImageLuma8(rgb.to_luma8()),
            DynamicImage::ImageRgba8(rgb.to_rgba8()),
        ] {
            let png = encode(&image, ImageFormat::Png);
            let back = decode_image(&png, &Limits::default()).unwrap();
            assert_eq!(back, image);
        }
        let jpeg = encode(&rgb, ImageFormat::Jpeg);
        let back = decode_image(&jpeg, &Limits::default()).unwrap();
        assert_eq!((back.width(), back.height()), (40, 30));
    }

    #[test]
    fn refuses_what_it_cannot_or_must_not_decode() {
        let png = encode(
            &DynamicImage::ImageRgb8(RgbImage::new(64, 64)),
            ImageFormat::Png,
        );
        let limits = Limits::default();
        assert_eq!(kind_of(b"", &limits), ErrorKind::UnsupportedFormat);
        assert_eq!(
            kind_of(b"hello, I am text", &limits),
            ErrorKind::UnsupportedFormat
        );
        assert_eq!(
            kind_of(b"GIF89a\x01\x00\x01\x00\x00\x00\x00;", &limits),
            ErrorKind::UnsupportedFormat
        );
        assert_eq!(
            kind_of(&png[..png.len() / 2], &limits),
            ErrorKind::CorruptImage
        );
        let mut flipped = png.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 0xff;
        assert_eq!(kind_of(&flipped, &limits), ErrorKind::CorruptImage);
        let jpeg = encode(
            &DynamicImage::ImageRgb8(RgbImage::new(64, 64)),
            ImageFormat::Jpeg,
        );
        assert_eq!(kind_of(&jpeg[..40], &limits), ErrorKind::CorruptImage);
        let small_bytes = Limits {
            max_bytes: 100,
            ..limits
        };
        assert_eq!(kind_of(&png, &small_bytes), ErrorKind::EncodedTooLarge);
        let few_pixels = Limits {
            max_pixels: 64 * 63,
            ..limits
        };
        assert_eq!(kind_of(&png, &few_pixels), ErrorKind::ImageTooLarge);
    }

    /// A PNG header announcing 60000x60000 pixels (3.6 GP) over a few hundred bytes of data is
    /// refused from the header, before a buffer is allocated.
    #[test]
    fn refuses_a_decompression_bomb_from_its_header() {
        let mut bomb = Vec::new();
        let encoder = image::codecs::png::PngEncoder::new(&mut bomb);
        // Only the header matters: write a valid 1-row image, then patch the declared size.
        encoder
            .write_image(&[0u8; 3], 1, 1, image::ExtendedColorType::Rgb8)
            .unwrap();
        // IHDR's width and height follow "IHDR" at offset 12; its CRC covers bytes 12..29.
        bomb[16..20].copy_from_slice(&60_000u32.to_be_bytes());
        bomb[20..24].copy_from_slice(&60_000u32.to_be_bytes());
        let crc = crc32(&bomb[12..29]);
        bomb[29..33].copy_from_slice(&crc.to_be_bytes());
        let err = decode_image(&bomb, &Limits::default()).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ImageTooLarge, "{err}");
        assert!(err.to_string().contains("60000x60000"));
    }

    /// The PNG chunk CRC (CRC-32, reflected, polynomial 0xEDB88320), so the forged header is
    /// otherwise valid and only the size limit can refuse it.
    fn crc32(data: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &byte in data {
            crc ^= u32::from(byte);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
}
