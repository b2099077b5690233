//! Milliseconds per frame for derain, steer and the pipeline, on the shipped models.
//!
//! `cargo bench -p derain-core --bench inference` reads `models/derain.onnx` and
//! `models/pilotnet.onnx` unless `DERAIN_BENCH_DERAIN` / `DERAIN_BENCH_STEERING` name other files
//! (scripts/bench_core.py exports width-32 stand-ins and runs onnxruntime on the same files, one
//! thread, in the same run). Everything runs on the calling thread: tract has no thread pool here.

use std::path::PathBuf;

use criterion::{criterion_group, criterion_main, Criterion};
use derain_core::image::{DynamicImage, Rgb, RgbImage};
use derain_core::{Derainer, Limits, LoadOptions, Pipeline, Steerer};

fn model_path(var: &str, default: &str) -> Option<PathBuf> {
    let path = std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(default)
    });
    if path.exists() {
        Some(path)
    } else {
        eprintln!("skipping: {} not found (set {var})", path.display());
        None
    }
}

fn camera_frame() -> DynamicImage {
    DynamicImage::ImageRgb8(RgbImage::from_fn(640, 480, |x, y| {
        Rgb([(x % 256) as u8, (y % 256) as u8, ((x * y) % 251) as u8])
    }))
}

fn benches(c: &mut Criterion) {
    let derainer = model_path("DERAIN_BENCH_DERAIN", "models/derain.onnx")
        .map(|p| Derainer::load(p, Limits::default()).expect("deraining model loads"));
    let steerer = model_path("DERAIN_BENCH_STEERING", "models/pilotnet.onnx")
        .map(|p| Steerer::load(p, Limits::default()).expect("steering model loads"));
    let frame = camera_frame();

    if let Some(derainer) = &derainer {
        let input = vec![0.5f32; derainer.contract().input_len()];
        c.bench_function("derain/network", |b| {
            b.iter(|| derainer.run_tensor(&input).unwrap())
        });
        c.bench_function("derain/frame_640x480", |b| {
            b.iter(|| derainer.derain(&frame).unwrap())
        });
        // tract's own lowering, the baseline the default plan's choices are measured against.
        let path = derainer.info().path.clone();
        let plain = Derainer::load_with(path, Limits::default(), &LoadOptions::tract_defaults())
            .expect("loads with tract's defaults");
        c.bench_function("derain/network_tract_defaults", |b| {
            b.iter(|| plain.run_tensor(&input).unwrap())
        });
    }
    if let Some(steerer) = &steerer {
        let input = vec![128.0f32; steerer.contract().input_len()];
        c.bench_function("steer/network", |b| {
            b.iter(|| steerer.run_tensor(&input).unwrap())
        });
        c.bench_function("steer/frame_640x480", |b| {
            b.iter(|| steerer.steer(&frame).unwrap())
        });
    }
    if let (Some(derainer), Some(steerer)) = (derainer, steerer) {
        let pipeline = Pipeline::new(derainer, steerer).expect("the models fit together");
        c.bench_function("pipeline/frame_640x480", |b| {
            b.iter(|| pipeline.run(&frame).unwrap())
        });
    }
}

criterion_group! {
    name = inference;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(6));
    targets = benches
}
criterion_main!(inference);
