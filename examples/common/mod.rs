//! What the examples share.

/// Uniform values in [-1, 1) from a fixed xorshift, so every run times the
/// same numbers.
#[allow(dead_code)]
pub fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// The value after `--name` in `args`, parsed; `default` when the flag is absent.
#[allow(dead_code)]
pub fn flag<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> tract_onnx::prelude::TractResult<T>
where
    T::Err: std::fmt::Display,
{
    use tract_onnx::prelude::TractError;
    match args.iter().position(|a| a == name) {
        None => Ok(default),
        Some(i) => {
            let v = args.get(i + 1).ok_or_else(|| TractError::msg(format!("{name} needs a value")))?;
            v.parse().map_err(|e| TractError::msg(format!("{name} {v}: {e}")))
        }
    }
}

/// The stepwise runs of the two stage tools allocate every node's output
/// afresh, and with glibc malloc's default thresholds those blocks (100-800
/// KB) were mapped and faulted in again on each run: the tiny image
/// encoder's per-node profile showed a 0.28 ms Pad and a 3.8-4.0 ms run
/// against the engine's 3.3-3.4 ms (`engine_bench`, which a plain run does
/// not slow so; the server's stages were the same either way). Keeping up to
/// 256 MiB of freed heap and serving blocks up to 32 MiB from it makes the
/// profile match a plain run (3.44-3.47 ms). `FLOORLOC_HEAP_RETAIN_MIB=0`
/// leaves malloc's defaults.
#[allow(dead_code)]
pub fn tune_heap() {
    let mib: usize = std::env::var("FLOORLOC_HEAP_RETAIN_MIB").ok().and_then(|v| v.parse().ok()).unwrap_or(256);
    if mib == 0 {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only stores the values under malloc's own lock.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, (32 << 20).min(mib << 20) as libc::c_int);
        libc::mallopt(libc::M_TRIM_THRESHOLD, (mib << 20).min(i32::MAX as usize) as libc::c_int);
    }
}

// The two stage tools (stage_profile, knob_ab) load one stage file alike;
// engine_bench goes through floorloc's engine and uses none of what follows.

/// Median of a non-empty sample.
#[allow(dead_code)]
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Input shapes given as dims joined by `x` (`1x256x96`).
#[allow(dead_code)]
pub fn parse_shapes(args: &[String]) -> tract_onnx::prelude::TractResult<Vec<Vec<usize>>> {
    Ok(args
        .iter()
        .map(|s| s.split('x').map(|d| d.parse::<usize>()).collect::<Result<Vec<_>, _>>())
        .collect::<Result<_, _>>()?)
}

/// One stage file typed the way floorloc's engine types it: value info and
/// output shapes ignored, the inputs given concrete shapes, an encoder's stem
/// rewritten to take patches. Also the shapes the inputs were typed with (an
/// image's `1x3xSxS` becomes its patches' `1x27xS/2xS/2` where the stem was
/// rewritten).
#[allow(dead_code)]
pub fn load_typed(
    file: &str,
    shapes: &[Vec<usize>],
) -> tract_onnx::prelude::TractResult<(tract_onnx::prelude::TypedModel, Vec<Vec<usize>>)> {
    use tract_onnx::prelude::*;
    let onnx = floorloc::engine::tract::onnx_loader();
    let mut shapes = shapes.to_vec();
    // an encoder's stem rewritten as the engine rewrites it, from the image's usual shape
    let (mut model, stem) = match shapes.first().map(Vec::as_slice) {
        Some(&[1, 3, h, w]) if h == w => floorloc::engine::stem::parse(&onnx, file.as_ref(), None, h)?,
        _ => (onnx.model_for_path(file)?, None),
    };
    if let Some(stem) = stem {
        shapes[0] = stem.shape().to_vec();
    }
    for (slot, shape) in shapes.iter().enumerate() {
        model.set_input_fact(slot, f32::fact(shape).into())?;
    }
    Ok((model.into_typed()?, shapes))
}

/// `typed` with input `slot` replaced by the constant `value` (as the
/// engine folds a floorplan's tokens into the fusion stage: tract folds
/// what depends on it alone and packs it once, at optimisation); the other
/// inputs stay.
#[allow(dead_code)]
pub fn bake_input(
    typed: &mut tract_onnx::prelude::TypedModel,
    slot: usize,
    value: tract_onnx::prelude::Tensor,
) -> tract_onnx::prelude::TractResult<()> {
    use tract_onnx::prelude::*;
    use tract_onnx::tract_core::internal::TypedModelPatch;
    let outlet = typed.input_outlets()?[slot];
    let mut patch = TypedModelPatch::default();
    let k = patch.add_const("baked_input", value)?;
    patch.shunt_outside(typed, outlet, k)?;
    patch.apply(typed)?;
    let rest: Vec<OutletId> = typed.input_outlets()?.iter().copied().filter(|o| *o != outlet).collect();
    typed.set_input_outlets(&rest)
}
