//! The pipeline derains, then steers on the derained and on the raw frame.

mod common;

use common::fixture;
use derain_core::image::{DynamicImage, Rgb, RgbImage};
use derain_core::{Derainer, Limits, Pipeline, Steerer};

#[test]
fn steers_on_both_the_derained_and_the_raw_frame() {
    let derainer = Derainer::load(fixture("derain_net.onnx"), Limits::default()).unwrap();
    let steerer = Steerer::load(fixture("pilotnet.onnx"), Limits::default()).unwrap();
    let pipeline = Pipeline::new(derainer.clone(), steerer.clone()).unwrap();

    // A 640x360 RGBA frame with a diagonal stripe, so the two branches see different images.
    let frame = DynamicImage::ImageRgb8(RgbImage::from_fn(640, 360, |x, y| {
        if (x + y) % 97 < 30 {
            Rgb([240, 240, 240])
        } else {
            Rgb([40, 90, (x % 256) as u8])
        }
    }));
    let frame = DynamicImage::ImageRgba8(frame.to_rgba8());
    let out = pipeline.run(&frame).unwrap();

    assert_eq!(out.derained.dimensions(), (256, 256));
    assert_eq!(out.derained, derainer.derain(&frame).unwrap());
    assert_eq!(
        out.steering_derained_deg,
        steerer.steer_frame(&out.derained).unwrap()
    );
    assert_eq!(out.steering_raw_deg, steerer.steer(&frame).unwrap());
    assert_ne!(out.steering_raw_deg, out.steering_derained_deg);
    assert!(out.timings.derain > std::time::Duration::ZERO);
    assert_eq!(
        out.timings.total(),
        out.timings.preprocess
            + out.timings.derain
            + out.timings.steer_derained
            + out.timings.steer_raw
    );
}
