use super::*;
use crate::engine::manifest::Normalize;
use crate::engine::preprocess::Geometry;

const S: usize = 8;

/// An engine whose answers are read off marks on the plan: the heatmap is
/// channel 0, the yaw points from the brightest pixel of channel 1 to that
/// of channel 2 (plan yaw: 0 = +x, counter-clockwise as displayed, so image
/// rows count down), so its answers move with the plan exactly as a
/// model's should.
struct Marked {
    spec: ModelSpec,
}

impl Marked {
    fn shared() -> SharedEngine {
        Arc::new(Marked {
            spec: ModelSpec {
                id: "marked@1".into(),
                dim: 3,
                floorplan_size: S,
                floorplan_tokens: S * S,
                floorplan_dim: 3,
                image_size: 2,
                image_tokens: 1,
                heatmap_size: S,
                cell_center: 0.5,
                normalize: Normalize { scale: 255.0, mean: [0.0; 3], std: [1.0; 3], pad_value: 0.0 },
                max_frames: 7,
                sequence_summaries: 0,
                kappa_scale: 64.0,
                kappa_offset: 0.01,
            },
        })
    }
}

fn argmax(v: impl Iterator<Item = f32>) -> usize {
    v.enumerate().fold((0, f32::MIN), |best, (i, x)| if x > best.1 { (i, x) } else { best }).0
}

impl Engine for Marked {
    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn encode_floorplan(&self, plan: &Preprocessed) -> Result<Tokens, EngineError> {
        // channels last: one token of three floats per pixel
        let n = S * S;
        let data = (0..n).flat_map(|p| (0..3).map(move |c| plan.data[c * n + p])).collect();
        Ok(Tokens::new(n, 3, data))
    }

    fn encode_images(&self, frames: &[&Preprocessed]) -> Result<Vec<Tokens>, EngineError> {
        Ok(frames.iter().map(|_| Tokens::new(1, 3, vec![0.0; 3])).collect())
    }

    fn aggregate(&self, _frames: &[&Tokens]) -> Result<Tokens, EngineError> {
        Ok(Tokens::new(1, 3, vec![0.0; 3]))
    }

    fn fuse(&self, pairs: &[(&Tokens, &Tokens)]) -> Result<Vec<FusionOutput>, EngineError> {
        Ok(pairs
            .iter()
            .map(|(_, plan)| {
                assert_eq!(plan.rows, S * S, "the inner engine gets one turn's tokens");
                let d = plan.data();
                let channel = |c: usize| d.iter().skip(c).step_by(3).copied();
                let (ya, xa) = (argmax(channel(1)) / S, argmax(channel(1)) % S);
                let (yb, xb) = (argmax(channel(2)) / S, argmax(channel(2)) % S);
                let yaw = (-(yb as f32 - ya as f32)).atan2(xb as f32 - xa as f32);
                FusionOutput {
                    heatmap: channel(0).map(|v| 10.0 * v).collect(),
                    heatmap_size: S,
                    orientation: [yaw.cos(), yaw.sin()],
                    kappa_raw: 0.25 + 0.5 * d[0].abs(), // the same for every turn here
                }
            })
            .collect())
    }
}

/// The engine's one answer for one frame against one floorplan's tokens.
fn answer(engine: &dyn Engine, frame: &Tokens, plan: &Tokens) -> FusionOutput {
    let mut outs = engine.fuse(&[(frame, plan)]).unwrap();
    assert_eq!(outs.len(), 1);
    outs.remove(0)
}

fn marked_plan() -> Preprocessed {
    let mut data = vec![0.0; 3 * S * S];
    data[3 * S + 5] = 1.0; // the peak: row 3, column 5
    data[S * S + 2 * S + 1] = 1.0; // the yaw from (row 2, column 1) ...
    data[2 * S * S + 6 * S + 6] = 1.0; // ... to (row 6, column 6)
    Preprocessed { size: S, data, geometry: Geometry::new(S as u32, S as u32, S) }
}

#[test]
fn a_quarter_turn_is_numpys_rot90_and_four_are_none() {
    // np.rot90([[1, 2], [3, 4]]) == [[2, 4], [1, 3]]
    assert_eq!(turn_planes(&[1.0, 2.0, 3.0, 4.0], 1, 2, 1), vec![2.0, 4.0, 1.0, 3.0]);
    let planes: Vec<f32> = (0..2 * 9).map(|v| v as f32).collect();
    for k in 0..4 {
        let back = turn_planes(&turn_planes(&planes, 2, 3, k), 2, 3, 4 - k);
        assert_eq!(back, planes, "turn {k} and back");
    }
    let mut four = planes.clone();
    for _ in 0..4 {
        four = turn_planes(&four, 2, 3, 1);
    }
    assert_eq!(four, planes);
}

#[test]
fn every_count_of_turns_answers_in_the_plans_own_pixels_and_yaw() {
    let alone = Marked::shared();
    let frame = Tokens::new(1, 3, vec![0.0; 3]);
    let plan = marked_plan();
    let own = answer(alone.as_ref(), &frame, &alone.encode_floorplan(&plan).unwrap());
    for count in [2, 4] {
        let turned = PlanTurns::new(alone.clone(), count).unwrap();
        assert_eq!(turned.spec().id, format!("marked@1+turns{count}"));
        let tokens = turned.encode_floorplan(&plan).unwrap();
        assert_eq!(tokens.rows, count * S * S);
        assert!(turned.spec().fits_floorplan(tokens.rows, tokens.dim));
        // the turns' tokens and the concatenation are both held, and counted
        assert!(tokens.bytes() >= 2 * count * S * S * 3 * 4);
        let out = answer(&turned, &frame, &tokens);
        assert_eq!(out.heatmap_size, S);
        assert_eq!(argmax(out.heatmap.iter().copied()), 3 * S + 5, "{count} turns: the peak cell");
        // every turn agrees here, so the mean is the plan's own heatmap
        for (a, b) in out.heatmap.iter().zip(&own.heatmap) {
            assert!((a - b).abs() < 1e-6);
        }
        // the heading and its concentration are the plan's as given
        assert_eq!((out.orientation, out.kappa_raw), (own.orientation, own.kappa_raw));
        // tokens read back from the store answer the same as fresh ones
        let read_back = Tokens::new(tokens.rows, tokens.dim, tokens.data().to_vec());
        turned.prepare_floorplan(&read_back);
        assert_eq!(answer(&turned, &frame, &read_back), out);
    }
}

#[test]
fn tokens_of_another_shape_and_bad_counts_are_refused() {
    let turned = PlanTurns::new(Marked::shared(), 4).unwrap();
    let frame = Tokens::new(1, 3, vec![0.0; 3]);
    let odd = Tokens::new(S * S + 1, 3, vec![0.0; (S * S + 1) * 3]);
    turned.prepare_floorplan(&odd);
    let err = turned.fuse(&[(&frame, &odd)]).unwrap_err().to_string();
    assert!(err.contains("not 4 turns"), "{err}");
    for bad in [0, 1, 3, 8] {
        assert!(PlanTurns::new(Marked::shared(), bad).is_err(), "{bad} turns");
    }
}

#[test]
fn each_turns_heatmap_comes_back_alone() {
    let marked = Marked::shared();
    let frame = Tokens::new(1, 3, vec![0.0; 3]);
    let plan = marked_plan();
    let own = answer(marked.as_ref(), &frame, &marked.encode_floorplan(&plan).unwrap());
    for k in 0..4 {
        let turned = Preprocessed { data: turn_planes(&plan.data, 3, S, k), ..plan.clone() };
        let out = answer(marked.as_ref(), &frame, &marked.encode_floorplan(&turned).unwrap());
        assert_eq!(turn_planes(&out.heatmap, 1, S, 4 - k), own.heatmap, "turn {k}: the heatmap back");
    }
}
