//! tract on the bundled fixtures computes what PyTorch computed: every
//! stage from the stored input tensors within the fixture's tolerance, and
//! the decoded pose of each fixture frame equal to the fixture's `expected`.
//! Our own preprocessing of the fixture images is compared too.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use floorloc::engine::decode::{decode, ImageLimits};
use floorloc::engine::postprocess::{postprocess, Options, PostParams};
use floorloc::engine::preprocess::{preprocess, Geometry};
use floorloc::engine::tract::TractEngine;
use floorloc::engine::{Engine, Preprocessed, Tokens};
use serde_json::Value;

/// The shipped bundle, or another one with fixtures (`FLOORLOC_PARITY_BUNDLE`,
/// e.g. an experiment's export checked before it is shipped).
fn bundle() -> PathBuf {
    match std::env::var_os("FLOORLOC_PARITY_BUNDLE") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny"),
    }
}

fn engine() -> Arc<TractEngine> {
    static ENGINE: OnceLock<Arc<TractEngine>> = OnceLock::new();
    ENGINE.get_or_init(|| Arc::new(TractEngine::load(&bundle()).expect("the bundled model loads"))).clone()
}

struct Fixtures {
    dir: PathBuf,
    json: Value,
}

impl Fixtures {
    fn load() -> Self {
        let dir = bundle().join("fixtures");
        let json = serde_json::from_slice(&std::fs::read(dir.join("fixtures.json")).unwrap()).unwrap();
        Fixtures { dir, json }
    }

    fn tensor(&self, name: &str) -> (Vec<usize>, Vec<f32>) {
        let t = &self.json["tensors"][name];
        let shape: Vec<usize> = t["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        let bytes = std::fs::read(self.dir.join(t["file"].as_str().unwrap())).unwrap();
        let data: Vec<f32> = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        assert_eq!(data.len(), shape.iter().product::<usize>(), "{name}");
        (shape, data)
    }

    fn tolerance(&self) -> f32 {
        self.json["tolerance"]["abs"].as_f64().unwrap() as f32
    }

    fn plan(&self) -> (u32, u32, f64) {
        let f = &self.json["floorplan"];
        let (w, h) = (f["width"].as_u64().unwrap() as u32, f["height"].as_u64().unwrap() as u32);
        (w, h, f["pixels_per_meter"].as_f64().unwrap())
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn chunk(data: &[f32], i: usize, n: usize) -> Vec<f32> {
    let len = data.len() / n;
    data[i * len..(i + 1) * len].to_vec()
}

const POST: PostParams = PostParams { suppression_radius_m: 2.0, ambiguity_ratio: 0.5 };

fn close_pose(got: (f64, f64, f64), want: &Value, what: &str) {
    let (x, y, yaw) =
        (want["x_px"].as_f64().unwrap(), want["y_px"].as_f64().unwrap(), want["yaw_deg"].as_f64().unwrap());
    assert!((got.0 - x).abs() < 1e-6 && (got.1 - y).abs() < 1e-6, "{what}: position {got:?} vs ({x}, {y})");
    let dyaw = ((got.2 - yaw + 540.0) % 360.0 - 180.0).abs();
    assert!(dyaw < 0.05, "{what}: yaw {} vs {yaw}", got.2);
}

#[test]
fn stages_match_pytorch_and_poses_decode_as_expected() {
    let fx = Fixtures::load();
    let engine = engine();
    let spec = engine.spec().clone();
    let tol = fx.tolerance();
    let (w, h, ppm) = fx.plan();
    let plan_geometry = Geometry::new(w, h, spec.floorplan_size);

    let (_, plan_input) = fx.tensor("floorplan_input");
    let plan = Preprocessed { size: spec.floorplan_size, data: plan_input, geometry: plan_geometry };
    let plan_tokens = engine.encode_floorplan(&plan).unwrap();
    let d = max_abs_diff(plan_tokens.data(), &fx.tensor("floorplan_tokens").1);
    eprintln!("floorplan_tokens max abs diff {d:e}");
    assert!(d <= tol, "floorplan_tokens differ by {d}");

    let (shape, images) = fx.tensor("image_input");
    let n = shape[0];
    let (_, want_tokens) = fx.tensor("image_tokens");
    let (_, want_heat) = fx.tensor("heatmap");
    let (_, want_orient) = fx.tensor("orientation");
    let (_, want_kappa) = fx.tensor("kappa");
    let frames = fx.json["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    let mut all_tokens: Vec<Tokens> = Vec::new();
    let mut worst = [0f32; 4];
    for (i, expected) in frames.iter().enumerate() {
        let frame = Preprocessed {
            size: spec.image_size,
            data: chunk(&images, i, n),
            geometry: Geometry::new(320, 240, spec.image_size),
        };
        let tokens = engine.encode_images(&[&frame]).unwrap().remove(0);
        worst[0] = worst[0].max(max_abs_diff(tokens.data(), &chunk(&want_tokens, i, n)));
        let out = engine.fuse(&[(&tokens, &plan_tokens)]).unwrap().remove(0);
        worst[1] = worst[1].max(max_abs_diff(&out.heatmap, &chunk(&want_heat, i, n)));
        worst[2] = worst[2].max(max_abs_diff(&out.orientation, &chunk(&want_orient, i, n)));
        worst[3] = worst[3].max(max_abs_diff(&[out.kappa_raw], &chunk(&want_kappa, i, n)));
        let e = postprocess(&out, &spec, &plan_geometry, ppm, &POST, &Options::default());
        close_pose((e.x_px, e.y_px, e.yaw_deg), &expected["expected"], &format!("frame {i}"));
        all_tokens.push(tokens);
    }
    eprintln!("image_tokens / heatmap / orientation / kappa max abs diff {worst:?}");
    assert!(worst.iter().all(|d| *d <= tol), "{worst:?} over {tol}");

    let refs: Vec<&Tokens> = all_tokens.iter().collect();
    let aggregated = engine.aggregate(&refs).unwrap();
    let d = max_abs_diff(aggregated.data(), &fx.tensor("aggregated_tokens").1);
    let out = engine.fuse(&[(&aggregated, &plan_tokens)]).unwrap().remove(0);
    let ds = [
        d,
        max_abs_diff(&out.heatmap, &fx.tensor("seq_heatmap").1),
        max_abs_diff(&out.orientation, &fx.tensor("seq_orientation").1),
        max_abs_diff(&[out.kappa_raw], &fx.tensor("seq_kappa").1),
    ];
    eprintln!("aggregated_tokens / seq heatmap / orientation / kappa max abs diff {ds:?}");
    assert!(ds.iter().all(|d| *d <= tol), "{ds:?} over {tol}");
    let e = postprocess(&out, &spec, &plan_geometry, ppm, &POST, &Options::default());
    close_pose((e.x_px, e.y_px, e.yaw_deg), &fx.json["sequence"]["expected"], "sequence");
}

#[test]
fn our_preprocessing_of_the_fixture_files_is_close_to_pytorch() {
    let fx = Fixtures::load();
    let spec = engine().spec().clone();
    let limits = ImageLimits { max_bytes: 1 << 26, max_side: 1 << 14, max_pixels: 1 << 28 };
    let norm = &spec.normalize;

    let png = std::fs::read(fx.dir.join(fx.json["floorplan"]["file"].as_str().unwrap())).unwrap();
    let ours = preprocess(&decode(&png, &limits).unwrap().rgb, spec.floorplan_size, norm);
    let (_, theirs) = fx.tensor("floorplan_input");
    let d = max_abs_diff(&ours.data, &theirs);
    let mean = ours.data.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).sum::<f32>() / theirs.len() as f32;
    eprintln!("floorplan preprocessing: max abs diff {d:.4}, mean {mean:.5} (normalised units)");
    // Same padding layout; resampling within one grey level (1/255/std).
    assert!(d < 0.02 && mean < 0.001, "floorplan diff max {d} mean {mean}");

    let (shape, images) = fx.tensor("image_input");
    for (i, f) in fx.json["frames"].as_array().unwrap().iter().enumerate() {
        let jpg = std::fs::read(fx.dir.join(f["file"].as_str().unwrap())).unwrap();
        let ours = preprocess(&decode(&jpg, &limits).unwrap().rgb, spec.image_size, norm);
        let theirs = chunk(&images, i, shape[0]);
        let mean = ours.data.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).sum::<f32>() / theirs.len() as f32;
        let d = max_abs_diff(&ours.data, &theirs);
        eprintln!("frame {i} preprocessing: max abs diff {d:.4}, mean {mean:.5}");
        // JPEG decoders may round differently: two grey levels at most.
        assert!(d < 0.04 && mean < 0.005, "frame {i}: diff max {d} mean {mean}");
    }
}

/// The fixture walk's image tokens as PyTorch computed them, repeated to
/// `count` frames (0: the walk's own n); and n.
fn fixture_frames(fx: &Fixtures, spec: &floorloc::engine::ModelSpec, count: usize) -> (usize, Vec<Tokens>) {
    let (shape, data) = fx.tensor("image_tokens");
    let n = shape[0];
    let count = if count == 0 { n } else { count };
    (n, (0..count).map(|i| Tokens::new(spec.image_tokens, spec.dim, chunk(&data, i % n, n))).collect())
}

/// One plan per frame count (engine::tract): every count from 1 to the
/// manifest's maximum runs, the past frames' order does not matter (they
/// carry no order embedding, only the last frame is marked), and a count
/// outside the range is an error that says the range.
#[test]
fn the_aggregator_takes_every_frame_count_up_to_its_maximum() {
    let fx = Fixtures::load();
    let engine = engine();
    let spec = engine.spec().clone();
    let (k, c) = (spec.image_tokens, spec.dim);
    let (n, tokens) = fixture_frames(&fx, &spec, spec.max_frames);
    let refs: Vec<&Tokens> = tokens.iter().collect();
    // PyTorch's tokens after each of the fixture walk's frames (frames 0..m aggregated)
    let (by_count_shape, by_count) = fx.tensor("aggregated_by_count");
    assert_eq!(by_count_shape[0], n);
    let tol = fx.tolerance();
    for m in 1..=spec.max_frames {
        let out = engine.aggregate(&refs[..m]).unwrap();
        assert_eq!(out.data().len(), k * c, "{m} frames");
        assert!(out.data().iter().all(|v| v.is_finite()), "{m} frames");
        if m <= n {
            let d = max_abs_diff(out.data(), &chunk(&by_count, m - 1, n));
            eprintln!("{m} frames: aggregated tokens max abs diff {d:.2e}");
            assert!(d <= tol, "{m} frames: {d} over {tol}");
        }
        if m >= 3 {
            let mut swapped = refs[..m].to_vec();
            swapped.swap(0, 1);
            let again = engine.aggregate(&swapped).unwrap();
            let d = max_abs_diff(out.data(), again.data());
            assert!(d < 1e-4, "{m} frames: past frames swapped changed the tokens by {d}");
        }
    }
    let mut too_many = refs.clone();
    too_many.push(refs[0]);
    for frames in [&refs[..0], &too_many[..]] {
        let err = engine.aggregate(frames).unwrap_err().to_string();
        assert!(err.contains(&format!("takes 1 to {} frames", spec.max_frames)), "{err}");
    }
    // tokens go in as they are held: the same count in another shape is refused, not reshaped
    let reshaped = Tokens::new(k / 2, 2 * c, tokens[0].data().to_vec());
    let err = engine.aggregate(&[&reshaped]).unwrap_err().to_string();
    assert!(err.contains(&format!("expected {k} x {c}")), "{err}");
    let plan = Tokens::new(spec.floorplan_tokens, spec.floorplan_dim, fx.tensor("floorplan_tokens").1);
    let err = engine.fuse(&[(&reshaped, &plan)]).unwrap_err().to_string();
    assert!(err.contains(&format!("expected {k} x {c}")), "{err}");
}

/// A SEQUENCE session keeps what `sequence_memory` makes of each frame (the
/// shipped bundle: its summaries, the `sequence_summaries` stage, which must
/// match PyTorch's), and aggregating a frame with the earlier frames'
/// memories answers as aggregating the frames' tokens.
#[test]
fn a_session_keeps_each_frames_memory_and_aggregates_from_it() {
    let fx = Fixtures::load();
    let engine = engine();
    let spec = engine.spec().clone();
    let (k, c) = (spec.image_tokens, spec.dim);
    let (n, tokens) = fixture_frames(&fx, &spec, 0);
    let memories: Vec<Tokens> = tokens.iter().map(|t| engine.sequence_memory(t).unwrap()).collect();
    let tol = fx.tolerance();
    if spec.sequence_summaries > 0 {
        let s = spec.sequence_summaries;
        let (want_shape, want) = fx.tensor("frame_summaries");
        assert_eq!(want_shape, [n, s, c]);
        for (i, m) in memories.iter().enumerate() {
            assert_eq!((m.rows, m.dim), (s, c), "a frame's memory is its {s} summaries");
            let d = max_abs_diff(m.data(), &chunk(&want, i, n));
            assert!(d <= tol, "frame {i}: summaries max abs diff {d} over {tol}");
        }
        eprintln!("frame summaries: {s} x {c} a frame, {} bytes against {} for its tokens", s * c * 4, k * c * 4);
    } else {
        assert!(memories.iter().zip(&tokens).all(|(m, t)| m.data() == t.data()), "a frame's memory is its tokens");
    }
    let refs: Vec<&Tokens> = tokens.iter().collect();
    for m in 1..=n.min(spec.max_frames) {
        let history: Vec<&Tokens> = memories[..m - 1].iter().collect();
        let session = engine.aggregate_sequence(&history, &tokens[m - 1], &memories[m - 1]).unwrap();
        let whole = engine.aggregate(&refs[..m]).unwrap();
        let d = max_abs_diff(session.data(), whole.data());
        assert!(d < 1e-5, "{m} frames: the session's way differs by {d}");
    }
    if spec.sequence_summaries > 0 {
        // a frame's tokens where its summaries belong are refused with the shape expected
        let err = engine.aggregate_sequence(&[&tokens[0]], &tokens[1], &memories[1]).unwrap_err().to_string();
        assert!(err.contains(&format!("expected {} x {c}", spec.sequence_summaries)), "{err}");
    }
}

/// A bundle whose aggregator takes every frame's tokens (the form of
/// bundles before sloft-tiny 0.12.0, and of the attention aggregator: no
/// `sequence_summaries` stage) still loads and answers as PyTorch did: the
/// shipped bundle with its aggregator in that form,
/// `tests/data/sequence_aggregator_frames.onnx` (`python -m
/// floorloc_trainer.export --config tiny-light-aggregator --checkpoint
/// ../models/sloft-tiny/weights.pt --frames-aggregator --out DIR`, the same
/// weights). A stream then keeps each frame's tokens.
#[test]
fn a_bundle_whose_aggregator_takes_the_frames_tokens_answers_alike() {
    use sha2::Digest;
    if std::env::var_os("FLOORLOC_PARITY_BUNDLE").is_some() {
        return; // the data file is the shipped bundle's aggregator
    }
    let fx = Fixtures::load();
    let shipped = bundle();
    let dir = tempfile::tempdir().unwrap();
    let mut manifest: Value = serde_json::from_slice(&std::fs::read(shipped.join("manifest.json")).unwrap()).unwrap();
    for stage in ["floorplan_encoder", "image_encoder", "fusion"] {
        let file = manifest["stages"][stage]["file"].as_str().unwrap().to_string();
        std::fs::copy(shipped.join(&file), dir.path().join(&file)).unwrap();
    }
    let frames_form = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/sequence_aggregator_frames.onnx");
    let bytes = std::fs::read(&frames_form).unwrap();
    std::fs::write(dir.path().join("sequence_aggregator.onnx"), &bytes).unwrap();
    manifest["stages"].as_object_mut().unwrap().remove("sequence_summaries");
    manifest["sequence"].as_object_mut().unwrap().remove("summaries");
    manifest["stages"]["sequence_aggregator"] = serde_json::json!({
        "file": "sequence_aggregator.onnx", "sha256": hex::encode(sha2::Sha256::digest(&bytes))});
    std::fs::write(dir.path().join("manifest.json"), serde_json::to_vec(&manifest).unwrap()).unwrap();

    let engine = TractEngine::load(dir.path()).unwrap();
    let spec = engine.spec().clone();
    assert_eq!(spec.sequence_summaries, 0);
    let (n, tokens) = fixture_frames(&fx, &spec, 0);
    let (_, by_count) = fx.tensor("aggregated_by_count");
    let tol = fx.tolerance();
    for m in 1..=n.min(spec.max_frames) {
        let refs: Vec<&Tokens> = tokens[..m].iter().collect();
        let out = engine.aggregate(&refs).unwrap();
        let d = max_abs_diff(out.data(), &chunk(&by_count, m - 1, n));
        assert!(d <= tol, "{m} frames: {d} over {tol}");
        // a stream keeps the tokens themselves, and aggregates from them alike
        let memory = engine.sequence_memory(&tokens[m - 1]).unwrap();
        assert_eq!(memory.data(), tokens[m - 1].data());
        let session = engine.aggregate_sequence(&refs[..m - 1], &tokens[m - 1], &memory).unwrap();
        assert_eq!(session.data(), out.data(), "{m} frames");
    }
    // and the two forms agree with each other
    let all: Vec<&Tokens> = tokens.iter().collect();
    let d = max_abs_diff(engine.aggregate(&all).unwrap().data(), self::engine().aggregate(&all).unwrap().data());
    eprintln!("the frames' form against the summaries' form, {n} frames: max abs diff {d:.2e}");
    assert!(d < 1e-4, "{d}");
}

/// Each floorplan gets a fusion plan with its tokens folded in (engine::tract,
/// `BakedFusion`): it answers as the shared plan does, for every fixture
/// frame, and the floorplan's cached bytes count the folded plan.
#[test]
fn a_floorplan_folded_into_its_own_fusion_plan_answers_as_the_shared_plan() {
    let fx = Fixtures::load();
    let folded = engine();
    let shared = TractEngine::load(&bundle()).unwrap().with_folded_floorplans(false);
    let spec = folded.spec().clone();
    let plan_data = fx.tensor("floorplan_tokens").1;
    let for_folded = Tokens::new(spec.floorplan_tokens, spec.floorplan_dim, plan_data.clone());
    let for_shared = Tokens::new(spec.floorplan_tokens, spec.floorplan_dim, plan_data);
    let floats = for_shared.bytes();
    assert_eq!(floats, spec.floorplan_tokens * spec.floorplan_dim * 4);
    let (shape, images) = fx.tensor("image_tokens");
    for i in 0..shape[0] {
        let image = Tokens::new(spec.image_tokens, spec.dim, chunk(&images, i, shape[0]));
        let a = folded.fuse(&[(&image, &for_folded)]).unwrap().remove(0);
        let b = shared.fuse(&[(&image, &for_shared)]).unwrap().remove(0);
        let d = max_abs_diff(&a.heatmap, &b.heatmap);
        eprintln!("frame {i}: folded vs shared fusion plan, heatmap max abs diff {d:.2e}");
        assert!(d < 1e-4, "frame {i}: heatmap {d}");
        assert!(max_abs_diff(&a.orientation, &b.orientation) < 1e-5 && (a.kappa_raw - b.kappa_raw).abs() < 1e-5);
    }
    if folded.folds_floorplans() {
        assert!(for_folded.bytes() > floats, "the folded plan is not counted: {}", for_folded.bytes());
    } else {
        // a bundle whose fusion file is too large to fold (FLOORLOC_PARITY_BUNDLE at paper size)
        assert_eq!(for_folded.bytes(), floats);
    }
    assert_eq!(for_shared.bytes(), floats, "folding off: only the floats");
}

/// Test-time rotation over the real engine (`--plan-turns`): the answer is
/// the mean of the turned plans' heatmaps, each turned back, with the heading
/// of the plan as given; tokens read back from the store (split and folded
/// again) answer the same and count the same bytes.
#[test]
fn the_plan_turns_answer_the_mean_of_the_turned_plans_heatmaps() {
    use floorloc::engine::turns::{turn_planes, PlanTurns};
    use floorloc::engine::SharedEngine;

    let fx = Fixtures::load();
    let inner = engine();
    let spec = inner.spec().clone();
    let (w, h, _) = fx.plan();
    let s = spec.floorplan_size;
    let plan = Preprocessed { size: s, data: fx.tensor("floorplan_input").1, geometry: Geometry::new(w, h, s) };
    let turned = PlanTurns::new(inner.clone() as SharedEngine, 4).unwrap();
    let tokens = turned.encode_floorplan(&plan).unwrap();
    let read_back = Tokens::new(tokens.rows, tokens.dim, tokens.data().to_vec());
    turned.prepare_floorplan(&read_back);
    assert_eq!(read_back.bytes(), tokens.bytes());
    let by_turn: Vec<Tokens> = (0..4)
        .map(|k| {
            let data = turn_planes(&plan.data, 3, s, k);
            inner.encode_floorplan(&Preprocessed { data, ..plan.clone() }).unwrap()
        })
        .collect();
    let (shape, images) = fx.tensor("image_tokens");
    for i in 0..shape[0] {
        let image = Tokens::new(spec.image_tokens, spec.dim, chunk(&images, i, shape[0]));
        let got = turned.fuse(&[(&image, &tokens)]).unwrap().remove(0);
        let mut want = vec![0.0f32; s * s];
        for (k, plan_k) in by_turn.iter().enumerate() {
            let out = inner.fuse(&[(&image, plan_k)]).unwrap().remove(0);
            for (m, v) in want.iter_mut().zip(turn_planes(&out.heatmap, 1, s, (4 - k) % 4)) {
                *m += v / 4.0;
            }
            if k == 0 {
                assert_eq!((got.orientation, got.kappa_raw), (out.orientation, out.kappa_raw), "frame {i}");
            }
        }
        let d = max_abs_diff(&got.heatmap, &want);
        assert!(d < 1e-4, "frame {i}: heatmap {d}");
        let again = turned.fuse(&[(&image, &read_back)]).unwrap().remove(0);
        assert!(max_abs_diff(&again.heatmap, &got.heatmap) < 1e-4, "frame {i}: read back");
    }
}
