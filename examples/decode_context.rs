//! What a frame's decode + preprocess costs where the server runs it: on an
//! inference thread, right after that thread ran the model stages for the
//! previous frame (its caches hold the encoders' weights, not the
//! decoder's), or right after it woke from waiting for work. Criterion times
//! the same call in a hot loop (`benches/preprocess.rs`); this example
//! alternates the three contexts on one thread and prints the medians.
//!
//!     cargo run --release --example decode_context -- models/sloft-tiny [ROUNDS]

use std::path::PathBuf;
use std::time::{Duration, Instant};

use floorloc::engine::decode::{decode, ImageLimits};
use floorloc::engine::preprocess::preprocess;
use floorloc::engine::tract::TractEngine;
use floorloc::engine::Engine;

mod common;
use common::median;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let bundle = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "models/sloft-tiny".into()));
    let rounds: usize = std::env::args().nth(2).map_or(Ok(200), |r| r.parse())?;
    let engine = TractEngine::load(&bundle)?.with_intra_op_threads(1);
    let spec = engine.spec().clone();
    let frame = std::fs::read(bundle.join("fixtures/frame_0.jpg"))?;
    let plan = std::fs::read(bundle.join("fixtures/floorplan.png"))?;
    let limits = ImageLimits { max_bytes: 32 << 20, max_side: 16384, max_pixels: 100_000_000 };
    let prepare = |bytes: &[u8], size| -> Result<_, Box<dyn std::error::Error>> {
        Ok(preprocess(&decode(bytes, &limits)?.rgb, size, &spec.normalize))
    };
    let plan_tokens = engine.encode_floorplan(&prepare(&plan, spec.floorplan_size)?)?;
    engine.prepare_floorplan(&plan_tokens);
    let timed = |f: &dyn Fn() -> Result<(), Box<dyn std::error::Error>>| -> Result<f64, Box<dyn std::error::Error>> {
        let t = Instant::now();
        f()?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    let decode_once = || prepare(&frame, spec.image_size).map(drop);
    let stages = || -> Result<(), Box<dyn std::error::Error>> {
        let input = prepare(&frame, spec.image_size)?;
        let tokens = engine.encode_images(&[&input])?;
        std::hint::black_box(engine.fuse(&[(&tokens[0], &plan_tokens)])?);
        Ok(())
    };
    for _ in 0..10 {
        stages()?;
    }
    let (mut hot, mut after_stages, mut after_sleep, mut stage_ms) = (vec![], vec![], vec![], vec![]);
    for _ in 0..rounds {
        decode_once()?;
        hot.push(timed(&decode_once)?);
        stage_ms.push(timed(&stages)?);
        after_stages.push(timed(&decode_once)?);
        std::thread::sleep(Duration::from_millis(20));
        after_sleep.push(timed(&decode_once)?);
    }
    println!("fixture frame decode + preprocess, {rounds} rounds, medians (ms):");
    println!("  hot (after another decode)        {:.3}", median(hot));
    println!("  after the model stages ran        {:.3}  (the stages: {:.2})", median(after_stages), median(stage_ms));
    println!("  after 20 ms asleep                {:.3}", median(after_sleep));
    Ok(())
}
