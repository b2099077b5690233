//! Property tests: random sizes and random bytes get a result or a typed error, never a panic.

mod common;

use std::sync::OnceLock;

use common::fixture;
use derain_core::image::{DynamicImage, GrayImage, ImageFormat, RgbImage, RgbaImage};
use derain_core::{decode_image, Contract, Derainer, ErrorKind, Limits};
use proptest::prelude::*;

fn derainer() -> &'static Derainer {
    static DERAINER: OnceLock<Derainer> = OnceLock::new();
    DERAINER.get_or_init(|| {
        let limits = Limits {
            max_pixels: 400 * 400,
            ..Limits::default()
        };
        Derainer::load(fixture("derain_net.onnx"), limits).unwrap()
    })
}

fn image_of(width: u32, height: u32, colour: u8, seed: u8) -> DynamicImage {
    let value = |x: u32, y: u32| {
        (x.wrapping_mul(31) ^ y.wrapping_mul(17)).wrapping_add(u32::from(seed)) as u8
    };
    match colour % 3 {
        0 => DynamicImage::ImageLuma8(GrayImage::from_fn(width, height, |x, y| {
            [value(x, y)].into()
        })),
        1 => DynamicImage::ImageRgb8(RgbImage::from_fn(width, height, |x, y| {
            [value(x, y), 0, value(y, x)].into()
        })),
        _ => DynamicImage::ImageRgba8(RgbaImage::from_fn(width, height, |x, y| {
            [value(x, y), 1, 2, value(y, x)].into()
        })),
    }
}

fn png_of(image: &DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut out), ImageFormat::Png)
        .unwrap();
    out
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_the_decoder(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let _ = decode_image(&bytes, &Limits::default());
    }

    /// Damaged real images reach deeper into the decoders than noise does.
    #[test]
    fn damaged_images_never_panic_the_decoder(
        jpeg in any::<bool>(),
        cut in 0usize..4096,
        flips in proptest::collection::vec((0usize..4096, any::<u8>()), 0..8),
    ) {
        let image = image_of(40, 30, 1, 7);
        let mut bytes = Vec::new();
        let format = if jpeg { ImageFormat::Jpeg } else { ImageFormat::Png };
        image.write_to(&mut std::io::Cursor::new(&mut bytes), format).unwrap();
        for (at, value) in flips {
            let at = at % bytes.len();
            bytes[at] ^= value;
        }
        bytes.truncate(bytes.len().saturating_sub(cut % (bytes.len() + 1)));
        if let Err(err) = decode_image(&bytes, &Limits::default()) {
            prop_assert!(matches!(
                err.kind(),
                ErrorKind::CorruptImage | ErrorKind::UnsupportedFormat | ErrorKind::ImageTooLarge
            ), "{err}");
        }
    }

    #[test]
    fn random_sizes_are_prepared_or_refused(width in 1u32..700, height in 1u32..700, colour in 0u8..3) {
        let contract = Contract::default_derain();
        let limits = Limits { max_pixels: 500 * 500, ..Limits::default() };
        let result = contract.prepare_frame_with_limits(&image_of(width, height, colour, 0), &limits);
        let pixels = u64::from(width) * u64::from(height);
        match result {
            Ok(frame) => {
                prop_assert_eq!(frame.dimensions(), (256, 256));
                prop_assert!(width.min(height) >= 256 && pixels <= limits.max_pixels);
            }
            Err(err) if pixels > limits.max_pixels => prop_assert_eq!(err.kind(), ErrorKind::ImageTooLarge),
            Err(err) => prop_assert_eq!(err.kind(), ErrorKind::ImageTooSmall),
        }
    }
}

proptest! {
    // Each case runs the network once; a few cases keep the suite fast.
    #![proptest_config(ProptestConfig { cases: 6, ..ProptestConfig::default() })]

    #[test]
    fn random_frames_are_derained_or_refused(width in 200u32..450, height in 200u32..450, colour in 0u8..3, seed in any::<u8>()) {
        let image = image_of(width, height, colour, seed);
        let decoded = decode_image(&png_of(&image), derainer().limits()).and_then(|img| derainer().derain(&img));
        match decoded {
            Ok(frame) => prop_assert_eq!(frame.dimensions(), (256, 256)),
            Err(err) => prop_assert!(matches!(err.kind(), ErrorKind::ImageTooSmall | ErrorKind::ImageTooLarge), "{err}"),
        }
    }
}
