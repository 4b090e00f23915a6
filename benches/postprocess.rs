//! Heatmap -> pose and confidence: softmax over the valid cells, peak, 68 %
//! radius, distinct peaks (ambiguity, top-k) and the optional picture, on a
//! heatmap of the bundle's size with two competing bumps (the ambiguous
//! case, the one that makes the suppression loop work).

use std::path::Path;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use floorloc::engine::manifest::Manifest;
use floorloc::engine::postprocess::{postprocess, Options, PostParams};
use floorloc::engine::preprocess::Geometry;
use floorloc::engine::FusionOutput;

const BUNDLE: &str = "models/sloft-tiny";

fn two_bumps(size: usize) -> Vec<f32> {
    let bump = |x: f32, y: f32, cx: f32, cy: f32, s: f32| (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * s * s)).exp();
    let n = size as f32;
    (0..size * size)
        .map(|i| {
            let (x, y) = ((i % size) as f32, (i / size) as f32);
            8.0 * bump(x, y, 0.3 * n, 0.4 * n, 0.03 * n) + 7.5 * bump(x, y, 0.7 * n, 0.6 * n, 0.04 * n)
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let dir = Path::new(BUNDLE);
    let spec = Manifest::load(dir).and_then(|m| m.spec(dir)).expect("bundle manifest");
    let out = FusionOutput {
        heatmap: two_bumps(spec.heatmap_size),
        heatmap_size: spec.heatmap_size,
        orientation: [0.6, 0.8],
        kappa_raw: 0.5,
    };
    // A 1600x1200 plan at 20 px/m: padding on the short side is excluded.
    let geometry = Geometry::new(1600, 1200, spec.floorplan_size);
    let params = PostParams { suppression_radius_m: 2.0, ambiguity_ratio: 0.5 };
    let mut g = c.benchmark_group("postprocess");
    for (name, options) in [
        ("pose_only", Options { top_k: 0, heatmap_size: 0 }),
        ("top_5", Options { top_k: 5, heatmap_size: 0 }),
        ("top_5_heatmap_64", Options { top_k: 5, heatmap_size: 64 }),
    ] {
        g.bench_with_input(BenchmarkId::new(format!("heatmap_{}", spec.heatmap_size), name), &options, |b, o| {
            b.iter(|| postprocess(&out, &spec, &geometry, 20.0, &params, o))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
