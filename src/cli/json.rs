//! Answers as JSON for the terminal and for scripts.

use serde_json::{json, Value};

use crate::proto as pb;

pub fn floorplan(f: &pb::Floorplan) -> Value {
    let r = f.floorplan.clone().unwrap_or_default();
    json!({
        "building_id": r.building_id,
        "floor_id": r.floor_id,
        "pixels_per_meter": f.pixels_per_meter,
        "world_transform": f.world_transform.as_ref().map(|w| json!({
            "origin_x_m": w.origin_x_m, "origin_y_m": w.origin_y_m, "rotation_deg": w.rotation_deg,
        })),
        "width": f.width,
        "height": f.height,
        "etag": f.etag,
        "format": f.format,
        "image_bytes": f.image_bytes,
        "model": f.model,
        "updated_at_unix_s": f.updated_at.as_ref().map(|t| t.seconds),
    })
}

pub fn timings(t: &pb::Timings) -> Value {
    json!({
        "decode_ms": t.decode_ms,
        "queue_ms": t.queue_ms,
        "encode_ms": t.encode_ms,
        "aggregate_ms": t.aggregate_ms,
        "fuse_ms": t.fuse_ms,
        "postprocess_ms": t.postprocess_ms,
        "floorplan_encode_ms": t.floorplan_encode_ms,
        "total_ms": t.total_ms,
    })
}

pub fn localization(r: &pb::LocalizeResponse) -> Value {
    let p = r.pose.unwrap_or_default();
    let c = r.confidence.unwrap_or_default();
    json!({
        "pose": {"x_px": p.x_px, "y_px": p.y_px, "x_m": p.x_m, "y_m": p.y_m, "yaw_deg": p.yaw_deg},
        "world_pose": r.world_pose.as_ref().map(|w| json!({"x_m": w.x_m, "y_m": w.y_m, "yaw_deg": w.yaw_deg})),
        "confidence": {
            "kappa": c.kappa,
            "yaw_std_deg": c.yaw_std_deg,
            "peak_probability": c.peak_probability,
            "radius_68_m": c.radius_68_m,
            "ambiguous": c.ambiguous,
            "second_peak_ratio": c.second_peak_ratio,
        },
        "candidates": r.candidates.iter().map(|k| json!({
            "x_px": k.x_px, "y_px": k.y_px, "x_m": k.x_m, "y_m": k.y_m, "mass": k.mass,
        })).collect::<Vec<_>>(),
        "frames_used": r.frames_used,
        "floorplan_etag": r.floorplan_etag,
        "model": r.model,
        "timings": r.timings.as_ref().map(timings),
    })
}
