//! A stage run both ways in one process, alternating run by run: as tract
//! optimises it alone, and with the engine's direct kernels: its 3x3
//! convolutions as direct convolutions (`floorloc::engine::direct_conv`) and
//! its products with constant weights unpacked (`direct_matmul`), its layer
//! norms and softmaxes as one-pass row ops (`direct_rows`). Both with
//! the stem rewritten where the file has one, as the engine does. Prints
//! how many ops were replaced, the medians, their ratio and the largest
//! difference between the two outputs. `--threads T`: both run on a
//! T-thread intra-op pool (what `--intra-op-threads` gives a lone frame).
//!
//!     cargo run --release --example conv_ab -- models/sloft-tiny/image_encoder.onnx 128 [--reps N] [--threads T]
//!     cargo run --release --example conv_ab -- models/sloft-tiny/floorplan_encoder.onnx 192
//!     cargo run --release --example conv_ab -- models/sloft-tiny/sequence_aggregator.onnx 1x7x256x96
//!     cargo run --release --example conv_ab -- models/sloft-tiny/fusion.onnx 1x256x96 1x2304x96
//!
//! An encoder's input is given by its side (the image is square); other
//! stages' by each input's dims joined by `x`, in the file's input order.
//! `--products`: the first way has the direct convolutions too, so that the
//! comparison is of the products (and row ops) alone; `--rows`: the first
//! way has the direct convolutions and products too, so that it is of the
//! row ops alone.
//! `--const I`: input I becomes a constant of the graph, as the engine
//! folds a floorplan's tokens into the fusion stage (`... fusion.onnx
//! 1x256x96 1x2304x96 --const 1`).

mod common;

use std::time::Instant;

use common::{bake_input, flag, load_typed, median, noise, parse_shapes, tune_heap};
use floorloc::engine::{direct_conv, direct_matmul, direct_rows};
use tract_linalg::multithread::{multithread_tract_scope, Executor};
use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    tune_heap();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let file =
        args.first().cloned().ok_or_else(|| TractError::msg("usage: conv_ab FILE.onnx SIDE|SHAPE.. [--reps N]"))?;
    let reps: usize = flag(&args, "--reps", 300)?;
    let threads: usize = flag(&args, "--threads", 1)?;
    let executor = if threads > 1 { Executor::multithread(threads) } else { Executor::SingleThread };
    if !direct_conv::available() {
        return Err(TractError::msg("this CPU lacks AVX2 or FMA: the engine keeps tract's own kernels"));
    }
    let positional: Vec<String> = args[1..].iter().take_while(|a| !a.starts_with("--")).cloned().collect();
    let shapes = match positional.as_slice() {
        [side] if side.parse::<usize>().is_ok() => vec![vec![1, 3, side.parse()?, side.parse()?]],
        _ => parse_shapes(&positional)?,
    };
    let (mut typed, shapes) = load_typed(&file, &shapes)?;
    let values: Vec<Vec<f32>> =
        shapes.iter().enumerate().map(|(i, s)| noise(s.iter().product(), 7 + i as u64)).collect();
    let baked: Option<usize> = args.iter().any(|a| a == "--const").then(|| flag(&args, "--const", 0)).transpose()?;
    if let Some(slot) = baked {
        bake_input(&mut typed, slot, Tensor::from_shape(&shapes[slot], &values[slot])?)?;
    }
    let direct = direct_conv::rewritten(typed.clone())?;
    let count = |f: fn(&TypedNode) -> bool| direct.nodes().iter().filter(|n| f(n)).count();
    let convs = count(|n| n.op_is::<direct_conv::DirectConv>());
    let products = count(|n| n.op_is::<direct_matmul::DirectMatMul>());
    let rows = count(|n| n.op_is::<direct_rows::DirectRows>());
    let rows_only = args.iter().any(|a| a == "--rows");
    let products_only = rows_only || args.iter().any(|a| a == "--products");
    let plain = if products_only {
        let mut convs = typed.into_decluttered()?;
        direct_conv::rewrite(&mut convs)?;
        if rows_only {
            direct_matmul::rewrite(&mut convs)?;
        }
        convs
    } else {
        typed
    };
    let plain = plain.into_optimized()?.into_runnable()?;
    let direct = direct.into_optimized()?.into_runnable()?;

    let input = || -> TractResult<TVec<TValue>> {
        let given = shapes.iter().zip(&values).enumerate().filter(|(i, _)| Some(*i) != baked);
        given.map(|(_, (s, v))| Ok(Tensor::from_shape(s, v)?.into())).collect()
    };
    let run_plain = |x: TVec<TValue>| multithread_tract_scope(executor.clone(), || plain.run(x));
    let run_direct = |x: TVec<TValue>| multithread_tract_scope(executor.clone(), || direct.run(x));
    let (a, b) = (run_plain(input()?)?, run_direct(input()?)?);
    let mut diff = 0f32;
    for (a, b) in a.iter().zip(&b) {
        let (a, b) = (a.try_as_plain_ram()?, b.try_as_plain_ram()?);
        // NaN on either side (an element left unwritten) reads as infinite
        let worst = |w: f32, d: f32| if d.is_nan() { f32::INFINITY } else { w.max(d) };
        diff = a.as_slice::<f32>()?.iter().zip(b.as_slice::<f32>()?).map(|(x, y)| (x - y).abs()).fold(diff, worst);
    }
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
        "{file}: {convs} convolutions, {products} products and {rows} row ops direct; {} {ma:.3} ms, direct {mb:.3} ms (x{:.3}), {reps} alternating runs each on {threads} thread(s); outputs max abs diff {diff:.2e}",
        if rows_only {
            "convolutions and products direct, tract's row ops"
        } else if products_only {
            "convolutions direct, tract's products"
        } else {
            "tract's own"
        },
        mb / ma
    );
    Ok(())
}
