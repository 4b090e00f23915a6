//! An encoder run both ways in one process, alternating run by run: as its
//! file has it, and with its stem rewritten as the engine rewrites it
//! (`floorloc::engine::stem`; the patches gathered in each timed run, as the
//! engine gathers them). Prints the medians, their ratio and the largest
//! difference between the two outputs. Side by side in one run, so the
//! host's speed, which moves by half within minutes here, moves both alike.
//!
//!     cargo run --release --example stem_ab -- models/sloft-tiny/image_encoder.onnx 128 [--reps N]
//!     cargo run --release --example stem_ab -- models/sloft-tiny/floorplan_encoder.onnx 192

mod common;

use std::time::Instant;

use common::{flag, median, noise, tune_heap};
use floorloc::engine::stem;
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    tune_heap();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (file, side) = match (args.first(), args.get(1).and_then(|s| s.parse::<usize>().ok())) {
        (Some(f), Some(s)) => (f.clone(), s),
        _ => return Err(TractError::msg("usage: stem_ab FILE.onnx SIDE [--reps N]")),
    };
    let reps: usize = flag(&args, "--reps", 300)?;
    let onnx = floorloc::engine::tract::onnx_loader();
    let optimised = |mut model: InferenceModel, shape: &[usize]| -> TractResult<_> {
        model.set_input_fact(0, f32::fact(shape).into())?;
        model.into_typed()?.into_optimized()?.into_runnable()
    };
    let plain = optimised(onnx.model_for_path(&file)?, &[1, 3, side, side])?;
    let (model, stem) = stem::parse(&onnx, file.as_ref(), None, side)?;
    let stem =
        stem.ok_or_else(|| TractError::msg("this file's first convolution is not the stem the engine rewrites"))?;
    let rewritten = optimised(model, &stem.shape())?;

    let image = noise(3 * side * side, 7);
    let run_plain =
        || -> TractResult<TVec<TValue>> { plain.run(tvec![Tensor::from_shape(&[1, 3, side, side], &image)?.into()]) };
    let run_rewritten = || -> TractResult<TVec<TValue>> { rewritten.run(tvec![stem.tensor(&image)?.into()]) };
    let (a, b) = (run_plain()?, run_rewritten()?);
    let (a, b) = (a[0].try_as_plain_ram()?, b[0].try_as_plain_ram()?);
    let diff = a.as_slice::<f32>()?.iter().zip(b.as_slice::<f32>()?).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let (mut ta, mut tb): (Vec<f64>, Vec<f64>) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for _ in 0..reps {
        let t = Instant::now();
        run_plain()?;
        ta.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        run_rewritten()?;
        tb.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (ma, mb) = (median(ta), median(tb));
    println!(
        "{file}: as the file has it {ma:.3} ms, stem over patches {mb:.3} ms (x{:.3}), {reps} alternating runs each; outputs max abs diff {diff:.2e}",
        mb / ma
    );
    Ok(())
}
