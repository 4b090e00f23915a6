use super::*;
use crate::engine::manifest::Normalize;

fn spec(size: usize) -> ModelSpec {
    ModelSpec {
        id: "t@0".into(),
        dim: 4,
        floorplan_size: size,
        floorplan_tokens: 4,
        floorplan_dim: 4,
        image_size: 8,
        image_tokens: 4,
        heatmap_size: size,
        cell_center: 0.5,
        normalize: Normalize { scale: 255.0, mean: [0.0; 3], std: [1.0; 3], pad_value: 0.0 },
        max_frames: 7,
        sequence_summaries: 0,
        kappa_scale: 64.0,
        kappa_offset: 0.01,
    }
}

const PARAMS: PostParams = PostParams { suppression_radius_m: 1.0, ambiguity_ratio: 0.5 };

fn output(size: usize, logits: Vec<f32>) -> FusionOutput {
    FusionOutput { heatmap: logits, heatmap_size: size, orientation: [1.0, 0.0], kappa_raw: 1.0 }
}

#[test]
fn peak_maps_to_original_pixels_and_padding_is_ignored() {
    // A 16x8 plan into 8x8: scale 0.5, rows 4..8 are padding.
    let spec = spec(8);
    let plan = Geometry::new(16, 8, 8);
    let mut logits = vec![0.0; 64];
    logits[8 + 6] = 30.0;
    logits[6 * 8 + 1] = 100.0; // padding: must not win
    let e = postprocess(&output(8, logits), &spec, &plan, 2.0, &PARAMS, &Options::default());
    assert_eq!((e.x_px, e.y_px), (13.0, 3.0));
    assert!(e.peak_probability > 0.999);
    // Half a cell: 0.5 cell * 2 px/cell / 2 px/m.
    assert!((e.radius_68_m - 0.5).abs() < 1e-9, "{}", e.radius_68_m);
    assert!(!e.ambiguous);
    assert!(e.candidates.is_empty() && e.heatmap.is_none());
    assert!((e.kappa - 64.01).abs() < 1e-6);
}

#[test]
fn two_equal_modes_are_ambiguous_and_listed() {
    let spec = spec(16);
    let plan = Geometry::new(16, 16, 16);
    let mut logits = vec![-10.0; 256];
    logits[2 * 16 + 2] = 10.0;
    logits[13 * 16 + 12] = 10.0;
    let opts = Options { top_k: 3, heatmap_size: 0 };
    let e = postprocess(&output(16, logits), &spec, &plan, 1.0, &PARAMS, &opts);
    assert!(e.ambiguous);
    assert!(e.second_peak_ratio > 0.99);
    assert_eq!(e.candidates.len(), 3);
    assert_eq!((e.candidates[0].x_px, e.candidates[0].y_px), (2.5, 2.5));
    assert_eq!((e.candidates[1].x_px, e.candidates[1].y_px), (12.5, 13.5));
    assert!((e.candidates[0].mass - 0.5).abs() < 1e-3);
    assert!(e.candidates[2].mass < 1e-3);
}

#[test]
fn gaussian_mass_gives_the_gaussian_radius() {
    let (n, sigma) = (64usize, 5.0f64);
    let spec = spec(n);
    let plan = Geometry::new(64, 64, 64);
    let logits = (0..n * n)
        .map(|i| {
            let (r, c) = ((i / n) as f64 - 32.0, (i % n) as f64 - 32.0);
            (-(r * r + c * c) / (2.0 * sigma * sigma)) as f32
        })
        .collect();
    let e = postprocess(&output(n, logits), &spec, &plan, 1.0, &PARAMS, &Options::default());
    // 2D Gaussian: P(d <= r) = 1 - exp(-r^2 / 2 sigma^2) = 0.68.
    let expected = sigma * (-2.0 * 0.32f64.ln()).sqrt();
    assert!((e.radius_68_m - expected).abs() < 0.3, "{} vs {expected}", e.radius_68_m);
    assert!(!e.ambiguous, "ratio {}", e.second_peak_ratio);
}

#[test]
fn picture_sums_the_valid_mass() {
    let spec = spec(16);
    let plan = Geometry::new(32, 16, 16); // 16 x 8 valid cells
    let logits = vec![0.0; 256];
    let opts = Options { top_k: 0, heatmap_size: 4 };
    let e = postprocess(&output(16, logits), &spec, &plan, 1.0, &PARAMS, &opts);
    let h = e.heatmap.unwrap();
    assert_eq!((h.width, h.height), (4, 2));
    let total: f64 = h.data.iter().map(|v| f64::from(*v) * h.scale).sum();
    assert!((total - 1.0).abs() < 0.01, "{total}");
    assert_eq!((h.cell_width_px, h.cell_height_px), (8.0, 8.0));
    assert!(h.data.iter().all(|v| *v == 255));
}

#[test]
fn nan_logits_do_not_poison_the_answer() {
    let spec = spec(8);
    let plan = Geometry::new(8, 8, 8);
    let mut logits = vec![0.0; 64];
    logits[3] = f32::NAN;
    logits[9] = 5.0;
    let e = postprocess(&output(8, logits), &spec, &plan, 1.0, &PARAMS, &Options::default());
    assert_eq!((e.x_px, e.y_px), (1.5, 1.5));
    assert!(e.peak_probability.is_finite());
}

#[test]
fn yaw_follows_the_convention() {
    assert_eq!(yaw_degrees(1.0, 0.0), 0.0);
    assert!((yaw_degrees(0.0, 1.0) - 90.0).abs() < 1e-12);
    assert_eq!(yaw_degrees(-1.0, 0.0), 180.0);
    assert_eq!(yaw_degrees(-1.0, -0.0), 180.0);
    assert!((yaw_degrees(0.0, -1.0) + 90.0).abs() < 1e-12);
}

#[test]
fn fast_exp_matches_libm() {
    let mut worst = 0.0f32;
    for i in 0..=80_000 {
        let x = -(i as f32) * 1e-3;
        let (got, want) = (exp_neg(x), x.exp());
        worst = worst.max(((got - want) / want).abs());
    }
    assert!(worst < 5e-7, "relative error {worst}");
    assert_eq!(exp_neg(0.0), 1.0);
}

#[test]
fn local_maxima_are_the_cells_no_neighbour_beats() {
    // pseudo-random values with ties, on a grid whose last rows/cols are padding
    let n = 12;
    let g = Grid { size: n, cell_px: 1.0, cell_center: 0.5, scale: 1.0, valid_cols: 10, valid_rows: 9 };
    let probs: Vec<f32> = (0..n * n).map(|i| ((i * 7919 + 13) % 17) as f32).collect();
    let brute: Vec<usize> = (0..g.valid_rows * g.valid_cols)
        .map(|k| (k / g.valid_cols, k % g.valid_cols))
        .filter(|&(r, c)| {
            let rs = r.saturating_sub(1)..=(r + 1).min(g.valid_rows - 1);
            rs.flat_map(|rr| (c.saturating_sub(1)..=(c + 1).min(g.valid_cols - 1)).map(move |cc| (rr, cc)))
                .all(|(rr, cc)| probs[rr * n + cc] <= probs[r * n + c])
        })
        .map(|(r, c)| r * n + c)
        .collect();
    assert!(!brute.is_empty());
    assert_eq!(local_maxima(&probs, &g, f32::NEG_INFINITY), brute);
    // a floor keeps only the maxima at or above it
    let high: Vec<usize> = brute.iter().copied().filter(|&i| probs[i] >= 9.0).collect();
    assert_eq!(local_maxima(&probs, &g, 9.0), high);
}

/// The straightforward forms of the peak search and the 68 % radius (every
/// local maximum by brute force in one heap, every cell's distance binned in
/// one pass), against which the fast ones must give the same answers.
fn reference_peaks(probs: &[f32], g: &Grid, radius: f64, count: usize) -> Vec<(usize, f64)> {
    let (rows, cols, n) = (g.valid_rows, g.valid_cols, g.size);
    let is_max = |r: usize, c: usize| {
        (r.saturating_sub(1)..=(r + 1).min(rows - 1))
            .all(|rr| (c.saturating_sub(1)..=(c + 1).min(cols - 1)).all(|cc| probs[rr * n + cc] <= probs[r * n + c]))
    };
    let mut order: BinaryHeap<(u32, std::cmp::Reverse<usize>)> = (0..rows * cols)
        .map(|k| (k / cols, k % cols))
        .filter(|&(r, c)| is_max(r, c))
        .map(|(r, c)| (probs[r * n + c].to_bits(), std::cmp::Reverse(r * n + c)))
        .collect();
    let mut claimed: Vec<bool> = (0..probs.len()).map(|i| i / n >= rows || i % n >= cols).collect();
    let mut peaks = Vec::new();
    while peaks.len() < count {
        let Some((_, std::cmp::Reverse(peak))) = order.pop() else { break };
        if claimed[peak] {
            continue;
        }
        let (pr, pc) = ((peak / n) as f64, (peak % n) as f64);
        let mut mass = 0.0;
        for i in 0..probs.len() {
            let d2 = ((i / n) as f64 - pr).powi(2) + ((i % n) as f64 - pc).powi(2);
            if d2 <= radius * radius && !claimed[i] {
                claimed[i] = true;
                mass += f64::from(probs[i]);
            }
        }
        peaks.push((peak, mass));
    }
    peaks
}

fn reference_radius(probs: &[f32], g: &Grid, peak: usize, fraction: f64) -> f64 {
    let (pr, pc) = ((peak / g.size) as f32, (peak % g.size) as f32);
    let max_d = ((g.valid_rows.pow(2) + g.valid_cols.pow(2)) as f64).sqrt();
    let mut bins = vec![0.0f64; (max_d * 4.0) as usize + 2];
    for r in 0..g.valid_rows {
        for c in 0..g.valid_cols {
            let d = ((r as f32 - pr).powi(2) + (c as f32 - pc).powi(2)).sqrt();
            bins[(d * 4.0) as usize] += f64::from(probs[r * g.size + c]);
        }
    }
    let target = fraction * bins.iter().sum::<f64>();
    let mut acc = 0.0;
    for (i, m) in bins.iter().enumerate() {
        if acc + m >= target && *m > 0.0 {
            return ((i as f64 + (target - acc) / m) / 4.0).max(0.5);
        }
        acc += m;
    }
    max_d
}

#[test]
fn the_fast_peak_search_and_radius_answer_as_the_plain_ones() {
    let n = 40;
    let g = Grid { size: n, cell_px: 1.0, cell_center: 0.5, scale: 1.0, valid_cols: 37, valid_rows: 33 };
    let mut seed = 7u64;
    let mut uniform = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 40) as f32 / (1u64 << 24) as f32
    };
    let bump = |i: usize, cx: f32, cy: f32, s: f32| {
        let (x, y) = ((i % n) as f32, (i / n) as f32);
        (-((x - cx).powi(2) + (y - cy).powi(2)) / (2.0 * s * s)).exp()
    };
    // logits: noise (many maxima), two bumps on a flat floor (plateaus, the
    // lower floors tried), one sharp peak with the rest far below it (every
    // floor tried), quantised noise (ties everywhere)
    let fields: Vec<Vec<f32>> = vec![
        (0..n * n).map(|_| uniform() * 3.0).collect(),
        (0..n * n).map(|i| 8.0 * bump(i, 9.0, 11.0, 2.0) + 7.5 * bump(i, 28.0, 20.0, 3.0)).collect(),
        (0..n * n).map(|i| if i == 5 * n + 30 { 40.0 } else { uniform() }).collect(),
        (0..n * n).map(|i| 30.0 * bump(i, 20.0, 15.0, 1.5) + uniform()).collect(),
        (0..n * n).map(|_| (uniform() * 4.0).floor()).collect(),
    ];
    for (f, logits) in fields.iter().enumerate() {
        let (probs, top) = softmax_valid(logits, &g);
        assert_eq!(top, lane_max(&probs));
        // the last radius is far beyond the grid (a large --suppression-radius-m
        // on a tiny plan of many pixels per meter): one peak claims everything
        for (radius, count) in [(2.0, 2), (2.0, 5), (4.5, 2), (7.3, 32), (30.0, 3), (1e12, 3)] {
            let fast = distinct_peaks(&probs, &g, radius, count, top);
            let plain = reference_peaks(&probs, &g, radius, count);
            assert_eq!(fast.len(), plain.len(), "field {f}, radius {radius}, count {count}");
            for (a, b) in fast.iter().zip(&plain) {
                assert_eq!(a.0, b.0, "field {f}, radius {radius}, count {count}");
                assert!((a.1 - b.1).abs() <= 1e-12 * b.1.max(1e-30), "field {f}: mass {} vs {}", a.1, b.1);
            }
        }
        for peak in [0, 5 * n + 30, 17 * n + 18, 32 * n + 36] {
            let (fast, plain) = (radius_cells(&probs, &g, peak, 0.68), reference_radius(&probs, &g, peak, 0.68));
            assert!((fast - plain).abs() < 1e-9, "field {f}, peak {peak}: {fast} vs {plain}");
        }
    }
}
