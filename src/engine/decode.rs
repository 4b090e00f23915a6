//! Image bytes -> 8-bit RGB, with limits checked before the full decode so
//! a small file that claims huge dimensions costs nothing. A frame may also
//! come as raw pixels (RGB8 or NV12), which are checked and taken as they are
//! or converted.

use std::io::Cursor;

use image::{DynamicImage, ImageFormat, ImageReader, RgbImage};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageLimits {
    pub max_bytes: usize,
    pub max_side: u32,
    pub max_pixels: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Png,
    Jpeg,
}

impl Format {
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Png => "png",
            Format::Jpeg => "jpeg",
        }
    }
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("the image is empty")]
    Empty,
    #[error("the image is {got} bytes; the limit is {limit} bytes")]
    TooManyBytes { got: usize, limit: usize },
    #[error("the image is not PNG or JPEG (the only formats accepted)")]
    UnsupportedFormat,
    #[error(
        "the image is {width}x{height} pixels; the limit is {max_side} pixels a side and {max_pixels} pixels in all"
    )]
    TooLarge { width: u32, height: u32, max_side: u32, max_pixels: u64 },
    #[error("the {format} image cannot be decoded: {reason}")]
    Corrupt { format: &'static str, reason: String },
    #[error("the raw {width}x{height} {format} image is {got} bytes; it needs {rule} = {expected}")]
    RawLength { width: u32, height: u32, format: &'static str, rule: &'static str, got: usize, expected: usize },
}

/// A camera frame as the client sent it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameImage {
    /// PNG or JPEG bytes.
    Encoded(Vec<u8>),
    /// Pixels as they are, row-major from the top-left.
    Raw { format: RawFormat, width: u32, height: u32, data: Vec<u8> },
}

/// How a raw frame's bytes hold its pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawFormat {
    /// Packed 8-bit RGB.
    Rgb8,
    /// YUV 4:2:0: the luma plane, then Cb and Cr interleaved at half the
    /// size each way (rounded up); full-range BT.601.
    Nv12,
}

impl Default for FrameImage {
    fn default() -> Self {
        FrameImage::Encoded(Vec::new())
    }
}

impl FrameImage {
    /// The frame's pixels: decoded, or raw ones checked against the same
    /// limits and their length, then taken without a copy (RGB8) or
    /// converted (NV12).
    pub fn into_rgb(self, limits: &ImageLimits) -> Result<RgbImage, DecodeError> {
        let (format, width, height, data) = match self {
            FrameImage::Encoded(bytes) => return decode(&bytes, limits).map(|d| d.rgb),
            FrameImage::Raw { format, width, height, data } => (format, width, height, data),
        };
        check_dimensions(width, height, limits)?;
        let (w, h) = (width as usize, height as usize);
        let (name, rule, expected) = match format {
            RawFormat::Rgb8 => ("RGB8", "width * height * 3", w * h * 3),
            RawFormat::Nv12 => (
                "NV12",
                "width * height + 2 * ceil(width / 2) * ceil(height / 2)",
                w * h + w.div_ceil(2) * h.div_ceil(2) * 2,
            ),
        };
        if data.len() != expected {
            return Err(DecodeError::RawLength { width, height, format: name, rule, got: data.len(), expected });
        }
        Ok(match format {
            RawFormat::Rgb8 => RgbImage::from_raw(width, height, data).expect("the length was checked"),
            RawFormat::Nv12 => nv12_to_rgb(&data, w, h),
        })
    }
}

/// Full-range BT.601 YCbCr (JPEG's, JFIF) to RGB, each chroma sample
/// shared by the 2x2 pixels it covers. The products are integers scaled by
/// 2^16, rounded to the nearest level and clamped; a chroma pair's three
/// terms are computed once for its pixels of a row.
fn nv12_to_rgb(data: &[u8], w: usize, h: usize) -> RgbImage {
    const HALF: i32 = 1 << 15;
    // 1.402, 0.344136, 0.714136, 1.772 scaled by 2^16
    const CR_R: i32 = 91_881;
    const CB_G: i32 = 22_554;
    const CR_G: i32 = 46_802;
    const CB_B: i32 = 116_130;
    let (luma, chroma) = data.split_at(w * h);
    let pairs = 2 * w.div_ceil(2);
    let mut out = vec![0u8; w * h * 3];
    let level = |v: i32| (v >> 16).clamp(0, 255) as u8;
    for (y, (orow, lrow)) in out.chunks_exact_mut(3 * w).zip(luma.chunks_exact(w)).enumerate() {
        let crow = &chroma[(y / 2) * pairs..(y / 2 + 1) * pairs];
        for ((px2, l2), c) in orow.chunks_mut(6).zip(lrow.chunks(2)).zip(crow.chunks_exact(2)) {
            let (cb, cr) = (i32::from(c[0]) - 128, i32::from(c[1]) - 128);
            let (r, g, b) = (CR_R * cr + HALF, HALF - CB_G * cb - CR_G * cr, CB_B * cb + HALF);
            for (px, &l) in px2.chunks_exact_mut(3).zip(l2) {
                let l = i32::from(l) << 16;
                px[0] = level(l + r);
                px[1] = level(l + g);
                px[2] = level(l + b);
            }
        }
    }
    RgbImage::from_raw(w as u32, h as u32, out).expect("w * h * 3 bytes")
}

fn check_dimensions(width: u32, height: u32, limits: &ImageLimits) -> Result<(), DecodeError> {
    let pixels = u64::from(width) * u64::from(height);
    if width == 0 || height == 0 || width > limits.max_side || height > limits.max_side || pixels > limits.max_pixels {
        return Err(DecodeError::TooLarge { width, height, max_side: limits.max_side, max_pixels: limits.max_pixels });
    }
    Ok(())
}

pub struct Decoded {
    pub rgb: RgbImage,
    pub format: Format,
}

pub fn decode(bytes: &[u8], limits: &ImageLimits) -> Result<Decoded, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    if bytes.len() > limits.max_bytes {
        return Err(DecodeError::TooManyBytes { got: bytes.len(), limit: limits.max_bytes });
    }
    let (format, image_format) = match image::guess_format(bytes) {
        Ok(ImageFormat::Png) => (Format::Png, ImageFormat::Png),
        Ok(ImageFormat::Jpeg) => (Format::Jpeg, ImageFormat::Jpeg),
        _ => return Err(DecodeError::UnsupportedFormat),
    };
    let corrupt = |e: image::ImageError| DecodeError::Corrupt { format: format.as_str(), reason: e.to_string() };
    let reader = || ImageReader::with_format(Cursor::new(bytes), image_format);
    let (width, height) = reader().into_dimensions().map_err(corrupt)?;
    check_dimensions(width, height, limits)?;
    let pixels = u64::from(width) * u64::from(height);
    let mut reader = reader();
    let mut decoder_limits = image::Limits::default();
    decoder_limits.max_image_width = Some(limits.max_side);
    decoder_limits.max_image_height = Some(limits.max_side);
    // Room for a 16-bit RGBA decode plus the 8-bit copy.
    decoder_limits.max_alloc = Some(pixels.saturating_mul(12).max(1 << 20));
    reader.limits(decoder_limits);
    let image = reader.decode().map_err(corrupt)?;
    Ok(Decoded { rgb: to_rgb_over_white(image), format })
}

/// Grey is expanded; alpha is composited over white (the contract's rule).
fn to_rgb_over_white(image: DynamicImage) -> RgbImage {
    if !image.color().has_alpha() {
        return image.into_rgb8();
    }
    let rgba = image.into_rgba8();
    let (w, h) = rgba.dimensions();
    let mut out = RgbImage::new(w, h);
    for (dst, src) in out.pixels_mut().zip(rgba.pixels()) {
        let a = u32::from(src[3]);
        for c in 0..3 {
            let v = u32::from(src[c]) * a + 255 * (255 - a);
            dst[c] = ((v + 127) / 255) as u8;
        }
    }
    out
}

#[cfg(test)]
#[path = "../../tests/common/png.rs"]
mod claimed_png;

#[cfg(test)]
mod tests {
    use super::*;
    use image::{Rgba, RgbaImage};

    const LIMITS: ImageLimits = ImageLimits { max_bytes: 1 << 20, max_side: 64, max_pixels: 64 * 48 };

    fn png(img: &DynamicImage) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png).unwrap();
        out
    }

    #[test]
    fn decodes_png_and_jpeg() {
        let img = DynamicImage::ImageRgb8(RgbImage::from_pixel(10, 7, image::Rgb([10, 200, 30])));
        let d = decode(&png(&img), &LIMITS).unwrap();
        assert_eq!((d.rgb.dimensions(), d.format), ((10, 7), Format::Png));
        let mut jpg = Vec::new();
        img.write_to(&mut Cursor::new(&mut jpg), ImageFormat::Jpeg).unwrap();
        let d = decode(&jpg, &LIMITS).unwrap();
        assert_eq!((d.rgb.dimensions(), d.format), ((10, 7), Format::Jpeg));
    }

    #[test]
    fn alpha_goes_over_white_and_grey_expands() {
        let mut img = RgbaImage::from_pixel(2, 1, Rgba([0, 0, 0, 0]));
        img.put_pixel(1, 0, Rgba([0, 0, 0, 255]));
        let d = decode(&png(&DynamicImage::ImageRgba8(img)), &LIMITS).unwrap();
        assert_eq!(d.rgb.get_pixel(0, 0).0, [255, 255, 255]);
        assert_eq!(d.rgb.get_pixel(1, 0).0, [0, 0, 0]);
        let grey = DynamicImage::ImageLuma8(image::GrayImage::from_pixel(1, 1, image::Luma([77])));
        assert_eq!(decode(&png(&grey), &LIMITS).unwrap().rgb.get_pixel(0, 0).0, [77, 77, 77]);
    }

    #[test]
    fn refuses_what_it_should() {
        assert_eq!(decode(&[], &LIMITS).err(), Some(DecodeError::Empty));
        assert_eq!(decode(b"GIF89a....", &LIMITS).err(), Some(DecodeError::UnsupportedFormat));
        let big = DynamicImage::ImageRgb8(RgbImage::new(65, 2));
        assert!(matches!(decode(&png(&big), &LIMITS), Err(DecodeError::TooLarge { width: 65, .. })));
        let many = DynamicImage::ImageRgb8(RgbImage::new(64, 64));
        assert!(matches!(decode(&png(&many), &LIMITS), Err(DecodeError::TooLarge { .. })));
        let small = ImageLimits { max_bytes: 10, ..LIMITS };
        let ok = png(&DynamicImage::ImageRgb8(RgbImage::new(4, 4)));
        assert!(matches!(decode(&ok, &small), Err(DecodeError::TooManyBytes { limit: 10, .. })));
        let mut truncated = ok.clone();
        truncated.truncate(ok.len() / 2);
        assert!(matches!(decode(&truncated, &LIMITS), Err(DecodeError::Corrupt { format: "png", .. })));
    }

    #[test]
    fn raw_rgb_is_taken_as_it_is_once_its_size_checks() {
        let data: Vec<u8> = (0..4 * 3 * 3).map(|v| v as u8).collect();
        let rgb = FrameImage::Raw { format: RawFormat::Rgb8, width: 4, height: 3, data: data.clone() }
            .into_rgb(&LIMITS)
            .unwrap();
        assert_eq!((rgb.dimensions(), rgb.as_raw()), ((4, 3), &data));
        assert_eq!(rgb.get_pixel(1, 0).0, [3, 4, 5]);
        let short = FrameImage::Raw { format: RawFormat::Rgb8, width: 4, height: 3, data: data[1..].to_vec() };
        assert_eq!(
            short.into_rgb(&LIMITS).err(),
            Some(DecodeError::RawLength {
                width: 4,
                height: 3,
                format: "RGB8",
                rule: "width * height * 3",
                got: 35,
                expected: 36
            })
        );
        let empty = FrameImage::Raw { format: RawFormat::Rgb8, width: 0, height: 3, data: Vec::new() };
        assert!(matches!(empty.into_rgb(&LIMITS), Err(DecodeError::TooLarge { width: 0, .. })));
        // the limits come before the length: a huge claim is refused as such
        let huge = FrameImage::Raw { format: RawFormat::Rgb8, width: 65, height: 2, data: vec![0; 65 * 2 * 3] };
        assert!(matches!(huge.into_rgb(&LIMITS), Err(DecodeError::TooLarge { width: 65, .. })));
        let many = FrameImage::Raw { format: RawFormat::Rgb8, width: 64, height: 64, data: vec![0; 64 * 64 * 3] };
        assert!(matches!(many.into_rgb(&LIMITS), Err(DecodeError::TooLarge { .. })));
    }

    /// RGB -> full-range BT.601 NV12 (the JFIF forward formulas), each
    /// chroma sample the mean of its 2x2 pixels.
    fn to_nv12(rgb: &RgbImage) -> Vec<u8> {
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let px = |x: usize, y: usize| rgb.get_pixel(x.min(w - 1) as u32, y.min(h - 1) as u32).0.map(f64::from);
        let mut out: Vec<u8> = (0..w * h)
            .map(|i| {
                let [r, g, b] = px(i % w, i / w);
                (0.299 * r + 0.587 * g + 0.114 * b).round() as u8
            })
            .collect();
        for cy in 0..h.div_ceil(2) {
            for cx in 0..w.div_ceil(2) {
                let (mut cb, mut cr) = (0.0, 0.0);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let [r, g, b] = px(2 * cx + dx, 2 * cy + dy);
                    cb += 128.0 - 0.168736 * r - 0.331264 * g + 0.5 * b;
                    cr += 128.0 + 0.5 * r - 0.418688 * g - 0.081312 * b;
                }
                out.push((cb / 4.0).round() as u8);
                out.push((cr / 4.0).round() as u8);
            }
        }
        out
    }

    #[test]
    fn nv12_converts_like_a_jpegs_ycbcr() {
        // flat colours convert exactly back, within a level of rounding
        for colour in [[255, 255, 255], [0, 0, 0], [200, 30, 60], [20, 140, 230], [128, 128, 128]] {
            let rgb = RgbImage::from_pixel(6, 4, image::Rgb(colour));
            let got = FrameImage::Raw { format: RawFormat::Nv12, width: 6, height: 4, data: to_nv12(&rgb) }
                .into_rgb(&LIMITS)
                .unwrap();
            for p in got.pixels() {
                for c in 0..3 {
                    assert!(p[c].abs_diff(colour[c]) <= 1, "{colour:?} -> {:?}", p.0);
                }
            }
        }
        // a colour per 2x2 block, at odd sizes (the last chroma column and
        // row cover one pixel): each chroma sample lands on its own block
        let blocks = [[250, 10, 10], [10, 250, 10], [10, 10, 250], [200, 200, 20], [20, 200, 200], [90, 60, 30]];
        let rgb = RgbImage::from_fn(5, 3, |x, y| image::Rgb(blocks[(y / 2 * 3 + x / 2) as usize]));
        let nv12 = to_nv12(&rgb);
        assert_eq!(nv12.len(), 5 * 3 + 3 * 2 * 2);
        let got =
            FrameImage::Raw { format: RawFormat::Nv12, width: 5, height: 3, data: nv12 }.into_rgb(&LIMITS).unwrap();
        assert_eq!(got.dimensions(), (5, 3));
        for (a, b) in got.pixels().zip(rgb.pixels()) {
            for c in 0..3 {
                assert!(a[c].abs_diff(b[c]) <= 1, "{:?} vs {:?}", a.0, b.0);
            }
        }
        let short = FrameImage::Raw { format: RawFormat::Nv12, width: 5, height: 3, data: vec![0; 26] };
        assert!(matches!(short.into_rgb(&LIMITS), Err(DecodeError::RawLength { expected: 27, got: 26, .. })));
    }

    #[test]
    fn an_encoded_frame_decodes_like_decode() {
        let img = DynamicImage::ImageRgb8(RgbImage::from_pixel(5, 3, image::Rgb([1, 2, 3])));
        let bytes = png(&img);
        let rgb = FrameImage::Encoded(bytes.clone()).into_rgb(&LIMITS).unwrap();
        assert_eq!(rgb, decode(&bytes, &LIMITS).unwrap().rgb);
        assert_eq!(FrameImage::default().into_rgb(&LIMITS).err(), Some(DecodeError::Empty));
    }

    #[test]
    fn header_with_huge_dimensions_is_refused_before_decoding() {
        // A valid PNG signature and IHDR claiming 100000 x 100000, no data.
        let bytes = super::claimed_png::png_claiming(100_000);
        assert!(matches!(decode(&bytes, &LIMITS), Err(DecodeError::TooLarge { width: 100_000, .. })));
    }
}
