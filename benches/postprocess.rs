//! Heatmap -> pose and confidence: softmax over the valid cells, peak, 68 %
//! radius, distinct peaks (ambiguity, top-k) and the optional picture, on a
//! heatmap of the bundle's size with two competing bumps (the ambiguous
//! case), the same with noise on every cell, and a diffuse one (a weak
//! model's answer).

use std::path::Path;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use floorloc::engine::manifest::Manifest;
use floorloc::engine::postprocess::{postprocess, Options, PostParams};
use floorloc::engine::preprocess::Geometry;
use floorloc::engine::FusionOutput;

const BUNDLE: &str = "models/sloft-tiny";

fn two_bumps(size: usize) -> Vec<f32> {
    let bump =
        |x: f32, y: f32, cx: f32, cy: f32, s: f32| (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * s * s)).exp();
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
    let head =
        |heatmap| FusionOutput { heatmap, heatmap_size: spec.heatmap_size, orientation: [0.6, 0.8], kappa_raw: 0.5 };
    let peaked = head(two_bumps(spec.heatmap_size));
    // A weak model's answer: mass spread over the whole plan.
    let diffuse = head((0..spec.heatmap_size.pow(2)).map(|i| ((i * 7919 % 1000) as f32) * 1e-3).collect());
    // The two bumps with noise of half a logit on every cell, as a trained
    // model's heatmaps have (no plateau of equal cells: about one cell in
    // nine is a local maximum).
    let noisy = head(
        two_bumps(spec.heatmap_size)
            .iter()
            .enumerate()
            .map(|(i, l)| l + ((i * 7919 + 13) % 1009) as f32 / 1009.0 * 0.5)
            .collect(),
    );
    let params = PostParams { suppression_radius_m: 2.0, ambiguity_ratio: 0.5 };
    let mut g = c.benchmark_group("postprocess");
    // A 1600x1200 plan at 20 px/m (the 2 m suppression radius is ~5 cells),
    // and the demo plan, 474x512 at 48.5 px/m (~36 cells): the peak
    // suppression costs grow with the radius in cells squared.
    for (plan, w, h, ppm) in [("plan_1600x1200_20ppm", 1600, 1200, 20.0), ("demo_474x512_48ppm", 474, 512, 48.48)] {
        let geometry = Geometry::new(w, h, spec.floorplan_size);
        for (name, out, options) in [
            ("pose_only", &peaked, Options { top_k: 0, heatmap_size: 0 }),
            ("top_5", &peaked, Options { top_k: 5, heatmap_size: 0 }),
            ("top_5_heatmap_64", &peaked, Options { top_k: 5, heatmap_size: 64 }),
            ("diffuse_pose_only", &diffuse, Options { top_k: 0, heatmap_size: 0 }),
            ("noisy_pose_only", &noisy, Options { top_k: 0, heatmap_size: 0 }),
            ("noisy_top_5", &noisy, Options { top_k: 5, heatmap_size: 0 }),
        ] {
            g.bench_with_input(BenchmarkId::new(plan, name), &options, |b, o| {
                b.iter(|| postprocess(out, &spec, &geometry, ppm, &params, o))
            });
        }
    }
    // The bundle's own answers: the fixture frames' heatmaps on the demo
    // plan (one of the seven per iteration, in turn).
    let bytes = std::fs::read(dir.join("fixtures/heatmap.f32")).expect("fixture heatmaps");
    let cells = spec.heatmap_size.pow(2);
    let real: Vec<FusionOutput> = bytes
        .chunks_exact(4 * cells)
        .map(|h| head(h.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()))
        .collect();
    let geometry = Geometry::new(474, 512, spec.floorplan_size);
    for (name, options) in
        [("pose_only", Options { top_k: 0, heatmap_size: 0 }), ("top_5", Options { top_k: 5, heatmap_size: 0 })]
    {
        g.bench_with_input(BenchmarkId::new("fixture_heatmaps", name), &options, |b, o| {
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % real.len();
                postprocess(&real[i], &spec, &geometry, 48.48, &params, o)
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
