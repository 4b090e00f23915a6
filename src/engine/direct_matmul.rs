//! Products with constant weight matrices, without packing the activations.
//!
//! tract runs a linear layer over a stage's tokens (`tokens x K` times
//! `K x N`) or a 1x1 convolution by packing panels of the activations,
//! every run, into the layout its matrix kernel reads, then running that
//! kernel; on the sequence aggregator's linear layers (256 tokens, K and N
//! 96 or 192) the packing was a fifth of the stage and the products ran at
//! 15-24 G multiply-adds a second. The kernel here reads the activations
//! as they lie: a tile of 6 rows x 16 columns of the output keeps its 12
//! sums in registers; each step over K loads two vectors of one operand
//! and broadcasts one value of the other per row. Three layouts
//! (`Layout`): the activations' rows broadcast against the weights packed
//! at load (a linear layer over tokens), the same with the activations
//! channel-major (a 1x1 convolution out to tokens, pixel-major), and the
//! weights broadcast against the activations' rows of pixels (a 1x1
//! convolution, channel-major in and out). A bias added right after, and a
//! ReLU after that, go into the op. The engine replaces, when it loads a
//! stage, each einsum that is such a product (`for_node`). The same
//! products, summed in another order.
//!
//! Only on x86-64 with AVX2 and FMA (`direct_conv::available`); elsewhere
//! tract's product stays.

use tract_linalg::multithread::{current_tract_executor, Executor};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::binary::{BinMiniOp, TypedBinOp};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math::{Add, Max};

use super::direct_conv::{available, Vector, LANES};

/// Rows of a tile: with 2 vectors of columns, 12 accumulators, which with
/// the two vectors of the other operand and a broadcast fit the 16 vector
/// registers.
const ROWS: usize = 6;

/// The broadcast operand's rows a kernel pass keeps in the L1 cache (32 KB
/// here, the rest for the vector operand's block and the output).
const CHUNK_BYTES: usize = 16 << 10;

/// The most bytes of weights a product may have here. The kernel re-reads
/// the weights for every chunk of rows, from the L2 cache where they fit
/// (512 KB a core here); larger matrices (the paper-size ViT's 768 x 3072)
/// need the blocking of tract's own matrix product, which packs both
/// operands into cache-sized panels.
const MAX_WEIGHT_BYTES: usize = 128 << 10;

/// Where the operands of `y[M, N] = a[M, K] b[K, N]` lie.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// The activations `[M, K]` (tokens x channels) times the weights; the
    /// output `[M, N]`, or `[M / I, N, I]` with `inner: Some(I)` (N before
    /// the activations' last free axis). N not a multiple of 8 is padded.
    Rows { inner: Option<usize> },
    /// The activations `[K, M]` (channels x pixels) times the weights; the
    /// output `[M, N]` (pixels x channels).
    Columns,
    /// The weights `[M, K]` times the activations `[K, N]` (channels x
    /// pixels, N a multiple of 8); the output `[M, N]`.
    WeightsLeft,
}

/// A product's sizes and layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Product {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub layout: Layout,
}

impl Product {
    /// The output channels: the weights' free axis (N, or M for `WeightsLeft`).
    pub fn channels(&self) -> usize {
        match self.layout {
            Layout::WeightsLeft => self.m,
            _ => self.n,
        }
    }
}

/// The weights as given: `[channels, K]` (ONNX's 1x1 convolution, `OI`)
/// or `[K, channels]` (a MatMul's right-hand side).
#[derive(Debug, Clone, Copy)]
pub enum Weights<'a> {
    ChannelMajor(&'a [f32]),
    KMajor(&'a [f32]),
}

impl Weights<'_> {
    fn len(&self) -> usize {
        match self {
            Weights::ChannelMajor(w) | Weights::KMajor(w) => w.len(),
        }
    }

    fn at(&self, channel: usize, kk: usize, k: usize, channels: usize) -> f32 {
        match self {
            Weights::ChannelMajor(w) => w[channel * k + kk],
            Weights::KMajor(w) => w[kk * channels + channel],
        }
    }
}

/// The op. For `Rows` and `Columns` the weights are packed per block of
/// columns: for each block of 16 (the last one 8 where the columns are not
/// a multiple of 16), K rows of the block's columns; for `WeightsLeft` they
/// are `[M, K]` as they are broadcast.
#[derive(Debug, Clone)]
pub struct DirectMatMul {
    product: Product,
    /// The output's shape (`[M, N]` with the einsum's axes).
    shape: TVec<usize>,
    /// N padded to a multiple of 8: the columns the kernel computes.
    cols: usize,
    weights: Arc<Vec<Vector>>,
    /// Added to every row (`[cols]`) and to every column (`[M]` rounded up
    /// to whole tiles); zeros but for the output channels' bias.
    col_bias: Arc<Vec<f32>>,
    row_bias: Arc<Vec<f32>>,
    /// Negative sums stored as 0.
    relu: bool,
}

/// Equal where the products, the shapes and the weights' and biases' bits
/// are (tract compares ops to merge identical nodes).
impl PartialEq for DirectMatMul {
    fn eq(&self, other: &Self) -> bool {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (self.product, &self.shape, self.relu) == (other.product, &other.shape, other.relu)
            && bits(Vector::floats(&self.weights)) == bits(Vector::floats(&other.weights))
            && bits(&self.col_bias) == bits(&other.col_bias)
            && bits(&self.row_bias) == bits(&other.row_bias)
    }
}

impl Eq for DirectMatMul {}

/// The column blocks: (first column, vectors), 2 vectors each, the last 1
/// where the columns are an odd number of vectors.
fn blocks(n: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..n / LANES).step_by(2).map(move |v| (v * LANES, (n / LANES - v).min(2)))
}

impl DirectMatMul {
    /// `bias`: one per output channel (`Product::channels`), or none;
    /// `relu`: the output's negative values stored as 0; `shape` the
    /// output's (its product `m * n`). None where the CPU cannot run the
    /// kernel, the sizes do not fit, or the weights are over
    /// `MAX_WEIGHT_BYTES`.
    pub fn new(
        product: Product,
        weights: Weights,
        bias: Option<&[f32]>,
        relu: bool,
        shape: TVec<usize>,
    ) -> Option<Self> {
        let Product { m, k, n, layout } = product;
        let channels = product.channels();
        if !available() || m == 0 || k == 0 || n == 0 || weights.len() != k * channels {
            return None;
        }
        if 4 * k * channels.div_ceil(LANES) * LANES > MAX_WEIGHT_BYTES {
            return None;
        }
        if shape.iter().product::<usize>() != m * n || bias.is_some_and(|b| b.len() != channels) {
            return None;
        }
        match layout {
            Layout::Rows { inner: Some(i) } if i == 0 || m % i != 0 => return None,
            Layout::WeightsLeft if n % LANES != 0 => return None,
            _ => {}
        }
        let cols = n.div_ceil(LANES) * LANES;
        let mut col_bias = vec![0.0; cols];
        let mut row_bias = vec![0.0; m.div_ceil(ROWS) * ROWS];
        let mut packed = Vec::new();
        if layout == Layout::WeightsLeft {
            row_bias[..m].copy_from_slice(bias.unwrap_or(&vec![0.0; m]));
            let rows: Vec<f32> =
                (0..m).flat_map(|r| (0..k).map(move |kk| (r, kk))).map(|(r, kk)| weights.at(r, kk, k, m)).collect();
            packed
                .extend(rows.chunks(LANES).map(|c| Vector(std::array::from_fn(|l| c.get(l).copied().unwrap_or(0.0)))));
        } else {
            if let Some(b) = bias {
                col_bias[..n].copy_from_slice(b);
            }
            let weight = |kk: usize, c: usize| if c < n { weights.at(c, kk, k, n) } else { 0.0 };
            for (c0, nv) in blocks(cols) {
                for kk in 0..k {
                    for v in 0..nv {
                        packed.push(Vector(std::array::from_fn(|l| weight(kk, c0 + v * LANES + l))));
                    }
                }
            }
        }
        Some(DirectMatMul {
            product,
            shape,
            cols,
            weights: Arc::new(packed),
            col_bias: Arc::new(col_bias),
            row_bias: Arc::new(row_bias),
            relu,
        })
    }

    /// Its sizes and layout.
    pub fn product(&self) -> Product {
        self.product
    }

    /// Whether negative sums are stored as 0 (a ReLU taken in).
    pub fn relu(&self) -> bool {
        self.relu
    }

    /// The bias added to each output channel (zeros where none was taken in).
    pub fn bias(&self) -> &[f32] {
        match self.product.layout {
            Layout::WeightsLeft => &self.row_bias[..self.product.m],
            _ => &self.col_bias[..self.product.n],
        }
    }

    /// Whether the kernel's `[M, cols]` sums are the output as they lie.
    fn in_place(&self) -> bool {
        self.cols == self.product.n
            && matches!(self.product.layout, Layout::Rows { inner: None } | Layout::Columns | Layout::WeightsLeft)
    }

    /// The activations `x` into `y` (the layouts' shapes).
    pub fn run(&self, x: &[f32], y: &mut [f32]) {
        let Product { m, k, n, layout } = self.product;
        let x_len = if layout == Layout::WeightsLeft { k * n } else { m * k };
        assert_eq!(x.len(), x_len, "input size");
        assert_eq!(y.len(), m * n, "output size");
        if self.in_place() {
            self.sums_into(x, y);
            return;
        }
        // padded columns or N before the last axis: the sums row by row,
        // then each in its place
        let mut sums = vec![0.0f32; m * self.cols];
        self.sums_into(x, &mut sums);
        match layout {
            Layout::Rows { inner: Some(inner) } => {
                for (r, row) in sums.chunks_exact(self.cols).enumerate() {
                    let (o, i) = (r / inner, r % inner);
                    for (c, v) in row[..n].iter().enumerate() {
                        y[(o * n + c) * inner + i] = *v;
                    }
                }
            }
            _ => {
                for (row, out) in sums.chunks_exact(self.cols).zip(y.chunks_exact_mut(n)) {
                    out.copy_from_slice(&row[..n]);
                }
            }
        }
    }

    /// The kernel's sums `[m, cols]` into `y`.
    fn sums_into(&self, x: &[f32], y: &mut [f32]) {
        assert_eq!(y.len(), self.product.m * self.cols, "sums size");
        let tiles = self.product.m.div_ceil(ROWS);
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
            // SAFETY: `x` and `y` have the op's sizes (checked by the caller and above).
            _ => unsafe { self.tiles_into(x, &out, 0..tiles) },
        }
    }

    /// Row tiles `ts` of the sums.
    ///
    /// # Safety
    /// `x` has the layout's size, `out` points at the whole `[m, cols]`
    /// sums, and no other call writes these rows at the same time.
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

// SAFETY: the threads given it write disjoint rows (DirectMatMul::sums_into).
unsafe impl Sync for Out {}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{blocks, DirectMatMul, Layout, Vector, CHUNK_BYTES, LANES, ROWS};

    /// # Safety
    /// AVX2 and FMA present; `x` is the op's input, `y` its `[m, cols]` sums.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(op: &DirectMatMul, x: &[f32], y: *mut f32, ts: Range<usize>) {
        let (m, k, cols) = (op.product.m, op.product.k, op.cols);
        let weights = Vector::floats(&op.weights);
        // the broadcast operand's start and its strides from row to row and
        // along K; the vector operand's block start and its stride along K
        let (a, rs, ks) = match op.product.layout {
            Layout::Rows { .. } => (x.as_ptr(), k, 1),
            Layout::Columns => (x.as_ptr(), 1, m),
            Layout::WeightsLeft => (weights.as_ptr(), k, 1),
        };
        let block = |c0: usize, nv: usize| match op.product.layout {
            Layout::WeightsLeft => (x[c0..].as_ptr(), cols),
            _ => (weights[c0 * k..].as_ptr(), nv * LANES),
        };
        // rows in chunks whose broadcast values stay in L1 while every block
        // of the other operand passes over them
        let chunk = (CHUNK_BYTES / (ROWS * k * 4)).max(1);
        for c in ts.clone().step_by(chunk) {
            for (c0, nv) in blocks(cols) {
                let (b, bs) = block(c0, nv);
                for t in c..(c + chunk).min(ts.end) {
                    let m0 = t * ROWS;
                    let rows = ROWS.min(m - m0);
                    // SAFETY: the tile reads `rows` rows of the broadcast
                    // operand from row m0 (K values each, `rs` apart, `ks`
                    // along K), K x 8nv values of the vector operand from
                    // `b` (`bs` apart), the biases of its rows and columns,
                    // and writes those rows' columns c0 .. c0+8nv of y.
                    unsafe {
                        let bias = (op.col_bias[c0..].as_ptr(), op.row_bias[m0..].as_ptr());
                        let args = (a.add(m0 * rs), rs, ks, b, bs, k, bias, y.add(m0 * cols + c0), cols, op.relu);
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

    /// A tile's broadcast operand (its first row, the stride from row to
    /// row and along K), its vector operand (the block's first vector, the
    /// stride along K), K, the column and row biases, its first output,
    /// the output's row stride, and whether negative sums become 0.
    type TileArgs =
        (*const f32, usize, usize, *const f32, usize, usize, (*const f32, *const f32), *mut f32, usize, bool);

    /// `NR` rows x `NV` vectors of columns, summed over K in registers from
    /// the biases on.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile<const NV: usize, const NR: usize>(
        (a, rs, ks, b, bs, k, (col_bias, row_bias), y, stride, relu): TileArgs,
    ) {
        unsafe {
            let mut acc = [[_mm256_setzero_ps(); NV]; NR];
            for (r, acc) in acc.iter_mut().enumerate() {
                let row = _mm256_broadcast_ss(&*row_bias.add(r));
                for (v, acc) in acc.iter_mut().enumerate() {
                    *acc = _mm256_add_ps(_mm256_loadu_ps(col_bias.add(v * LANES)), row);
                }
            }
            let (mut a, mut b) = (a, b);
            for _ in 0..k {
                let mut bv = [_mm256_setzero_ps(); NV];
                for (v, bv) in bv.iter_mut().enumerate() {
                    *bv = _mm256_loadu_ps(b.add(v * LANES));
                }
                b = b.add(bs);
                for (r, acc) in acc.iter_mut().enumerate() {
                    let av = _mm256_broadcast_ss(&*a.add(r * rs));
                    for v in 0..NV {
                        acc[v] = _mm256_fmadd_ps(av, bv[v], acc[v]);
                    }
                }
                a = a.add(ks);
            }
            let zero = _mm256_setzero_ps();
            for (r, acc) in acc.iter().enumerate() {
                for (v, &acc) in acc.iter().enumerate() {
                    let out = if relu { _mm256_max_ps(acc, zero) } else { acc };
                    _mm256_storeu_ps(y.add(r * stride + v * LANES), out);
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
        let Product { m, k, n, layout } = self.product;
        Ok(vec![format!("[{m}, {k}] x [{k}, {n}], {layout:?}{}", if self.relu { ", ReLU" } else { "" })])
    }

    op_as_typed_op!();
}

impl EvalOp for DirectMatMul {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let x = input.try_as_plain_ram()?;
        let x = x.as_slice::<f32>()?;
        let Product { m, k, n, layout } = self.product;
        let want = if layout == Layout::WeightsLeft { k * n } else { m * k };
        ensure!(x.len() == want, "DirectMatMul input {:?}", input.shape());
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
        let Product { m, k, n, .. } = self.product;
        Ok(tvec!((Cost::FMA(f32::datum_type()), (m * k * n).to_dim())))
    }

    as_op!();
}

/// The op for `node` where it is an einsum the kernel serves, and the
/// nodes after it that it takes in (a bias's addition, then a ReLU): 32-bit
/// floats of concrete shapes, input 0 the activations, input 1 constant
/// weights with one free axis (the output channels) besides the contracted
/// ones, which lie in the same order in both and together in the
/// activations, first or last. Axes of size 1 are left out of every
/// comparison (they change no memory layout). The activations' free axes
/// and the channels make the output in one of the layouts' orders.
fn for_node(model: &TypedModel, node: &TypedNode) -> TractResult<Option<(DirectMatMul, usize)>> {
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
    let (inputs, outputs) = einsum.axes.to_strs();
    // an axis written twice in one operand (a diagonal) is not a plain product
    let repeats = |s: &str| s.chars().enumerate().any(|(i, c)| s.chars().skip(i + 1).any(|d| d == c));
    if inputs.iter().chain(outputs.iter()).any(|s| repeats(s)) {
        return Ok(None);
    }
    // each operand's axes of more than one element, in order, with their sizes
    let axes = |s: &str, dims: &[usize]| -> Option<Vec<(char, usize)>> {
        (s.chars().count() == dims.len())
            .then(|| s.chars().zip(dims.iter().copied()).filter(|&(_, d)| d != 1).collect())
    };
    let (Some(xs), Some(ws), Some(ys)) =
        (axes(&inputs[0], &a_dims), axes(&inputs[1], weights.shape()), axes(&outputs[0], &out_dims))
    else {
        return Ok(None);
    };
    let in_x = |c: char| xs.iter().any(|&(x, _)| x == c);
    let in_y = |c: char| ys.iter().any(|&(y, _)| y == c);
    // the weights: the contracted axes and one channel axis, first or last
    let contracted: Vec<(char, usize)> = ws.iter().copied().filter(|&(c, _)| in_x(c)).collect();
    let free_w: Vec<(char, usize)> = ws.iter().copied().filter(|&(c, _)| !in_x(c)).collect();
    let [channel] = free_w[..] else { return Ok(None) };
    if contracted.is_empty() || contracted.iter().any(|&(c, _)| in_y(c)) || !in_y(channel.0) {
        return Ok(None);
    }
    let weights_of = if ws.last() == Some(&channel) {
        Weights::KMajor
    } else if ws.first() == Some(&channel) {
        Weights::ChannelMajor
    } else {
        return Ok(None);
    };
    // the activations: their free axes, and the contracted ones together at one end
    let free: Vec<(char, usize)> =
        xs.iter().copied().filter(|&(c, _)| !contracted.iter().any(|&(w, _)| w == c)).collect();
    let k: usize = contracted.iter().map(|c| c.1).product();
    let p: usize = free.iter().map(|c| c.1).product();
    let with_channel = |before: &[(char, usize)], after: &[(char, usize)]| [before, &[channel], after].concat();
    let layout = if xs == [free.as_slice(), &contracted].concat() {
        match free.split_last() {
            _ if ys == with_channel(&free, &[]) => Layout::Rows { inner: None },
            Some((&last, outer)) if ys == with_channel(outer, &[last]) => Layout::Rows { inner: Some(last.1) },
            _ => return Ok(None),
        }
    } else if xs == [contracted.as_slice(), &free].concat() {
        if ys == with_channel(&free, &[]) {
            Layout::Columns
        } else if ys == with_channel(&[], &free) {
            Layout::WeightsLeft
        } else {
            return Ok(None);
        }
    } else {
        return Ok(None);
    };
    let product = match layout {
        Layout::WeightsLeft => Product { m: channel.1, k, n: p, layout },
        _ => Product { m: p, k, n: channel.1, layout },
    };
    let Ok(weights) = weights.try_as_plain_ram() else { return Ok(None) };
    let weights = weights_of(weights.as_slice::<f32>()?);
    // a bias added right after, then a ReLU, go in too where they can
    let channel_axis = outputs[0].chars().position(|c| c == channel.0).unwrap_or(0);
    let mut last = node.id;
    let mut bias = None;
    if let Some((add, b)) = bias_after(model, node, channel_axis, channel.1)? {
        (last, bias) = (add, Some(b));
    }
    let relu = relu_after(model, model.node(last))?;
    if let Some(max) = relu {
        last = max;
    }
    Ok(DirectMatMul::new(product, weights, bias.as_deref(), relu.is_some(), out_dims.into()).map(|op| (op, last)))
}

/// The node that adds a constant, one value per output channel (axis
/// `axis` of `node`'s output, `channels` of them), to `node`'s output, its
/// only use, without changing its shape; and the values.
fn bias_after(
    model: &TypedModel,
    node: &TypedNode,
    axis: usize,
    channels: usize,
) -> TractResult<Option<(usize, Vec<f32>)>> {
    let Some((succ, konst)) = binary_after::<Add>(model, node)? else { return Ok(None) };
    // the constant's shape aligned to the output's on the right
    let rank = node.outputs[0].fact.rank();
    let shape = konst.shape();
    if shape.len() > rank || konst.datum_type() != f32::datum_type() {
        return Ok(None);
    }
    let offset = rank - shape.len();
    let fits = (0..rank).all(|i| {
        let d = if i < offset { 1 } else { shape[i - offset] };
        if i == axis {
            d == channels
        } else {
            d == 1
        }
    });
    if !fits {
        return Ok(None);
    }
    let Ok(konst) = konst.try_as_plain_ram() else { return Ok(None) };
    Ok(Some((succ, konst.as_slice::<f32>()?.to_vec())))
}

/// The node that takes the maximum of `node`'s output and a constant 0
/// (a ReLU), its only use, without changing its shape.
pub(super) fn relu_after(model: &TypedModel, node: &TypedNode) -> TractResult<Option<usize>> {
    let Some((succ, konst)) = binary_after::<Max>(model, node)? else { return Ok(None) };
    let zero = konst.len() == 1 && konst.cast_to_scalar::<f32>().is_ok_and(|v| v == 0.0);
    Ok(zero.then_some(succ))
}

/// `node`'s only use where it is the binary op `B` with a constant as its
/// other input and the same output shape; that node and the constant.
pub(super) fn binary_after<B: BinMiniOp>(
    model: &TypedModel,
    node: &TypedNode,
) -> TractResult<Option<(usize, Arc<Tensor>)>> {
    // a model output stays as it is (taking the next op in would compute it twice)
    if model.outputs.iter().any(|o| o.node == node.id) {
        return Ok(None);
    }
    let Some(succ) = model.single_succ(node.id)? else { return Ok(None) };
    let Some(bin) = succ.op_as::<TypedBinOp>() else { return Ok(None) };
    if !bin.0.is::<B>() || succ.inputs.len() != 2 || succ.outputs[0].fact.shape != node.outputs[0].fact.shape {
        return Ok(None);
    }
    let other = succ.inputs.iter().find(|i| **i != OutletId::new(node.id, 0));
    let konst = other.and_then(|o| model.outlet_fact(*o).ok()).and_then(|f| f.konst.clone());
    Ok(konst.map(|k| (succ.id, k)))
}

/// Replaces every einsum of a decluttered `model` that `DirectMatMul`
/// serves (and the bias and ReLU it takes in); how many were replaced.
/// Nothing where the CPU lacks AVX2 or FMA.
pub fn rewrite(model: &mut TypedModel) -> TractResult<usize> {
    super::direct_conv::replace_each(model, for_node)
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::engine::direct_conv::tests::{noise, worst_diff};

    /// The product by its definition, laid out as the op's output; the
    /// weights `[channels, K]`.
    fn reference(p: Product, weights: &[f32], bias: Option<&[f32]>, relu: bool, x: &[f32]) -> Vec<f32> {
        let Product { m, k, n, layout } = p;
        let mut out = vec![0.0f32; m * n];
        for r in 0..m {
            for c in 0..n {
                let channel = if layout == Layout::WeightsLeft { r } else { c };
                let mut sum = bias.map_or(0.0, |b| b[channel] as f64);
                for kk in 0..k {
                    let xv = match layout {
                        Layout::Rows { .. } => x[r * k + kk],
                        Layout::Columns => x[kk * m + r],
                        Layout::WeightsLeft => x[kk * n + c],
                    };
                    sum += (xv * weights[channel * k + kk]) as f64;
                }
                let at = match layout {
                    Layout::Rows { inner: Some(i) } => (r / i * n + c) * i + r % i,
                    _ => r * n + c,
                };
                out[at] = if relu { sum.max(0.0) as f32 } else { sum as f32 };
            }
        }
        out
    }

    fn shape_of(p: Product) -> TVec<usize> {
        match p.layout {
            Layout::Rows { inner: Some(i) } => tvec![p.m / i, p.n, i],
            _ => tvec![p.m, p.n],
        }
    }

    fn x_len(p: Product) -> usize {
        if p.layout == Layout::WeightsLeft {
            p.k * p.n
        } else {
            p.m * p.k
        }
    }

    #[test]
    fn equals_the_product_by_its_definition() {
        if !available() {
            return;
        }
        let rows = Layout::Rows { inner: None };
        // rows that fill tiles and rows that leave 1 to 5 over; columns of 1,
        // 2 and 3 vectors, and fewer than 8 or not a multiple of 8 (padded);
        // with a bias, a ReLU; N before the last axis; channel-major
        // activations; the weights on the left
        for (i, &(m, k, n, layout, bias, relu)) in [
            (1, 8, 8, rows, false, false),
            (6, 96, 96, rows, true, false),
            (7, 5, 16, rows, false, true),
            (13, 33, 24, rows, true, true),
            (256, 96, 192, rows, true, false),
            (28, 96, 96, rows, false, false),
            (12, 9, 12, rows, true, false),
            (8, 10, 16, rows, false, false),
            (9, 10, 32, rows, true, true),
            (11, 10, 8, rows, false, false),
            (17, 12, 24, Layout::Columns, true, false),
            (15, 12, 16, Layout::WeightsLeft, false, true),
            (1792, 96, 4, Layout::Rows { inner: Some(256) }, false, false),
            (10, 7, 3, Layout::Rows { inner: Some(5) }, false, false),
            (18, 20, 40, Layout::Rows { inner: Some(6) }, false, false),
            (256, 64, 96, Layout::Columns, true, false),
            (37, 11, 20, Layout::Columns, false, true),
            (24, 27, 4096, Layout::WeightsLeft, true, true),
            (13, 16, 40, Layout::WeightsLeft, false, false),
            (48, 96, 144, Layout::WeightsLeft, true, false),
        ]
        .iter()
        .enumerate()
        {
            let p = Product { m, k, n, layout };
            let seed = 4 * i as u64;
            let c = p.channels();
            let (weights, b, x) = (noise(c * k, seed + 1), noise(c, seed + 2), noise(x_len(p), seed + 3));
            let bias = bias.then_some(b.as_slice());
            // the weights given either way
            let transposed: Vec<f32> = (0..k * c).map(|j| weights[(j % c) * k + j / c]).collect();
            for given in [Weights::ChannelMajor(&weights), Weights::KMajor(&transposed)] {
                let op = DirectMatMul::new(p, given, bias, relu, shape_of(p)).expect("served");
                let mut out = vec![f32::NAN; m * n];
                op.run(&x, &mut out);
                let want = reference(p, &weights, bias, relu, &x);
                let worst = worst_diff(&want, &out);
                assert!(worst < 1e-5 * (k as f32).sqrt(), "{p:?} {given:?}: max diff {worst}");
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
        for (m, k, n, layout) in [
            (256, 96, 192, Layout::Rows { inner: None }),
            (31, 17, 16, Layout::Rows { inner: None }),
            (1792, 96, 4, Layout::Rows { inner: Some(256) }),
            (256, 64, 96, Layout::Columns),
            (24, 27, 4096, Layout::WeightsLeft),
        ] {
            let p = Product { m, k, n, layout };
            let (weights, bias, x) = (noise(p.channels() * k, 21), noise(p.channels(), 22), noise(x_len(p), 23));
            let op =
                DirectMatMul::new(p, Weights::ChannelMajor(&weights), Some(&bias), true, shape_of(p)).expect("served");
            let mut alone = vec![f32::NAN; m * n];
            op.run(&x, &mut alone);
            let mut split = vec![f32::NAN; m * n];
            multithread_tract_scope(pool.clone(), || op.run(&x, &mut split));
            assert_eq!(alone, split, "{p:?}");
        }
    }

    /// A stage file typed with `shape`, and with the engine's direct kernels.
    pub(in crate::engine) fn stage(file: &str, shape: &[usize]) -> (TypedModel, TypedModel) {
        stage_of(file, &[shape])
    }

    /// The same for a stage of several inputs, `shapes` in the file's order.
    pub(in crate::engine) fn stage_of(file: &str, shapes: &[&[usize]]) -> (TypedModel, TypedModel) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models/sloft-tiny").join(file);
        let (mut model, stem) = match shapes {
            [[1, 3, h, _]] => {
                crate::engine::stem::parse(&crate::engine::tract::onnx_loader(), &path, None, *h).unwrap()
            }
            _ => (crate::engine::tract::onnx_loader().model_for_path(&path).unwrap(), None),
        };
        for (i, shape) in shapes.iter().enumerate() {
            let shape: Vec<usize> = stem.map_or(shape.to_vec(), |s| s.shape().to_vec());
            model.set_input_fact(i, f32::fact(&shape).into()).unwrap();
        }
        let typed = model.into_typed().unwrap();
        let direct = super::super::direct_conv::rewritten(typed.clone()).unwrap();
        (typed, direct)
    }

    /// The largest difference between the two models' first outputs on noise.
    pub(in crate::engine) fn max_diff(a: TypedModel, b: TypedModel) -> f32 {
        let inputs: TVec<TValue> = (0..a.inputs.len())
            .map(|i| {
                let fact = a.input_fact(i).unwrap();
                let shape: Vec<usize> = fact.shape.iter().map(|d| d.to_usize().unwrap()).collect();
                Tensor::from_shape(&shape, &noise(shape.iter().product(), 5 + i as u64)).unwrap().into()
            })
            .collect();
        let run = |m: TypedModel| m.into_optimized().unwrap().into_runnable().unwrap().run(inputs.clone()).unwrap();
        let (a, b) = (run(a), run(b));
        let (a, b) = (a[0].try_as_plain_ram().unwrap(), b[0].try_as_plain_ram().unwrap());
        worst_diff(a.as_slice::<f32>().unwrap(), b.as_slice::<f32>().unwrap())
    }

    #[test]
    fn the_tiny_aggregators_weight_products_are_replaced_and_answer_alike() {
        if !available() {
            return;
        }
        // the read: the localized frame's tokens over seven frames' four summaries each
        let (typed, direct) = stage_of("sequence_aggregator.onnx", &[&[1, 256, 96], &[1, 7, 4, 96]]);
        let count = |m: &TypedModel, f: &dyn Fn(&TypedNode) -> bool| m.nodes().iter().filter(|n| f(n)).count();
        let weights =
            |m: &TypedModel, n: &TypedNode| n.inputs.iter().any(|i| m.outlet_fact(*i).unwrap().konst.is_some());
        // the query, key, value and output projections
        assert_eq!(count(&direct, &|n| n.op_is::<DirectMatMul>()), 4);
        // no product with constant weights is left to tract (the two left multiply activations)
        assert_eq!(count(&direct, &|n| n.op_is::<EinSum>() && weights(&direct, n)), 0);
        assert_eq!(count(&direct, &|n| n.op_is::<EinSum>()), 2);
        let worst = max_diff(typed, direct);
        assert!(worst < 1e-5, "read: max diff {worst}");
        // a frame's summaries: the pooling scores, then the pooling itself
        let (typed, direct) = stage("sequence_summaries.onnx", &[1, 256, 96]);
        assert_eq!(count(&direct, &|n| n.op_is::<DirectMatMul>()), 1);
        assert_eq!(count(&direct, &|n| n.op_is::<EinSum>() && weights(&direct, n)), 0);
        let worst = max_diff(typed, direct);
        assert!(worst < 1e-5, "summaries: max diff {worst}");
    }

    #[test]
    fn the_tiny_image_encoders_1x1_convolutions_are_replaced_with_their_bias_and_relu() {
        if !available() {
            return;
        }
        let (typed, direct) = stage("image_encoder.onnx", &[1, 3, 128, 128]);
        let ops: Vec<&DirectMatMul> = direct.nodes().iter().filter_map(|n| n.op_as::<DirectMatMul>()).collect();
        // the stem over its patches (bias and ReLU in), the projection out to tokens (bias in)
        let layouts: Vec<(Layout, bool)> = ops.iter().map(|op| (op.product().layout, op.relu())).collect();
        assert_eq!(layouts, [(Layout::WeightsLeft, true), (Layout::Columns, false)]);
        // each with its convolution's bias (trained, so not all zero) ...
        assert!(ops.iter().all(|op| op.bias().iter().any(|&b| b != 0.0)));
        // ... and no bias or ReLU left after it
        let after_direct = |n: &TypedNode| {
            n.inputs.iter().any(|i| direct.node(i.node).op_is::<DirectMatMul>())
                && n.op_as::<TypedBinOp>().is_some_and(|b| b.0.is::<Add>() || b.0.is::<Max>())
        };
        assert_eq!(direct.nodes().iter().filter(|n| after_direct(n)).count(), 0);
        assert_eq!(direct.nodes().iter().filter(|n| n.op_is::<EinSum>()).count(), 0);
        let worst = max_diff(typed, direct);
        assert!(worst < 1e-4, "max diff {worst}");
    }

    /// Whether `for_node` takes the einsum `expr` of activations of shape
    /// `x` times constant weights of shape `w`.
    fn served(expr: &str, x: &[usize], w: &[usize]) -> bool {
        let (inputs, output) = expr.split_once("->").unwrap();
        let inputs: Vec<&str> = inputs.split(',').collect();
        let axes = AxesMapping::from_strs(&inputs, &[output]).unwrap();
        let mut model = TypedModel::default();
        let xs = model.add_source("x", f32::fact(x)).unwrap();
        let weights = Tensor::from_shape(w, &noise(w.iter().product(), 1)).unwrap();
        let ws = model.add_const("w", weights).unwrap();
        let y = model.wire_node("product", EinSum::new(axes, f32::datum_type()), &[xs, ws]).unwrap();
        model.select_output_outlets(&y).unwrap();
        for_node(&model, model.node(y[0].node)).unwrap().is_some()
    }

    #[test]
    fn takes_only_the_einsums_whose_layout_it_has() {
        if !available() {
            return;
        }
        // a linear layer over tokens, either way round; a 1x1 convolution, to tokens or to channels
        assert!(served("amk,kn->amn", &[1, 12, 8], &[8, 16]));
        assert!(served("mk,nk->mn", &[12, 8], &[16, 8]));
        assert!(served("ihw,oi->hwo", &[8, 4, 6], &[16, 8]));
        assert!(served("nihw,oi->nohw", &[1, 8, 4, 6], &[16, 8]));
        // a diagonal (an axis twice in one operand)
        assert!(!served("mkk,kkn->mn", &[12, 4, 4], &[4, 4, 8]));
        // weights with two free axes, or a batch axis of their own
        assert!(!served("mk,kno->mno", &[12, 8], &[8, 4, 8]));
        assert!(!served("bmk,bkn->bmn", &[2, 12, 8], &[2, 8, 16]));
        // the contracted axes apart in the activations, or in another order than in the weights
        assert!(!served("kmj,kjn->mn", &[4, 12, 2], &[4, 2, 8]));
        assert!(!served("mkj,jkn->mn", &[12, 4, 2], &[2, 4, 8]));
        // the output's axes in an order no layout writes
        assert!(!served("hwk,kn->whn", &[4, 6, 8], &[8, 16]));
    }

    #[test]
    fn refuses_what_it_does_not_serve() {
        let w = vec![0.0; 4 * 8];
        let shape = |d: &[usize]| d.iter().copied().collect::<TVec<usize>>();
        let rows = |m, k, n| Product { m, k, n, layout: Layout::Rows { inner: None } };
        let plain = Weights::KMajor(&w);
        assert_eq!(DirectMatMul::new(rows(6, 4, 8), plain, None, false, shape(&[6, 8])).is_some(), available());
        let short = Weights::KMajor(&w[1..]);
        assert!(
            DirectMatMul::new(rows(6, 4, 8), short, None, false, shape(&[6, 8])).is_none(),
            "weights of the wrong size"
        );
        assert!(
            DirectMatMul::new(rows(6, 4, 8), plain, Some(&[0.0; 7]), false, shape(&[6, 8])).is_none(),
            "bias of the wrong size"
        );
        assert!(
            DirectMatMul::new(rows(6, 4, 8), plain, None, false, shape(&[6, 9])).is_none(),
            "an output of another size"
        );
        let inner = Product { m: 6, k: 4, n: 8, layout: Layout::Rows { inner: Some(4) } };
        assert!(DirectMatMul::new(inner, plain, None, false, shape(&[1, 8, 6])).is_none(), "I not dividing M");
        assert!(DirectMatMul::new(rows(0, 4, 8), plain, None, false, shape(&[0, 8])).is_none(), "no rows");
        let left = Product { m: 8, k: 4, n: 12, layout: Layout::WeightsLeft };
        assert!(
            DirectMatMul::new(left, plain, None, false, shape(&[8, 12])).is_none(),
            "12 pixels: not a multiple of 8"
        );
        // the paper size's linear layers stay tract's (its blocking for large matrices)
        let big = vec![0.0; 768 * 768];
        let vit = Product { m: 2025, k: 768, n: 768, layout: Layout::Rows { inner: None } };
        assert!(DirectMatMul::new(vit, Weights::KMajor(&big), None, false, shape(&[2025, 768])).is_none(), "2.3 MB");
        let tiny = vec![0.0; 192 * 96];
        let mlp = Product { m: 256, k: 192, n: 96, layout: Layout::Rows { inner: None } };
        let served = DirectMatMul::new(mlp, Weights::KMajor(&tiny), None, false, shape(&[256, 96])).is_some();
        assert_eq!(served, available(), "72 KB");
    }
}
