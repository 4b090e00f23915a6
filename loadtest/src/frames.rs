//! The frames a run sends, read and prepared once before it starts: as
//! their files' bytes, re-encoded at a smaller size, or as raw RGB pixels
//! (what a client that holds camera buffers sends, with nothing for the
//! server to decode).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use image::codecs::jpeg::JpegEncoder;
use image::imageops::FilterType;
use image::{ImageFormat, RgbImage};

use crate::proto as pb;

/// Raw pixel formats the load generator can send.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RawFormat {
    /// Packed RGB, 3 bytes a pixel.
    Rgb8,
    /// YUV 4:2:0 (luma, then Cb Cr interleaved at half size), full-range
    /// BT.601: what a phone camera gives.
    Nv12,
}

/// How each frame goes on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameForm {
    /// Raw pixels of this format instead of PNG / JPEG bytes.
    pub raw: Option<RawFormat>,
    /// Resized first so that the longer side is this many pixels.
    pub side: Option<u32>,
}

impl FrameForm {
    /// The name the report gives the frames' format.
    pub fn label(&self) -> &'static str {
        match self.raw {
            None => "encoded",
            Some(RawFormat::Rgb8) => "raw_rgb8",
            Some(RawFormat::Nv12) => "raw_nv12",
        }
    }
}

/// JPEG quality of a frame re-encoded at --frame-side (that of the
/// bundle's fixture frames).
const JPEG_QUALITY: u8 = 90;

/// Frames in name order. The default folders are the bundle's fixtures and
/// the walk-through's demo frames; files named floorplan* are skipped.
pub fn load(dir: Option<&Path>, form: FrameForm) -> anyhow::Result<(PathBuf, Vec<pb::Frame>)> {
    let dirs: Vec<PathBuf> = match dir {
        Some(d) => vec![d.to_path_buf()],
        None => vec!["models/sloft-tiny/fixtures".into(), "examples/demo/frames".into()],
    };
    for d in &dirs {
        let Ok(entries) = std::fs::read_dir(d) else { continue };
        let mut paths: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
                format_of(p).is_some() && !stem.starts_with("floorplan")
            })
            .collect();
        paths.sort();
        if paths.is_empty() {
            continue;
        }
        let frames = paths
            .iter()
            .map(|p| {
                let bytes = std::fs::read(p).with_context(|| format!("reading {}", p.display()))?;
                prepare(bytes, format_of(p).expect("filtered above"), form)
                    .with_context(|| format!("preparing {}", p.display()))
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        return Ok((d.clone(), frames));
    }
    bail!("no frames (.jpg/.jpeg/.png) found in {dirs:?}; pass --frames DIR")
}

fn format_of(path: &Path) -> Option<ImageFormat> {
    match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
        "jpg" | "jpeg" => Some(ImageFormat::Jpeg),
        "png" => Some(ImageFormat::Png),
        _ => None,
    }
}

/// One file's bytes as the frame to send.
pub fn prepare(bytes: Vec<u8>, format: ImageFormat, form: FrameForm) -> anyhow::Result<pb::Frame> {
    if form.raw.is_none() && form.side.is_none() {
        return Ok(pb::Frame { image: bytes, raw: None });
    }
    let mut rgb = image::load_from_memory_with_format(&bytes, format)?.into_rgb8();
    if let Some(side) = form.side {
        let (w, h) = resized(rgb.width(), rgb.height(), side);
        if (w, h) != rgb.dimensions() {
            rgb = image::imageops::resize(&rgb, w, h, FilterType::Triangle);
        }
    }
    if let Some(raw) = form.raw {
        let (width, height) = rgb.dimensions();
        let (format, data) = match raw {
            RawFormat::Rgb8 => (pb::PixelFormat::Rgb8, rgb.into_raw()),
            RawFormat::Nv12 => (pb::PixelFormat::Nv12, to_nv12(&rgb)),
        };
        let raw = pb::RawImage { width, height, format: format.into(), data };
        return Ok(pb::Frame { image: Vec::new(), raw: Some(raw) });
    }
    Ok(pb::Frame { image: encode(&rgb, format)?, raw: None })
}

/// RGB to full-range BT.601 NV12 (JPEG's forward formulas); each chroma
/// sample is the mean of the 2x2 pixels it covers (those inside the image).
fn to_nv12(rgb: &RgbImage) -> Vec<u8> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let px = |x: usize, y: usize| rgb.get_pixel(x as u32, y as u32).0.map(f64::from);
    let mut out: Vec<u8> = Vec::with_capacity(w * h + w.div_ceil(2) * h.div_ceil(2) * 2);
    for y in 0..h {
        for x in 0..w {
            let [r, g, b] = px(x, y);
            out.push((0.299 * r + 0.587 * g + 0.114 * b).round().clamp(0.0, 255.0) as u8);
        }
    }
    for cy in 0..h.div_ceil(2) {
        for cx in 0..w.div_ceil(2) {
            let (mut cb, mut cr, mut n) = (0.0, 0.0, 0.0);
            for (x, y) in [(2 * cx, 2 * cy), (2 * cx + 1, 2 * cy), (2 * cx, 2 * cy + 1), (2 * cx + 1, 2 * cy + 1)] {
                if x < w && y < h {
                    let [r, g, b] = px(x, y);
                    cb += 128.0 - 0.168_736 * r - 0.331_264 * g + 0.5 * b;
                    cr += 128.0 + 0.5 * r - 0.418_688 * g - 0.081_312 * b;
                    n += 1.0;
                }
            }
            out.push((cb / n).round().clamp(0.0, 255.0) as u8);
            out.push((cr / n).round().clamp(0.0, 255.0) as u8);
        }
    }
    out
}

/// The longer side made `side`, the aspect kept (rounded, at least 1).
fn resized(width: u32, height: u32, side: u32) -> (u32, u32) {
    let scale = f64::from(side) / f64::from(width.max(height));
    let f = |v: u32| ((f64::from(v) * scale).round() as u32).max(1);
    (f(width), f(height))
}

fn encode(rgb: &RgbImage, format: ImageFormat) -> anyhow::Result<Vec<u8>> {
    let mut out = Vec::new();
    if format == ImageFormat::Jpeg {
        rgb.write_with_encoder(JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY))?;
    } else {
        rgb.write_to(&mut std::io::Cursor::new(&mut out), format)?;
    }
    Ok(out)
}

/// Bytes of image data per frame, on average (what a run puts on the wire
/// besides the protobuf framing).
pub fn mean_bytes(frames: &[pb::Frame]) -> f64 {
    let bytes = |f: &pb::Frame| f.image.len() + f.raw.as_ref().map_or(0, |r| r.data.len());
    frames.iter().map(bytes).sum::<usize>() as f64 / frames.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        encode(&RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 90])), ImageFormat::Jpeg).unwrap()
    }

    #[test]
    fn files_go_as_they_are_unless_asked_otherwise() {
        let bytes = jpeg(40, 30);
        let plain = FrameForm { raw: None, side: None };
        let f = prepare(bytes.clone(), ImageFormat::Jpeg, plain).unwrap();
        assert_eq!((f.image, f.raw), (bytes, None));
    }

    #[test]
    fn raw_frames_carry_the_decoded_pixels_at_the_asked_size() {
        let bytes = jpeg(40, 30);
        let decoded = image::load_from_memory(&bytes).unwrap().into_rgb8();
        let raw =
            prepare(bytes.clone(), ImageFormat::Jpeg, FrameForm { raw: Some(RawFormat::Rgb8), side: None }).unwrap();
        let r = raw.raw.expect("raw");
        assert!(raw.image.is_empty());
        assert_eq!((r.width, r.height, r.format), (40, 30, pb::PixelFormat::Rgb8 as i32));
        assert_eq!(r.data, decoded.into_raw());
        let small = prepare(bytes, ImageFormat::Jpeg, FrameForm { raw: Some(RawFormat::Rgb8), side: Some(16) })
            .unwrap()
            .raw
            .unwrap();
        assert_eq!((small.width, small.height, small.data.len()), (16, 12, 16 * 12 * 3));
    }

    #[test]
    fn nv12_frames_have_both_planes() {
        let f = prepare(jpeg(40, 30), ImageFormat::Jpeg, FrameForm { raw: Some(RawFormat::Nv12), side: Some(15) });
        let r = f.unwrap().raw.expect("raw");
        // 15x11: the chroma plane is 8x6 pairs
        assert_eq!((r.width, r.height, r.format), (15, 11, pb::PixelFormat::Nv12 as i32));
        assert_eq!(r.data.len(), 15 * 11 + 8 * 6 * 2);
        // grey has no chroma
        let grey = to_nv12(&RgbImage::from_pixel(3, 3, image::Rgb([77, 77, 77])));
        assert_eq!(grey, [vec![77; 9], vec![128; 8]].concat());
    }

    #[test]
    fn a_resized_encoded_frame_is_a_jpeg_of_that_size() {
        let f = prepare(jpeg(40, 30), ImageFormat::Jpeg, FrameForm { raw: None, side: Some(20) }).unwrap();
        assert!(f.raw.is_none());
        let img = image::load_from_memory_with_format(&f.image, ImageFormat::Jpeg).unwrap();
        assert_eq!((img.width(), img.height()), (20, 15));
        assert!(mean_bytes(&[f]) > 0.0);
    }

    #[test]
    fn the_longer_side_is_the_one_set() {
        assert_eq!(resized(320, 240, 128), (128, 96));
        assert_eq!(resized(240, 320, 128), (96, 128));
        assert_eq!(resized(1000, 1, 8), (8, 1));
    }
}
