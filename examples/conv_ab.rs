//! A stage run both ways in one process, alternating run by run: as the
//! engine loaded it before its 3x3 convolutions became direct convolutions
//! (tract's own Conv), and with them (`floorloc::engine::direct_conv`).
//! Both with the stem rewritten where the file has one, as the engine does.
//! Prints how many convolutions were replaced, the medians, their ratio and
//! the largest difference between the two outputs. `--threads T`: both run
//! on a T-thread intra-op pool (what `--intra-op-threads` gives a lone frame).
//!
//!     cargo run --release --example conv_ab -- models/sloft-tiny/image_encoder.onnx 128 [--reps N] [--threads T]
//!     cargo run --release --example conv_ab -- models/sloft-tiny/floorplan_encoder.onnx 192

mod common;

use std::time::Instant;

use common::{flag, median, noise, tune_heap};
use floorloc::engine::{direct_conv, stem};
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    tune_heap();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (file, side) = match (args.first(), args.get(1).and_then(|s| s.parse::<usize>().ok())) {
        (Some(f), Some(s)) => (f.clone(), s),
        _ => return Err(TractError::msg("usage: conv_ab FILE.onnx SIDE [--reps N]")),
    };
    let reps: usize = flag(&args, "--reps", 300)?;
    let threads: usize = flag(&args, "--threads", 1)?;
    let executor = if threads > 1 { Executor::multithread(threads) } else { Executor::SingleThread };
    if !direct_conv::available() {
        return Err(TractError::msg("this CPU lacks AVX2 or FMA: the engine keeps tract's convolutions"));
    }
    let onnx = floorloc::engine::tract::onnx_loader();
    let (model, stem) = stem::parse(&onnx, file.as_ref(), None, side)?;
    let shape = stem.map_or_else(|| vec![1, 3, side, side], |s| s.shape().to_vec());
    let mut model = model;
    model.set_input_fact(0, f32::fact(&shape).into())?;
    let typed = model.into_typed()?;
    let direct = direct_conv::rewritten(typed.clone())?;
    let replaced = direct.nodes().iter().filter(|n| n.op_is::<direct_conv::DirectConv>()).count();
    let plain = typed.into_optimized()?.into_runnable()?;
    let direct = direct.into_optimized()?.into_runnable()?;

    let image = noise(3 * side * side, 7);
    let input = || -> TractResult<TValue> {
        Ok(match stem {
            Some(s) => s.tensor(&image)?.into(),
            None => Tensor::from_shape(&shape, &image)?.into(),
        })
    };
    let run_plain = |x: TValue| multithread_tract_scope(executor.clone(), || plain.run(tvec![x]));
    let run_direct = |x: TValue| multithread_tract_scope(executor.clone(), || direct.run(tvec![x]));
    let (a, b) = (run_plain(input()?)?, run_direct(input()?)?);
    let (a, b) = (a[0].try_as_plain_ram()?, b[0].try_as_plain_ram()?);
    let diff = a.as_slice::<f32>()?.iter().zip(b.as_slice::<f32>()?).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let (mut ta, mut tb): (Vec<f64>, Vec<f64>) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for _ in 0..reps {
        let t = Instant::now();
        run_plain(input()?)?;
        ta.push(t.elapsed().as_secs_f64() * 1e3);
        let t = Instant::now();
        run_direct(input()?)?;
        tb.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let (ma, mb) = (median(ta), median(tb));
    println!(
        "{file}: {replaced} convolutions direct; tract's Conv {ma:.3} ms, direct {mb:.3} ms (x{:.3}), {reps} alternating runs each on {threads} thread(s); outputs max abs diff {diff:.2e}",
        mb / ma
    );
    Ok(())
}
