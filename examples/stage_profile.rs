//! Where tract spends a stage's time, op by op: one ONNX stage file loaded
//! the way floorloc's engine loads it (value info ignored, the inputs typed
//! with concrete shapes, optimised, made runnable), run REPS times on
//! pseudo-random inputs, each node timed. Prints the ops that took the most
//! (median per run over the repetitions), grouped by op name and one line
//! per node, so a graph change can be aimed at what costs and checked
//! against it.
//!
//!     cargo run --release --example stage_profile -- FILE.onnx SHAPE [SHAPE ...] [--reps N] [--top K] [--direct] [--graph] [--decluttered]
//!
//! `--direct`: the engine's direct kernels in, as it loads every stage (the
//! 3x3 convolutions, `floorloc::engine::direct_conv`, and the products with
//! small constant weights, `direct_matmul`; without it, tract's own).
//! `--graph`: also every node of the plan in order, with its inputs, its
//! output's shape and its median time, to see what a pattern looks like
//! once tract has optimised it; `--decluttered`: the same of the model
//! before tract's optimisation, as the engine's rewrites see it.
//!
//! SHAPE is one input's dims joined by `x`, in the file's input order, e.g.
//! for the tiny aggregator over 7 frames:
//!
//!     stage_profile models/sloft-tiny/sequence_aggregator.onnx 1x7x256x96
//!     stage_profile models/sloft-tiny/fusion.onnx 1x256x96 1x2304x96
//!
//! One thread (the engine's default); timings include the per-node
//! bookkeeping of a stepwise run, so their sum is a little above a plain run.

use std::collections::HashMap;
use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::{eval, SimpleState};

mod common;
use common::{load_typed, median, noise, parse_shapes};

fn main() -> TractResult<()> {
    common::tune_heap();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut reps = 20usize;
    let mut top = 25usize;
    let mut baked: Option<usize> = None;
    let mut direct = false;
    let mut graph = false;
    let mut decluttered = false;
    let mut positional = Vec::new();
    let mut it = args.iter();
    while let Some(a) = it.next() {
        match a.as_str() {
            "--reps" => reps = it.next().ok_or_else(|| TractError::msg("--reps needs a value"))?.parse()?,
            "--const" => baked = Some(it.next().ok_or_else(|| TractError::msg("--const needs a value"))?.parse()?),
            "--direct" => direct = true,
            "--graph" => graph = true,
            "--decluttered" => decluttered = true,
            "--top" => top = it.next().ok_or_else(|| TractError::msg("--top needs a value"))?.parse()?,
            _ => positional.push(a.clone()),
        }
    }
    let (file, shapes) =
        positional.split_first().ok_or_else(|| TractError::msg("usage: FILE.onnx SHAPE [SHAPE ...]"))?;
    let (mut typed, shapes) = load_typed(file, &parse_shapes(shapes)?)?;
    if direct {
        // the kernels the engine puts in (direct_conv.rs, direct_matmul.rs)
        typed = floorloc::engine::direct_conv::rewritten(typed)?;
    }
    let values: Vec<Tensor> = shapes
        .iter()
        .enumerate()
        .map(|(i, s)| Tensor::from_shape(s, &noise(s.iter().product(), 7 + i as u64)))
        .collect::<TractResult<_>>()?;
    if let Some(ci) = baked {
        common::bake_input(&mut typed, ci, values[ci].clone())?;
    }
    if decluttered {
        let model = if direct { typed.clone() } else { typed.clone().into_decluttered()? };
        println!("decluttered, in order");
        print_graph(&model, &model.eval_order()?, &HashMap::new());
    }
    let t_opt = Instant::now();
    let plan = typed.into_optimized()?.into_runnable()?;
    eprintln!("optimised in {:.0} ms", t_opt.elapsed().as_secs_f64() * 1e3);
    let inputs: TVec<TValue> =
        values.into_iter().enumerate().filter(|(i, _)| Some(*i) != baked).map(|(_, t)| t.into()).collect();

    let mut per_node: HashMap<usize, Vec<f64>> = HashMap::new();
    let mut names: HashMap<usize, (String, String)> = HashMap::new();
    let mut totals = Vec::with_capacity(reps);
    for rep in 0..=reps {
        let mut state = SimpleState::new(&plan)?;
        let mut times: Vec<(usize, f64)> = Vec::new();
        let t0 = Instant::now();
        state.run_plan_with_eval(inputs.clone(), |ctx, st, node, input| {
            let t = Instant::now();
            let r = eval(ctx, st, node, input);
            times.push((node.id, t.elapsed().as_secs_f64() * 1e3));
            if rep == 0 {
                names.insert(node.id, (node.op().name().to_string(), node.name.clone()));
            }
            r
        })?;
        let total = t0.elapsed().as_secs_f64() * 1e3;
        if rep == 0 {
            continue; // warm-up
        }
        totals.push(total);
        for (id, ms) in times {
            per_node.entry(id).or_default().push(ms);
        }
    }
    let nodes: Vec<(usize, f64)> = per_node.into_iter().map(|(id, v)| (id, median(v))).collect();
    if graph {
        println!("plan, in order");
        print_graph(plan.model(), plan.order_without_consts(), &nodes.iter().copied().collect());
    }
    let summed: f64 = nodes.iter().map(|(_, ms)| ms).sum();
    println!(
        "{file}: {} nodes, median run {:.3} ms (sum of node medians {summed:.3} ms), {reps} runs",
        nodes.len(),
        median(totals)
    );
    let mut by_op: HashMap<&str, (f64, usize)> = HashMap::new();
    for (id, ms) in &nodes {
        let e = by_op.entry(names[id].0.as_str()).or_default();
        e.0 += ms;
        e.1 += 1;
    }
    let mut by_op: Vec<_> = by_op.into_iter().collect();
    by_op.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0));
    println!("\nby op                              ms      share  nodes");
    for (op, (ms, n)) in by_op.iter().take(top) {
        println!("{op:<30} {ms:>8.3} {:>9.1}% {n:>6}", 100.0 * ms / summed);
    }
    let mut nodes = nodes;
    nodes.sort_by(|a, b| b.1.total_cmp(&a.1));
    println!("\nslowest nodes                                                  ms      share");
    for (id, ms) in nodes.iter().take(top) {
        let (op, name) = &names[id];
        let label = format!("#{id} {op} {name}");
        println!("{:<60} {ms:>8.3} {:>9.1}%", label.chars().take(60).collect::<String>(), 100.0 * ms / summed);
    }
    Ok(())
}

/// Each node of `model` in `order`: its op, its output's shape, its inputs,
/// and its median time where `ms` has one.
fn print_graph(model: &TypedModel, order: &[usize], ms: &HashMap<usize, f64>) {
    for &id in order {
        let node = &model.nodes()[id];
        let shape = node.outputs.first().map(|o| format!("{:?}", o.fact.shape)).unwrap_or_default();
        let inputs: Vec<String> = node.inputs.iter().map(|i| format!("#{}", i.node)).collect();
        let label: String = format!("#{id} {} {}", node.op().name(), node.name).chars().take(48).collect();
        let time = ms.get(&id).map(|t| format!("{t:.3}")).unwrap_or_default();
        println!("{label:<48} {time:>6}  {shape}  <- {}", inputs.join(" "));
    }
    println!();
}
