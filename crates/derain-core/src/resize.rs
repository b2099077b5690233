//! The contract's resampling: a box of an RGB frame, resized with the contract's filter.
//!
//! Every frame a camera sends goes through this once (the 256x256 square) and every steering
//! input once more (the road crop to 200x66), so it is on the service's critical path and in the
//! trainer's data path alike (Python calls the same code through the bindings). It runs on
//! `fast_image_resize`, whose convolution kernels are SIMD (AVX2 / SSE4.1 / NEON, picked at run
//! time).
//!
//! The contract's filters were first defined by the `image` crate's `imageops::resize`; it stays
//! here as [`reference_resize`], and the tests hold the fast path within
//! [`REFERENCE_TOLERANCE`] of it (fixed-point weights and an 8-bit intermediate row give at most
//! a level or two where the reference accumulates in `f32`).

use std::cell::RefCell;

use fast_image_resize as fr;
use image::{imageops, RgbImage};

use crate::contract::ResizeFilter;
use crate::error::{Error, Result};

/// Largest per-channel difference from [`reference_resize`] the fast path may make, in 8-bit
/// levels; the mean absolute difference stays far below one level (see the tests).
pub const REFERENCE_TOLERANCE: u8 = 2;

/// A rectangle of the source frame, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CropBox {
    pub left: u32,
    pub top: u32,
    pub width: u32,
    pub height: u32,
}

impl CropBox {
    /// The whole of an image.
    pub fn whole(image: &RgbImage) -> CropBox {
        CropBox {
            left: 0,
            top: 0,
            width: image.width(),
            height: image.height(),
        }
    }

    /// The contract's crop of a `width` x `height` frame: the centred square of its short side
    /// (odd leftovers go to the right and bottom).
    pub fn centre_square(width: u32, height: u32) -> CropBox {
        let side = width.min(height);
        CropBox {
            left: (width - side) / 2,
            top: (height - side) / 2,
            width: side,
            height: side,
        }
    }

    fn check(&self, image: &RgbImage) -> Result<()> {
        let fits = self.width > 0
            && self.height > 0
            && u64::from(self.left) + u64::from(self.width) <= u64::from(image.width())
            && u64::from(self.top) + u64::from(self.height) <= u64::from(image.height());
        if fits {
            Ok(())
        } else {
            Err(Error::invalid_input(format!(
                "crop box {self:?} does not fit a {}x{} image",
                image.width(),
                image.height()
            )))
        }
    }
}

thread_local! {
    // A resizer keeps its scratch rows between calls: one per thread, as frames arrive per worker.
    static RESIZER: RefCell<fr::Resizer> = RefCell::new(fr::Resizer::new());
}

/// `crop` of `image` resized to `width` x `height` with `filter`: the contract's resampling.
pub fn resize(
    image: &RgbImage,
    crop: CropBox,
    width: u32,
    height: u32,
    filter: ResizeFilter,
) -> Result<RgbImage> {
    crop.check(image)?;
    if width == 0 || height == 0 {
        return Err(Error::invalid_input(format!(
            "cannot resize to an empty {width}x{height} image"
        )));
    }
    if (crop.width, crop.height) == (width, height) {
        return Ok(imageops::crop_imm(image, crop.left, crop.top, width, height).to_image());
    }
    let algorithm = match filter {
        ResizeFilter::Triangle => fr::ResizeAlg::Convolution(fr::FilterType::Bilinear),
        ResizeFilter::CatmullRom => fr::ResizeAlg::Convolution(fr::FilterType::CatmullRom),
        ResizeFilter::Lanczos3 => fr::ResizeAlg::Convolution(fr::FilterType::Lanczos3),
        // Nearest picks pixels by its own rounding rule; the reference's is the contract's.
        ResizeFilter::Nearest => return Ok(reference_resize(image, crop, width, height, filter)),
    };
    // The crop is a view over the frame's rows, not a copy (a 720x720 square of a 1280x720 frame
    // is 1.5 MB). A view, not the resizer's own crop option: that one lets the filter read the
    // pixels just outside the box, where the contract (crop, then resize) clamps at its edge.
    let source = fr::images::CroppedImage::new(image, crop.left, crop.top, crop.width, crop.height)
        .map_err(|e| Error::invalid_input(format!("crop failed: {e}")))?;
    let options = fr::ResizeOptions::new().resize_alg(algorithm);
    let mut out = RgbImage::new(width, height);
    RESIZER
        .with(|resizer| resizer.borrow_mut().resize(&source, &mut out, &options))
        .map_err(|e| Error::invalid_input(format!("resize failed: {e}")))?;
    Ok(out)
}

/// The contract's resampling as first defined: crop, then the `image` crate's separable filter
/// in `f32`. Slower; kept as the reference the fast path is tested against.
pub fn reference_resize(
    image: &RgbImage,
    crop: CropBox,
    width: u32,
    height: u32,
    filter: ResizeFilter,
) -> RgbImage {
    let square = imageops::crop_imm(image, crop.left, crop.top, crop.width, crop.height).to_image();
    if (crop.width, crop.height) == (width, height) {
        return square;
    }
    imageops::resize(&square, width, height, filter.filter_type())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use image::Rgb;
    use proptest::prelude::*;

    /// A frame with smooth gradients, hard edges and noise, like a road scene's mix.
    fn scene(width: u32, height: u32, seed: u32) -> RgbImage {
        let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        RgbImage::from_fn(width, height, |x, y| {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            let noise = (state % 24) as u8;
            let edge = if (x / 37 + y / 23) % 2 == 0 { 60 } else { 0 };
            Rgb([
                ((x * 255 / width.max(1)) as u8 / 2).saturating_add(noise),
                ((y * 255 / height.max(1)) as u8 / 2).saturating_add(edge),
                (((x + y) % 256) as u8 / 3).saturating_add(noise / 2),
            ])
        })
    }

    /// Largest and mean per-channel difference of two images of one size, in 8-bit levels.
    pub(crate) fn differences(a: &RgbImage, b: &RgbImage) -> (u8, f64) {
        assert_eq!(a.dimensions(), b.dimensions());
        let mut max = 0u8;
        let mut sum = 0u64;
        for (p, q) in a.as_raw().iter().zip(b.as_raw()) {
            let d = p.abs_diff(*q);
            max = max.max(d);
            sum += u64::from(d);
        }
        (max, sum as f64 / a.as_raw().len() as f64)
    }

    /// The fast path against the reference on one crop: largest and mean channel difference.
    fn against_reference(
        frame: &RgbImage,
        crop: CropBox,
        width: u32,
        height: u32,
        filter: ResizeFilter,
    ) -> (u8, f64) {
        let fast = resize(frame, crop, width, height, filter).unwrap();
        differences(&fast, &reference_resize(frame, crop, width, height, filter))
    }

    #[test]
    fn camera_frame_to_the_contract_square_matches_the_reference() {
        // a 1280x720 camera frame's centre square to 256, and the road crop to PilotNet's 200x66
        let frame = scene(1280, 720, 7);
        let square = CropBox {
            left: 280,
            top: 0,
            width: 720,
            height: 720,
        };
        for filter in [
            ResizeFilter::Triangle,
            ResizeFilter::CatmullRom,
            ResizeFilter::Lanczos3,
        ] {
            let (max, mean) = against_reference(&frame, square, 256, 256, filter);
            assert!(
                max <= REFERENCE_TOLERANCE && mean < 0.25,
                "{filter:?}: max {max}, mean {mean}"
            );
        }
        let prepared = scene(256, 256, 3);
        let road = CropBox {
            left: 0,
            top: 100,
            width: 256,
            height: 128,
        };
        let (max, mean) = against_reference(&prepared, road, 200, 66, ResizeFilter::Triangle);
        assert!(
            max <= REFERENCE_TOLERANCE && mean < 0.25,
            "road crop: max {max}, mean {mean}"
        );
    }

    #[test]
    fn flat_colours_stay_flat_and_same_size_is_a_plain_crop() {
        let flat = RgbImage::from_pixel(640, 480, Rgb([12, 200, 99]));
        let out = resize(
            &flat,
            CropBox::whole(&flat),
            256,
            256,
            ResizeFilter::Triangle,
        )
        .unwrap();
        assert!(out.pixels().all(|p| *p == Rgb([12, 200, 99])));
        let frame = scene(300, 300, 1);
        let crop = CropBox {
            left: 10,
            top: 20,
            width: 256,
            height: 256,
        };
        let same = resize(&frame, crop, 256, 256, ResizeFilter::Triangle).unwrap();
        assert_eq!(
            same,
            reference_resize(&frame, crop, 256, 256, ResizeFilter::Triangle)
        );
        assert_eq!(same.get_pixel(0, 0), frame.get_pixel(10, 20));
    }

    /// The crop clamps at its own edge: nothing outside the box leaks into the result, however
    /// different it is (a flat square inside a white frame comes out flat).
    #[test]
    fn nothing_outside_the_crop_box_reaches_the_result() {
        let crop = CropBox {
            left: 280,
            top: 3,
            width: 714,
            height: 714,
        };
        let frame = RgbImage::from_fn(1280, 720, |x, y| {
            let inside = (crop.left..crop.left + crop.width).contains(&x)
                && (crop.top..crop.top + crop.height).contains(&y);
            if inside {
                Rgb([90, 128, 30])
            } else {
                Rgb([255, 255, 255])
            }
        });
        let out = resize(&frame, crop, 256, 256, ResizeFilter::Triangle).unwrap();
        assert!(out.pixels().all(|p| *p == Rgb([90, 128, 30])));
    }

    #[test]
    fn refuses_a_crop_box_outside_the_image_and_an_empty_target() {
        let frame = scene(64, 64, 2);
        let outside = CropBox {
            left: 40,
            top: 0,
            width: 30,
            height: 30,
        };
        let err = resize(&frame, outside, 16, 16, ResizeFilter::Triangle).unwrap_err();
        assert!(
            err.to_string().contains("does not fit a 64x64 image"),
            "{err}"
        );
        assert!(resize(
            &frame,
            CropBox::whole(&frame),
            0,
            16,
            ResizeFilter::Triangle
        )
        .is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn any_downscale_stays_within_the_reference_tolerance(
            width in 64u32..600, height in 64u32..600, side in 8u32..64, seed in 0u32..1000
        ) {
            let frame = scene(width, height, seed);
            let short = width.min(height);
            let crop = CropBox { left: (width - short) / 2, top: (height - short) / 2, width: short, height: short };
            let (max, mean) = against_reference(&frame, crop, side, side, ResizeFilter::Triangle);
            prop_assert!(max <= REFERENCE_TOLERANCE && mean < 0.3, "max {} mean {}", max, mean);
        }
    }
}
