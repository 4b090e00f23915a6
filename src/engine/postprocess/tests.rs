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
    assert_eq!(local_maxima(&probs, &g), brute);
}
