//! The encoders' 3x3 convolutions as direct convolutions.
//!
//! tract runs a convolution as a matrix product behind a lazy im2col: it
//! packs panels of the patch matrix on the fly and feeds them to its matrix
//! kernel. On the CNN encoders' 3x3 convolutions that ran at 20-27 G
//! multiply-adds a second on this host's cores, where a loop of nothing but
//! FMAs reaches 45. The patch matrix needs no packing at all: for one
//! kernel tap and one input channel, the inputs of neighbouring output
//! pixels are neighbouring floats of the (padded) input row. So the engine
//! replaces, when it loads an encoder, each 3x3, pad-1, stride-1 or -2
//! convolution of 32-bit floats with this op: the output in tiles of 16
//! output channels x 6 pixels of a row (the rest of the row in a narrower
//! one; 8 x 12 for the last 8 channels of a count not a multiple of 16),
//! the 12 accumulators in registers, each
//! step one tap of one input channel (the tile's weights for it, packed at
//! load in the order the loop reads them, times each pixel's input,
//! broadcast from the padded row). 30-42 G a second; the tiny image encoder
//! x0.74-0.78, the floorplan encoder x0.69 (`examples/conv_ab`). The bundle is
//! unchanged; the function is the same (each output the same products,
//! summed in another order).
//!
//! Only on x86-64 with AVX2 and FMA; elsewhere tract's convolution stays.

use tract_linalg::multithread::{current_tract_executor, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::conv::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::cnn::PaddingSpec;
use tract_onnx::tract_core::ops::nn::DataFormat;

pub(super) const LANES: usize = 8;
/// The widest tile: 2 vectors of output channels. (Tiles of 3 vectors x 4
/// pixels, 12 accumulators too, left one register for the broadcasts and
/// ran at half the rate.)
const MAX_VECTORS: usize = 2;
/// The most pixels of a row a tile holds: an output row must be as wide.
const MAX_PIXELS: usize = 12;

/// Pixels of a row per tile of `nv` vectors of output channels: 12
/// accumulators either way, which with the weights and the broadcast input
/// fit the 16 vector registers (a row's last tile may be narrower).
const fn pixels(nv: usize) -> usize {
    match nv {
        2 => 6,
        _ => 12,
    }
}

/// A row's tiles of pixels: (first pixel, pixels).
type RowTiles = Vec<(usize, usize)>;

/// The output channels cut into tiles: (first channel, vectors), widest first.
fn tiles(cout: usize) -> Vec<(usize, usize)> {
    let (mut v, mut oc0, mut out) = (cout / LANES, 0, Vec::new());
    while v > 0 {
        let t = v.min(MAX_VECTORS);
        out.push((oc0, t));
        oc0 += t * LANES;
        v -= t;
    }
    out
}

/// Eight weights, aligned so that no vector load of the weights crosses a
/// cache line.
#[derive(Debug, Clone, Copy)]
#[repr(C, align(32))]
pub(super) struct Vector(pub(super) [f32; LANES]);

impl Vector {
    pub(super) fn floats(v: &[Vector]) -> &[f32] {
        // SAFETY: Vector is repr(C) over [f32; LANES] with no padding
        // (32 bytes, align 32), so the slice is that many floats.
        unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<f32>(), v.len() * LANES) }
    }
}

/// A 3x3, pad-1 convolution of an `[n, cin, h, w]` (or `[cin, h, w]`) float
/// tensor, its weights packed per tile of output channels: for each tile,
/// input channel-major, then kernel row, then column, then the tile's
/// channels.
#[derive(Debug, Clone)]
pub struct DirectConv {
    pub cin: usize,
    pub cout: usize,
    pub stride: usize,
    pub h: usize,
    pub w: usize,
    packed: Arc<Vec<Vector>>,
    bias: Arc<Vec<f32>>,
    /// Negative sums written as 0 (a ReLU right after, taken in).
    relu: bool,
}

/// Equal where the geometry and the weights' bits are (tract compares ops
/// to merge identical nodes).
impl PartialEq for DirectConv {
    fn eq(&self, other: &Self) -> bool {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (self.cin, self.cout, self.stride, self.h, self.w, self.relu)
            == (other.cin, other.cout, other.stride, other.h, other.w, other.relu)
            && bits(Vector::floats(&self.packed)) == bits(Vector::floats(&other.packed))
            && bits(&self.bias) == bits(&other.bias)
    }
}

impl Eq for DirectConv {}

impl DirectConv {
    /// `weights` `[cout, cin, 3, 3]` (ONNX's order), `bias` `[cout]`.
    /// None where the CPU cannot run the kernel (`available`) or the shape
    /// is not one it serves: `cout` a multiple of 8, stride 1 or 2, an
    /// output row at least 12 pixels wide.
    pub fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        h: usize,
        w: usize,
        weights: &[f32],
        bias: &[f32],
    ) -> Option<Self> {
        if h == 0 || w == 0 || !available() {
            return None;
        }
        let op = DirectConv {
            cin,
            cout,
            stride,
            h,
            w,
            packed: Arc::new(Vec::new()),
            bias: Arc::new(bias.to_vec()),
            relu: false,
        };
        if cin == 0 || cout == 0 || cout % LANES != 0 || !(1..=2).contains(&stride) || op.out_w() < MAX_PIXELS {
            return None;
        }
        if weights.len() != cout * cin * 9 || bias.len() != cout {
            return None;
        }
        let mut packed = Vec::with_capacity(weights.len() / LANES);
        for (oc0, nv) in tiles(cout) {
            let lanes = nv * LANES;
            for c in 0..cin {
                for tap in 0..9 {
                    packed.extend(
                        (oc0..oc0 + lanes)
                            .step_by(LANES)
                            .map(|oc| Vector(std::array::from_fn(|l| weights[((oc + l) * cin + c) * 9 + tap]))),
                    );
                }
            }
        }
        Some(DirectConv { packed: Arc::new(packed), ..op })
    }

    /// The same with a ReLU after it taken in.
    pub fn with_relu(self) -> Self {
        DirectConv { relu: true, ..self }
    }

    pub fn relu(&self) -> bool {
        self.relu
    }

    pub fn out_h(&self) -> usize {
        (self.h - 1) / self.stride + 1
    }

    pub fn out_w(&self) -> usize {
        (self.w - 1) / self.stride + 1
    }

    /// The padded input's row length and plane size.
    fn padded(&self) -> (usize, usize) {
        let pw = self.w + 2;
        (pw, pw * (self.h + 2))
    }

    /// One image: `input` `[cin, h, w]` into `out` `[cout, out_h, out_w]`.
    /// `scratch` is reused for the padded copy of the input.
    pub fn run_image(&self, input: &[f32], out: &mut [f32], scratch: &mut Scratch) {
        let Scratch { padded: scratch, row } = scratch;
        let (pw, plane) = self.padded();
        assert_eq!(input.len(), self.cin * self.h * self.w, "input size");
        assert_eq!(out.len(), self.cout * self.out_h() * self.out_w(), "output size");
        scratch.clear();
        scratch.resize(self.cin * plane, 0.0);
        for c in 0..self.cin {
            for y in 0..self.h {
                let src = &input[(c * self.h + y) * self.w..][..self.w];
                scratch[c * plane + (y + 1) * pw + 1..][..self.w].copy_from_slice(src);
            }
        }
        let oh = self.out_h();
        let out = Rows(out.as_mut_ptr());
        let padded = scratch.as_slice();
        // On the intra-op pool where the engine runs the stage on one (a lone
        // frame on an idle server), the rows split between its threads; each
        // part writes its own rows of every output channel.
        let parts = match current_tract_executor() {
            Executor::MultiThread(pool) if oh >= 2 * pool.current_num_threads() => Some(pool),
            _ => None,
        };
        match parts {
            Some(pool) => {
                let n = pool.current_num_threads();
                pool.scope(|scope| {
                    for part in 0..n {
                        let ys = part * oh / n..(part + 1) * oh / n;
                        let out = &out;
                        // SAFETY: as below; the parts' rows do not overlap.
                        scope.spawn(move |_| unsafe { self.rows_into(padded, out, ys, &mut Vec::new()) });
                    }
                });
            }
            // SAFETY: `out` holds the op's whole output (checked above), and
            // `padded` its padded input.
            None => unsafe { self.rows_into(padded, &out, 0..oh, row) },
        }
    }

    /// Output rows `ys` of every channel into `out` from the padded input.
    ///
    /// # Safety
    /// `out` points at the op's whole output, `padded` is its padded input,
    /// and no other call writes rows `ys` at the same time.
    unsafe fn rows_into(&self, padded: &[f32], out: &Rows, ys: std::ops::Range<usize>, row: &mut Vec<f32>) {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the op is made only where the CPU has AVX2 and FMA
            // (`available`); the rest is the caller's.
            unsafe { avx2::run(self, padded, out.0, ys, row) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (padded, out, ys, row);
            unreachable!("DirectConv is made only on x86-64");
        }
    }
}

/// The output, written row by row by one or more threads.
struct Rows(*mut f32);

// SAFETY: the threads given it write disjoint rows (run_image).
unsafe impl Sync for Rows {}

/// Buffers `run_image` reuses from one image to the next: the padded input
/// and one output row's sums.
#[derive(Debug, Default)]
pub struct Scratch {
    padded: Vec<f32>,
    row: Vec<f32>,
}

thread_local! {
    /// The scratch of the ops run on this thread, kept from run to run: a
    /// padded input is up to a few hundred KB, which malloc serves with a
    /// fresh mapping each time, and its first touch of every page faults.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Whether this CPU runs the op.
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{pixels, tiles, DirectConv, Vector, LANES};

    /// # Safety
    /// AVX2 and FMA present; `padded` is the op's padded input, `out` its output.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(op: &DirectConv, padded: &[f32], out: *mut f32, ys: Range<usize>, row: &mut Vec<f32>) {
        match op.stride {
            1 => unsafe { rows::<1>(op, padded, out, ys, row) },
            _ => unsafe { rows::<2>(op, padded, out, ys, row) },
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows<const S: usize>(
        op: &DirectConv,
        padded: &[f32],
        out: *mut f32,
        ys: Range<usize>,
        row: &mut Vec<f32>,
    ) {
        let (pw, plane) = op.padded();
        let (oh, ow) = (op.out_h(), op.out_w());
        // each tap's offset in the padded input: read from memory in the
        // loop, so the compiler cannot see that neighbouring taps share
        // inputs (keeping those in registers spills the accumulators)
        let mut taps = [0usize; 9];
        for (t, o) in taps.iter_mut().enumerate() {
            *o = (t / 3) * pw + t % 3;
        }
        let taps = std::hint::black_box(taps);
        // per tile of channels, a row's tiles (start, pixels): of 16 channels,
        // 6 pixels each and the rest of the row in a narrower one; of 8, 12
        // pixels each, where the width is not a multiple of 12 the last
        // ending at the row's end and overlapping the one before (those
        // pixels computed twice, to the same sums)
        let plan: Vec<(usize, usize, super::RowTiles)> = tiles(op.cout)
            .into_iter()
            .map(|(oc0, nv)| {
                let np = pixels(nv);
                let row: Vec<(usize, usize)> = if nv == 2 {
                    (0..ow.div_ceil(np)).map(|t| (t * np, np.min(ow - t * np))).collect()
                } else {
                    (0..ow.div_ceil(np)).map(|t| ((t * np).min(ow - np), np)).collect()
                };
                (oc0, nv, row)
            })
            .collect();
        // one output row's sums, pixel-major ([ow][cout]): the tiles store
        // their vectors whole, and the row is written out channel by channel
        // once done (a tile writing its channels' rows of the output directly
        // writes to rows 4 KB apart, which share the L1 cache's sets)
        row.clear();
        row.resize(ow * op.cout, 0.0);
        let packed = Vector::floats(&op.packed);
        for oy in ys {
            for (oc0, nv, starts) in &plan {
                let (oc0, nv) = (*oc0, *nv);
                let w = packed[oc0 * op.cin * 9..].as_ptr();
                let bias = op.bias[oc0..].as_ptr();
                for &(ox, np) in starts {
                    let sums = row[ox * op.cout + oc0..].as_mut_ptr();
                    // SAFETY: the tile reads rows S*oy .. S*oy+2 and columns
                    // S*ox .. S*(ox+np-1)+2 of every padded plane, all inside
                    // them (out_w and out_h follow from h and w), the packed
                    // weights and the bias of the tile's channels, and writes
                    // the sums of its np pixels and 8 nv channels in the row.
                    unsafe {
                        let x = padded.as_ptr().add(S * oy * pw + S * ox);
                        let args = (w, x, op.cin, plane, &taps, bias, sums, op.cout);
                        match (nv, np) {
                            (2, 6) => tile::<2, 6, S>(args),
                            (2, 5) => tile::<2, 5, S>(args),
                            (2, 4) => tile::<2, 4, S>(args),
                            (2, 3) => tile::<2, 3, S>(args),
                            (2, 2) => tile::<2, 2, S>(args),
                            (2, _) => tile::<2, 1, S>(args),
                            _ => tile::<1, 12, S>(args),
                        }
                    }
                }
            }
            for oc in 0..op.cout {
                // SAFETY: row oy of channel oc, inside the output (the caller's)
                let dst = unsafe { std::slice::from_raw_parts_mut(out.add((oc * oh + oy) * ow), ow) };
                if op.relu {
                    for (ox, d) in dst.iter_mut().enumerate() {
                        *d = row[ox * op.cout + oc].max(0.0);
                    }
                } else {
                    for (ox, d) in dst.iter_mut().enumerate() {
                        *d = row[ox * op.cout + oc];
                    }
                }
            }
        }
    }

    /// A tile's weights, input, input channels, plane size, tap offsets,
    /// bias, where its sums go and their stride from pixel to pixel.
    type TileArgs<'a> = (*const f32, *const f32, usize, usize, &'a [usize; 9], *const f32, *mut f32, usize);

    /// One tile: `NV` vectors of output channels x `NP` pixels, the
    /// accumulators in registers from the bias on, summed over the input
    /// channels and taps, then stored pixel by pixel, `stride` floats apart.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const NV: usize, const NP: usize, const S: usize>(
        (w, x, cin, plane, taps, bias, sums, stride): TileArgs,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; NP];
            for a in acc.iter_mut() {
                for (v, a) in a.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(bias.add(v * LANES));
                }
            }
            let mut w = w;
            for c in 0..cin {
                let xc = x.add(c * plane);
                for &tap in taps {
                    let mut wv = [_mm256_setzero_ps(); NV];
                    for (v, wv) in wv.iter_mut().enumerate() {
                        *wv = _mm256_loadu_ps(w.add(v * LANES));
                    }
                    w = w.add(NV * LANES);
                    let xk = xc.add(tap);
                    for (p, a) in acc.iter_mut().enumerate() {
                        let b = _mm256_broadcast_ss(&*xk.add(p * S));
                        for v in 0..NV {
                            a[v] = _mm256_fmadd_ps(b, wv[v], a[v]);
                        }
                    }
                }
            }
            for (p, a) in acc.iter().enumerate() {
                for (v, a) in a.iter().enumerate() {
                    _mm256_storeu_ps(sums.add(p * stride + v * LANES), *a);
                }
            }
        }
    }
}

impl Op for DirectConv {
    fn name(&self) -> StaticName {
        "DirectConv3x3".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let relu = if self.relu { ", ReLU" } else { "" };
        Ok(vec![format!("{} -> {} channels, {}x{}, stride {}{relu}", self.cin, self.cout, self.h, self.w, self.stride)])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let shape = input.shape();
        let (n, image) = match shape {
            [n, image @ ..] if image.len() == 3 => (*n, image),
            image => (1, image),
        };
        ensure!(image == [self.cin, self.h, self.w], "DirectConv input {shape:?}");
        let x = input.try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        let (oh, ow) = (self.out_h(), self.out_w());
        // SAFETY: every element is written by run_image (each output
        // channel's rows and pixels are covered by the tiles).
        let out_shape = [n, self.cout, oh, ow];
        let out_shape = &out_shape[4 - shape.len()..];
        let mut y = unsafe { Tensor::uninitialized::<f32>(out_shape)? };
        {
            let mut plain = y.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            let (isz, osz) = (self.cin * self.h * self.w, self.cout * oh * ow);
            SCRATCH.with_borrow_mut(|scratch| {
                for i in 0..n {
                    self.run_image(&x[i * isz..][..isz], &mut out[i * osz..][..osz], scratch);
                }
            });
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for DirectConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let image = [self.cout.to_dim(), self.out_h().to_dim(), self.out_w().to_dim()];
        let shape: TVec<TDim> = match inputs[0].rank() {
            4 => std::iter::once(inputs[0].shape[0].clone()).chain(image).collect(),
            _ => image.into_iter().collect(),
        };
        Ok(tvec!(f32::fact(shape)))
    }

    fn cost(&self, inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let macs = self.cin * 9 * self.cout * self.out_h() * self.out_w();
        let n = if inputs[0].rank() == 4 { inputs[0].shape[0].clone() } else { 1.to_dim() };
        Ok(tvec!((Cost::FMA(f32::datum_type()), n * macs)))
    }

    as_op!();
}

/// The op for `node` where it is a convolution the kernel serves: 3x3,
/// explicit padding of 1 on every side, stride 1 or 2, undilated,
/// ungrouped, NCHW (or CHW) floats of known channels and sides, weights and bias
/// constants.
fn for_node(model: &TypedModel, node: &TypedNode) -> TractResult<Option<DirectConv>> {
    let Some(conv) = node.op_as::<Conv>() else { return Ok(None) };
    let spec = &conv.pool_spec;
    let ones = |v: &Option<TVec<usize>>| v.as_ref().is_none_or(|v| v.iter().all(|&d| d == 1));
    let pad_one = match &spec.padding {
        PaddingSpec::Explicit(b, a) | PaddingSpec::ExplicitOnnxPool(b, a, _) => {
            b.iter().chain(a.iter()).all(|&p| p == 1)
        }
        _ => false,
    };
    let stride = match spec.strides.as_deref() {
        None => 1,
        Some([a, b]) if a == b => *a,
        Some(_) => return Ok(None),
    };
    if conv.q_params.is_some()
        || conv.group != 1
        || conv.kernel_fmt != KernelFormat::OIHW
        || !matches!(spec.data_format, DataFormat::NCHW | DataFormat::CHW)
        || spec.kernel_shape.as_slice() != [3, 3]
        || !ones(&spec.dilations)
        || !pad_one
        || node.inputs.len() != 3
    {
        return Ok(None);
    }
    let input = model.outlet_fact(node.inputs[0])?;
    let batched = spec.data_format == DataFormat::NCHW;
    if input.datum_type != f32::datum_type() || input.rank() != 3 + usize::from(batched) {
        return Ok(None);
    }
    let Some(dims) =
        input.shape.iter().skip(usize::from(batched)).map(|d| d.to_usize().ok()).collect::<Option<Vec<_>>>()
    else {
        return Ok(None);
    };
    let (Some(kernel), Some(bias)) =
        (model.outlet_fact(node.inputs[1])?.konst.clone(), model.outlet_fact(node.inputs[2])?.konst.clone())
    else {
        return Ok(None);
    };
    let (cin, cout) = (spec.input_channels, spec.output_channels);
    if kernel.datum_type() != f32::datum_type() || kernel.shape() != [cout, cin, 3, 3] || dims[0] != cin {
        return Ok(None);
    }
    let kernel = kernel.try_as_plain_ram()?;
    let weights = kernel.as_slice::<f32>()?;
    let bias = bias.cast_to::<f32>()?;
    let bias = bias.try_as_plain_ram()?;
    let bias: Vec<f32> = match bias.as_slice::<f32>()? {
        [b] => vec![*b; cout],
        b if b.len() == cout => b.to_vec(),
        _ => return Ok(None),
    };
    Ok(DirectConv::new(cin, cout, stride, dims[1], dims[2], weights, &bias))
}

/// `model` decluttered (where tract's convolutions and products have their
/// weights and bias as constants) with the engine's direct kernels in: its
/// 3x3 convolutions replaced (`rewrite`), then its products with small
/// constant weights (`direct_matmul::rewrite`), then its layer norms and
/// softmaxes over the last axis (`direct_rows::rewrite`); as it is where
/// the CPU lacks AVX2 or FMA.
pub fn rewritten(model: TypedModel) -> TractResult<TypedModel> {
    if !available() {
        return Ok(model);
    }
    let mut model = model.into_decluttered()?;
    rewrite(&mut model)?;
    super::direct_matmul::rewrite(&mut model)?;
    super::direct_rows::rewrite(&mut model)?;
    Ok(model)
}

/// `model` optimised with the direct kernels in: decluttered once, the
/// rewrites (`rewritten`), then tract's optimisation (`into_optimized` would declutter the
/// graph a second time). The engine's way for every stage it rewrites, at
/// start-up and for each folded floorplan.
pub fn optimized(model: TypedModel) -> TractResult<TypedModel> {
    if !available() {
        return model.into_optimized();
    }
    let mut model = rewritten(model)?;
    model.optimize()?;
    Ok(model)
}

/// Replaces every convolution of `model` that `DirectConv` serves, with
/// the ReLU right after it where there is one; how many were replaced.
/// Nothing where the CPU lacks AVX2 or FMA.
pub fn rewrite(model: &mut TypedModel) -> TractResult<usize> {
    replace_each(model, |model, node| {
        let Some(op) = for_node(model, node)? else { return Ok(None) };
        Ok(Some(match super::direct_matmul::relu_after(model, node)? {
            Some(relu) => (op.with_relu(), relu),
            None => (op, node.id),
        }))
    })
}

/// The direct kernels' rewrite: for every node of `model` (in evaluation
/// order) that `take` gives an op for, the op is wired to the node's first
/// input and takes the place of the output of the node `take` names (the
/// node itself, or one after it that the op took in); how many were
/// replaced. Nothing where the CPU lacks AVX2 or FMA.
pub(super) fn replace_each<O: TypedOp>(
    model: &mut TypedModel,
    take: impl Fn(&TypedModel, &TypedNode) -> TractResult<Option<(O, usize)>>,
) -> TractResult<usize> {
    if !available() {
        return Ok(0);
    }
    let mut count = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some((op, last)) = take(model, node)? else { continue };
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let y = patch.wire_node(&node.name, op, &[x])?[0];
        patch.shunt_outside(model, OutletId::new(last, 0), y)?;
        patch.apply(model)?;
        count += 1;
    }
    Ok(count)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::binary::TypedBinOp;

    /// The convolution by its definition.
    fn reference(op: &DirectConv, weights: &[f32], bias: &[f32], x: &[f32]) -> Vec<f32> {
        let (h, w, s) = (op.h as isize, op.w as isize, op.stride as isize);
        let (oh, ow) = (op.out_h(), op.out_w());
        let mut out = vec![0.0f32; op.cout * oh * ow];
        for oc in 0..op.cout {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut sum = bias[oc] as f64;
                    for c in 0..op.cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (y, xx) = (oy as isize * s + ky - 1, ox as isize * s + kx - 1);
                                if (0..h).contains(&y) && (0..w).contains(&xx) {
                                    let v = x[(c * op.h + y as usize) * op.w + xx as usize];
                                    sum +=
                                        (weights[((oc * op.cin + c) * 3 + ky as usize) * 3 + kx as usize] * v) as f64;
                                }
                            }
                        }
                    }
                    out[(oc * oh + oy) * ow + ox] = if op.relu { sum.max(0.0) as f32 } else { sum as f32 };
                }
            }
        }
        out
    }

    /// The largest absolute difference, infinite where either side is NaN
    /// (an element left unwritten: the outputs start as NaN).
    pub(in crate::engine) fn worst_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len(), "outputs of different sizes");
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |w, d| if d.is_nan() { f32::INFINITY } else { w.max(d) })
    }

    /// Deterministic values in [-1, 1).
    pub(in crate::engine) fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    #[test]
    fn equals_the_convolution_by_its_definition() {
        if !available() {
            return;
        }
        // stride 1 and 2; tiles of 1 and 2 vectors of channels; widths that
        // are multiples of the tiles' pixels and widths that leave 1 to 5
        // pixels over; not square
        for (i, &(cin, cout, stride, h, w)) in [
            (3, 8, 1, 8, 12),
            (24, 24, 1, 8, 14),
            (24, 48, 2, 16, 24),
            (48, 16, 1, 7, 13),
            (5, 32, 2, 13, 25),
            (48, 48, 1, 32, 32),
            (40, 64, 2, 20, 30),
            (17, 56, 1, 5, 19),
            (8, 16, 1, 6, 16),
            (8, 16, 1, 6, 17),
        ]
        .iter()
        .enumerate()
        {
            let weights = noise(cout * cin * 9, 3 * i as u64 + 1);
            let bias = noise(cout, 3 * i as u64 + 2);
            let x = noise(2 * cin * h * w, 3 * i as u64 + 3);
            let op = DirectConv::new(cin, cout, stride, h, w, &weights, &bias).expect("served");
            // every other one with a ReLU taken in
            let op = if i % 2 == 1 { op.with_relu() } else { op };
            let out_len = cout * op.out_h() * op.out_w();
            let mut out = vec![f32::NAN; 2 * out_len];
            let mut scratch = Scratch::default();
            for n in 0..2 {
                let xi = &x[n * cin * h * w..][..cin * h * w];
                op.run_image(xi, &mut out[n * out_len..][..out_len], &mut scratch);
                let want = reference(&op, &weights, &bias, xi);
                let worst = worst_diff(&want, &out[n * out_len..][..out_len]);
                assert!(worst < 1e-4 * (cin as f32 * 9.0).sqrt(), "{cin}->{cout} s{stride} {h}x{w}: max diff {worst}");
            }
        }
    }

    #[test]
    fn on_the_intra_op_pool_the_rows_split_between_its_threads_to_the_same_sums() {
        if !available() {
            return;
        }
        use tract_linalg::multithread::multithread_tract_scope;
        let pool = Executor::multithread(2);
        for (cin, cout, stride, h, w) in [(24, 40, 1, 9, 14), (16, 32, 2, 17, 30), (8, 16, 1, 3, 12)] {
            let (weights, bias, x) = (noise(cout * cin * 9, 11), noise(cout, 12), noise(cin * h * w, 13));
            let op = DirectConv::new(cin, cout, stride, h, w, &weights, &bias).expect("served");
            let mut alone = vec![f32::NAN; cout * op.out_h() * op.out_w()];
            op.run_image(&x, &mut alone, &mut Scratch::default());
            let mut split = vec![f32::NAN; alone.len()];
            multithread_tract_scope(pool.clone(), || op.run_image(&x, &mut split, &mut Scratch::default()));
            // each output the same products in the same order, whichever thread sums them
            assert_eq!(alone, split, "{cin}->{cout} s{stride} {h}x{w}");
        }
    }

    #[test]
    fn the_tiny_image_encoders_3x3_convolutions_are_the_ones_replaced() {
        if !available() {
            return;
        }
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny/image_encoder.onnx");
        let (mut model, stem) =
            crate::engine::stem::parse(&crate::engine::tract::onnx_loader(), &path, None, 128).unwrap();
        model.set_input_fact(0, f32::fact(stem.expect("the stem is rewritten").shape()).into()).unwrap();
        let typed = rewritten(model.into_typed().unwrap()).unwrap();
        let count = |f: fn(&TypedNode) -> bool| typed.nodes().iter().filter(|n| f(n)).count();
        // 24 -> 48 and 48 -> 64 at stride 2, two 48 -> 48 and two 64 -> 64
        assert_eq!(count(|n| n.op_is::<DirectConv>()), 6);
        // and none is left to tract (the stem is a 1x1 over its patches since stem.rs)
        assert_eq!(count(|n| n.op_as::<Conv>().is_some_and(|c| c.pool_spec.kernel_shape.as_slice() == [3, 3])), 0);
        // the ReLU right after four of them taken in (the other two end in a
        // residual sum before theirs), none left after a direct one
        assert_eq!(count(|n| n.op_as::<DirectConv>().is_some_and(|c| c.relu())), 4);
        let relu_after_direct = |n: &TypedNode| {
            n.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<tract_onnx::tract_core::ops::math::Max>())
                && n.inputs.iter().any(|i| typed.node(i.node).op_is::<DirectConv>())
        };
        assert_eq!(typed.nodes().iter().filter(|n| relu_after_direct(n)).count(), 0);
        let (plain, direct) = crate::engine::direct_matmul::tests::stage("image_encoder.onnx", &[1, 3, 128, 128]);
        let worst = crate::engine::direct_matmul::tests::max_diff(plain, direct);
        assert!(worst < 1e-4, "max diff {worst}");
    }

    #[test]
    fn refuses_what_it_does_not_serve() {
        let (w, b) = (vec![0.0; 12 * 4 * 9], vec![0.0; 12]);
        assert!(DirectConv::new(4, 12, 1, 8, 8, &w, &b).is_none(), "12 output channels: not a multiple of 8");
        let (w, b) = (vec![0.0; 8 * 4 * 9], vec![0.0; 8]);
        assert!(DirectConv::new(4, 8, 3, 32, 32, &w, &b).is_none(), "stride 3");
        assert!(DirectConv::new(4, 8, 2, 8, 8, &w, &b).is_none(), "a 4-pixel output row is narrower than a tile");
        assert!(DirectConv::new(4, 8, 1, 8, 11, &w, &b).is_none(), "an 11-pixel output row too");
        assert_eq!(DirectConv::new(4, 8, 1, 8, 12, &w, &b).is_some(), available());
        assert!(DirectConv::new(4, 8, 1, 0, 12, &w, &b).is_none(), "no rows");
        assert!(DirectConv::new(4, 8, 1, 8, 8, &w[1..], &b).is_none(), "weights of the wrong size");
    }
}
