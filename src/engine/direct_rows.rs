//! Row ops over a tensor's last axis, one pass over each row: a softmax and
//! a layer norm.
//!
//! The stages write every softmax out for tract as `exp(x - max) / sum`
//! (`model.softmax` in the trainer: tract's own `Softmax` op cost ~8 us a
//! row), which tract runs as five ops (the row maximum, a subtraction, exp,
//! a sum, a reciprocal times the exponentials), each a pass over the tensor
//! into a fresh one: 0.18 ms for the sequence aggregator's attention
//! weights ([4, 256, 28]), against 1.4 M multiply-adds of products around
//! them. tract's `LayerNorm` copies its input when the input has another
//! reader (a residual stream always has) and calls two kernels a row: 0.073
//! ms for the aggregator's 256 x 96 tokens. Here each row is read once into
//! registers or L1 and written once: the maximum, then the exponentials and
//! their sum, then the scaling; or the mean, the variance and the
//! normalisation.
//!
//! The engine replaces, when it loads a stage (after the direct
//! convolutions and products, `direct_conv::rewritten`), each `LayerNorm`
//! over the last axis without its affine inputs (the exports fold the
//! scale and shift into the next linear layer) and each softmax chain over
//! the last axis (`softmax_for`). A softmax does not depend on the per-row
//! value subtracted before the exponentials, so the chain's own row maximum
//! (a `MaxPool`, over rows padded with -inf where the length is symbolic) is
//! not looked at: the op subtracts the true maximum, and the nodes that
//! computed the chain's are left without readers and pruned.
//!
//! Only on x86-64 with AVX2 and FMA (`direct_conv::available`); elsewhere
//! tract's ops stay.

use tract_linalg::multithread::{current_tract_executor, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::element_wise::{ElementWiseMiniOp, ElementWiseOp};
use tract_onnx::tract_core::ops::math::{Add, Exp, Mul, Recip, Sub};
use tract_onnx::tract_core::ops::nn::{LayerNorm, Reduce, Reducer};

use super::direct_conv::available;
use super::direct_matmul::binary_after;

/// What is done to each row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RowOp {
    /// `exp(x - max) / sum(exp(x - max))`
    Softmax,
    /// `(x - mean) / sqrt(variance + eps)`
    LayerNorm { eps: f32 },
}

/// A row op over the last axis, of `len` values a row.
#[derive(Clone, Debug, PartialEq)]
pub struct DirectRows {
    pub op: RowOp,
    pub len: usize,
    /// A layer norm's scale and shift per value of a row (the products and
    /// sums by constants right after it, taken in).
    pub affine: Option<Arc<Affine>>,
    /// A softmax whose rows lie along this axis of the input (not its
    /// last), written out with that axis last: the input of a `MoveAxis`
    /// that fed the chain, read in place.
    pub moved: Option<usize>,
}

impl Eq for DirectRows {}

/// `y * scale + shift`, value by value along a row.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

/// The longest rows a moved softmax takes (their vectors held on the stack).
const MOVED_MAX_LEN: usize = 32;

/// Below this many values a tensor is done on the calling thread: handing
/// rows to the intra-op pool costs more than they do.
const POOL_MIN_VALUES: usize = 1 << 16;

impl DirectRows {
    pub fn new(op: RowOp, len: usize) -> Self {
        DirectRows { op, len, affine: None, moved: None }
    }

    /// The output's shape for an input of `shape`: the same, or with the
    /// moved axis last.
    fn out_shape<D: Clone>(&self, shape: &[D]) -> TVec<D> {
        let mut out: TVec<D> = shape.into();
        if let Some(axis) = self.moved {
            let d = out.remove(axis);
            out.push(d);
        }
        out
    }

    /// A moved softmax: `x` `[outer, len, inner]` into `y` `[outer, inner, len]`.
    pub fn run_moved(&self, x: &[f32], inner: usize, y: &mut [f32]) {
        assert!(self.op == RowOp::Softmax && self.len <= MOVED_MAX_LEN, "a moved softmax of at most 32 values a row");
        assert!(inner > 0 && x.len() % (self.len * inner) == 0, "not a whole number of blocks");
        assert_eq!(x.len(), y.len(), "output size");
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the op is made only where the CPU has AVX2 and FMA (`available`).
            unsafe { avx2::moved_softmax(self.len, inner, x, y) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (x, y);
            unreachable!("DirectRows is made only on x86-64");
        }
    }

    /// `x`'s rows into `y` (both a whole number of rows).
    pub fn run(&self, x: &[f32], y: &mut [f32]) {
        assert!(self.len > 0 && x.len() % self.len == 0, "not a whole number of rows");
        assert_eq!(x.len(), y.len(), "output size");
        let rows = x.len() / self.len;
        match current_tract_executor() {
            Executor::MultiThread(pool) if x.len() >= POOL_MIN_VALUES && rows >= 2 * pool.current_num_threads() => {
                let parts = pool.current_num_threads();
                let mut rest = &mut *y;
                pool.scope(|scope| {
                    for part in 0..parts {
                        let rs = part * rows / parts..(part + 1) * rows / parts;
                        let (mine, tail) = rest.split_at_mut(rs.len() * self.len);
                        rest = tail;
                        let x = &x[rs.start * self.len..rs.end * self.len];
                        scope.spawn(move |_| self.rows_into(x, mine));
                    }
                });
            }
            _ => self.rows_into(x, y),
        }
    }

    fn rows_into(&self, x: &[f32], y: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the op is made only where the CPU has AVX2 and FMA (`available`).
            unsafe { avx2::rows(self.op, self.len, self.affine.as_deref(), x, y) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (x, y);
            unreachable!("DirectRows is made only on x86-64");
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{Affine, RowOp};

    const LANES: usize = 8;

    /// # Safety
    /// The CPU has AVX2 and FMA; `x` and `y` hold the same whole number of
    /// rows of `len`; `affine`'s vectors have `len` values.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows(op: RowOp, len: usize, affine: Option<&Affine>, x: &[f32], y: &mut [f32]) {
        // SAFETY (all calls): the CPU has AVX2 and FMA; the rows have `len` values
        unsafe {
            match (op, len.div_ceil(LANES)) {
                (RowOp::Softmax, 1) => short_softmax::<1>(len, x, y),
                (RowOp::Softmax, 2) => short_softmax::<2>(len, x, y),
                (RowOp::Softmax, 3) => short_softmax::<3>(len, x, y),
                (RowOp::Softmax, 4) => short_softmax::<4>(len, x, y),
                _ => {
                    for (x, y) in x.chunks_exact(len).zip(y.chunks_exact_mut(len)) {
                        match op {
                            RowOp::Softmax => softmax(x, y),
                            RowOp::LayerNorm { eps } => layer_norm(x, y, eps, affine),
                        }
                    }
                }
            }
        }
    }

    /// Softmax of rows of at most `V` vectors, each row held in registers:
    /// one load and one store per vector (rows of 8 to 32 values: the yaw
    /// bins, sub-cell pixels, room types of fusion, the aggregator's
    /// attention over its 28 summaries).
    #[target_feature(enable = "avx2,fma")]
    unsafe fn short_softmax<const V: usize>(len: usize, x: &[f32], y: &mut [f32]) {
        debug_assert!(len.div_ceil(LANES) == V);
        let rem = len - (V - 1) * LANES;
        let mask = tail_mask(rem);
        let fmask = _mm256_castsi256_ps(mask);
        let ninf = _mm256_set1_ps(f32::NEG_INFINITY);
        for (x, y) in x.chunks_exact(len).zip(y.chunks_exact_mut(len)) {
            let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
            // SAFETY: the first V - 1 vectors are whole in the row, the last
            // one's lanes beyond the row are masked
            unsafe {
                let mut v = [ninf; V];
                for (i, v) in v.iter_mut().enumerate().take(V - 1) {
                    *v = _mm256_loadu_ps(xp.add(i * LANES));
                }
                v[V - 1] = _mm256_blendv_ps(ninf, _mm256_maskload_ps(xp.add((V - 1) * LANES), mask), fmask);
                let m = v.iter().fold(ninf, |m, &v| _mm256_max_ps(m, v));
                let mv = _mm256_set1_ps(hmax(m));
                let mut s = _mm256_setzero_ps();
                for v in &mut v {
                    *v = exp_neg(_mm256_sub_ps(*v, mv));
                    s = _mm256_add_ps(s, *v);
                }
                let iv = _mm256_set1_ps(1.0 / hsum(s));
                for (i, v) in v.iter().enumerate().take(V - 1) {
                    _mm256_storeu_ps(yp.add(i * LANES), _mm256_mul_ps(*v, iv));
                }
                _mm256_maskstore_ps(yp.add((V - 1) * LANES), mask, _mm256_mul_ps(v[V - 1], iv));
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)))
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hmax(v: __m256) -> f32 {
        let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_max_ss(s, _mm_shuffle_ps(s, s, 1)))
    }

    /// Lanes below `n` (0..=8) all ones: the tail of a row as one vector.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tail_mask(n: usize) -> __m256i {
        _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
    }

    /// The row's vectors, the last one partial (`mask`'s lanes) unless the
    /// row is a whole number of vectors: (offset, mask or None).
    fn vectors(len: usize) -> impl Iterator<Item = (usize, Option<usize>)> {
        (0..len.div_ceil(LANES)).map(move |v| {
            let at = v * LANES;
            (at, (len - at < LANES).then_some(len - at))
        })
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn load(p: *const f32, tail: Option<usize>, fill: f32) -> __m256 {
        unsafe {
            match tail {
                None => _mm256_loadu_ps(p),
                Some(n) => {
                    let m = tail_mask(n);
                    _mm256_blendv_ps(_mm256_set1_ps(fill), _mm256_maskload_ps(p, m), _mm256_castsi256_ps(m))
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn store(p: *mut f32, tail: Option<usize>, v: __m256) {
        unsafe {
            match tail {
                None => _mm256_storeu_ps(p, v),
                Some(n) => _mm256_maskstore_ps(p, tail_mask(n), v),
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn softmax(x: &[f32], y: &mut [f32]) {
        let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
        // SAFETY: every vector's lanes lie in the row (the tail's are masked)
        unsafe {
            let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
            for (at, tail) in vectors(x.len()) {
                m = _mm256_max_ps(m, load(xp.add(at), tail, f32::NEG_INFINITY));
            }
            let mv = _mm256_set1_ps(hmax(m));
            let mut s = _mm256_setzero_ps();
            for (at, tail) in vectors(x.len()) {
                // the tail's missing lanes at -inf: e^-inf = 0 adds nothing
                let e = exp_neg(_mm256_sub_ps(load(xp.add(at), tail, f32::NEG_INFINITY), mv));
                store(yp.add(at), tail, e);
                s = _mm256_add_ps(s, e);
            }
            let iv = _mm256_set1_ps(1.0 / hsum(s));
            for (at, tail) in vectors(x.len()) {
                store(yp.add(at), tail, _mm256_mul_ps(load(yp.add(at), tail, 0.0), iv));
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn layer_norm(x: &[f32], y: &mut [f32], eps: f32, affine: Option<&Affine>) {
        let n = x.len() as f32;
        let (xp, yp) = (x.as_ptr(), y.as_mut_ptr());
        // SAFETY: as in softmax
        unsafe {
            let mut s = _mm256_setzero_ps();
            for (at, tail) in vectors(x.len()) {
                s = _mm256_add_ps(s, load(xp.add(at), tail, 0.0));
            }
            let mean = hsum(s) / n;
            let mv = _mm256_set1_ps(mean);
            let mut q = _mm256_setzero_ps();
            for (at, tail) in vectors(x.len()) {
                // the tail's missing lanes at the mean: no deviation
                let d = _mm256_sub_ps(load(xp.add(at), tail, mean), mv);
                q = _mm256_fmadd_ps(d, d, q);
            }
            let iv = _mm256_set1_ps(1.0 / (hsum(q) / n + eps).sqrt());
            for (at, tail) in vectors(x.len()) {
                let d = _mm256_sub_ps(load(xp.add(at), tail, mean), mv);
                let n = _mm256_mul_ps(d, iv);
                let v = match affine {
                    Some(a) => {
                        let (sp, bp) = (a.scale.as_ptr().add(at), a.shift.as_ptr().add(at));
                        _mm256_fmadd_ps(n, load(sp, tail, 0.0), load(bp, tail, 0.0))
                    }
                    None => n,
                };
                store(yp.add(at), tail, v);
            }
        }
    }

    /// Softmax along the middle axis of `x` `[outer, len, inner]`, 8 inner
    /// positions at a time (their `len` values one vector each: no
    /// horizontal sums), written to `y` `[outer, inner, len]`.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; `len <= 32`; `x` and `y` hold the same
    /// whole number of `len * inner` blocks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn moved_softmax(len: usize, inner: usize, x: &[f32], y: &mut [f32]) {
        let mut e = [_mm256_setzero_ps(); 32];
        let mut t = [[0f32; LANES]; 32];
        for (xb, yb) in x.chunks_exact(len * inner).zip(y.chunks_exact_mut(len * inner)) {
            for (i0, tail) in vectors(inner) {
                let lanes = tail.unwrap_or(LANES);
                // SAFETY: row l's lanes i0..i0+lanes lie in the block (the
                // tail's others are masked)
                unsafe {
                    let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
                    for (l, v) in e.iter_mut().enumerate().take(len) {
                        *v = load(xb.as_ptr().add(l * inner + i0), tail, 0.0);
                        m = _mm256_max_ps(m, *v);
                    }
                    let mut s = _mm256_setzero_ps();
                    for v in e.iter_mut().take(len) {
                        *v = exp_neg(_mm256_sub_ps(*v, m));
                        s = _mm256_add_ps(s, *v);
                    }
                    let inv = _mm256_div_ps(_mm256_set1_ps(1.0), s);
                    for (v, t) in e.iter().zip(t.iter_mut()).take(len) {
                        _mm256_storeu_ps(t.as_mut_ptr(), _mm256_mul_ps(*v, inv));
                    }
                }
                // each inner position's row, written out whole
                for lane in 0..lanes {
                    let row = &mut yb[(i0 + lane) * len..][..len];
                    for (l, v) in row.iter_mut().enumerate() {
                        *v = t[l][lane];
                    }
                }
            }
        }
    }

    /// e^x for x <= 0 (relative error ~1e-7; 0 below -87, so -inf gives 0):
    /// 2^k e^r with |r| <= ln 2 / 2 and a degree-6 polynomial, as
    /// `postprocess::exp_neg` lane by lane.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn exp_neg(x: __m256) -> __m256 {
        const LN2_HI: f32 = 0.693_359_4;
        const LN2_LO: f32 = -2.121_944_4e-4;
        let keep = _mm256_cmp_ps(x, _mm256_set1_ps(-87.0), _CMP_GE_OQ);
        let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.0)), _mm256_setzero_ps());
        let k = _mm256_round_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E)),
            _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC,
        );
        let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(k, _mm256_set1_ps(LN2_LO), r);
        let mut p = _mm256_set1_ps(1.987_569_2e-4);
        for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5] {
            p = _mm256_fmadd_ps(p, r, _mm256_set1_ps(c));
        }
        let e = _mm256_fmadd_ps(_mm256_mul_ps(p, r), r, _mm256_add_ps(r, _mm256_set1_ps(1.0)));
        let two_k =
            _mm256_castsi256_ps(_mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(k), _mm256_set1_epi32(127)), 23));
        _mm256_and_ps(_mm256_mul_ps(e, two_k), keep)
    }
}

impl Op for DirectRows {
    fn name(&self) -> StaticName {
        match self.op {
            RowOp::Softmax => "DirectSoftmax".into(),
            RowOp::LayerNorm { .. } => "DirectLayerNorm".into(),
        }
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let affine = if self.affine.is_some() { ", scale and shift" } else { "" };
        let moved = self.moved.map(|a| format!(", along axis {a}, written last")).unwrap_or_default();
        Ok(vec![format!("{:?} over rows of {}{affine}{moved}", self.op, self.len)])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectRows {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let shape = input.shape();
        let axis = self.moved.unwrap_or(shape.len().saturating_sub(1));
        ensure!(shape.get(axis) == Some(&self.len), "{} input {:?}", self.name(), shape);
        let x = input.try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        // SAFETY: every element is written by run / run_moved (every row, every value).
        let mut y = unsafe { Tensor::uninitialized::<f32>(&self.out_shape(shape))? };
        {
            let mut plain = y.try_as_plain_ram_mut()?;
            let out = plain.as_slice_mut::<f32>()?;
            match self.moved {
                Some(axis) => self.run_moved(x, shape[axis + 1..].iter().product(), out),
                None => self.run(x, out),
            }
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for DirectRows {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(self.out_shape(&inputs[0].shape))))
    }

    fn cost(&self, inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let count: TDim = inputs[0].shape.iter().product();
        Ok(tvec!((Cost::FMA(f32::datum_type()), count * 4)))
    }

    as_op!();
}

/// The last axis's length of a 32-bit float outlet, where it is known.
fn row_len(model: &TypedModel, outlet: OutletId) -> TractResult<Option<usize>> {
    let fact = model.outlet_fact(outlet)?;
    if fact.datum_type != f32::datum_type() || fact.konst.is_some() {
        return Ok(None);
    }
    Ok(fact.shape.last().and_then(|d| d.to_usize().ok()).filter(|&n| n > 0))
}

/// The op for a `LayerNorm` over the last axis without affine inputs, and
/// the last node it takes in: a product by constants along the last axis
/// right after it, then a sum of them (the scale and shift of a layer norm
/// that is a stage's output, not folded into a next layer).
fn layer_norm_for(model: &TypedModel, node: &TypedNode) -> TractResult<Option<(DirectRows, usize)>> {
    let Some(ln) = node.op_as::<LayerNorm>() else { return Ok(None) };
    let rank = model.outlet_fact(node.inputs[0])?.rank();
    if node.inputs.len() != 1 || ln.axis + 1 != rank {
        return Ok(None);
    }
    let Ok(eps) = ln.eps.cast_to_scalar::<f32>() else { return Ok(None) };
    let Some(len) = row_len(model, node.inputs[0])? else { return Ok(None) };
    let mut op = DirectRows::new(RowOp::LayerNorm { eps }, len);
    let Some((mul, scale)) = binary_after::<Mul>(model, node)? else { return Ok(Some((op, node.id))) };
    let Some(scale) = along_rows(&scale, len)? else { return Ok(Some((op, node.id))) };
    // the sum after the product, where it adds one constant per position too
    let shift = match binary_after::<Add>(model, model.node(mul))? {
        Some((add, k)) => along_rows(&k, len)?.map(|shift| (add, shift)),
        None => None,
    };
    let (last, shift) = shift.unwrap_or_else(|| (mul, vec![0.0; len]));
    op.affine = Some(Arc::new(Affine { scale, shift }));
    Ok(Some((op, last)))
}

/// A constant's `len` values where it is one value per position of a row
/// (shape `[.., 1, len]`, 32-bit floats).
fn along_rows(k: &Tensor, len: usize) -> TractResult<Option<Vec<f32>>> {
    let shape = k.shape();
    if k.datum_type() != f32::datum_type() || shape.last() != Some(&len) || shape.iter().rev().skip(1).any(|&d| d != 1)
    {
        return Ok(None);
    }
    Ok(Some(k.try_as_plain_ram()?.as_slice::<f32>()?.to_vec()))
}

fn element_wise_is<E: ElementWiseMiniOp>(node: &TypedNode) -> bool {
    node.op_as::<ElementWiseOp>().is_some_and(|e| e.0.is::<E>())
}

fn binary_is<B: BinMiniOp>(node: &TypedNode) -> bool {
    node.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<B>())
}

/// The op for a softmax chain over the last axis, anchored on its
/// subtraction, and the chain's last node (whose output it replaces):
/// `d = x - m` with `m` one value a row, `e = exp(d)` read by exactly a sum
/// over the last axis and a product, `r = recip(sum)` read by that product
/// alone, the product `e * r`. None of them but the last is a model output.
fn softmax_for(model: &TypedModel, node: &TypedNode) -> TractResult<Option<(DirectRows, usize)>> {
    if !binary_is::<Sub>(node) || node.inputs.len() != 2 {
        return Ok(None);
    }
    let Some(len) = row_len(model, node.inputs[0])? else { return Ok(None) };
    let (x, m) = (model.outlet_fact(node.inputs[0])?, model.outlet_fact(node.inputs[1])?);
    let rank = x.rank();
    let one_a_row = m.rank() == rank
        && m.shape[rank - 1] == 1.to_dim()
        && m.shape.iter().zip(x.shape.iter()).take(rank - 1).all(|(a, b)| a == b);
    if !one_a_row || node.outputs[0].fact.shape != x.shape {
        return Ok(None);
    }
    let is_output = |id: usize| model.outputs.iter().any(|o| o.node == id);
    let Some(exp) = model.single_succ(node.id)? else { return Ok(None) };
    if is_output(node.id) || !element_wise_is::<Exp>(exp) || is_output(exp.id) {
        return Ok(None);
    }
    let readers: Vec<&TypedNode> = exp.outputs[0].successors.iter().map(|s| model.node(s.node)).collect();
    if readers.len() != 2 {
        return Ok(None);
    }
    let sum = readers
        .iter()
        .find(|n| n.op_as::<Reduce>().is_some_and(|r| r.reducer == Reducer::Sum && *r.axes == [rank - 1]));
    let Some(sum) = sum else { return Ok(None) };
    let Some(recip) = model.single_succ(sum.id)? else { return Ok(None) };
    if is_output(sum.id) || !element_wise_is::<Recip>(recip) || is_output(recip.id) {
        return Ok(None);
    }
    let Some(mul) = model.single_succ(recip.id)? else { return Ok(None) };
    let takes = |id: usize| mul.inputs.iter().any(|i| i.node == id);
    let the_other = readers.iter().any(|n| n.id == mul.id);
    if !binary_is::<Mul>(mul) || mul.inputs.len() != 2 || !takes(exp.id) || !takes(recip.id) || !the_other {
        return Ok(None);
    }
    // a chain replaced before (from its MoveAxis) is still there, unread
    if mul.outputs[0].fact.shape != x.shape || (mul.outputs[0].successors.is_empty() && !is_output(mul.id)) {
        return Ok(None);
    }
    Ok(Some((DirectRows::new(RowOp::Softmax, len), mul.id)))
}

/// The op for a `MoveAxis` of an axis to the last place whose output is a
/// softmax chain's input (`softmax_for`), and the chain's last node: the
/// softmax read along that axis of the MoveAxis's input, in place, and
/// written with the axis last, as the chain's output lies (fusion's yaw
/// bins per cell: [12, 2304] moved to [2304, 12], 0.03-0.04 ms, then rows of
/// 12, 0.06-0.09 ms).
fn moved_softmax_for(model: &TypedModel, node: &TypedNode) -> TractResult<Option<(DirectRows, usize)>> {
    let Some(AxisOp::Move(from, to)) = node.op_as::<AxisOp>() else { return Ok(None) };
    let input = model.outlet_fact(node.inputs[0])?;
    let rank = input.rank();
    if *to + 1 != rank || *from + 1 >= rank || input.shape.iter().any(|d| d.to_usize().is_err()) {
        return Ok(None);
    }
    for succ in &node.outputs[0].successors {
        let sub = model.node(succ.node);
        if sub.inputs.first() != Some(&OutletId::new(node.id, 0)) {
            continue;
        }
        if let Some((op, last)) = softmax_for(model, sub)? {
            if op.len > MOVED_MAX_LEN {
                return Ok(None);
            }
            return Ok(Some((DirectRows { moved: Some(*from), ..op }, last)));
        }
    }
    Ok(None)
}

/// Replaces every layer norm and softmax chain of a decluttered `model`
/// over the last axis (`layer_norm_for`, `softmax_for`); how many were
/// replaced. Nothing where the CPU lacks AVX2 or FMA.
pub fn rewrite(model: &mut TypedModel) -> TractResult<usize> {
    if !available() {
        return Ok(0);
    }
    super::direct_conv::replace_each(model, |model, node| {
        if let Some(taken) = layer_norm_for(model, node)? {
            return Ok(Some(taken));
        }
        if let Some(taken) = moved_softmax_for(model, node)? {
            return Ok(Some(taken));
        }
        softmax_for(model, node)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::direct_conv::tests::{noise, worst_diff};
    use crate::engine::direct_matmul::tests::{max_diff, stage, stage_of};
    use tract_onnx::tract_core::ops::math;

    fn reference(op: RowOp, len: usize, x: &[f32]) -> Vec<f32> {
        x.chunks(len)
            .flat_map(|row| {
                let row: Vec<f64> = row.iter().map(|&v| v as f64).collect();
                match op {
                    RowOp::Softmax => {
                        let max = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        let e: Vec<f64> = row.iter().map(|v| (v - max).exp()).collect();
                        let s: f64 = e.iter().sum();
                        e.into_iter().map(|v| (v / s) as f32).collect::<Vec<_>>()
                    }
                    RowOp::LayerNorm { eps } => {
                        let n = row.len() as f64;
                        let mean = row.iter().sum::<f64>() / n;
                        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
                        row.iter().map(|v| ((v - mean) / (var + eps as f64).sqrt()) as f32).collect()
                    }
                }
            })
            .collect()
    }

    #[test]
    fn equals_the_row_ops_by_their_definition() {
        if !available() {
            return;
        }
        // rows of whole vectors, with a tail of 1 to 7, shorter than a vector;
        // values spread wide (exponentials that underflow) and offset (a mean
        // far from 0)
        for (i, &(rows, len, scale, offset)) in [
            (256, 96, 1.0, 0.0),
            (1024, 28, 8.0, 3.0),
            (5, 12, 30.0, -2.0),
            (3, 5, 1.0, 100.0),
            (2, 1, 1.0, 0.0),
            (7, 256, 0.1, 0.0),
        ]
        .iter()
        .enumerate()
        {
            let x: Vec<f32> = noise(rows * len, 40 + i as u64).iter().map(|v| v * scale + offset).collect();
            for op in [RowOp::Softmax, RowOp::LayerNorm { eps: 1e-5 }] {
                let want = reference(op, len, &x);
                let mut got = vec![f32::NAN; x.len()];
                DirectRows::new(op, len).run(&x, &mut got);
                let worst = worst_diff(&got, &want);
                let tol = if op == RowOp::Softmax { 1e-6 } else { 2e-5 };
                assert!(worst < tol, "{op:?} {rows}x{len}: {worst}");
            }
        }
    }

    #[test]
    fn padding_at_minus_infinity_weighs_nothing() {
        if !available() {
            return;
        }
        let x = [0.5, f32::NEG_INFINITY, -1.0, f32::NEG_INFINITY, 2.0, 0.0, f32::NEG_INFINITY, -90.0, 1.0, 0.25];
        let mut y = [f32::NAN; 10];
        DirectRows::new(RowOp::Softmax, 10).run(&x, &mut y);
        for i in [1, 3, 6] {
            assert_eq!(y[i], 0.0);
        }
        let finite: Vec<f32> = x.iter().map(|&v| if v.is_finite() { v } else { -1e30 }).collect();
        assert!(worst_diff(&y, &reference(RowOp::Softmax, 10, &finite)) < 1e-6);
    }

    #[test]
    fn the_pool_splits_rows_as_one_thread_does() {
        if !available() {
            return;
        }
        let (rows, len) = (1000, 96);
        let x = noise(rows * len, 9);
        for op in [RowOp::Softmax, RowOp::LayerNorm { eps: 1e-6 }] {
            let op = DirectRows::new(op, len);
            let mut one = vec![f32::NAN; x.len()];
            op.run(&x, &mut one);
            let mut two = vec![f32::NAN; x.len()];
            let pool = Executor::multithread(2);
            tract_linalg::multithread::multithread_tract_scope(pool, || op.run(&x, &mut two));
            assert_eq!(one, two);
        }
    }

    #[test]
    fn the_tiny_aggregators_norms_and_softmaxes_are_replaced_and_answer_alike() {
        if !available() {
            return;
        }
        let rows = |op: RowOp| move |n: &TypedNode| n.op_as::<DirectRows>().is_some_and(|d| d.op == op);
        let plain = |n: &TypedNode| n.op_is::<LayerNorm>() || element_wise_is::<Exp>(n) || element_wise_is::<Recip>(n);
        // the read over seven frames' summaries and three's (28 and 12 to attend to)
        for frames in [7, 3] {
            let (typed, direct) = stage_of("sequence_aggregator.onnx", &[&[1, 256, 96], &[1, frames, 4, 96]]);
            let count = |f: &dyn Fn(&TypedNode) -> bool| direct.nodes().iter().filter(|n| f(n)).count();
            // the query's and the summaries' layer norms, the attention's softmax
            assert_eq!(count(&rows(RowOp::LayerNorm { eps: 1e-5 })), 2);
            assert_eq!(count(&rows(RowOp::Softmax)), 1);
            assert_eq!(count(&plain), 0);
            let worst = max_diff(typed, direct);
            assert!(worst < 1e-5, "{frames} frames: max diff {worst}");
        }
        // a frame's summaries: the pooling weights' softmax
        let (typed, direct) = stage("sequence_summaries.onnx", &[1, 256, 96]);
        assert_eq!(direct.nodes().iter().filter(|n| rows(RowOp::Softmax)(n)).count(), 1);
        assert_eq!(direct.nodes().iter().filter(|n| plain(n)).count(), 0);
        let worst = max_diff(typed, direct);
        assert!(worst < 1e-5, "summaries: max diff {worst}");
    }

    /// A softmax chain over `x` [4, 6] along `axis`, with `extra` a third
    /// reader of its exponentials; the model and the chain's subtraction.
    fn chain(axis: usize, extra: bool) -> (TypedModel, usize) {
        let mut m = TypedModel::default();
        let x = m.add_source("x", f32::fact([4, 6])).unwrap();
        let max = m.wire_node("max", Reduce::new(tvec![axis], Reducer::Max), &[x]).unwrap()[0];
        let d = m.wire_node("sub", math::sub(), &[x, max]).unwrap()[0];
        let e = m.wire_node("exp", math::exp(), &[d]).unwrap()[0];
        let s = m.wire_node("sum", Reduce::new(tvec![axis], Reducer::Sum), &[e]).unwrap()[0];
        let r = m.wire_node("recip", math::recip(), &[s]).unwrap()[0];
        let y = m.wire_node("mul", math::mul(), &[e, r]).unwrap()[0];
        let mut outputs = vec![y];
        if extra {
            outputs.push(m.wire_node("log", math::ln(), &[e]).unwrap()[0]);
        }
        m.select_output_outlets(&outputs).unwrap();
        (m, d.node)
    }

    #[test]
    fn softmax_for_takes_the_chain_over_the_last_axis_only() {
        let (m, sub) = chain(1, false);
        let (op, last) = softmax_for(&m, m.node(sub)).unwrap().expect("over the last axis");
        assert_eq!((op, m.node(last).name.as_str()), (DirectRows::new(RowOp::Softmax, 6), "mul"));
        // over the first axis; the exponentials read by another node too
        for (axis, extra) in [(0, false), (1, true)] {
            let (m, sub) = chain(axis, extra);
            assert!(softmax_for(&m, m.node(sub)).unwrap().is_none(), "axis {axis}, extra {extra}");
        }
        if !available() {
            return;
        }
        // rewritten, the chain is one op and answers as tract's did
        let (m, _) = chain(1, false);
        let mut direct = m.clone();
        assert_eq!(rewrite(&mut direct).unwrap(), 1);
        let direct = direct.into_decluttered().unwrap();
        assert_eq!(direct.nodes().iter().filter(|n| n.op_is::<DirectRows>()).count(), 1);
        assert_eq!(direct.nodes().len(), 2, "the chain's maximum is left without readers and pruned");
        assert!(max_diff(m, direct) < 1e-6);
    }

    #[test]
    fn a_layer_norms_scale_and_shift_are_taken_in() {
        if !available() {
            return;
        }
        // a row with a tail; the scale and shift value by value
        let (rows, len) = (7, 20);
        let x = noise(rows * len, 3);
        let (scale, shift) = (noise(len, 4), noise(len, 5));
        let affine = Some(Arc::new(Affine { scale: scale.clone(), shift: shift.clone() }));
        let op = DirectRows { affine, ..DirectRows::new(RowOp::LayerNorm { eps: 1e-5 }, len) };
        let mut got = vec![f32::NAN; x.len()];
        op.run(&x, &mut got);
        let want: Vec<f32> =
            reference(op.op, len, &x).iter().enumerate().map(|(i, v)| v * scale[i % len] + shift[i % len]).collect();
        assert!(worst_diff(&got, &want) < 2e-5);
        // the image encoder's final layer norm (its output): replaced with
        // its scale and shift, the stage's output now the op's
        let (typed, direct) = stage("image_encoder.onnx", &[1, 3, 128, 128]);
        let ops: Vec<&DirectRows> = direct.nodes().iter().filter_map(|n| n.op_as::<DirectRows>()).collect();
        assert_eq!(ops.len(), 1);
        assert!(ops[0].affine.as_ref().is_some_and(|a| a.scale.len() == 96 && a.scale.iter().any(|&v| v != 1.0)));
        assert!(direct.node(direct.outputs[0].node).op_is::<DirectRows>());
        let worst = max_diff(typed, direct);
        assert!(worst < 1e-4, "max diff {worst}");
    }

    #[test]
    fn a_moved_softmax_reads_its_axis_in_place_and_writes_it_last() {
        if !available() {
            return;
        }
        // [outer 3, len 12, inner 21]: 2 whole vectors of inner positions and a tail of 5
        let (outer, len, inner) = (3, 12, 21);
        let x: Vec<f32> = noise(outer * len * inner, 17).iter().map(|v| v * 6.0).collect();
        let op = DirectRows { moved: Some(1), ..DirectRows::new(RowOp::Softmax, len) };
        let mut got = vec![f32::NAN; x.len()];
        op.run_moved(&x, inner, &mut got);
        // the input moved by hand, then the softmax over its rows
        let mut moved = vec![0.0; x.len()];
        for o in 0..outer {
            for l in 0..len {
                for i in 0..inner {
                    moved[(o * inner + i) * len + l] = x[(o * len + l) * inner + i];
                }
            }
        }
        assert!(worst_diff(&got, &reference(RowOp::Softmax, len, &moved)) < 1e-6);
    }

    #[test]
    fn fusions_yaw_bins_softmax_is_read_in_place_and_answers_alike() {
        if !available() {
            return;
        }
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny/fusion.onnx");
        let mut model = crate::engine::tract::onnx_loader().model_for_path(&path).unwrap();
        let shapes = [[1, 256, 96], [1, 2304, 96]];
        for (i, shape) in shapes.iter().enumerate() {
            model.set_input_fact(i, f32::fact(shape).into()).unwrap();
        }
        let typed = model.into_typed().unwrap();
        let direct = crate::engine::direct_conv::rewritten(typed.clone()).unwrap();
        let moved: Vec<&DirectRows> =
            direct.nodes().iter().filter_map(|n| n.op_as::<DirectRows>()).filter(|d| d.moved.is_some()).collect();
        assert_eq!(moved.len(), 1, "the per-cell yaw bins");
        assert_eq!(moved[0].len, 12);
        let inputs: TVec<TValue> = shapes
            .iter()
            .enumerate()
            .map(|(i, s)| Tensor::from_shape(s, &noise(s.iter().product(), 30 + i as u64)).unwrap().into())
            .collect();
        let run = |m: TypedModel| m.into_optimized().unwrap().into_runnable().unwrap().run(inputs.clone()).unwrap();
        let (a, b) = (run(typed), run(direct));
        for (a, b) in a.iter().zip(&b) {
            let (a, b) = (a.try_as_plain_ram().unwrap(), b.try_as_plain_ram().unwrap());
            let worst = worst_diff(a.as_slice::<f32>().unwrap(), b.as_slice::<f32>().unwrap());
            assert!(worst < 1e-4, "max diff {worst}");
        }
    }
}
