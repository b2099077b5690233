//! Milliseconds from a camera's encoded frame to the network's input: JPEG decode of a 1280x720
//! frame (libjpeg-turbo, and the `image` crate's decoder beside it), then the contract's centre
//! crop + resize to 256 (the SIMD path and the reference it is tested against), and the steering
//! model's road crop + YUV. `*_centre` rows decode only around the contract's centre square
//! (`decode_frame`, what the service does); the others decode the whole frame (`decode_image`).
//!
//! `cargo bench -p derain-core --bench frame_path`. The first frame is synthetic but camera-like
//! (gradients, edges and noise, JPEG quality 90): its noise makes it about three times the size of a
//! real dashcam JPEG, so its decode is the worst case. A real camera frame is timed beside it when one
//! is at hand: `DERAIN_BENCH_JPEG=FILE`, or else the first frame of the shared 1280x720 Udacity clip
//! (`../shared/real/`) when this checkout sits beside it.

use criterion::{criterion_group, criterion_main, Criterion};
use derain_core::image::codecs::jpeg::JpegEncoder;
use derain_core::image::{Rgb, RgbImage};
use derain_core::resize::{reference_resize, CropBox};
use derain_core::{decode_frame, decode_image, Contract, Limits};

fn camera_jpeg(width: u32, height: u32) -> Vec<u8> {
    let mut state = 12345u32;
    let image = RgbImage::from_fn(width, height, |x, y| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        let noise = (state % 16) as u8;
        let sky = y < height / 2;
        let edge = if (x / 41 + y / 29) % 2 == 0 { 40 } else { 0 };
        Rgb([
            (if sky { 120 } else { 70 } + (x % 97) as u8 / 3).saturating_add(noise),
            (if sky { 150 } else { 75 } + (y % 89) as u8 / 3).saturating_add(edge),
            (if sky { 200 } else { 80 } + noise),
        ])
    });
    let mut bytes = Vec::new();
    JpegEncoder::new_with_quality(&mut bytes, 90)
        .encode_image(&image)
        .expect("encodes");
    bytes
}

/// A real camera JPEG to time beside the synthetic one, if one is at hand (see the module doc).
fn real_camera_jpeg() -> Option<(String, Vec<u8>)> {
    let path = std::env::var("DERAIN_BENCH_JPEG").unwrap_or_else(|_| {
        concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../../shared/real/udacity_highway_1280x720/1.jpg"
        )
        .to_string()
    });
    std::fs::read(&path).ok().map(|bytes| (path, bytes))
}

/// The `image` crate's pure-Rust decoder: what `decode_image` used before libjpeg-turbo (and
/// still uses without the `libjpeg-turbo` feature), timed beside it.
fn image_crate_decode(jpeg: &[u8]) -> derain_core::image::DynamicImage {
    derain_core::image::load_from_memory_with_format(jpeg, derain_core::image::ImageFormat::Jpeg)
        .expect("decodes")
}

/// The decode row and the decode + prepare row of one JPEG, each for the whole frame
/// (`decode_image`) and, with `_centre` appended, for the centre square alone (`decode_frame`).
fn decode_rows(
    c: &mut Criterion,
    derain: &Contract,
    jpeg: &[u8],
    decode_row: &str,
    prepare_row: &str,
) {
    let limits = Limits::default();
    type Decode = fn(&[u8], &Limits) -> derain_core::Result<derain_core::image::DynamicImage>;
    for (suffix, decode) in [
        ("", decode_image as Decode),
        ("_centre", decode_frame as Decode),
    ] {
        c.bench_function(&format!("{decode_row}{suffix}"), |b| {
            b.iter(|| decode(jpeg, &limits).unwrap())
        });
        c.bench_function(&format!("{prepare_row}{suffix}"), |b| {
            b.iter(|| {
                derain
                    .prepare_frame(&decode(jpeg, &limits).unwrap())
                    .unwrap()
            })
        });
    }
}

fn benches(c: &mut Criterion) {
    let jpeg = camera_jpeg(1280, 720);
    let limits = Limits::default();
    let derain = Contract::default_derain();
    let steering = Contract::default_steering();
    let decoded = decode_image(&jpeg, &limits).expect("decodes");
    let rgb = decoded.to_rgb8();
    let square = CropBox::centre_square(1280, 720);

    decode_rows(
        c,
        &derain,
        &jpeg,
        "frame/decode_jpeg_1280x720",
        "frame/decode_and_prepare_1280x720",
    );
    c.bench_function("frame/decode_jpeg_1280x720_image_crate", |b| {
        b.iter(|| image_crate_decode(&jpeg))
    });
    c.bench_function("frame/prepare_1280x720", |b| {
        b.iter(|| derain.prepare_frame(&decoded).unwrap())
    });
    c.bench_function("frame/prepare_1280x720_reference", |b| {
        b.iter(|| {
            reference_resize(
                &rgb,
                square,
                256,
                256,
                derain_core::contract::ResizeFilter::Triangle,
            )
        })
    });
    match real_camera_jpeg() {
        Some((path, real)) => {
            let frame = decode_image(&real, &limits).expect("the real camera frame decodes");
            eprintln!(
                "real camera frame: {path} ({}x{}, {} bytes)",
                frame.width(),
                frame.height(),
                real.len()
            );
            decode_rows(
                c,
                &derain,
                &real,
                "frame/decode_real_jpeg",
                "frame/decode_and_prepare_real_jpeg",
            );
            c.bench_function("frame/decode_real_jpeg_image_crate", |b| {
                b.iter(|| image_crate_decode(&real))
            });
        }
        None => eprintln!("no real camera frame (DERAIN_BENCH_JPEG): its rows are skipped"),
    }
    let prepared = derain.prepare_frame(&decoded).unwrap();
    c.bench_function("frame/steering_input", |b| {
        b.iter(|| steering.steering_input(&prepared).unwrap())
    });
}

criterion_group! {
    name = frame_path;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(4));
    targets = benches
}
criterion_main!(frame_path);
