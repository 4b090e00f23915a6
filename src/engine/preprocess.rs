//! Resize with the aspect kept, normalise, pad at the top-left: the one
//! preprocessing rule of the bundle contract, for floorplans and frames.
//! The resize and the normalisation are one pass (`resample`).

use image::RgbImage;

use super::manifest::Normalize;
use super::resample;

/// A model input and where the original image lies inside it.
#[derive(Debug, Clone, PartialEq)]
pub struct Preprocessed {
    /// Side of the square input tensor.
    pub size: usize,
    /// `3 x size x size`, channel-major.
    pub data: Vec<f32>,
    pub geometry: Geometry,
}

/// How an original image maps into a `size x size` model input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geometry {
    pub width: u32,
    pub height: u32,
    /// `size / max(width, height)`.
    pub scale: f64,
    pub resized_width: u32,
    pub resized_height: u32,
}

impl Geometry {
    pub fn new(width: u32, height: u32, size: usize) -> Self {
        let scale = size as f64 / f64::from(width.max(height));
        // Python's round() (ties to even) is what the trainer uses.
        let side = |v: u32| ((f64::from(v) * scale).round_ties_even() as u32).clamp(1, size as u32);
        Geometry { width, height, scale, resized_width: side(width), resized_height: side(height) }
    }
}

pub fn preprocess(rgb: &RgbImage, size: usize, norm: &Normalize) -> Preprocessed {
    let geometry = Geometry::new(rgb.width(), rgb.height(), size);
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let (rw, rh) = (geometry.resized_width as usize, geometry.resized_height as usize);
    let mul: [f32; 3] = std::array::from_fn(|c| 1.0 / (norm.scale * norm.std[c]));
    let add: [f32; 3] = std::array::from_fn(|c| -norm.mean[c] / norm.std[c]);
    let mut data = vec![norm.pad_value; 3 * size * size];
    // at equal sizes the windows are the identity, so this copies and normalises
    resample::resize_normalise_into(rgb.as_raw(), w, h, rw, rh, size, mul, add, &mut data);
    Preprocessed { size, data, geometry }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NORM: Normalize =
        Normalize { scale: 255.0, mean: [0.485, 0.456, 0.406], std: [0.229, 0.224, 0.225], pad_value: 0.0 };

    #[test]
    fn geometry_keeps_aspect_and_rounds_like_python() {
        let g = Geometry::new(400, 300, 192);
        assert_eq!((g.resized_width, g.resized_height), (192, 144));
        assert!((g.scale - 0.48).abs() < 1e-12);
        // 5 * 0.5 = 2.5 rounds to 2 in Python.
        let g = Geometry::new(10, 5, 5);
        assert_eq!((g.resized_width, g.resized_height), (5, 2));
        let g = Geometry::new(1000, 1, 8);
        assert_eq!(g.resized_height, 1);
    }

    #[test]
    fn normalises_and_pads_top_left() {
        let img = RgbImage::from_pixel(4, 2, image::Rgb([255, 0, 128]));
        let p = preprocess(&img, 4, &NORM);
        assert_eq!(p.data.len(), 3 * 16);
        let r = (1.0 - 0.485) / 0.229;
        let g = (0.0 - 0.456) / 0.224;
        assert!((p.data[0] - r).abs() < 1e-5);
        assert!((p.data[16 + 3] - g).abs() < 1e-5);
        // Rows 2 and 3 are padding in every channel.
        for c in 0..3 {
            assert!(p.data[c * 16 + 8..c * 16 + 16].iter().all(|v| *v == 0.0));
        }
        assert_eq!((p.geometry.resized_width, p.geometry.resized_height), (4, 2));
    }

    #[test]
    fn downscales_to_the_target() {
        let img = RgbImage::from_pixel(640, 480, image::Rgb([10, 20, 30]));
        let p = preprocess(&img, 128, &NORM);
        assert_eq!((p.geometry.resized_width, p.geometry.resized_height), (128, 96));
        let v = (10.0 / 255.0 - 0.485) / 0.229;
        assert!((p.data[127] - v).abs() < 1e-4);
        assert_eq!(p.data[96 * 128], 0.0);
    }
}
