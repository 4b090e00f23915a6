//! The overlay picture: the plan, the last answer's heatmap in red, its
//! 68 % circle, and an arrow per answer (older ones thinner, in blue).

use std::io::Cursor;
use std::path::Path;

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};

use crate::proto as pb;

pub fn draw(plan: &[u8], pixels_per_meter: f64, answers: &[&pb::LocalizeResponse], out: &Path) -> Result<()> {
    let plan = image::ImageReader::new(Cursor::new(plan))
        .with_guessed_format()?
        .decode()
        .context("decoding the floorplan image")?
        .into_rgb8();
    // Small plans are drawn larger so that arrows and circles stay legible;
    // every coordinate below is in original plan pixels times `zoom`.
    let zoom = (MIN_SIDE / f64::from(plan.width().max(plan.height()))).max(1.0);
    let (w, h) = ((f64::from(plan.width()) * zoom) as u32, (f64::from(plan.height()) * zoom) as u32);
    let mut img = image::imageops::resize(&plan, w, h, image::imageops::FilterType::Nearest);
    let scale = f64::from(w.max(h));
    if let Some(last) = answers.last() {
        if let Some(h) = &last.heatmap {
            heatmap(&mut img, h, zoom);
        }
    }
    let arrow_len = (scale * 0.04).max(12.0);
    let thickness = (scale / 300.0).max(1.5);
    for (i, a) in answers.iter().enumerate() {
        let Some(p) = &a.pose else { continue };
        let last = i + 1 == answers.len();
        let (colour, t) = if last { (Rgb([220, 20, 20]), thickness * 1.5) } else { (Rgb([30, 80, 220]), thickness) };
        if last {
            if let Some(c) = &a.confidence {
                ring(
                    &mut img,
                    p.x_px * zoom,
                    p.y_px * zoom,
                    c.radius_68_m * pixels_per_meter * zoom,
                    t,
                    Rgb([255, 140, 0]),
                );
            }
        }
        arrow(&mut img, p.x_px * zoom, p.y_px * zoom, p.yaw_deg.to_radians(), arrow_len, t, colour);
    }
    img.save(out).with_context(|| format!("writing {}", out.display()))
}

fn blend(img: &mut RgbImage, x: i64, y: i64, colour: Rgb<u8>, alpha: f64) {
    if x < 0 || y < 0 || x >= i64::from(img.width()) || y >= i64::from(img.height()) {
        return;
    }
    let px = img.get_pixel_mut(x as u32, y as u32);
    for c in 0..3 {
        px[c] = (f64::from(px[c]) * (1.0 - alpha) + f64::from(colour[c]) * alpha).round() as u8;
    }
}

const MIN_SIDE: f64 = 640.0;

fn heatmap(img: &mut RgbImage, h: &pb::Heatmap, zoom: f64) {
    for row in 0..h.height {
        for col in 0..h.width {
            let v = h.data.get((row * h.width + col) as usize).copied().unwrap_or(0);
            // Opacity grows with the cell's mass relative to the peak's.
            let alpha = 0.65 * (f64::from(v) / 255.0).powi(2);
            if alpha < 0.01 {
                continue;
            }
            let (cw, ch) = (h.cell_width_px * zoom, h.cell_height_px * zoom);
            let (x0, y0) = (f64::from(col) * cw, f64::from(row) * ch);
            for y in y0 as i64..(y0 + ch).ceil() as i64 {
                for x in x0 as i64..(x0 + cw).ceil() as i64 {
                    blend(img, x, y, Rgb([255, 0, 0]), alpha);
                }
            }
        }
    }
}

fn disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, colour: Rgb<u8>) {
    let reach = r.ceil() as i64;
    for dy in -reach..=reach {
        for dx in -reach..=reach {
            if (dx * dx + dy * dy) as f64 <= r * r {
                blend(img, cx.round() as i64 + dx, cy.round() as i64 + dy, colour, 1.0);
            }
        }
    }
}

fn line(img: &mut RgbImage, (x0, y0): (f64, f64), (x1, y1): (f64, f64), t: f64, colour: Rgb<u8>) {
    let steps = ((x1 - x0).hypot(y1 - y0) * 2.0).ceil().max(1.0) as usize;
    for i in 0..=steps {
        let f = i as f64 / steps as f64;
        disc(img, x0 + (x1 - x0) * f, y0 + (y1 - y0) * f, t / 2.0, colour);
    }
}

/// Yaw points along the pixel vector (cos, -sin): y grows downwards.
fn arrow(img: &mut RgbImage, x: f64, y: f64, yaw: f64, len: f64, t: f64, colour: Rgb<u8>) {
    let tip = (x + len * yaw.cos(), y - len * yaw.sin());
    line(img, (x, y), tip, t, colour);
    for side in [2.6f64, -2.6] {
        let a = yaw + side;
        line(img, tip, (tip.0 + len * 0.35 * a.cos(), tip.1 - len * 0.35 * a.sin()), t, colour);
    }
    disc(img, x, y, t * 1.5, colour);
}

fn ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, t: f64, colour: Rgb<u8>) {
    let steps = (r * 8.0).ceil().max(16.0) as usize;
    for i in 0..steps {
        let a = i as f64 / steps as f64 * std::f64::consts::TAU;
        disc(img, cx + r * a.cos(), cy + r * a.sin(), t / 2.0, colour);
    }
}
