//! A frame's way into the model: bytes -> RGB (with the limit checks) ->
//! resize with the aspect kept, normalise, pad. Timed on the bundle's own
//! fixture frame, on a camera-sized JPEG made from it, on one at the
//! model's input size, on the same as raw RGB8 and NV12 pixels, and on the
//! fixture floorplan at the floorplan input size.

use std::io::Cursor;
use std::path::Path;

use criterion::{criterion_group, criterion_main, BatchSize, BenchmarkId, Criterion, Throughput};
use floorloc::engine::decode::{decode, FrameImage, ImageLimits, RawFormat};
use floorloc::engine::manifest::Manifest;
use floorloc::engine::preprocess::preprocess;
use image::imageops::FilterType;
use image::ImageFormat;

const BUNDLE: &str = "models/sloft-tiny";

fn limits() -> ImageLimits {
    ImageLimits { max_bytes: 32 << 20, max_side: 16384, max_pixels: 100_000_000 }
}

/// The fixture frame upscaled to 1280x960 and re-encoded: what a phone or
/// robot camera sends.
fn camera_jpeg(frame: &[u8]) -> Vec<u8> {
    resized_jpeg(frame, 1280, 960)
}

fn resized_jpeg(frame: &[u8], width: u32, height: u32) -> Vec<u8> {
    let rgb = decode(frame, &limits()).expect("fixture frame decodes").rgb;
    let resized = image::imageops::resize(&rgb, width, height, FilterType::Triangle);
    let mut out = Cursor::new(Vec::new());
    resized.write_to(&mut out, ImageFormat::Jpeg).expect("jpeg encodes");
    out.into_inner()
}

fn bench(c: &mut Criterion) {
    let dir = Path::new(BUNDLE);
    let spec = Manifest::load(dir).and_then(|m| m.spec(dir)).expect("bundle manifest");
    let fixtures = dir.join("fixtures");
    let frame = std::fs::read(fixtures.join("frame_0.jpg")).expect("fixture frame");
    let plan = std::fs::read(fixtures.join("floorplan.png")).expect("fixture floorplan");
    let inputs = [
        ("fixture_frame", frame.clone(), spec.image_size),
        ("camera_1280x960", camera_jpeg(&frame), spec.image_size),
        // what a client that scales its frames to the model's input sends
        ("model_size_128x96", resized_jpeg(&frame, 128, 96), spec.image_size),
        ("floorplan_png", plan, spec.floorplan_size),
    ];
    let mut g = c.benchmark_group("preprocess");
    for (name, bytes, size) in &inputs {
        g.throughput(Throughput::Bytes(bytes.len() as u64));
        g.bench_with_input(BenchmarkId::new("decode", name), bytes, |b, bytes| {
            b.iter(|| decode(bytes, &limits()).expect("decodes"))
        });
        let rgb = decode(bytes, &limits()).expect("decodes").rgb;
        g.bench_with_input(BenchmarkId::new("resize_pad_normalise", name), &rgb, |b, rgb| {
            b.iter(|| preprocess(rgb, *size, &spec.normalize))
        });
        g.bench_with_input(BenchmarkId::new("decode_and_preprocess", name), bytes, |b, bytes| {
            b.iter(|| preprocess(&decode(bytes, &limits()).expect("decodes").rgb, *size, &spec.normalize))
        });
    }
    // raw frames at the model's size: the checks (and for NV12 the colour
    // conversion), then the copy that normalises
    let small = decode(&resized_jpeg(&frame, 128, 96), &limits()).expect("decodes").rgb;
    let (w, h) = small.dimensions();
    let luma: Vec<u8> = small.pixels().map(|p| p[1]).collect();
    let nv12 = [luma, vec![128u8; (w as usize).div_ceil(2) * (h as usize).div_ceil(2) * 2]].concat();
    let raws = [
        ("raw_rgb8_128x96", FrameImage::Raw { format: RawFormat::Rgb8, width: w, height: h, data: small.into_raw() }),
        ("raw_nv12_128x96", FrameImage::Raw { format: RawFormat::Nv12, width: w, height: h, data: nv12 }),
    ];
    for (name, raw) in &raws {
        g.bench_with_input(BenchmarkId::new("raw_and_preprocess", name), raw, |b, raw| {
            b.iter_batched(
                || raw.clone(),
                |raw| preprocess(&raw.into_rgb(&limits()).expect("valid"), spec.image_size, &spec.normalize),
                BatchSize::SmallInput,
            )
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
