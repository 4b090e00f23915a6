//! Times the stages of a model bundle through floorloc's own engine (the
//! `TractEngine` the server runs, built the same way), one command per line
//! on stdin, so that `scripts/bench_engine.py` can alternate its rounds with
//! onnxruntime's on the same ONNX files. Inputs are pseudo-random tensors of
//! the manifest's shapes; the bundle is loaded (and its plans optimised)
//! once, before the first command.
//!
//! Protocol: it prints one JSON line `{"ready": ...}`, then answers each
//! `run STAGE REPS` with `{"stage": STAGE, "ms": [...]}`; `quit` or end of
//! input stops it. STAGE is floorplan_encoder, image_encoder,
//! sequence_aggregator (the stage file alone, over max_frames frames:
//! `sequence_aggregator@N` for N; with a `sequence_summaries` stage it reads
//! the frames' stored summaries, without one their tokens),
//! sequence_summaries (one frame's summaries, that stage alone),
//! sequence_step (what the server runs for a SEQUENCE frame besides its
//! encode: the new frame's memory, then the aggregator over it and the
//! stored ones; `sequence_step@N`), fusion (the floorplan's tokens folded into its own plan, as the
//! server runs it, where the fusion file is small enough to fold: `ready`'s
//! `folds_floorplans`), fusion_shared (one plan for every floorplan), fold (folding a
//! floorplan's tokens into its own fusion plan, which the server's encode_floorplan
//! does after the stage; floorplan_encoder times the stage alone), or postprocess (the
//! server's post-processing of the fusion stage's answer on these inputs).
//!
//!     cargo run --release --example engine_bench -- models/sloft-tiny [THREADS]
//!
//! THREADS (default 1) is the engine's intra-op thread pool
//! (`--intra-op-threads` of the server).

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::time::Instant;

use floorloc::engine::postprocess::{postprocess, Options, PostParams};
use floorloc::engine::preprocess::Geometry;
use floorloc::engine::tract::TractEngine;
use floorloc::engine::{Engine, FusionOutput, Preprocessed, Tokens};

mod common;
use common::noise;

struct Inputs {
    plan: Preprocessed,
    frame: Preprocessed,
    plan_tokens: Tokens,
    frame_tokens: Vec<Tokens>,
    /// What a SEQUENCE stream keeps of each of them (`Engine::sequence_memory`).
    frame_memories: Vec<Tokens>,
    /// The fusion stage's answer on the first frame's tokens (postprocess input).
    head: FusionOutput,
}

impl Inputs {
    fn new(engine: &TractEngine) -> Result<Self, Box<dyn std::error::Error>> {
        let spec = engine.spec();
        let image = |size: usize, seed| Preprocessed {
            size,
            data: noise(3 * size * size, seed),
            geometry: Geometry::new(size as u32, size as u32, size),
        };
        let frames = spec.max_frames.max(1);
        let plan_tokens = Tokens::new(
            spec.floorplan_tokens,
            spec.floorplan_dim,
            noise(spec.floorplan_tokens * spec.floorplan_dim, 3),
        );
        let frame_tokens: Vec<Tokens> = (0..frames)
            .map(|i| Tokens::new(spec.image_tokens, spec.dim, noise(spec.image_tokens * spec.dim, 4 + i as u64)))
            .collect();
        let head = engine.fuse(&[(&frame_tokens[0], &plan_tokens)])?.remove(0);
        let frame_memories = frame_tokens.iter().map(|t| engine.sequence_memory(t)).collect::<Result<_, _>>()?;
        Ok(Inputs {
            plan: image(spec.floorplan_size, 1),
            frame: image(spec.image_size, 2),
            plan_tokens,
            frame_tokens,
            frame_memories,
            head,
        })
    }
}

/// N of `STAGE@N` (1..=max), or max for `STAGE` alone.
fn frame_count(s: &str, stage: &str, max: usize) -> Result<usize, String> {
    let n = match s.strip_prefix(stage).unwrap_or_default() {
        "" => max,
        tail => {
            tail.strip_prefix('@').and_then(|n| n.parse().ok()).ok_or_else(|| format!("bad frame count in {s:?}"))?
        }
    };
    if n == 0 || n > max {
        return Err(format!("{s:?}: 1..={max} frames"));
    }
    Ok(n)
}

fn run_stage(engine: &TractEngine, shared: &TractEngine, inputs: &Inputs, stage: &str) -> Result<(), String> {
    let r = match stage {
        "fusion_shared" => shared.fuse(&[(&inputs.frame_tokens[0], &inputs.plan_tokens)]).map(drop),
        // the stage alone (the service's encode_floorplan also folds the fusion plan: `fold`)
        "floorplan_encoder" => engine.run_floorplan_stage(&inputs.plan).map(drop),
        "fold" => {
            // fresh tokens each time: a prepared plan is kept with its tokens
            let spec = engine.spec();
            let t = Tokens::new(spec.floorplan_tokens, spec.floorplan_dim, inputs.plan_tokens.data().to_vec());
            engine.prepare_floorplan(&t);
            Ok(())
        }
        "image_encoder" => engine.encode_images(&[&inputs.frame]).map(drop),
        "sequence_summaries" => engine.sequence_memory(&inputs.frame_tokens[0]).map(drop),
        s if s.starts_with("sequence_aggregator") => {
            let n = frame_count(s, "sequence_aggregator", inputs.frame_tokens.len())?;
            let history: Vec<&Tokens> = inputs.frame_memories[..n - 1].iter().collect();
            engine.aggregate_sequence(&history, &inputs.frame_tokens[n - 1], &inputs.frame_memories[n - 1]).map(drop)
        }
        s if s.starts_with("sequence_step") => {
            let n = frame_count(s, "sequence_step", inputs.frame_tokens.len())?;
            let history: Vec<&Tokens> = inputs.frame_memories[..n - 1].iter().collect();
            let current = &inputs.frame_tokens[n - 1];
            engine.sequence_memory(current).and_then(|m| engine.aggregate_sequence(&history, current, &m)).map(drop)
        }
        "fusion" => engine.fuse(&[(&inputs.frame_tokens[0], &inputs.plan_tokens)]).map(drop),
        "postprocess" => {
            // The server's default parameters on the demo floorplan's
            // geometry (474 x 512 px at 48.5 px/m), on this model's answer.
            let head = &inputs.head;
            let plan = Geometry::new(474, 512, engine.spec().floorplan_size);
            let params = PostParams { suppression_radius_m: 2.0, ambiguity_ratio: 0.5 };
            std::hint::black_box(postprocess(head, engine.spec(), &plan, 48.5, &params, &Options::default()));
            Ok(())
        }
        other => return Err(format!("unknown stage {other:?}")),
    };
    r.map_err(|e| e.to_string())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let bundle = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "models/sloft-tiny".into()));
    let t0 = Instant::now();
    let threads: usize = std::env::args().nth(2).map_or(Ok(1), |t| t.parse())?;
    let engine = TractEngine::load(&bundle)?.with_intra_op_threads(threads);
    // the same bundle without per-floorplan fusion plans, for `fusion_shared`
    let shared = TractEngine::load(&bundle)?.with_intra_op_threads(threads).with_folded_floorplans(false);
    let load_s = t0.elapsed().as_secs_f64();
    let spec = engine.spec().clone();
    let inputs = Inputs::new(&engine)?;
    let mut out = std::io::stdout().lock();
    let ready = serde_json::json!({
        "ready": true,
        "bundle": bundle.display().to_string(),
        "model": spec.id,
        "load_s": load_s,
        "max_frames": spec.max_frames,
        // false for a fusion file too large to fold (then `fusion` and `fold` run the shared plan)
        "folds_floorplans": engine.folds_floorplans(),
        "intra_op_pool": engine.pooled_stage_names(),
    });
    writeln!(out, "{ready}")?;
    out.flush()?;
    for line in std::io::stdin().lock().lines() {
        let line = line?;
        let words: Vec<&str> = line.split_whitespace().collect();
        let reply = match words.as_slice() {
            ["quit"] | [] => break,
            ["run", stage, reps] => {
                let reps: usize = reps.parse()?;
                let mut ms = Vec::with_capacity(reps);
                let mut error = None;
                for _ in 0..reps {
                    let t = Instant::now();
                    if let Err(e) = run_stage(&engine, &shared, &inputs, stage) {
                        error = Some(e);
                        break;
                    }
                    ms.push(t.elapsed().as_secs_f64() * 1e3);
                }
                serde_json::json!({"stage": stage, "ms": ms, "error": error})
            }
            _ => serde_json::json!({"error": format!("unknown command {line:?}")}),
        };
        writeln!(out, "{reply}")?;
        out.flush()?;
    }
    Ok(())
}
