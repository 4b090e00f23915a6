//! Heads -> pose and confidence: softmax over the heatmap cells that cover
//! the floorplan (padding excluded), peak, 68 % radius, distinct peaks by
//! greedy suppression (ambiguity and top-k), yaw and its spread, and an
//! optional downsampled, quantized picture of the distribution.

use std::collections::BinaryHeap;

use super::preprocess::Geometry;
use super::{vonmises, FusionOutput, ModelSpec};

/// Tuning of the confidence numbers; see `Config` for the trade-offs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PostParams {
    pub suppression_radius_m: f64,
    pub ambiguity_ratio: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Options {
    pub top_k: usize,
    pub heatmap_size: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    pub x_px: f64,
    pub y_px: f64,
    pub mass: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct HeatmapImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
    pub scale: f64,
    pub cell_width_px: f64,
    pub cell_height_px: f64,
}

/// A pose in original floorplan pixels with its confidence.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    pub x_px: f64,
    pub y_px: f64,
    pub yaw_deg: f64,
    pub kappa: f64,
    pub yaw_std_deg: f64,
    pub peak_probability: f64,
    pub radius_68_m: f64,
    pub ambiguous: bool,
    pub second_peak_ratio: f64,
    pub candidates: Vec<Candidate>,
    pub heatmap: Option<HeatmapImage>,
}

/// The heatmap's cells, mapped to the original floorplan.
struct Grid {
    size: usize,
    /// Preprocessed pixels per heatmap cell.
    cell_px: f64,
    cell_center: f64,
    scale: f64,
    valid_cols: usize,
    valid_rows: usize,
}

impl Grid {
    fn new(spec: &ModelSpec, plan: &Geometry, size: usize) -> Self {
        let cell_px = spec.floorplan_size as f64 / size as f64;
        // A cell is real floorplan when its centre lies inside the resized image.
        let valid =
            |extent: u32| (0..size).take_while(|i| (*i as f64 + 0.5) * cell_px < f64::from(extent)).count().max(1);
        Grid {
            size,
            cell_px,
            cell_center: spec.cell_center,
            scale: plan.scale,
            valid_cols: valid(plan.resized_width),
            valid_rows: valid(plan.resized_height),
        }
    }

    fn to_px(&self, index: usize) -> (f64, f64) {
        let (row, col) = (index / self.size, index % self.size);
        let f = |i: usize| (i as f64 + self.cell_center) * self.cell_px / self.scale;
        (f(col), f(row))
    }
}

pub fn postprocess(
    out: &FusionOutput,
    spec: &ModelSpec,
    plan: &Geometry,
    pixels_per_meter: f64,
    params: &PostParams,
    options: &Options,
) -> Estimate {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2.
        return unsafe { postprocess_avx2(out, spec, plan, pixels_per_meter, params, options) };
    }
    postprocess_with(out, spec, plan, pixels_per_meter, params, options)
}

/// The same code compiled for AVX2: the release build targets baseline
/// x86-64, whose SSE2 loops are half as wide. Both give the same floats
/// (Rust never fuses a multiply and an add on its own). The parameter list
/// is written out again on purpose: a generic `with_avx2(closure)` leaves
/// the closure a function of its own, compiled without AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn postprocess_avx2(
    out: &FusionOutput,
    spec: &ModelSpec,
    plan: &Geometry,
    pixels_per_meter: f64,
    params: &PostParams,
    options: &Options,
) -> Estimate {
    postprocess_with(out, spec, plan, pixels_per_meter, params, options)
}

// Everything below is inlined into the two entry points above.
#[inline(always)]
fn postprocess_with(
    out: &FusionOutput,
    spec: &ModelSpec,
    plan: &Geometry,
    pixels_per_meter: f64,
    params: &PostParams,
    options: &Options,
) -> Estimate {
    let grid = Grid::new(spec, plan, out.heatmap_size);
    let (probs, top) = softmax_valid(&out.heatmap, &grid);
    // Heatmap cells -> meters.
    let cell_m = grid.cell_px / grid.scale / pixels_per_meter;
    let suppression_cells = (params.suppression_radius_m / cell_m).max(2.0);
    let peaks = distinct_peaks(&probs, &grid, suppression_cells, options.top_k.max(2), top);
    let (peak, peak_mass) = peaks.first().copied().unwrap_or((0, 0.0));
    let second_peak_ratio = match peaks.get(1) {
        Some((_, m)) if peak_mass > 0.0 => (m / peak_mass).min(1.0),
        _ => 0.0,
    };
    let (x_px, y_px) = grid.to_px(peak);
    let [c, s] = out.orientation.map(f64::from);
    let kappa = spec.concentration(f64::from(out.kappa_raw));
    Estimate {
        x_px,
        y_px,
        yaw_deg: yaw_degrees(c, s),
        kappa,
        yaw_std_deg: vonmises::yaw_std_deg(kappa),
        peak_probability: f64::from(probs[peak]),
        radius_68_m: radius_cells(&probs, &grid, peak, 0.68) * cell_m,
        ambiguous: second_peak_ratio >= params.ambiguity_ratio,
        second_peak_ratio,
        candidates: peaks
            .iter()
            .take(options.top_k)
            .map(|&(i, mass)| {
                let (x_px, y_px) = grid.to_px(i);
                Candidate { x_px, y_px, mass }
            })
            .collect(),
        heatmap: (options.heatmap_size > 0).then(|| picture(&probs, &grid, options.heatmap_size)),
    }
}

/// atan2 in degrees, in (-180, 180].
pub fn yaw_degrees(cos: f64, sin: f64) -> f64 {
    let d = sin.atan2(cos).to_degrees();
    if d <= -180.0 {
        d + 360.0
    } else {
        d
    }
}

/// Probabilities over the full grid (padding cells get exactly 0) and the
/// largest of them: the top logit's cell, e^0 = 1 times the normaliser.
#[inline(always)]
fn softmax_valid(logits: &[f32], grid: &Grid) -> (Vec<f32>, f32) {
    let mut probs = vec![0.0f32; logits.len()];
    let rows = || (0..grid.valid_rows).map(|r| r * grid.size..r * grid.size + grid.valid_cols);
    // NaN logits (a broken model) never win a comparison: they get 0 below
    let max = rows().map(|r| lane_max(&logits[r])).fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f64;
    for r in rows() {
        let out = &mut probs[r.clone()];
        for (p, l) in out.iter_mut().zip(&logits[r]) {
            // exp below e^-80 is 0 at f32 precision against the peak's 1
            let d = l - max;
            let e = exp_neg(d.max(-80.0));
            *p = if d > -80.0 { e } else { 0.0 };
        }
        sum += f64::from(lane_sum(out));
    }
    let inv = if sum > 0.0 && sum.is_finite() { (1.0 / sum) as f32 } else { 0.0 };
    probs.iter_mut().for_each(|p| *p *= inv);
    (probs, inv)
}

/// Largest non-NaN value; eight independent lanes so that it vectorises
/// (a single running maximum is a dependency chain the compiler keeps scalar).
#[inline(always)]
fn lane_max(v: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder();
    for ch in chunks {
        for (m, &x) in lanes.iter_mut().zip(ch) {
            *m = if x > *m { x } else { *m };
        }
    }
    tail.iter().chain(&lanes).fold(f32::NEG_INFINITY, |m, &x| if x > m { x } else { m })
}

/// Sum in eight lanes (vectorises; f32 addition order is otherwise fixed).
#[inline(always)]
fn lane_sum(v: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = v.chunks_exact(8);
    let tail: f32 = chunks.remainder().iter().sum();
    for ch in chunks {
        for (s, &x) in lanes.iter_mut().zip(ch) {
            *s += x;
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// e^x for x in [-80, 0] (clamped to [-87, 0]; relative error ~1e-7): range reduction to
/// 2^k e^r with |r| <= ln 2 / 2 and a degree-6 polynomial. Branch-free, so
/// the softmax loop vectorises; libm's expf was half of postprocessing.
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // round to nearest without libm: adding 1.5 * 2^23 pushes the fraction out
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 0.0);
    let shifted = x * LOG2_E + ROUND;
    let k = shifted - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = 1.987_569_2e-4_f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    // 2^k from k's integer value, which sits in the low bits of `shifted`
    // (no float-to-int conversion, so the loop stays in vector registers)
    let biased = shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    e * f32::from_bits(biased << 23)
}

/// Cells at least as likely as each of their (in-grid) 8 neighbours and at
/// least `floor`, by a separable 3x3 max filter: the three-way maximum along
/// each row, then across three consecutive rows (probabilities are finite,
/// so plain comparisons do). Each pass is a loop over equal slices without
/// bounds checks, so it vectorises; the cells that pass are rare.
#[inline(always)]
fn local_maxima(probs: &[f32], grid: &Grid, floor: f32) -> Vec<usize> {
    let (rows, cols, n) = (grid.valid_rows, grid.valid_cols, grid.size);
    let row = |r: usize| &probs[r * n..r * n + cols];
    // rolling window of the row maxima of rows r-1, r, r+1
    let mut win = [vec![0.0f32; cols], vec![0.0f32; cols], vec![0.0f32; cols]];
    let mut hit = vec![0u8; cols];
    // row -1 does not exist: repeating row 0 leaves the maximum unchanged
    row_max3(row(0), &mut win[1]);
    let (above, rest) = win.split_at_mut(1);
    above[0].copy_from_slice(&rest[0]);
    let mut maxima = Vec::new();
    for r in 0..rows {
        if r + 1 < rows {
            row_max3(row(r + 1), &mut win[2]);
        } else {
            // likewise for the row below the last
            let (done, below) = win.split_at_mut(2);
            below[0].copy_from_slice(&done[1]);
        }
        let around = win[0].iter().zip(&win[1]).zip(&win[2]);
        for ((h, &p), ((&a, &b), &c)) in hit.iter_mut().zip(row(r)).zip(around) {
            *h = u8::from((p >= floor) & (p >= max2(max2(a, b), c)));
        }
        // hits are rare: eight cells at a time are one word to test
        let eights = hit.chunks_exact(8);
        let tail = eights.len() * 8;
        for (k, eight) in eights.enumerate() {
            if u64::from_ne_bytes(eight.try_into().expect("eight bytes")) != 0 {
                let base = r * n + 8 * k;
                maxima.extend(eight.iter().enumerate().filter(|(_, &h)| h != 0).map(|(c, _)| base + c));
            }
        }
        maxima.extend((tail..cols).filter(|&c| hit[c] != 0).map(|c| r * n + c));
        win.rotate_left(1);
    }
    maxima
}

/// `out[c]` = the largest of `row[c - 1..=c + 1]` (within the row). A
/// function, inlined, rather than a closure: a closure that is not inlined
/// is compiled without the caller's AVX2.
#[inline(always)]
fn row_max3(row: &[f32], out: &mut [f32]) {
    let cols = row.len();
    if cols == 1 {
        out[0] = row[0];
        return;
    }
    out[0] = max2(row[0], row[1]);
    out[cols - 1] = max2(row[cols - 2], row[cols - 1]);
    let inner = out[1..cols - 1].iter_mut().zip(row.iter().zip(&row[1..]).zip(&row[2..]));
    for (o, ((&a, &b), &c)) in inner {
        *o = max2(max2(a, b), c);
    }
}

#[inline(always)]
fn max2(a: f32, b: f32) -> f32 {
    if a > b {
        a
    } else {
        b
    }
}

/// Greedy suppression over local maxima: take the most likely unclaimed
/// local maximum, claim every unclaimed cell within `radius` cells of it;
/// its mass is what it claimed. Only local maxima compete, so the flank of
/// one broad peak is never mistaken for a second one. Ties go to the lower
/// index (row-major order).
///
/// The greedy order is by probability, so the maxima below some floor come
/// last: once `count` peaks have won above it, none below could have
/// changed the answer (which cells a peak claims does not depend on the
/// maxima considered). So the maxima of at least a thousandth of the top
/// cell are tried first, then those of a millionth, then all of them, each
/// only when the last gave fewer than `count` peaks; the answer is what
/// all of them would give.
#[inline(always)]
fn distinct_peaks(probs: &[f32], grid: &Grid, radius: f64, count: usize, top: f32) -> Vec<(usize, f64)> {
    for floor in [top * 1e-3, top * 1e-6] {
        let peaks = greedy_peaks(probs, grid, radius, count, floor);
        if peaks.len() >= count {
            return peaks;
        }
    }
    greedy_peaks(probs, grid, radius, count, 0.0)
}

#[inline(always)]
fn greedy_peaks(probs: &[f32], grid: &Grid, radius: f64, count: usize, floor: f32) -> Vec<(usize, f64)> {
    let (rows, cols, n) = (grid.valid_rows, grid.valid_cols, grid.size);
    assert!(probs.len() <= u32::MAX as usize, "heatmap indices must fit the heap keys");
    // no cell lies farther than the grid's diagonal, so a larger radius
    // claims the same cells (and a huge one would overflow the spans)
    let radius = radius.min(((rows * rows + cols * cols) as f64).sqrt() + 1.0);
    let mut claimed = vec![true; probs.len()];
    for r in 0..rows {
        claimed[r * n..r * n + cols].fill(false);
    }
    // probabilities are finite and >= 0, so their bit patterns order like
    // them; below them the index, inverted so that the lower one wins a tie
    let key = |i: usize| u64::from(probs[i].to_bits()) << 32 | u64::from(!(i as u32));
    let mut order: BinaryHeap<u64> = local_maxima(probs, grid, floor).into_iter().map(key).collect();
    let reach = radius.ceil() as usize;
    let r2 = radius * radius;
    let mut peaks = Vec::with_capacity(count);
    while peaks.len() < count {
        let Some(k) = order.pop() else { break };
        let peak = !(k as u32) as usize;
        if claimed[peak] {
            continue;
        }
        let (pr, pc) = (peak / n, peak % n);
        let mut mass = 0.0f64;
        for r in pr.saturating_sub(reach)..=(pr + reach).min(rows - 1) {
            // the columns c with (r - pr)^2 + (c - pc)^2 <= radius^2
            let Some(half) = half_chord(r2 - (r.abs_diff(pr) as f64).powi(2)) else { continue };
            let span = r * n + pc.saturating_sub(half)..=r * n + (pc + half).min(cols - 1);
            mass += claim(&mut claimed[span.clone()], &probs[span]);
        }
        peaks.push((peak, mass));
    }
    peaks
}

/// Marks a span of cells claimed and returns the mass of those that were
/// not yet, in four lanes (independent chains of additions; a single sum
/// waits for each addition before the next).
#[inline(always)]
fn claim(claimed: &mut [bool], probs: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 4];
    let mut taken = claimed.chunks_exact_mut(4);
    let mut ps = probs.chunks_exact(4);
    for (t, p) in (&mut taken).zip(&mut ps) {
        for k in 0..4 {
            lanes[k] += if t[k] { 0.0 } else { f64::from(p[k]) };
            t[k] = true;
        }
    }
    for (t, &p) in taken.into_remainder().iter_mut().zip(ps.remainder()) {
        lanes[0] += if *t { 0.0 } else { f64::from(p) };
        *t = true;
    }
    (lanes[0] + lanes[1]) + (lanes[2] + lanes[3])
}

/// The largest whole h with h^2 <= `rest`, none for `rest` < 0.
#[inline(always)]
fn half_chord(rest: f64) -> Option<usize> {
    if rest < 0.0 {
        return None;
    }
    let mut h = rest.sqrt() as usize;
    while ((h + 1) * (h + 1)) as f64 <= rest {
        h += 1;
    }
    while h > 0 && (h * h) as f64 > rest {
        h -= 1;
    }
    Some(h)
}

/// Smallest radius (in cells) around `peak` holding `fraction` of the mass,
/// interpolated within quarter-cell distance bins; at least half a cell.
/// Per row, the cells' bins are computed first (a loop that vectorises),
/// then their mass is added into four banks of bins in turn: neighbouring
/// cells often fall in the same bin, and one bank would make every addition
/// wait for the previous one.
#[inline(always)]
fn radius_cells(probs: &[f32], grid: &Grid, peak: usize, fraction: f64) -> f64 {
    const BINS_PER_CELL: f32 = 4.0;
    let (pr, pc) = ((peak / grid.size) as f32, (peak % grid.size) as f32);
    let cols = grid.valid_cols;
    let max_d = ((grid.valid_rows.pow(2) + cols.pow(2)) as f64).sqrt();
    let len = (max_d * f64::from(BINS_PER_CELL)) as usize + 2;
    let mut banks = vec![[0.0f64; 4]; len];
    let dc2: Vec<f32> = (0..cols).map(|c| (c as f32 - pc).powi(2)).collect();
    let mut bin = vec![0u32; cols];
    for r in 0..grid.valid_rows {
        let dr2 = (r as f32 - pr).powi(2);
        for (b, &d2) in bin.iter_mut().zip(&dc2) {
            // truncation of a distance >= 0. Rust's checked `as i32` stays
            // scalar (a compare and a branch for NaN a cell); the plain
            // truncation is one vector instruction for eight cells (there is
            // none for u32 before AVX-512)
            let d = (dr2 + d2).sqrt() * BINS_PER_CELL;
            // SAFETY: squares of grid offsets below 2^12 are exact, so `d` is
            // finite, >= 0 and far inside i32's range.
            *b = unsafe { d.to_int_unchecked::<i32>() } as u32;
        }
        let row = &probs[r * grid.size..r * grid.size + cols];
        let (quads, tail) = (row.chunks_exact(4), row.len() / 4 * 4);
        for (ps, bs) in quads.zip(bin.chunks_exact(4)) {
            for k in 0..4 {
                banks[bs[k] as usize][k] += f64::from(ps[k]);
            }
        }
        for c in tail..cols {
            banks[bin[c] as usize][c % 4] += f64::from(row[c]);
        }
    }
    let bins: Vec<f64> = banks.iter().map(|b| (b[0] + b[1]) + (b[2] + b[3])).collect();
    let total: f64 = bins.iter().sum();
    let target = fraction * total;
    let mut acc = 0.0;
    for (i, m) in bins.iter().enumerate() {
        if acc + m >= target && *m > 0.0 {
            let within = (target - acc) / m;
            return ((i as f64 + within) / f64::from(BINS_PER_CELL)).max(0.5);
        }
        acc += m;
    }
    max_d
}

/// The valid part of the distribution summed into at most `max_side` cells
/// on the longer side, quantized to bytes (mass = value * scale).
#[inline(always)]
fn picture(probs: &[f32], grid: &Grid, max_side: usize) -> HeatmapImage {
    let (vw, vh) = (grid.valid_cols, grid.valid_rows);
    let factor = (vw.max(vh) as f64 / max_side as f64).max(1.0);
    let width = ((vw as f64 / factor).ceil() as usize).max(1);
    let height = ((vh as f64 / factor).ceil() as usize).max(1);
    let mut mass = vec![0.0f64; width * height];
    for r in 0..vh {
        let y = r * height / vh;
        for c in 0..vw {
            mass[y * width + c * width / vw] += f64::from(probs[r * grid.size + c]);
        }
    }
    let max = mass.iter().copied().fold(0.0, f64::max);
    let scale = if max > 0.0 { max / 255.0 } else { 1.0 };
    let extent_px = |cells: usize| cells as f64 * grid.cell_px / grid.scale;
    HeatmapImage {
        width,
        height,
        data: mass.iter().map(|m| (m / scale).round().clamp(0.0, 255.0) as u8).collect(),
        scale,
        cell_width_px: extent_px(vw) / width as f64,
        cell_height_px: extent_px(vh) / height as f64,
    }
}

#[cfg(test)]
mod tests;
