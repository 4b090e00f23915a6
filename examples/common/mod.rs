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
/// output shapes ignored, the inputs given concrete shapes.
#[allow(dead_code)]
pub fn load_typed(
    file: &str,
    shapes: &[Vec<usize>],
) -> tract_onnx::prelude::TractResult<tract_onnx::prelude::TypedModel> {
    use tract_onnx::prelude::*;
    let mut model =
        tract_onnx::onnx().with_ignore_value_info(true).with_ignore_output_shapes(true).model_for_path(file)?;
    for (slot, shape) in shapes.iter().enumerate() {
        model.set_input_fact(slot, f32::fact(shape).into())?;
    }
    model.into_typed()
}
