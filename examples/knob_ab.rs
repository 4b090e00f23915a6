//! Does a tract knob pay on one stage? The same ONNX stage file optimised
//! twice in one process, once as the engine does and once inside a
//! `KnobScope` of the given knobs (tract reads scopable knobs while it
//! optimises), then run alternately: ROUNDS rounds of REPS runs of each,
//! the order flipped every round, medians per round and the ratio. The
//! outputs of the two plans are compared too (a knob may only change speed).
//!
//!     cargo run --release --example knob_ab -- FILE.onnx SHAPE [SHAPE ...] --knob NAME=VALUE [--knob ...] [--rounds R] [--reps N]
//!
//! e.g. eager im2col for every 3x3 convolution of the image encoder:
//!
//!     knob_ab models/sloft-tiny/image_encoder.onnx 1x3x128x128 --knob TRACT_LAZY_IM2COL_MIN_KERNEL=100

use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::knobs::KnobScope;

mod common;
use common::{load_typed, median, noise, parse_shapes};

fn main() -> TractResult<()> {
    common::tune_heap();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (mut rounds, mut reps) = (8usize, 30usize);
    let mut knobs: Vec<(String, String)> = Vec::new();
    let mut positional = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let mut value = |flag: &str| it.next().cloned().ok_or_else(|| TractError::msg(format!("{flag} needs a value")));
        match a.as_str() {
            "--rounds" => rounds = value("--rounds")?.parse()?,
            "--reps" => reps = value("--reps")?.parse()?,
            "--knob" => {
                let kv = value("--knob")?;
                let (k, v) = kv.split_once('=').ok_or_else(|| TractError::msg("--knob takes NAME=VALUE"))?;
                knobs.push((k.to_string(), v.to_string()));
            }
            _ => positional.push(a.clone()),
        }
    }
    let (file, shapes) = positional
        .split_first()
        .ok_or_else(|| TractError::msg("usage: FILE.onnx SHAPE [SHAPE ...] --knob NAME=VALUE"))?;
    let given = parse_shapes(shapes)?;
    let typed = || load_typed(file, &given);
    let (model, shapes) = typed()?;
    let base = model.into_optimized()?.into_runnable()?;
    let scope = KnobScope::new(knobs.iter().map(|(k, v)| (k.as_str(), v.as_str())))?;
    let tuned = scope.enter(|| -> TractResult<_> { typed()?.0.into_optimized()?.into_runnable() })?;
    let inputs: TVec<TValue> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::from_shape(s, &noise(s.iter().product(), 7 + i as u64)).map(Into::into))
        .collect::<TractResult<_>>()?;

    let a = base.run(inputs.clone())?;
    let b = tuned.run(inputs.clone())?;
    let mut diff = 0f32;
    for (x, y) in a.iter().zip(b.iter()) {
        let (x, y) = (x.try_as_plain_ram()?, y.try_as_plain_ram()?);
        for (p, q) in x.as_slice::<f32>()?.iter().zip(y.as_slice::<f32>()?) {
            diff = diff.max((p - q).abs());
        }
    }
    println!(
        "{file}: plans {} / {} nodes; outputs max abs diff {diff:.2e}",
        base.model().nodes().len(),
        tuned.model().nodes().len()
    );
    let time = |plan: &std::sync::Arc<TypedRunnableModel>| -> TractResult<f64> {
        let mut v = Vec::with_capacity(reps);
        for _ in 0..reps {
            let t = Instant::now();
            plan.run(inputs.clone())?;
            v.push(t.elapsed().as_secs_f64() * 1e3);
        }
        Ok(median(v))
    };
    time(&base)?;
    time(&tuned)?;
    let mut ratios = Vec::new();
    println!("round  default ms  with knobs ms  ratio");
    for r in 0..rounds {
        let (d, k) = if r % 2 == 0 {
            let d = time(&base)?;
            (d, time(&tuned)?)
        } else {
            let k = time(&tuned)?;
            (time(&base)?, k)
        };
        ratios.push(k / d);
        println!("{r:>5}  {d:>10.3}  {k:>13.3}  {:>5.3}", k / d);
    }
    let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = ratios.iter().copied().fold(0.0, f64::max);
    println!("median ratio (with knobs / default) {:.3} (range {lo:.3}-{hi:.3})", median(ratios.clone()));
    Ok(())
}
