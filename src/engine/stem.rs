//! An encoder's first convolution as a matrix product over patches.
//!
//! The CNN encoders open with a 3x3, stride-2 convolution of the 3-channel
//! image: 27 multiply-adds per output. tract runs it behind a lazy im2col
//! that packs those 27 rows on the fly, at a few G multiply-adds a second
//! (0.79 ms for the tiny image encoder's stem, 18 % of the stage, where
//! onnxruntime takes 0.22). Handed the 27 x n x n patches instead, the same
//! weights run as a 1x1 convolution in 0.19 ms. So the engine rewrites the
//! stem when it loads the file (the bundle is unchanged; the weights keep
//! their bytes, [out, 3, 3, 3] read as [out, 27, 1, 1]), and gathers the
//! patches itself from the preprocessed image. The same function: each
//! output is the same 27 products, only their order in the sum may differ.

use std::path::Path;

use tract_onnx::pb;
use tract_onnx::prelude::*;

/// The geometry of a rewritten stem: the patches it takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stem {
    /// channels of the image (3)
    pub channels: usize,
    /// side of the square image
    pub side: usize,
    /// side of the stem's output grid
    pub out: usize,
}

const KERNEL: usize = 3;
const STRIDE: usize = 2;
const PAD: usize = 1;

impl Stem {
    /// Rows of the patch matrix: channel-major, then kernel row, then column
    /// (the order of an ONNX Conv weight's last three axes).
    pub fn rows(&self) -> usize {
        self.channels * KERNEL * KERNEL
    }

    /// The input shape the rewritten stage takes.
    pub fn shape(&self) -> [usize; 4] {
        [1, self.rows(), self.out, self.out]
    }

    /// `image` (`channels x side x side`, channel-major) as the patch matrix
    /// `rows x out x out`, zero where a patch reaches over the border (the
    /// convolution's zero padding).
    pub fn patches(&self, image: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; self.rows() * self.out * self.out];
        self.patches_into(image, &mut out);
        out
    }

    /// The patches as a `shape()` tensor (what the rewritten stage takes),
    /// gathered straight into it.
    pub fn tensor(&self, image: &[f32]) -> TractResult<Tensor> {
        let mut t = Tensor::zero::<f32>(&self.shape())?;
        self.patches_into(image, t.try_as_plain_ram_mut()?.as_slice_mut::<f32>()?);
        Ok(t)
    }

    /// `patches` into `out`, which holds zeros (the border is not written).
    fn patches_into(&self, image: &[f32], out: &mut [f32]) {
        let (s, n) = (self.side, self.out);
        assert_eq!(image.len(), self.channels * s * s, "image size");
        assert_eq!(out.len(), self.rows() * n * n, "patches size");
        for c in 0..self.channels {
            let plane = &image[c * s * s..(c + 1) * s * s];
            for ky in 0..KERNEL {
                for kx in 0..KERNEL {
                    let row = (c * KERNEL + ky) * KERNEL + kx;
                    let dst = &mut out[row * n * n..(row + 1) * n * n];
                    // output columns whose input column 2 * ox + kx - 1 lies inside
                    let ox0 = usize::from(kx < PAD);
                    let ox1 = n.min((s + PAD - kx).div_ceil(STRIDE));
                    for oy in 0..n {
                        let Some(y) = (STRIDE * oy + ky).checked_sub(PAD).filter(|y| *y < s) else {
                            continue;
                        };
                        let src = &plane[y * s..(y + 1) * s];
                        let line = &mut dst[oy * n..(oy + 1) * n];
                        for ox in ox0..ox1 {
                            line[ox] = src[STRIDE * ox + kx - PAD];
                        }
                    }
                }
            }
        }
    }
}

/// A stage file decoded once and parsed, with its stem rewritten where it is
/// one (`rewrite`; `input` names the image, None: the file's first input):
/// the model, and the Stem where the rewrite was made.
pub fn parse(
    onnx: &tract_onnx::Onnx,
    path: &Path,
    input: Option<&str>,
    side: usize,
) -> TractResult<(InferenceModel, Option<Stem>)> {
    let mut proto = onnx.proto_model_for_path(path)?;
    let first = || proto.graph.as_ref().and_then(|g| g.input.first()).map(|i| i.name.clone());
    let stem = match input.map(str::to_string).or_else(first) {
        Some(name) => rewrite(&mut proto, &name, side),
        None => None,
    };
    // the file's folder, for weights stored beside it (as model_for_path does)
    let parsed = onnx.parse(&proto, path.parent().and_then(Path::to_str))?;
    if !parsed.unresolved_inputs.is_empty() {
        return Err(TractError::msg(format!("could not resolve inputs at top level: {:?}", parsed.unresolved_inputs)));
    }
    Ok((parsed.model, stem))
}

/// Rewrites, in place, the convolution that reads graph input `input` into
/// a 1x1 convolution over the patches of `Stem`, where it is the only
/// reader of that input and a 3x3, stride-2, pad-1, undilated, ungrouped
/// convolution of a `side x side` image with its weights stored in the file.
/// None (nothing changed) for any other graph.
pub fn rewrite(proto: &mut pb::ModelProto, input: &str, side: usize) -> Option<Stem> {
    let graph = proto.graph.as_mut()?;
    let mut readers = graph.node.iter().enumerate().filter(|(_, n)| n.input.iter().any(|i| i == input));
    let (at, _) = readers.next()?;
    if readers.next().is_some() {
        return None;
    }
    let node = &graph.node[at];
    let ints = |name: &str| node.attribute.iter().find(|a| a.name == name).map(|a| a.ints.clone());
    let int = |name: &str| node.attribute.iter().find(|a| a.name == name).map(|a| a.i);
    let auto_pad = node.attribute.iter().find(|a| a.name == "auto_pad").map(|a| a.s.clone());
    let fits = node.op_type == "Conv"
        && node.input.first().map(String::as_str) == Some(input)
        && ints("kernel_shape") == Some(vec![3, 3])
        && ints("strides") == Some(vec![2, 2])
        && ints("pads") == Some(vec![1, 1, 1, 1])
        && ints("dilations").is_none_or(|d| d == [1, 1])
        && int("group").is_none_or(|g| g == 1)
        && auto_pad.is_none_or(|p| p.is_empty() || p == b"NOTSET")
        && side % STRIDE == 0;
    if !fits {
        return None;
    }
    let weight = node.input.get(1)?.clone();
    let w = graph.initializer.iter_mut().find(|t| t.name == weight)?;
    let [o, c, 3, 3] = w.dims[..] else { return None };
    w.dims = vec![o, c * 9, 1, 1];
    let node = &mut graph.node[at];
    for a in node.attribute.iter_mut() {
        match a.name.as_str() {
            "kernel_shape" | "strides" | "dilations" => a.ints = vec![1, 1],
            "pads" => a.ints = vec![0, 0, 0, 0],
            _ => {}
        }
    }
    Some(Stem { channels: c as usize, side, out: side / STRIDE })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    }

    /// The 3x3 stride-2 pad-1 convolution written out directly.
    fn direct(image: &[f32], w: &[f32], c: usize, s: usize, o: usize) -> Vec<f32> {
        let n = s / 2;
        let mut out = vec![0.0f32; o * n * n];
        for oc in 0..o {
            for oy in 0..n {
                for ox in 0..n {
                    let mut acc = 0.0f32;
                    for ic in 0..c {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (y, x) = ((2 * oy + ky) as isize - 1, (2 * ox + kx) as isize - 1);
                                if y < 0 || x < 0 || y >= s as isize || x >= s as isize {
                                    continue;
                                }
                                acc += w[((oc * c + ic) * 3 + ky) * 3 + kx]
                                    * image[(ic * s + y as usize) * s + x as usize];
                            }
                        }
                    }
                    out[(oc * n + oy) * n + ox] = acc;
                }
            }
        }
        out
    }

    #[test]
    fn patches_times_the_weights_are_the_convolution() {
        for s in [2, 6, 16] {
            let (c, o) = (3, 4);
            let image = noise(c * s * s, s as u64);
            let w = noise(o * c * 9, 7);
            let stem = Stem { channels: c, side: s, out: s / 2 };
            let p = stem.patches(&image);
            let n = s / 2;
            assert_eq!(p.len(), 27 * n * n);
            let want = direct(&image, &w, c, s, o);
            for oc in 0..o {
                for px in 0..n * n {
                    let got: f32 = (0..27).map(|r| w[oc * 27 + r] * p[r * n * n + px]).sum();
                    assert!((got - want[oc * n * n + px]).abs() < 1e-5, "side {s}, out {oc}, pixel {px}");
                }
            }
        }
    }

    fn conv(attrs: &[(&str, Vec<i64>)], inputs: &[&str]) -> pb::ModelProto {
        let attribute = attrs
            .iter()
            .map(|(name, ints)| pb::AttributeProto { name: name.to_string(), ints: ints.clone(), ..Default::default() })
            .collect();
        let node = pb::NodeProto {
            op_type: "Conv".into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec!["y".into()],
            attribute,
            ..Default::default()
        };
        let weight = pb::TensorProto { name: "w".into(), dims: vec![24, 3, 3, 3], ..Default::default() };
        let graph = pb::GraphProto { node: vec![node], initializer: vec![weight], ..Default::default() };
        pb::ModelProto { graph: Some(graph), ..Default::default() }
    }

    #[test]
    fn only_the_stem_it_knows_is_rewritten() {
        let stem = vec![("kernel_shape", vec![3, 3]), ("strides", vec![2, 2]), ("pads", vec![1, 1, 1, 1])];
        let mut proto = conv(&stem, &["image", "w"]);
        assert_eq!(rewrite(&mut proto, "image", 128), Some(Stem { channels: 3, side: 128, out: 64 }));
        let g = proto.graph.unwrap();
        assert_eq!(g.initializer[0].dims, vec![24, 27, 1, 1]);
        let ints: Vec<_> = g.node[0].attribute.iter().map(|a| (a.name.as_str(), a.ints.clone())).collect();
        assert_eq!(ints, vec![("kernel_shape", vec![1, 1]), ("strides", vec![1, 1]), ("pads", vec![0, 0, 0, 0])]);
        // another stride, another input, an odd side: left as they are
        let mut other = stem.clone();
        other[1].1 = vec![1, 1];
        assert_eq!(rewrite(&mut conv(&other, &["image", "w"]), "image", 128), None);
        assert_eq!(rewrite(&mut conv(&stem, &["x", "w"]), "image", 128), None);
        assert_eq!(rewrite(&mut conv(&stem, &["image", "w"]), "image", 127), None);
    }
}
