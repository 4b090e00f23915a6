//! proto <-> domain. Requests are destructured whole, so a field added to
//! the proto does not compile until it is handled here.

use std::time::Duration;

use crate::engine::decode::{FrameImage, RawFormat};
use crate::engine::postprocess::Options;
use crate::floorplans::Record;
use crate::proto as pb;
use crate::service::{
    FloorplanInfo, Localization, LocalizeCommand, PutFloorplan, ServiceError, StreamConfig, StreamMode,
};
use crate::world::WorldTransform;

fn floorplan_ref(r: Option<pb::FloorplanRef>) -> Result<(String, String), ServiceError> {
    let pb::FloorplanRef { building_id, floor_id } =
        r.ok_or_else(|| ServiceError::invalid("floorplan", "is required (building_id and floor_id)"))?;
    Ok((building_id, floor_id))
}

/// A frame's image, encoded or raw: exactly one of the two.
pub fn frame_image(frame: pb::Frame) -> Result<FrameImage, ServiceError> {
    let pb::Frame { image, raw } = frame;
    let Some(pb::RawImage { width, height, format, data }) = raw else { return Ok(FrameImage::Encoded(image)) };
    if !image.is_empty() {
        return Err(ServiceError::invalid("frame", "has both image and raw: set one"));
    }
    match pb::PixelFormat::try_from(format) {
        Ok(pb::PixelFormat::Rgb8) => Ok(FrameImage::Raw { format: RawFormat::Rgb8, width, height, data }),
        Ok(pb::PixelFormat::Nv12) => Ok(FrameImage::Raw { format: RawFormat::Nv12, width, height, data }),
        Ok(pb::PixelFormat::Unspecified) => Err(ServiceError::invalid(
            "frame.raw.format",
            "is not set: say which format the pixels are (PIXEL_FORMAT_RGB8 or PIXEL_FORMAT_NV12)",
        )),
        Err(_) => Err(ServiceError::invalid(
            "frame.raw.format",
            format!("{format} is not a known PixelFormat (PIXEL_FORMAT_RGB8 and PIXEL_FORMAT_NV12 are)"),
        )),
    }
}

fn options(o: Option<pb::LocalizeOptions>) -> Options {
    let pb::LocalizeOptions { top_k, heatmap_size } = o.unwrap_or_default();
    Options { top_k: top_k as usize, heatmap_size: heatmap_size as usize }
}

fn world_in(w: Option<pb::WorldTransform>) -> Option<WorldTransform> {
    w.map(|pb::WorldTransform { origin_x_m, origin_y_m, rotation_deg }| WorldTransform {
        origin_x_m,
        origin_y_m,
        rotation_deg,
    })
}

impl TryFrom<pb::PutFloorplanRequest> for PutFloorplan {
    type Error = ServiceError;
    fn try_from(req: pb::PutFloorplanRequest) -> Result<Self, ServiceError> {
        let pb::PutFloorplanRequest { floorplan, image, pixels_per_meter, world_transform } = req;
        let (building, floor) = floorplan_ref(floorplan)?;
        Ok(PutFloorplan { building, floor, image, pixels_per_meter, world_transform: world_in(world_transform) })
    }
}

impl TryFrom<pb::LocalizeRequest> for LocalizeCommand {
    type Error = ServiceError;
    fn try_from(req: pb::LocalizeRequest) -> Result<Self, ServiceError> {
        let pb::LocalizeRequest { floorplan, frame, options: opts } = req;
        let (building, floor) = floorplan_ref(floorplan)?;
        let image = frame_image(frame.ok_or_else(|| ServiceError::invalid("frame", "is required"))?)?;
        Ok(LocalizeCommand { building, floor, image, options: options(opts) })
    }
}

impl TryFrom<pb::StreamConfig> for StreamConfig {
    type Error = ServiceError;
    fn try_from(c: pb::StreamConfig) -> Result<Self, ServiceError> {
        let pb::StreamConfig { floorplan, mode, sequence_length, options: opts } = c;
        let (building, floor) = floorplan_ref(floorplan)?;
        let mode = match pb::Mode::try_from(mode) {
            Ok(pb::Mode::Unspecified | pb::Mode::Single) => StreamMode::Single,
            Ok(pb::Mode::Sequence) => StreamMode::Sequence,
            Err(_) => return Err(ServiceError::invalid("mode", format!("{mode} is not a known Mode"))),
        };
        Ok(StreamConfig { building, floor, mode, sequence_length: sequence_length as usize, options: options(opts) })
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn timestamp(unix_ms: u64) -> prost_types::Timestamp {
    prost_types::Timestamp { seconds: (unix_ms / 1000) as i64, nanos: ((unix_ms % 1000) * 1_000_000) as i32 }
}

impl From<FloorplanInfo> for pb::Floorplan {
    fn from(info: FloorplanInfo) -> Self {
        let FloorplanInfo { record, model } = info;
        let Record {
            building_id,
            floor_id,
            pixels_per_meter,
            world_transform,
            width,
            height,
            etag,
            format,
            image_bytes,
            updated_unix_ms,
        } = record;
        pb::Floorplan {
            floorplan: Some(pb::FloorplanRef { building_id, floor_id }),
            pixels_per_meter,
            world_transform: world_transform.map(|w| pb::WorldTransform {
                origin_x_m: w.origin_x_m,
                origin_y_m: w.origin_y_m,
                rotation_deg: w.rotation_deg,
            }),
            width,
            height,
            etag,
            format,
            image_bytes,
            model,
            updated_at: Some(timestamp(updated_unix_ms)),
        }
    }
}

pub fn timings(t: &crate::service::Timings) -> pb::Timings {
    let s = &t.stages;
    pb::Timings {
        decode_ms: ms(s.decode),
        queue_ms: ms(s.queue),
        encode_ms: ms(s.encode),
        aggregate_ms: ms(s.aggregate),
        fuse_ms: ms(s.fuse),
        postprocess_ms: ms(s.postprocess),
        floorplan_encode_ms: ms(s.floorplan_encode),
        total_ms: ms(t.total),
    }
}

impl From<Localization> for pb::LocalizeResponse {
    fn from(l: Localization) -> Self {
        let Localization { estimate: e, pixels_per_meter: ppm, world, frames_used, etag, model, timings: t } = l;
        pb::LocalizeResponse {
            pose: Some(pb::Pose {
                x_px: e.x_px,
                y_px: e.y_px,
                x_m: e.x_px / ppm,
                y_m: e.y_px / ppm,
                yaw_deg: e.yaw_deg,
            }),
            world_pose: world.map(|w| pb::WorldPose { x_m: w.x_m, y_m: w.y_m, yaw_deg: w.yaw_deg }),
            confidence: Some(pb::Confidence {
                kappa: e.kappa,
                yaw_std_deg: e.yaw_std_deg,
                peak_probability: e.peak_probability,
                radius_68_m: e.radius_68_m,
                ambiguous: e.ambiguous,
                second_peak_ratio: e.second_peak_ratio,
            }),
            candidates: e
                .candidates
                .iter()
                .map(|c| pb::Candidate {
                    x_px: c.x_px,
                    y_px: c.y_px,
                    x_m: c.x_px / ppm,
                    y_m: c.y_px / ppm,
                    mass: c.mass,
                })
                .collect(),
            heatmap: e.heatmap.map(|h| pb::Heatmap {
                width: h.width as u32,
                height: h.height as u32,
                data: h.data,
                scale: h.scale,
                cell_width_px: h.cell_width_px,
                cell_height_px: h.cell_height_px,
            }),
            frames_used: frames_used as u32,
            floorplan_etag: etag,
            model,
            timings: Some(timings(&t)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(format: i32, data: Vec<u8>) -> Option<pb::RawImage> {
        Some(pb::RawImage { width: 2, height: 1, format, data })
    }

    fn refusal(frame: pb::Frame) -> (&'static str, String) {
        match frame_image(frame) {
            Err(ServiceError::InvalidArgument { field, reason }) => (field, reason),
            other => panic!("expected INVALID_ARGUMENT, got {other:?}"),
        }
    }

    #[test]
    fn a_frame_is_encoded_or_raw_rgb_and_says_so() {
        let jpeg = pb::Frame { image: vec![0xff, 0xd8], raw: None };
        assert_eq!(frame_image(jpeg).unwrap(), FrameImage::Encoded(vec![0xff, 0xd8]));
        let rgb = pb::Frame { image: Vec::new(), raw: raw(pb::PixelFormat::Rgb8 as i32, vec![1; 6]) };
        assert_eq!(
            frame_image(rgb).unwrap(),
            FrameImage::Raw { format: RawFormat::Rgb8, width: 2, height: 1, data: vec![1; 6] }
        );
        let nv12 = pb::Frame { image: Vec::new(), raw: raw(pb::PixelFormat::Nv12 as i32, vec![1; 4]) };
        assert_eq!(
            frame_image(nv12).unwrap(),
            FrameImage::Raw { format: RawFormat::Nv12, width: 2, height: 1, data: vec![1; 4] }
        );
        // an empty frame is left to the decoder, which names it empty
        assert_eq!(frame_image(pb::Frame::default()).unwrap(), FrameImage::Encoded(Vec::new()));
    }

    #[test]
    fn a_frame_with_both_or_an_unknown_format_is_refused_by_field() {
        let both = pb::Frame { image: vec![1], raw: raw(pb::PixelFormat::Rgb8 as i32, vec![1; 6]) };
        assert_eq!(refusal(both).0, "frame");
        let (field, reason) = refusal(pb::Frame { image: Vec::new(), raw: raw(0, vec![1; 6]) });
        assert_eq!(field, "frame.raw.format");
        assert!(reason.contains("PIXEL_FORMAT_RGB8"), "{reason}");
        let (field, reason) = refusal(pb::Frame { image: Vec::new(), raw: raw(99, vec![1; 6]) });
        assert_eq!(field, "frame.raw.format");
        assert!(reason.starts_with("99 is not a known PixelFormat"), "{reason}");
    }
}
