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
//!
//! For the service's frame path ([`crate::decode_frame`]) only the part of the frame the
//! contract's centre square keeps is decoded: libjpeg-turbo still reads every entropy-coded block
//! but skips the inverse DCT, upsampling and colour conversion of the columns (or rows) outside
//! it, 44% of a 16:9 frame. Its cropping region must start on an iMCU column, so the region is
//! widened to the grid and by one iMCU more, beyond the reach of the chroma upsampling filter,
//! so the square's pixels are exactly those of a whole decode (a test holds them equal).
//!
//! The TurboJPEG 3 API is called directly (`turbojpeg::raw`, the crate's own bindings), since
//! the crate's safe wrapper has no cropping region; [`Handle`] keeps the unsafe calls in one place.

use std::cell::RefCell;
use std::ffi::{c_int, CStr};

use image::{DynamicImage, GrayImage, RgbImage};
use turbojpeg::raw;

use crate::error::{Error, Result};
use crate::image_io::{Limits, Wanted};
use crate::resize::CropBox;

/// Most scans a progressive JPEG may have. A camera's progressive file has about ten; a file
/// with thousands of tiny scans is a known way to make a decoder spend seconds on a few
/// kilobytes, so libjpeg-turbo stops at this many.
const MAX_SCANS: c_int = 256;

/// The iMCU width in pixels per chroma subsampling (TurboJPEG's `tjMCUWidth`, indexed by
/// `TJSAMP`: 4:4:4, 4:2:2, 4:2:0, grey, 4:4:0, 4:1:1, 4:4:1).
const IMCU_WIDTH: [u32; 7] = [8, 16, 16, 8, 8, 32, 8];

thread_local! {
    // One decompressor per thread: frames arrive per worker, and a handle is reusable.
    static HANDLE: RefCell<Option<Handle>> = const { RefCell::new(None) };
}

/// Decodes `bytes` (already known to be a JPEG) with libjpeg-turbo; `Ok(None)` when the file is
/// a kind it leaves to the `image` crate (see the module doc).
pub(crate) fn decode_jpeg(
    bytes: &[u8],
    limits: &Limits,
    wanted: Wanted,
) -> Result<Option<DynamicImage>> {
    HANDLE.with(|cell| {
        let mut slot = cell.borrow_mut();
        let handle = match slot.as_mut() {
            Some(handle) => handle,
            None => slot.insert(Handle::new()?),
        };
        let decoded = decode_with(handle, bytes, limits, wanted);
        if decoded.is_err() {
            // A decoder that failed part-way may keep state that points into freed memory.
            *slot = None;
        }
        decoded
    })
}

fn decode_with(
    handle: &mut Handle,
    bytes: &[u8],
    limits: &Limits,
    wanted: Wanted,
) -> Result<Option<DynamicImage>> {
    handle.read_header(bytes)?;
    let width = dimension(handle.get(raw::TJPARAM_TJPARAM_JPEGWIDTH))?;
    let height = dimension(handle.get(raw::TJPARAM_TJPARAM_JPEGHEIGHT))?;
    limits.check_header(width, height)?;
    // 12- and 16-bit samples (and lossless files, which may have them): the `image` crate's turn.
    if handle.get(raw::TJPARAM_TJPARAM_PRECISION) != 8 {
        return Ok(None);
    }
    let colorspace = handle.get(raw::TJPARAM_TJPARAM_COLORSPACE);
    let (format, channels) = match colorspace as raw::TJCS {
        raw::TJCS_TJCS_GRAY => (raw::TJPF_TJPF_GRAY, 1usize),
        raw::TJCS_TJCS_RGB | raw::TJCS_TJCS_YCbCr => (raw::TJPF_TJPF_RGB, 3usize),
        // CMYK and YCCK: libjpeg-turbo decodes them only to CMYK.
        _ => return Ok(None),
    };
    let whole = CropBox {
        left: 0,
        top: 0,
        width,
        height,
    };
    // A lossless JPEG has no inverse DCT to skip, and libjpeg-turbo crops only lossy ones; an
    // unknown subsampling has no iMCU grid to align to.
    let lossless = handle.get(raw::TJPARAM_TJPARAM_LOSSLESS) != 0;
    let imcu = usize::try_from(handle.get(raw::TJPARAM_TJPARAM_SUBSAMP))
        .ok()
        .and_then(|subsamp| IMCU_WIDTH.get(subsamp).copied());
    let crop = match (wanted, imcu) {
        (Wanted::CentreSquare, Some(imcu)) if !lossless => Some(centre_region(width, height, imcu)),
        _ => None,
    };
    handle.set_cropping_region(crop)?;
    let region = crop.unwrap_or(whole);

    let (w, h) = (width as usize, height as usize);
    let pitch = w * channels;
    let mut pixels = vec![0u8; pitch * h];
    let offset = region.top as usize * pitch + region.left as usize * channels;
    handle.decompress(
        bytes,
        &mut pixels[offset..],
        pitch,
        region,
        channels,
        format,
    )?;
    let image = if channels == 1 {
        GrayImage::from_raw(width, height, pixels).map(DynamicImage::ImageLuma8)
    } else {
        RgbImage::from_raw(width, height, pixels).map(DynamicImage::ImageRgb8)
    };
    // The buffer was sized from the same width and height, so this cannot be short.
    image.map(Some).ok_or_else(|| Error::CorruptImage {
        reason: "the decoded pixels do not fill the image".into(),
    })
}

/// Rows decoded above (and below) the centre square of a portrait frame: more than the chroma
/// upsampling reaches (one chroma row, two pixel rows at 4:2:0), so skipping the rest is exact.
const ROW_MARGIN: u32 = 16;

/// The region to decode for the centre square of a `width` x `height` frame whose iMCU is
/// `imcu` pixels wide: the square's columns widened left to the iMCU grid and by one iMCU more
/// (the chroma upsampling reads a neighbour), its rows by [`ROW_MARGIN`] (rows need no grid),
/// and as far right (down) as left (up), so the region's own centre square is the frame's.
pub(crate) fn centre_region(width: u32, height: u32, imcu: u32) -> CropBox {
    let square = CropBox::centre_square(width, height);
    let left = (square.left - square.left % imcu).saturating_sub(imcu);
    let top = square.top.saturating_sub(ROW_MARGIN);
    CropBox {
        left,
        top,
        width: width - 2 * left,
        height: height - 2 * top,
    }
}

fn dimension(value: c_int) -> Result<u32> {
    u32::try_from(value)
        .ok()
        .filter(|&side| side > 0)
        .ok_or_else(|| Error::CorruptImage {
            reason: format!("JPEG: the header declares a side of {value} pixels"),
        })
}

/// A TurboJPEG decompressor (`tj3Init` .. `tj3Destroy`): every unsafe call of this module.
struct Handle(raw::tjhandle);

impl Handle {
    fn new() -> Result<Handle> {
        // SAFETY: tj3Init has no preconditions; a null handle is refused below.
        let pointer = unsafe { raw::tj3Init(raw::TJINIT_TJINIT_DECOMPRESS as c_int) };
        if pointer.is_null() {
            return Err(Error::CorruptImage {
                reason: "JPEG: libjpeg-turbo could not start a decompressor".into(),
            });
        }
        let handle = Handle(pointer);
        // SAFETY: a live handle; the parameter and value are TurboJPEG's own.
        handle.status(unsafe {
            raw::tj3Set(handle.0, raw::TJPARAM_TJPARAM_SCANLIMIT as c_int, MAX_SCANS)
        })?;
        Ok(handle)
    }

    /// `Ok` for a zero status, else the handle's last error as a corrupt-image error.
    fn status(&self, status: c_int) -> Result<()> {
        if status == 0 {
            return Ok(());
        }
        // SAFETY: a live handle; the message is a NUL-terminated string TurboJPEG owns, copied
        // before the next call.
        let message = unsafe { CStr::from_ptr(raw::tj3GetErrorStr(self.0)) };
        Err(Error::CorruptImage {
            reason: format!("JPEG: {}", message.to_string_lossy()),
        })
    }

    fn get(&self, parameter: raw::TJPARAM) -> c_int {
        // SAFETY: a live handle; reading a parameter has no other precondition.
        unsafe { raw::tj3Get(self.0, parameter as c_int) }
    }

    fn read_header(&mut self, bytes: &[u8]) -> Result<()> {
        // SAFETY: a live handle; the pointer and length describe `bytes`, which outlives the call.
        self.status(unsafe {
            raw::tj3DecompressHeader(self.0, bytes.as_ptr(), bytes.len() as raw::size_t)
        })
    }

    /// The region of the next decode (after [`Handle::read_header`]); `None` decodes it whole.
    fn set_cropping_region(&mut self, crop: Option<CropBox>) -> Result<()> {
        let region = match crop {
            Some(crop) => raw::tjregion {
                x: crop.left as c_int,
                y: crop.top as c_int,
                w: crop.width as c_int,
                h: crop.height as c_int,
            },
            // TurboJPEG's TJUNCROPPED
            None => raw::tjregion {
                x: 0,
                y: 0,
                w: 0,
                h: 0,
            },
        };
        // SAFETY: a live handle whose header has been read; the region is passed by value.
        self.status(unsafe { raw::tj3SetCroppingRegion(self.0, region) })
    }

    /// Decodes the region set last into `out`, row by row `pitch` bytes apart.
    fn decompress(
        &mut self,
        bytes: &[u8],
        out: &mut [u8],
        pitch: usize,
        region: CropBox,
        channels: usize,
        format: raw::TJPF,
    ) -> Result<()> {
        // libjpeg-turbo writes `region.height` rows of `region.width` pixels, `pitch` apart.
        let needed = (region.height as usize - 1) * pitch + region.width as usize * channels;
        if out.len() < needed {
            return Err(Error::CorruptImage {
                reason: "JPEG: the output buffer is smaller than the decoded region".into(),
            });
        }
        let pitch = c_int::try_from(pitch).map_err(|_| Error::CorruptImage {
            reason: "JPEG: the frame's rows are too long".into(),
        })?;
        // SAFETY: a live handle whose header has been read; `out` holds every byte the decoder
        // writes (checked above) and outlives the call; `bytes` is read only.
        self.status(unsafe {
            raw::tj3Decompress8(
                self.0,
                bytes.as_ptr(),
                bytes.len() as raw::size_t,
                out.as_mut_ptr(),
                pitch,
                format,
            )
        })
    }
}

impl Drop for Handle {
    fn drop(&mut self) {
        // SAFETY: the handle came from tj3Init and is destroyed once, here.
        unsafe { raw::tj3Destroy(self.0) }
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

    /// A JPEG made by libjpeg-turbo itself, at a chosen chroma subsampling.
    fn turbo_jpeg(image: &RgbImage, subsamp: turbojpeg::Subsamp) -> Vec<u8> {
        let mut compressor = turbojpeg::Compressor::new().unwrap();
        compressor.set_quality(85).unwrap();
        compressor.set_subsamp(subsamp).unwrap();
        let source = turbojpeg::Image {
            pixels: image.as_raw().as_slice(),
            width: image.width() as usize,
            pitch: image.width() as usize * 3,
            height: image.height() as usize,
            format: turbojpeg::PixelFormat::RGB,
        };
        compressor.compress_to_vec(source).unwrap()
    }

    fn square_of(image: &DynamicImage) -> DynamicImage {
        let square = CropBox::centre_square(image.width(), image.height());
        image.crop_imm(square.left, square.top, square.width, square.height)
    }

    /// The frame path decodes only around the centre square, and that square comes out exactly as
    /// a whole decode's: landscape, portrait, square and odd sizes, every chroma subsampling.
    #[test]
    fn the_centre_square_of_a_partial_decode_is_exactly_the_whole_decodes() {
        use turbojpeg::Subsamp;
        let subsamplings = [
            Subsamp::None,
            Subsamp::Sub2x1,
            Subsamp::Sub2x2,
            Subsamp::Sub1x2,
            Subsamp::Sub4x1,
        ];
        for (width, height) in [(1280, 720), (203, 117), (117, 203), (64, 64), (333, 40)] {
            let source = camera_like(width, height);
            for subsamp in subsamplings {
                let bytes = turbo_jpeg(&source, subsamp);
                let whole = crate::decode_image(&bytes, &Limits::default()).unwrap();
                let partial = crate::decode_frame(&bytes, &Limits::default()).unwrap();
                assert_eq!((partial.width(), partial.height()), (width, height));
                assert!(
                    square_of(&partial) == square_of(&whole),
                    "{width}x{height} {subsamp:?}: the centre square differs"
                );
            }
        }
        let grey = DynamicImage::ImageRgb8(camera_like(300, 100)).to_luma8();
        let mut bytes = Vec::new();
        JpegEncoder::new_with_quality(&mut bytes, 90)
            .encode(grey.as_raw(), 300, 100, image::ExtendedColorType::L8)
            .unwrap();
        let whole = crate::decode_image(&bytes, &Limits::default()).unwrap();
        let partial = crate::decode_frame(&bytes, &Limits::default()).unwrap();
        assert!(square_of(&partial) == square_of(&whole), "grey");
    }

    /// What the service feeds the network is the same either way.
    #[test]
    fn the_contracts_frame_is_the_same_from_a_partial_decode() {
        let contract = crate::Contract::default_derain();
        for (width, height) in [(1280, 720), (540, 960)] {
            let bytes = turbo_jpeg(&camera_like(width, height), turbojpeg::Subsamp::Sub2x2);
            let whole = crate::decode_image(&bytes, &Limits::default()).unwrap();
            let partial = crate::decode_frame(&bytes, &Limits::default()).unwrap();
            assert!(
                contract.prepare_frame(&partial).unwrap()
                    == contract.prepare_frame(&whole).unwrap(),
                "{width}x{height}"
            );
        }
    }

    /// A wide frame really is decoded in part: the far left and right columns stay black.
    #[test]
    fn a_wide_frames_outer_columns_are_skipped() {
        let bytes = turbo_jpeg(&camera_like(1280, 720), turbojpeg::Subsamp::Sub2x2);
        let partial = crate::decode_frame(&bytes, &Limits::default())
            .unwrap()
            .to_rgb8();
        let region = centre_region(1280, 720, 16);
        assert_eq!((region.left, region.width), (256, 768));
        assert!(
            partial.get_pixel(0, 0).0 == [0, 0, 0] && partial.get_pixel(1279, 719).0 == [0, 0, 0]
        );
        assert!(partial.get_pixel(640, 360).0 != [0, 0, 0]);
    }

    /// Over many frame sizes and iMCU widths the region starts on the grid, holds the square with
    /// a margin, fits the frame and keeps the square at its own centre.
    #[test]
    fn the_centre_region_is_on_the_grid_and_centred_on_the_square() {
        for imcu in [8, 16, 32] {
            for width in (1..400).step_by(7) {
                for height in (1..400).step_by(11) {
                    let square = CropBox::centre_square(width, height);
                    let region = centre_region(width, height, imcu);
                    assert_eq!(region.left % imcu, 0);
                    assert!(
                        region.left + region.width <= width && region.top + region.height <= height
                    );
                    assert!(region.left == 0 || square.left - region.left >= imcu);
                    assert!(region.top == 0 || square.top - region.top >= ROW_MARGIN);
                    let inner = CropBox::centre_square(region.width, region.height);
                    assert_eq!(
                        (
                            region.left + inner.left,
                            region.top + inner.top,
                            inner.width
                        ),
                        (square.left, square.top, square.width),
                        "{width}x{height}, iMCU {imcu}"
                    );
                }
            }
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
        let err = decode_jpeg(&bytes, &few_pixels, Wanted::Whole).unwrap_err();
        assert_eq!(err.kind(), ErrorKind::ImageTooLarge);
        for cut in [40, bytes.len() / 2] {
            let err = decode_image(&bytes[..cut], &Limits::default()).unwrap_err();
            assert_eq!(err.kind(), ErrorKind::CorruptImage, "cut at {cut}: {err}");
        }
    }
}
