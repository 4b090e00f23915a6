//! Products of activations with constant weight matrices, without packing
//! the activations.
//!
//! tract runs a `tokens x K` times `K x N` product (a linear layer over a
//! stage's tokens) by packing panels of the activations, every run, into
//! the layout its matrix kernel reads, then running that kernel; on the
//! sequence aggregator's linear layers (256 tokens, K and N 96 or 192) the
//! packing was a fifth of the stage and the products ran at 15-24 G
//! multiply-adds a second. The kernel here reads the activations as they
//! lie: a tile of 6 rows x 16 output columns keeps its 12 sums in
//! registers; each step over K loads the tile's two weight vectors (packed
//! at load, K-major per block of 16 columns, 32-byte aligned) and
//! broadcasts each row's activation straight from its row. The engine
//! replaces, when it loads a stage, each einsum that is such a product
//! (`for_node`): one input the activations (any leading axes, contracted
//! ones last), the other a constant `[K.., N]` with N a multiple of 8, the
//! output the activations' free axes then N (axes of size 1 anywhere). The
//! same products, summed in another order.
//!
//! Only on x86-64 with AVX2 and FMA (`direct_conv::available`); elsewhere
//! tract's product stays.

use tract_linalg::multithread::{current_tract_executor, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::Add;

use super::direct_conv::{available, Vector, LANES};

/// Rows of a tile: with 2 vectors of columns, 12 accumulators, which with
/// the two weight vectors and a broadcast fit the 16 vector registers.
const ROWS: usize = 6;

/// The activations' rows a kernel pass keeps in the L1 cache (32 KB here,
/// the rest for the weights' block and the output).
const CHUNK_BYTES: usize = 16 << 10;

/// `y[M, N] = x[M, K] w[K, N]` with `w` packed per block of columns: for
/// each block of 16 (the last one 8 where the columns are not a multiple of
/// 16), K rows of the block's columns. N not a multiple of 8 is padded with
/// zero columns; the output is either `[M, N]` or, where the einsum puts N
/// before the activations' last free axis (of size I), `[M / I, N, I]`.
#[derive(Debug, Clone)]
pub struct DirectMatMul {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    /// The output's shape (the product's `[M, N]` with the einsum's axes).
    shape: TVec<usize>,
    /// N padded to a multiple of 8: the columns the kernel computes.
    cols: usize,
    /// `Some(I)`: the output is `[M / I, N, I]`.
    inner: Option<usize>,
    packed: Arc<Vec<Vector>>,
    /// Added to every row (`[n]`; zeros where the product has none).
    bias: Arc<Vec<f32>>,
}

/// Equal where the shapes and the weights' bits are (tract compares ops to
/// merge identical nodes).
impl PartialEq for DirectMatMul {
    fn eq(&self, other: &Self) -> bool {
        let bits = |v: &[Vector]| Vector::floats(v).iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let bias = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (self.m, self.k, self.n, &self.shape, self.inner) == (other.m, other.k, other.n, &other.shape, other.inner)
            && bits(&self.packed) == bits(&other.packed)
            && bias(&self.bias) == bias(&other.bias)
    }
}

impl Eq for DirectMatMul {}

/// The column blocks: (first column, vectors), 2 vectors each, the last 1
/// where N is an odd number of vectors.
fn blocks(n: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..n / LANES).step_by(2).map(move |v| (v * LANES, (n / LANES - v).min(2)))
}

impl DirectMatMul {
    /// `weights` `[k, n]` row-major, `bias` `[n]` or none; `shape` the
    /// output's (its product `m * n`); `inner`: `Some(I)` for the `[M / I,
    /// N, I]` output (I dividing M). None where the CPU cannot run the
    /// kernel or the sizes do not fit.
    pub fn new(
        m: usize,
        k: usize,
        n: usize,
        weights: &[f32],
        bias: Option<&[f32]>,
        shape: TVec<usize>,
        inner: Option<usize>,
    ) -> Option<Self> {
        if !available() || m == 0 || k == 0 || n == 0 || weights.len() != k * n {
            return None;
        }
        if shape.iter().product::<usize>() != m * n || inner.is_some_and(|i| i == 0 || m % i != 0) {
            return None;
        }
        let cols = n.div_ceil(LANES) * LANES;
        let mut padded = vec![0.0; cols];
        match bias {
            Some(b) if b.len() == n => padded[..n].copy_from_slice(b),
            Some(_) => return None,
            None => {}
        }
        let weight = |kk: usize, c: usize| if c < n { weights[kk * n + c] } else { 0.0 };
        let mut packed = Vec::with_capacity(k * cols / LANES);
        for (c0, nv) in blocks(cols) {
            for kk in 0..k {
                for v in 0..nv {
                    packed.push(Vector(std::array::from_fn(|l| weight(kk, c0 + v * LANES + l))));
                }
            }
        }
        Some(DirectMatMul { m, k, n, shape, cols, inner, packed: Arc::new(packed), bias: Arc::new(padded) })
    }

    /// Whether the kernel's `[M, cols]` sums are the output as they lie.
    fn in_place(&self) -> bool {
        self.cols == self.n && self.inner.is_none()
    }

    /// `x` `[m, k]` into `y` (`[m, n]`, or `[m / I, n, I]`).
    pub fn run(&self, x: &[f32], y: &mut [f32]) {
        assert_eq!(x.len(), self.m * self.k, "input size");
        assert_eq!(y.len(), self.m * self.n, "output size");
        if self.in_place() {
            self.sums_into(x, y);
            return;
        }
        // padded columns or N before the last axis: the sums row by row,
        // then each in its place
        let mut sums = vec![0.0f32; self.m * self.cols];
        self.sums_into(x, &mut sums);
        let (n, cols) = (self.n, self.cols);
        match self.inner {
            None => {
                for (row, out) in sums.chunks_exact(cols).zip(y.chunks_exact_mut(n)) {
                    out.copy_from_slice(&row[..n]);
                }
            }
            Some(inner) => {
                for (r, row) in sums.chunks_exact(cols).enumerate() {
                    let (o, i) = (r / inner, r % inner);
                    for (c, v) in row[..n].iter().enumerate() {
                        y[(o * n + c) * inner + i] = *v;
                    }
                }
            }
        }
    }

    /// The kernel's sums `[m, cols]` into `y`.
    fn sums_into(&self, x: &[f32], y: &mut [f32]) {
        assert_eq!(y.len(), self.m * self.cols, "sums size");
        let tiles = self.m.div_ceil(ROWS);
        let out = Out(y.as_mut_ptr());
        // On the intra-op pool (a lone frame on an idle server) the row tiles
        // split between its threads; each part writes its own rows.
        match current_tract_executor() {
            Executor::MultiThread(pool) if tiles >= 2 * pool.current_num_threads() => {
                let parts = pool.current_num_threads();
                pool.scope(|scope| {
                    for part in 0..parts {
                        let ts = part * tiles / parts..(part + 1) * tiles / parts;
                        let out = &out;
                        // SAFETY: as below; the parts' rows do not overlap.
                        scope.spawn(move |_| unsafe { self.tiles_into(x, out, ts) });
                    }
                });
            }
            // SAFETY: `x` and `y` have the op's sizes (checked above).
            _ => unsafe { self.tiles_into(x, &out, 0..tiles) },
        }
    }

    /// Row tiles `ts` of the output.
    ///
    /// # Safety
    /// `x` is `[m, k]`, `out` points at the whole `[m, cols]` sums, and no
    /// other call writes these rows at the same time.
    unsafe fn tiles_into(&self, x: &[f32], out: &Out, ts: std::ops::Range<usize>) {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: the op is made only where the CPU has AVX2 and FMA
            // (`available`); the rest is the caller's.
            unsafe { avx2::run(self, x, out.0, ts) }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            let _ = (x, out, ts);
            unreachable!("DirectMatMul is made only on x86-64");
        }
    }
}

/// The output, written tile by tile by one or more threads.
struct Out(*mut f32);

// SAFETY: the threads given it write disjoint rows (DirectMatMul::run).
unsafe impl Sync for Out {}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{blocks, DirectMatMul, Vector, CHUNK_BYTES, LANES, ROWS};

    /// # Safety
    /// AVX2 and FMA present; `x` is the op's `[m, k]` input, `y` its `[m, cols]` sums.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(op: &DirectMatMul, x: &[f32], y: *mut f32, ts: Range<usize>) {
        let (k, n) = (op.k, op.cols);
        let packed = Vector::floats(&op.packed);
        // rows in chunks whose activations stay in L1 while every block of
        // the weights passes over them (a block is K x 16 floats, 6-12 KB)
        let chunk = (CHUNK_BYTES / (ROWS * k * 4)).max(1);
        for c in (ts.start..ts.end).step_by(chunk) {
            for (c0, nv) in blocks(n) {
                for t in c..(c + chunk).min(ts.end) {
                    let m0 = t * ROWS;
                    let rows = ROWS.min(op.m - m0);
                    // SAFETY: the tile reads rows m0 .. m0+rows of x (K floats
                    // each), the block's K x 8nv packed weights, and writes
                    // those rows' columns c0 .. c0+8nv of y.
                    unsafe {
                        let args = (
                            packed[c0 * k..].as_ptr(),
                            x[m0 * k..].as_ptr(),
                            k,
                            op.bias[c0..].as_ptr(),
                            y.add(m0 * n + c0),
                            n,
                        );
                        match (nv, rows) {
                            (2, 6) => tile::<2, 6>(args),
                            (2, 5) => tile::<2, 5>(args),
                            (2, 4) => tile::<2, 4>(args),
                            (2, 3) => tile::<2, 3>(args),
                            (2, 2) => tile::<2, 2>(args),
                            (2, _) => tile::<2, 1>(args),
                            (_, 6) => tile::<1, 6>(args),
                            (_, 5) => tile::<1, 5>(args),
                            (_, 4) => tile::<1, 4>(args),
                            (_, 3) => tile::<1, 3>(args),
                            (_, 2) => tile::<1, 2>(args),
                            (_, _) => tile::<1, 1>(args),
                        }
                    }
                }
            }
        }
    }

    /// A tile's packed weights, its first row of x, K, its columns' bias,
    /// its first output and the output's row stride.
    type TileArgs = (*const f32, *const f32, usize, *const f32, *mut f32, usize);

    /// `NR` rows x `NV` vectors of columns, summed over K in registers from
    /// the bias on.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const NV: usize, const NR: usize>((w, x, k, bias, y, stride): TileArgs) {
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; NR];
            for a in acc.iter_mut() {
                for (v, a) in a.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(bias.add(v * LANES));
                }
            }
            let mut w = w;
            for kk in 0..k {
                let mut wv = [_mm256_setzero_ps(); NV];
                for (v, wv) in wv.iter_mut().enumerate() {
                    *wv = _mm256_load_ps(w.add(v * LANES));
                }
                w = w.add(NV * LANES);
                for (r, a) in acc.iter_mut().enumerate() {
                    let b = _mm256_broadcast_ss(&*x.add(r * k + kk));
                    for v in 0..NV {
                        a[v] = _mm256_fmadd_ps(b, wv[v], a[v]);
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                for v in 0..NV {
                    _mm256_storeu_ps(y.add(r * stride + v * LANES), a[v]);
                }
            }
        }
    }
}

impl Op for DirectMatMul {
    fn name(&self) -> StaticName {
        "DirectMatMul".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("[{}, {}] x [{}, {}]", self.m, self.k, self.k, self.n)])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectMatMul {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        ensure!(input.len() == self.m * self.k, "DirectMatMul input {:?}", input.shape());
        let x = input.try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        // SAFETY: every element is written by run (the tiles cover every row
        // and every block of columns).
        let mut y = unsafe { Tensor::uninitialized::<f32>(&self.shape)? };
        {
            let mut plain = y.try_as_plain_ram_mut()?;
            self.run(x, plain.as_slice_mut::<f32>()?);
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for DirectMatMul {
    fn output_facts(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        Ok(tvec!(f32::fact(&*self.shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        Ok(tvec!((Cost::FMA(f32::datum_type()), (self.m * self.k * self.n).to_dim())))
    }

    as_op!();
}

/// The op for `node` where it is an einsum the kernel serves: 32-bit floats
/// of concrete shapes, input 0 the activations, input 1 a constant whose
/// axes are the contracted ones (the activations' last axes, in the same
/// order) then one output axis N, last in the output; the activations' free
/// axes in the output in their order. Axes of size 1 may be on either side
/// (they change no memory layout).
fn for_node(model: &TypedModel, node: &TypedNode) -> TractResult<Option<(DirectMatMul, Option<usize>)>> {
    let Some(einsum) = node.op_as::<EinSum>() else { return Ok(None) };
    if einsum.q_params.is_some() || einsum.operating_dt != f32::datum_type() || node.inputs.len() != 2 {
        return Ok(None);
    }
    let (a, b) = (model.outlet_fact(node.inputs[0])?, model.outlet_fact(node.inputs[1])?);
    let output = &node.outputs[0].fact;
    let Some(weights) = b.konst.clone() else { return Ok(None) };
    if a.datum_type != f32::datum_type() || weights.datum_type() != f32::datum_type() || a.konst.is_some() {
        return Ok(None);
    }
    let concrete = |s: &ShapeFact| s.iter().map(|d| d.to_usize().ok()).collect::<Option<Vec<usize>>>();
    let (Some(a_dims), Some(out_dims)) = (concrete(&a.shape), concrete(&output.shape)) else { return Ok(None) };
    let b_dims = weights.shape().to_vec();
    let (inputs, outputs) = einsum.axes.to_strs();
    let (a_axes, b_axes, out_axes): (Vec<char>, Vec<char>, Vec<char>) =
        (inputs[0].chars().collect(), inputs[1].chars().collect(), outputs[0].chars().collect());
    if a_axes.len() != a_dims.len() || b_axes.len() != b_dims.len() || out_axes.len() != out_dims.len() {
        return Ok(None);
    }
    let Some((&n_axis, contracted)) = b_axes.split_last() else { return Ok(None) };
    let n = *b_dims.last().unwrap_or(&0);
    // N: only in the weights and the output
    if a_axes.contains(&n_axis) || !out_axes.contains(&n_axis) || contracted.is_empty() || n < 2 {
        return Ok(None);
    }
    // the contracted axes: the activations' last ones in the weights' order, in no output
    let free = a_axes.len().checked_sub(contracted.len());
    let Some(free) = free else { return Ok(None) };
    if &a_axes[free..] != contracted || contracted.iter().any(|c| out_axes.contains(c)) {
        return Ok(None);
    }
    if a_dims[free..] != b_dims[..contracted.len()] {
        return Ok(None);
    }
    // the free axes in the output, in order, then N, or N before the last
    // of them; those of size 1 left out
    let non_unit = |axes: &[char], dims: &[usize]| -> Vec<(char, usize)> {
        axes.iter().zip(dims).filter(|(_, &d)| d != 1).map(|(&c, &d)| (c, d)).collect()
    };
    let a_free = non_unit(&a_axes[..free], &a_dims[..free]);
    let out_order = non_unit(&out_axes, &out_dims);
    let last_n = [a_free.as_slice(), &[(n_axis, n)]].concat();
    let inner = match a_free.split_last() {
        _ if out_order == last_n => None,
        Some((&last, outer)) if out_order == [outer, &[(n_axis, n), last]].concat() => Some(last.1),
        _ => return Ok(None),
    };
    let m: usize = a_dims[..free].iter().product();
    let k: usize = a_dims[free..].iter().product();
    let weights = weights.try_as_plain_ram()?;
    let weights = weights.as_slice::<f32>()?;
    // a bias added right after (a constant along N alone, the same shape out) goes in too
    if let (None, Some((add, bias))) = (inner, bias_after(model, node, n)?) {
        if let Some(op) = DirectMatMul::new(m, k, n, weights, Some(&bias), out_dims.clone().into(), None) {
            return Ok(Some((op, Some(add))));
        }
    }
    Ok(DirectMatMul::new(m, k, n, weights, None, out_dims.into(), inner).map(|op| (op, None)))
}

/// The node that adds a constant bias `[n]` (any axes of size 1 before it)
/// to `node`'s output, its only use, without changing its shape; and the bias.
fn bias_after(model: &TypedModel, node: &TypedNode, n: usize) -> TractResult<Option<(usize, Vec<f32>)>> {
    let Some(succ) = model.single_succ(node.id)? else { return Ok(None) };
    let Some(bin) = succ.op_as::<TypedBinOp>() else { return Ok(None) };
    if !bin.0.is::<Add>() || succ.inputs.len() != 2 || succ.outputs[0].fact.shape != node.outputs[0].fact.shape {
        return Ok(None);
    }
    let other = succ.inputs.iter().find(|i| **i != OutletId::new(node.id, 0));
    let Some(konst) = other.and_then(|o| model.outlet_fact(*o).ok()).and_then(|f| f.konst.clone()) else {
        return Ok(None);
    };
    let shape = konst.shape();
    if konst.datum_type() != f32::datum_type()
        || shape.last() != Some(&n)
        || shape.iter().rev().skip(1).any(|&d| d != 1)
    {
        return Ok(None);
    }
    let konst = konst.try_as_plain_ram()?;
    Ok(Some((succ.id, konst.as_slice::<f32>()?.to_vec())))
}

/// Replaces every einsum of a decluttered `model` that `DirectMatMul`
/// serves; how many were replaced. Nothing where the CPU lacks AVX2 or FMA.
pub fn rewrite(model: &mut TypedModel) -> TractResult<usize> {
    if !available() {
        return Ok(0);
    }
    let mut count = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some((op, add)) = for_node(model, node)? else { continue };
        let mut patch = TypedModelPatch::default();
        let x = patch.tap_model(model, node.inputs[0])?;
        let y = patch.wire_node(&node.name, op, &[x])?[0];
        // the product, or the bias's addition after it, now comes from the op
        patch.shunt_outside(model, OutletId::new(add.unwrap_or(id), 0), y)?;
        patch.apply(model)?;
        count += 1;
    }
    Ok(count)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::direct_conv::tests::noise;

    /// The product by its definition, laid out as the op's output.
    fn reference(op: &DirectMatMul, weights: &[f32], bias: Option<&[f32]>, x: &[f32]) -> Vec<f32> {
        let (m, k, n) = (op.m, op.k, op.n);
        let mut out = vec![0.0f32; m * n];
        for r in 0..m {
            for c in 0..n {
                let mut sum = bias.map_or(0.0, |b| b[c] as f64);
                for kk in 0..k {
                    sum += (x[r * k + kk] * weights[kk * n + c]) as f64;
                }
                let at = match op.inner {
                    None => r * n + c,
                    Some(i) => (r / i * n + c) * i + r % i,
                };
                out[at] = sum as f32;
            }
        }
        out
    }

    #[test]
    fn equals_the_product_by_its_definition() {
        if !available() {
            return;
        }
        // rows that fill tiles and rows that leave 1 to 5 over; columns of 1,
        // 2 and 3 vectors, and fewer than 8 or not a multiple of 8 (padded);
        // with a bias; N before the last axis
        for (i, &(m, k, n, bias, inner)) in [
            (1, 8, 8, false, None),
            (6, 96, 96, true, None),
            (7, 5, 16, false, None),
            (13, 33, 24, true, None),
            (256, 96, 192, true, None),
            (28, 96, 96, false, None),
            (12, 9, 12, true, None),
            (1792, 96, 4, false, Some(256)),
            (10, 7, 3, false, Some(5)),
            (18, 20, 40, false, Some(6)),
        ]
        .iter()
        .enumerate()
        {
            let seed = 4 * i as u64;
            let (weights, b, x) = (noise(k * n, seed + 1), noise(n, seed + 2), noise(m * k, seed + 3));
            let bias = bias.then_some(b.as_slice());
            let shape: TVec<usize> = match inner {
                None => tvec![m, n],
                Some(i) => tvec![m / i, n, i],
            };
            let op = DirectMatMul::new(m, k, n, &weights, bias, shape, inner).expect("served");
            let mut out = vec![f32::NAN; m * n];
            op.run(&x, &mut out);
            let want = reference(&op, &weights, bias, &x);
            let worst = want.iter().zip(&out).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-5 * (k as f32).sqrt(), "[{m}, {k}] x [{k}, {n}] {inner:?}: max diff {worst}");
        }
    }

    #[test]
    fn on_the_intra_op_pool_the_rows_split_between_its_threads_to_the_same_sums() {
        if !available() {
            return;
        }
        use tract_linalg::multithread::multithread_tract_scope;
        let pool = Executor::multithread(2);
        for (m, k, n, inner) in [(256, 96, 192, None), (31, 17, 16, None), (1792, 96, 4, Some(256))] {
            let (weights, bias, x) = (noise(k * n, 21), noise(n, 22), noise(m * k, 23));
            let shape: TVec<usize> = inner.map_or(tvec![m, n], |i| tvec![m / i, n, i]);
            let op = DirectMatMul::new(m, k, n, &weights, Some(&bias), shape, inner).expect("served");
            let mut alone = vec![f32::NAN; m * n];
            op.run(&x, &mut alone);
            let mut split = vec![f32::NAN; m * n];
            multithread_tract_scope(pool.clone(), || op.run(&x, &mut split));
            assert_eq!(alone, split, "[{m}, {k}] x [{k}, {n}]");
        }
    }

    #[test]
    fn the_tiny_aggregators_weight_products_are_replaced_and_answer_alike() {
        if !available() {
            return;
        }
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny/sequence_aggregator.onnx");
        let mut model = crate::engine::tract::onnx_loader().model_for_path(&path).unwrap();
        model.set_input_fact(0, f32::fact([1, 7, 256, 96]).into()).unwrap();
        let typed = model.into_typed().unwrap();
        let direct = super::super::direct_conv::rewritten(typed.clone()).unwrap();
        let count = |f: &dyn Fn(&TypedNode) -> bool| direct.nodes().iter().filter(|n| f(n)).count();
        // the pooling scores, the query, key, value and output projections, the MLP's two layers
        assert_eq!(count(&|n| n.op_is::<DirectMatMul>()), 7);
        // no product with constant weights is left to tract (the two left multiply activations)
        let weights = |n: &TypedNode| n.inputs.iter().any(|i| direct.outlet_fact(*i).unwrap().konst.is_some());
        assert_eq!(count(&|n| n.op_is::<EinSum>() && weights(n)), 0);
        assert_eq!(count(&|n| n.op_is::<EinSum>()), 4);
        let x = tract_ndarray::Array4::from_shape_vec((1, 7, 256, 96), noise(7 * 256 * 96, 5)).unwrap();
        let run = |m: TypedModel| {
            m.into_optimized().unwrap().into_runnable().unwrap().run(tvec![Tensor::from(x.clone()).into()]).unwrap()
        };
        let (a, b) = (run(typed), run(direct));
        let (a, b) = (a[0].try_as_plain_ram().unwrap(), b[0].try_as_plain_ram().unwrap());
        let worst = a
            .as_slice::<f32>()
            .unwrap()
            .iter()
            .zip(b.as_slice::<f32>().unwrap())
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(worst < 1e-5, "max diff {worst}");
    }

    #[test]
    fn refuses_what_it_does_not_serve() {
        let w = vec![0.0; 4 * 8];
        let shape = |d: &[usize]| d.iter().copied().collect::<TVec<usize>>();
        assert_eq!(DirectMatMul::new(6, 4, 8, &w, None, shape(&[6, 8]), None).is_some(), available());
        assert!(DirectMatMul::new(6, 4, 8, &w[1..], None, shape(&[6, 8]), None).is_none(), "weights of the wrong size");
        assert!(
            DirectMatMul::new(6, 4, 8, &w, Some(&[0.0; 7]), shape(&[6, 8]), None).is_none(),
            "bias of the wrong size"
        );
        assert!(DirectMatMul::new(6, 4, 8, &w, None, shape(&[6, 9]), None).is_none(), "an output of another size");
        assert!(DirectMatMul::new(6, 4, 8, &w, None, shape(&[1, 8, 6]), Some(4)).is_none(), "I not dividing M");
        assert!(DirectMatMul::new(0, 4, 8, &[], None, shape(&[0, 8]), None).is_none(), "no rows");
    }
}
