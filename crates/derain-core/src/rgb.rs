//! Any frame layout the engine accepts, as the 8-bit RGB the contract works in.
//!
//! Grey (IR and mono cameras, grey JPEGs) and RGBA (browser canvases, PNG screenshots) frames
//! become RGB here. The `image` crate's own conversion goes through its colour-space machinery a
//! float per channel with a rounding call each (76 ms for a 2000x2000 grey frame on a Zen 3,
//! against 3.8 ms to prepare the same frame in RGB); for the 8-bit layouts that conversion is a
//! copy (grey replicated, alpha dropped), so those are written as the copy and tested equal to
//! the crate's result for every value. Other layouts (16-bit, float) keep the crate's path.

use std::borrow::Cow;

use image::{DynamicImage, RgbImage};

use crate::resize::CropBox;

/// The whole of `image` as RGB: borrowed when it already is.
pub(crate) fn rgb_frame(image: &DynamicImage) -> Cow<'_, RgbImage> {
    match image {
        DynamicImage::ImageRgb8(rgb) => Cow::Borrowed(rgb),
        other => Cow::Owned(rgb_crop(
            other,
            CropBox {
                left: 0,
                top: 0,
                width: other.width(),
                height: other.height(),
            },
        )),
    }
}

/// `image` as RGB, taking over its buffer when it already is (a decoded RGB JPEG).
pub fn into_rgb(image: DynamicImage) -> RgbImage {
    match image {
        DynamicImage::ImageRgb8(rgb) => rgb,
        other => rgb_frame(&other).into_owned(),
    }
}

/// `crop` of `image` as RGB, converting only the pixels the crop keeps. The crop must lie
/// inside the image (the crate's callers derive it from the image's size). An RGB frame (the
/// callers read one in place) takes the `image` crate's crop, already a plain copy for it.
pub(crate) fn rgb_crop(image: &DynamicImage, crop: CropBox) -> RgbImage {
    let CropBox {
        left,
        top,
        width,
        height,
    } = crop;
    let (left, top, width) = (left as usize, top as usize, width as usize);
    let row_pixels = image.width() as usize;
    let rows = top..top + height as usize;
    let mut out = Vec::with_capacity(width * height as usize * 3);
    match image {
        DynamicImage::ImageLuma8(grey) => {
            for row in rows {
                let start = row * row_pixels + left;
                for &v in &grey.as_raw()[start..start + width] {
                    out.extend_from_slice(&[v, v, v]);
                }
            }
        }
        DynamicImage::ImageLumaA8(grey) => {
            for row in rows {
                let start = (row * row_pixels + left) * 2;
                for pixel in grey.as_raw()[start..start + width * 2].chunks_exact(2) {
                    out.extend_from_slice(&[pixel[0], pixel[0], pixel[0]]);
                }
            }
        }
        DynamicImage::ImageRgba8(rgba) => {
            for row in rows {
                let start = (row * row_pixels + left) * 4;
                for pixel in rgba.as_raw()[start..start + width * 4].chunks_exact(4) {
                    out.extend_from_slice(&pixel[..3]);
                }
            }
        }
        other => {
            return other
                .crop_imm(crop.left, crop.top, crop.width, crop.height)
                .to_rgb8()
        }
    }
    RgbImage::from_raw(crop.width, crop.height, out)
        .expect("the crop's rows fill exactly width x height x 3 values")
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{GrayAlphaImage, GrayImage, ImageBuffer, Luma, LumaA, Rgba, RgbaImage};

    /// Every 8-bit value, each with a different alpha, in a 16x16 (x something) frame.
    fn layouts() -> Vec<DynamicImage> {
        let grey = GrayImage::from_fn(17, 16, |x, y| Luma([((y * 17 + x) % 256) as u8]));
        let grey_alpha = GrayAlphaImage::from_fn(17, 16, |x, y| {
            let v = ((y * 17 + x) % 256) as u8;
            LumaA([v, v.wrapping_mul(7)])
        });
        let rgba = RgbaImage::from_fn(17, 16, |x, y| {
            let v = ((y * 17 + x) % 256) as u8;
            Rgba([v, 255 - v, v.wrapping_mul(3), v.wrapping_mul(11)])
        });
        let rgb16 = ImageBuffer::from_fn(17, 16, |x, y| {
            let v = ((y * 17 + x) * 257) as u16;
            image::Rgb([v, v / 2, u16::MAX - v])
        });
        vec![
            DynamicImage::ImageLuma8(grey),
            DynamicImage::ImageLumaA8(grey_alpha),
            DynamicImage::ImageRgba8(rgba.clone()),
            DynamicImage::ImageRgb8(DynamicImage::ImageRgba8(rgba).to_rgb8()),
            DynamicImage::ImageRgb16(rgb16),
        ]
    }

    #[test]
    fn every_layout_converts_exactly_as_the_image_crate_does() {
        for image in layouts() {
            assert_eq!(*rgb_frame(&image), image.to_rgb8(), "{:?}", image.color());
        }
    }

    #[test]
    fn a_crop_converts_only_its_own_pixels() {
        let crop = CropBox {
            left: 3,
            top: 2,
            width: 9,
            height: 11,
        };
        for image in layouts() {
            let want = image.crop_imm(3, 2, 9, 11).to_rgb8();
            assert_eq!(rgb_crop(&image, crop), want, "{:?}", image.color());
        }
    }

    #[test]
    fn an_rgb_frame_is_borrowed_not_copied() {
        let image = DynamicImage::ImageRgb8(RgbImage::new(4, 4));
        assert!(matches!(rgb_frame(&image), Cow::Borrowed(_)));
        for image in layouts() {
            assert_eq!(into_rgb(image.clone()), image.to_rgb8());
        }
    }
}
