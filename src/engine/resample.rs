//! Resize + normalise in one pass over the pixels, written for the request
//! path: a 1280x960 camera frame shrinks to the 128-pixel model input in a
//! fraction of what a generic resize and a separate normalise loop cost.
//!
//! The filter is the one the trainer's preprocessing uses (PIL's BILINEAR:
//! a triangle whose support widens with the shrink factor, so shrinking
//! averages instead of aliasing), separable, with the same window and weight
//! rule per output sample. Two differences from PIL, together at most one
//! grey level: the vertical pass runs first (it reads whole rows, which the
//! compiler vectorises, so the costly pass runs on contiguous memory), and
//! the intermediate stays f32 (PIL rounds it to 8 bits). The final value is
//! rounded to 8 bits like PIL's output image, then normalised. (With AVX2 +
//! FMA the products are fused, so a value that lands exactly on a .5 can
//! round to the neighbouring grey level on a CPU without them.)

/// For every output sample, a window of `taps` consecutive input samples
/// starting at `start[i]` and its weights (summing to one; zeros pad the
/// windows that PIL truncates at the image border).
#[derive(Debug, Clone, PartialEq)]
pub struct Taps {
    pub taps: usize,
    pub start: Vec<usize>,
    pub weights: Vec<f32>,
}

impl Taps {
    /// The windows that map `input` samples onto `output` samples.
    pub fn new(input: usize, output: usize) -> Self {
        assert!(input > 0 && output > 0, "resample sizes must be positive");
        let scale = input as f64 / output as f64;
        let filterscale = scale.max(1.0);
        let support = filterscale; // the triangle's support is 1 input pixel, widened when shrinking
        let windows: Vec<(usize, Vec<f64>)> = (0..output)
            .map(|i| {
                let center = (i as f64 + 0.5) * scale;
                let lo = ((center - support + 0.5).floor().max(0.0)) as usize;
                let hi = (((center + support + 0.5).floor()) as usize).min(input);
                let w: Vec<f64> =
                    (lo..hi).map(|x| (1.0 - ((x as f64 - center + 0.5) / filterscale).abs()).max(0.0)).collect();
                (lo, w)
            })
            .collect();
        let taps = windows.iter().map(|(_, w)| w.len()).max().unwrap_or(1).clamp(1, input);
        let mut start = Vec::with_capacity(output);
        let mut weights = vec![0.0f32; output * taps];
        for (i, (lo, w)) in windows.iter().enumerate() {
            // Slide the fixed-width window left where it would run past the end.
            let s = (*lo).min(input - taps);
            let sum: f64 = w.iter().sum();
            let norm = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            for (j, v) in w.iter().enumerate() {
                weights[i * taps + (lo - s) + j] = (v * norm) as f32;
            }
            start.push(s);
        }
        Taps { taps, start, weights }
    }

    fn window(&self, i: usize) -> (usize, &[f32]) {
        (self.start[i], &self.weights[i * self.taps..(i + 1) * self.taps])
    }
}

/// Resample interleaved RGB `src` (`width x height`) to `out_w x out_h` and
/// write it normalised, channel-major, into the top-left of `dst`
/// (`3 x side x side`): `dst[c][y][x] = round(v) * mul[c] + add[c]`.
#[allow(clippy::too_many_arguments)]
pub fn resize_normalise_into(
    src: &[u8],
    width: usize,
    height: usize,
    out_w: usize,
    out_h: usize,
    side: usize,
    mul: [f32; 3],
    add: [f32; 3],
    dst: &mut [f32],
) {
    assert_eq!(src.len(), 3 * width * height, "source is not RGB of its size");
    assert!(out_w <= side && out_h <= side && dst.len() == 3 * side * side);
    if (out_w, out_h) == (width, height) {
        // a frame sent at the model's size: the windows are the identity
        normalise_into(src, width, height, side, mul, add, dst);
        return;
    }
    let rows = Taps::new(height, out_h);
    let cols = Taps::new(width, out_w);
    let stride = 3 * width;
    let plane = side * side;
    let accumulate = accumulator();
    // one float more than the row, so that every pixel loads as four lanes
    let mut acc = vec![0.0f32; stride + 1];
    let (mul, add) = ([mul[0], mul[1], mul[2], 0.0], [add[0], add[1], add[2], 0.0]);
    for y in 0..out_h {
        // vertical: one output row as a weighted sum of whole input rows
        acc.fill(0.0);
        let (s, w) = rows.window(y);
        for (t, &wt) in w.iter().enumerate() {
            if wt == 0.0 {
                continue;
            }
            accumulate(&mut acc[..stride], &src[(s + t) * stride..(s + t + 1) * stride], wt);
        }
        // horizontal: each output pixel from its window of that row
        horizontal(&acc, &cols, &mut dst[y * side..], plane, mul, add);
    }
}

/// What `resize_normalise_into` computes when nothing is resized (each
/// window is one pixel of weight 1 and one of weight 0, so the sum is the
/// pixel and its rounding does nothing): `dst[c][y][x] = v * mul[c] +
/// add[c]`, a multiply and an add, without the passes.
fn normalise_into(src: &[u8], width: usize, height: usize, side: usize, mul: [f32; 3], add: [f32; 3], dst: &mut [f32]) {
    let plane = side * side;
    for (y, row) in src.chunks_exact(3 * width).take(height).enumerate() {
        for c in 0..3 {
            let out = &mut dst[c * plane + y * side..c * plane + y * side + width];
            for (o, px) in out.iter_mut().zip(row.chunks_exact(3)) {
                *o = f32::from(px[c]) * mul[c] + add[c];
            }
        }
    }
}

/// One output row of the horizontal pass: pixel `x` of `acc` (interleaved
/// RGB with one float to spare) resampled by `cols`, rounded to 8 bits and
/// normalised into `dst[x]`, `dst[plane + x]`, `dst[2 * plane + x]`.
/// On x86-64 a pixel's three channels are one SSE vector (baseline, no
/// detection needed); elsewhere the same arithmetic lane by lane. Both give
/// the same floats: a multiply and an add each, in the same order.
fn horizontal(acc: &[f32], cols: &Taps, dst: &mut [f32], plane: usize, mul: [f32; 4], add: [f32; 4]) {
    let out_w = cols.start.len();
    assert!(out_w == 0 || dst.len() >= 2 * plane + out_w);
    let mut put = |x: usize, v: [f32; 4]| {
        dst[x] = v[0];
        dst[plane + x] = v[1];
        dst[2 * plane + x] = v[2];
    };
    let window = |x: usize| {
        let (s, w) = cols.window(x);
        (&acc[3 * s..3 * (s + w.len()) + 1], w)
    };
    // two pixels at a time: their sums are two independent chains of
    // additions, which the CPU overlaps (each pixel's order is unchanged)
    for x in (0..out_w / 2 * 2).step_by(2) {
        let [a, b] = pixel_pair([window(x), window(x + 1)], mul, add);
        put(x, a);
        put(x + 1, b);
    }
    if out_w % 2 == 1 {
        let (px, w) = window(out_w - 1);
        put(out_w - 1, pixel_lanes(px, w, mul, add));
    }
}

/// Two pixels' `pixel_lanes`; each `px` holds its `w.len()` RGB pixels and
/// one float more.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn pixel_pair(windows: [(&[f32], &[f32]); 2], mul: [f32; 4], add: [f32; 4]) -> [[f32; 4]; 2] {
    use std::arch::x86_64::*;
    let [(p0, w0), (p1, w1)] = windows;
    assert!(w0.len() == w1.len() && p0.len() > 3 * w0.len() && p1.len() > 3 * w1.len());
    // SAFETY: SSE2 is part of x86-64; every load reads p[3t..3t+4], inside
    // `p` by the assertion above.
    unsafe {
        let (mut v0, mut v1) = (_mm_setzero_ps(), _mm_setzero_ps());
        for t in 0..w0.len() {
            v0 = _mm_add_ps(v0, _mm_mul_ps(_mm_set1_ps(w0[t]), _mm_loadu_ps(p0.as_ptr().add(3 * t))));
            v1 = _mm_add_ps(v1, _mm_mul_ps(_mm_set1_ps(w1[t]), _mm_loadu_ps(p1.as_ptr().add(3 * t))));
        }
        let finish = |v: __m128| {
            // 8-bit like the trainer's resized image (round half up, clamp):
            // floor(v + 0.5) clamped to 0..=255 as the truncation of the
            // clamped value (max first, which turns NaN into 0)
            let clamped = _mm_min_ps(_mm_max_ps(_mm_add_ps(v, _mm_set1_ps(0.5)), _mm_setzero_ps()), _mm_set1_ps(255.0));
            let q = _mm_cvtepi32_ps(_mm_cvttps_epi32(clamped));
            let r = _mm_add_ps(_mm_mul_ps(q, _mm_loadu_ps(mul.as_ptr())), _mm_loadu_ps(add.as_ptr()));
            let mut out = [0.0f32; 4];
            _mm_storeu_ps(out.as_mut_ptr(), r);
            out
        };
        [finish(v0), finish(v1)]
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn pixel_pair(windows: [(&[f32], &[f32]); 2], mul: [f32; 4], add: [f32; 4]) -> [[f32; 4]; 2] {
    windows.map(|(px, w)| pixel_lanes(px, w, mul, add))
}

/// One pixel: its window's weighted sum per channel, rounded to 8 bits and
/// normalised (lane 3 is spare).
fn pixel_lanes(px: &[f32], w: &[f32], mul: [f32; 4], add: [f32; 4]) -> [f32; 4] {
    let mut v = [0.0f32; 4];
    for (t, &wt) in w.iter().enumerate() {
        for c in 0..4 {
            v[c] += wt * px[3 * t + c];
        }
    }
    std::array::from_fn(|c| {
        // the float-to-u8 cast truncates (and takes NaN to 0)
        f32::from((v[c] + 0.5).clamp(0.0, 255.0) as u8) * mul[c] + add[c]
    })
}

/// `acc += wt * row`, the vertical pass's inner loop (nearly all of the
/// work). The build targets baseline x86-64 (SSE2), so the AVX2 + FMA form
/// of the same loop is chosen at run time where the CPU has it: 8 lanes
/// instead of 4.
fn accumulator() -> fn(&mut [f32], &[u8], f32) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
        return |acc, row, wt| {
            // SAFETY: chosen only where the CPU has AVX2 and FMA (checked above).
            unsafe { accumulate_avx2(acc, row, wt) }
        };
    }
    accumulate_plain
}

fn accumulate_plain(acc: &mut [f32], row: &[u8], wt: f32) {
    for (a, &p) in acc.iter_mut().zip(row) {
        *a += wt * f32::from(p);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn accumulate_avx2(acc: &mut [f32], row: &[u8], wt: f32) {
    // mul_add is one instruction here (a libm call without FMA)
    for (a, &p) in acc.iter_mut().zip(row) {
        *a = wt.mul_add(f32::from(p), *a);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_windows_stay_inside() {
        for (input, output) in [(1280, 128), (960, 96), (474, 192), (100, 100), (10, 37), (3, 1), (1, 5)] {
            let t = Taps::new(input, output);
            for i in 0..output {
                let (s, w) = t.window(i);
                assert!(s + t.taps <= input, "{input}->{output}: window {i} runs past the end");
                let sum: f32 = w.iter().sum();
                assert!((sum - 1.0).abs() < 1e-5, "{input}->{output}: window {i} sums to {sum}");
            }
        }
    }

    #[test]
    fn same_size_is_the_identity() {
        let t = Taps::new(7, 7);
        for i in 0..7 {
            let (s, w) = t.window(i);
            for (j, v) in w.iter().enumerate() {
                let want = if s + j == i { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-6, "sample {i} tap {j}: {v}");
            }
        }
    }

    #[test]
    fn halving_averages_pixel_pairs_with_their_neighbours() {
        // PIL's 2x bilinear shrink: weights 1/8, 3/8, 3/8, 1/8 around each pair
        let t = Taps::new(8, 4);
        let (s, w) = t.window(1);
        let got: Vec<f32> = (0..8).map(|x| if x >= s && x < s + t.taps { w[x - s] } else { 0.0 }).collect();
        let want = [0.0, 0.125, 0.375, 0.375, 0.125, 0.0, 0.0, 0.0];
        for (g, e) in got.iter().zip(want) {
            assert!((g - e).abs() < 1e-6, "{got:?}");
        }
    }

    #[test]
    fn the_vector_pixels_are_the_lane_by_lane_ones() {
        let mut seed = 3u32;
        let mut next = move || {
            seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (seed >> 8) as f32 / (1 << 24) as f32
        };
        let (mul, add) = ([1.0 / 58.4, 1.0 / 57.1, 1.0 / 57.4, 0.0], [-2.1, -2.0, -1.8, 0.0]);
        for taps in [1usize, 2, 3, 6, 11] {
            for _ in 0..200 {
                // values around the rounding edges and beyond 0..=255
                let px: Vec<f32> = (0..3 * taps + 1).map(|_| next() * 300.0 - 20.0).collect();
                let raw: Vec<f32> = (0..taps).map(|_| next()).collect();
                let sum: f32 = raw.iter().sum();
                let w: Vec<f32> = raw.iter().map(|v| v / sum).collect();
                let shifted: Vec<f32> = px.iter().map(|v| 255.0 - v).collect();
                let [a, b] = pixel_pair([(&px, &w), (&shifted, &w)], mul, add);
                assert_eq!(a[..3], pixel_lanes(&px, &w, mul, add)[..3], "taps {taps}: {px:?} {w:?}");
                assert_eq!(b[..3], pixel_lanes(&shifted, &w, mul, add)[..3], "taps {taps}: {shifted:?} {w:?}");
            }
        }
        let nan = [f32::NAN; 4];
        assert_eq!(pixel_pair([(&nan, &[1.0]), (&nan, &[1.0])], [1.0; 4], [0.0; 4])[1][..3], [0.0; 3]);
    }

    #[test]
    fn at_the_same_size_the_copy_gives_the_passes_floats() {
        let (w, h, side) = (13usize, 9usize, 16usize);
        let src: Vec<u8> = (0..3 * w * h).map(|i| (i * 37 % 256) as u8).collect();
        let (mul, add) = ([1.0 / 58.395, 1.0 / 57.12, 1.0 / 57.375], [-2.1179, -2.0357, -1.8044]);
        // the general path's two passes, run by hand at the identity
        let mut passes = vec![-9.0f32; 3 * side * side];
        let rows = Taps::new(h, h);
        let cols = Taps::new(w, w);
        let mut acc = vec![0.0f32; 3 * w + 1];
        for y in 0..h {
            acc.fill(0.0);
            let (s, wt) = rows.window(y);
            for (t, &k) in wt.iter().enumerate() {
                accumulator()(&mut acc[..3 * w], &src[(s + t) * 3 * w..(s + t + 1) * 3 * w], k);
            }
            let m4 = [mul[0], mul[1], mul[2], 0.0];
            let a4 = [add[0], add[1], add[2], 0.0];
            horizontal(&acc, &cols, &mut passes[y * side..], side * side, m4, a4);
        }
        let mut copy = vec![-9.0f32; 3 * side * side];
        resize_normalise_into(&src, w, h, w, h, side, mul, add, &mut copy);
        assert_eq!(copy, passes);
        assert_eq!(copy[w], -9.0, "padding is left alone");
    }

    #[test]
    fn a_ramp_shrinks_to_its_local_means_and_pads_untouched() {
        // 8x2 image whose red channel is 0, 32, ..., 224 along x: halving
        // gives the mean of each window, green and blue constant
        let (w, h) = (8usize, 2usize);
        let mut src = vec![0u8; 3 * w * h];
        for y in 0..h {
            for x in 0..w {
                let p = 3 * (y * w + x);
                src[p] = (32 * x) as u8;
                src[p + 1] = 100;
                src[p + 2] = 7;
            }
        }
        let side = 5;
        let mut dst = vec![-9.0f32; 3 * side * side];
        resize_normalise_into(&src, w, h, 4, 1, side, [1.0; 3], [0.0; 3], &mut dst);
        // window 1 (centre 3.0): 1/8*32 + 3/8*64 + 3/8*96 + 1/8*128 = 80
        assert_eq!(dst[1], 80.0);
        assert_eq!(dst[side * side + 2], 100.0);
        assert_eq!(dst[2 * side * side + 3], 7.0);
        // outside the 4x1 image nothing was written
        assert_eq!(dst[4], -9.0);
        assert_eq!(dst[side], -9.0);
    }
}
