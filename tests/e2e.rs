//! End to end on the bundled model: register the sample floorplan, localize
//! the sample frames (unary and streaming, SINGLE and SEQUENCE), check units
//! and frames, then restart on the same data directory and check that no
//! floorplan is re-encoded.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use common::*;
use floorloc::engine::tract::TractEngine;
use floorloc::engine::SharedEngine;
use floorloc::proto as pb;
use futures_util::StreamExt;
use serde_json::Value;
use sha2::Digest;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn bundle() -> PathBuf {
    root().join("models/sloft-tiny")
}

fn engine() -> SharedEngine {
    static ENGINE: OnceLock<SharedEngine> = OnceLock::new();
    ENGINE.get_or_init(|| Arc::new(TractEngine::load(&bundle()).expect("the bundled model loads"))).clone()
}

struct Demo {
    plan: Vec<u8>,
    ppm: f64,
    width: f64,
    height: f64,
    frames: Vec<Vec<u8>>,
    fixtures: Value,
}

fn demo() -> Demo {
    let dir = root().join("examples/demo");
    let meta: Value = serde_json::from_slice(&std::fs::read(dir.join("floorplan.json")).unwrap()).unwrap();
    let fixtures = serde_json::from_slice(&std::fs::read(bundle().join("fixtures/fixtures.json")).unwrap()).unwrap();
    Demo {
        plan: std::fs::read(dir.join("floorplan.png")).unwrap(),
        ppm: meta["pixels_per_meter"].as_f64().unwrap(),
        width: meta["width"].as_f64().unwrap(),
        height: meta["height"].as_f64().unwrap(),
        frames: (0..7).map(|i| std::fs::read(dir.join(format!("frames/frame_{i}.jpg"))).unwrap()).collect(),
        fixtures,
    }
}

fn put(d: &Demo, world: Option<pb::WorldTransform>) -> pb::PutFloorplanRequest {
    pb::PutFloorplanRequest {
        floorplan: fref("demo", "1"),
        image: d.plan.clone(),
        pixels_per_meter: d.ppm,
        world_transform: world,
    }
}

fn pose(r: &pb::LocalizeResponse) -> pb::Pose {
    r.pose.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn register_localize_stream_and_restart_warm() {
    let d = demo();
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(data_config(bundle(), dir.path()), engine()).await;
    server.serving().await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;

    let world = pb::WorldTransform { origin_x_m: 100.0, origin_y_m: 200.0, rotation_deg: 90.0 };
    let r = fp.put_floorplan(put(&d, Some(world))).await.unwrap().into_inner();
    let f = r.floorplan.unwrap();
    assert!(r.created);
    assert_eq!((f64::from(f.width), f64::from(f.height)), (d.width, d.height));
    assert_eq!(f.etag, hex::encode(sha2::Sha256::digest(&d.plan)));
    assert_eq!(f.model, engine().spec().id);
    assert!(r.timings.unwrap().floorplan_encode_ms > 0.0);
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"encode\"}").await, 1.0);

    // Unary: each frame decodes to a pose in pixels, meters and the world.
    let mut unary = Vec::new();
    for (i, image) in d.frames.iter().enumerate() {
        let req = pb::LocalizeRequest {
            floorplan: fref("demo", "1"),
            frame: Some(pb::Frame { image: image.clone(), raw: None }),
            options: Some(pb::LocalizeOptions { top_k: 3, heatmap_size: 32 }),
        };
        let r = loc.localize(req).await.unwrap().into_inner();
        let p = pose(&r);
        assert!((p.x_m - p.x_px / d.ppm).abs() < 1e-9 && (p.y_m - p.y_px / d.ppm).abs() < 1e-9);
        assert!((0.0..d.width).contains(&p.x_px) && (0.0..d.height).contains(&p.y_px), "frame {i}: {p:?}");
        assert!(p.yaw_deg > -180.0 && p.yaw_deg <= 180.0);
        let w = r.world_pose.unwrap();
        // rotation 90: x_w = 100 + y_m, y_w = 200 + x_m, yaw + 90.
        assert!((w.x_m - (100.0 + p.y_m)).abs() < 1e-9 && (w.y_m - (200.0 + p.x_m)).abs() < 1e-9);
        let c = r.confidence.unwrap();
        assert!(c.peak_probability > 0.0 && c.peak_probability <= 1.0);
        assert!(c.radius_68_m > 0.0 && c.yaw_std_deg > 0.0 && c.yaw_std_deg <= 180.0);
        let spec = engine().spec().clone();
        assert!(c.kappa >= spec.kappa_offset && c.kappa <= spec.kappa_offset + spec.kappa_scale);
        assert!(!r.candidates.is_empty() && r.candidates.len() <= 3);
        assert_eq!((r.candidates[0].x_px, r.candidates[0].y_px), (p.x_px, p.y_px));
        let h = r.heatmap.unwrap();
        assert!(h.width <= 32 && h.height <= 32 && h.data.len() == (h.width * h.height) as usize);
        let mass: f64 = h.data.iter().map(|v| f64::from(*v) * h.scale).sum();
        assert!((mass - 1.0).abs() < 0.1, "heatmap mass {mass}");
        assert_eq!((r.frames_used, r.model.as_str()), (1, engine().spec().id.as_str()));
        assert_eq!(r.floorplan_etag, f.etag);
        let t = r.timings.unwrap();
        assert!(t.encode_ms > 0.0 && t.fuse_ms > 0.0 && t.decode_ms > 0.0 && t.aggregate_ms == 0.0);
        assert!(t.total_ms >= t.decode_ms + t.encode_ms + t.fuse_ms);
        // Our decode of the JPEG differs from PyTorch's by at most two grey
        // levels; the pose must still be the fixture's within one cell.
        let want = &d.fixtures["frames"][i]["expected"];
        let cell = d.width.max(d.height) / engine().spec().heatmap_size as f64;
        assert!((p.x_px - want["x_px"].as_f64().unwrap()).abs() <= cell + 1e-9, "frame {i}: {p:?} vs {want}");
        assert!((p.y_px - want["y_px"].as_f64().unwrap()).abs() <= cell + 1e-9, "frame {i}: {p:?} vs {want}");
        unary.push(p);
    }

    // Stream, SINGLE: one answer per frame, in order, the same as unary.
    let mut msgs = vec![config_msg("demo", "1", pb::Mode::Single, 0)];
    msgs.extend(d.frames.iter().cloned().map(frame_msg));
    let answers: Vec<_> = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner().collect().await;
    assert_eq!(answers.len(), 7);
    for (i, a) in answers.into_iter().enumerate() {
        let a = a.unwrap();
        assert_eq!(a.frame_index, i as u64);
        let r = a.result.unwrap();
        assert_eq!((pose(&r).x_px, pose(&r).y_px), (unary[i].x_px, unary[i].y_px));
        assert_eq!(r.frames_used, 1);
    }

    // The same frames as raw RGB pixels (decoded here as the server decodes
    // them): the same answers, with nothing for the server to decode.
    let raw = |image: &[u8]| {
        let rgb = image::load_from_memory(image).unwrap().into_rgb8();
        let (width, height) = rgb.dimensions();
        let raw = pb::RawImage { width, height, format: pb::PixelFormat::Rgb8.into(), data: rgb.into_raw() };
        pb::LocalizeStreamRequest {
            message: Some(pb::localize_stream_request::Message::Frame(pb::Frame { image: Vec::new(), raw: Some(raw) })),
        }
    };
    let mut msgs = vec![config_msg("demo", "1", pb::Mode::Single, 0)];
    msgs.extend(d.frames.iter().map(|f| raw(f)));
    let answers: Vec<_> = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner().collect().await;
    let raw_poses: Vec<(f64, f64, f64)> =
        answers.into_iter().map(|a| pose(&a.unwrap().result.unwrap())).map(|p| (p.x_px, p.y_px, p.yaw_deg)).collect();
    let jpeg_poses: Vec<(f64, f64, f64)> = unary.iter().map(|p| (p.x_px, p.y_px, p.yaw_deg)).collect();
    assert_eq!(raw_poses, jpeg_poses);
    // a raw frame whose bytes do not match its size ends the stream with
    // INVALID_ARGUMENT that says what they should be
    let mut short = raw(&d.frames[0]);
    if let Some(pb::localize_stream_request::Message::Frame(f)) = &mut short.message {
        f.raw.as_mut().unwrap().data.pop();
    }
    let msgs = vec![config_msg("demo", "1", pb::Mode::Single, 0), short];
    let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
    let status = answers.next().await.unwrap().unwrap_err();
    assert_eq!(status.code(), tonic::Code::InvalidArgument);
    assert!(status.message().contains("needs width * height * 3"), "{}", status.message());

    // Stream, SEQUENCE of 7 and of 3: frames_used grows 1..N, then stays.
    for n in [7u32, 3] {
        let mut msgs = vec![config_msg("demo", "1", pb::Mode::Sequence, n)];
        msgs.extend(d.frames.iter().cloned().map(frame_msg));
        let answers: Vec<_> = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner().collect().await;
        let results: Vec<pb::LocalizeResponse> = answers.into_iter().map(|a| a.unwrap().result.unwrap()).collect();
        let used: Vec<u32> = results.iter().map(|r| r.frames_used).collect();
        let want: Vec<u32> = (1..=7).map(|i| i.min(n)).collect();
        assert_eq!(used, want);
        assert!(results.iter().all(|r| r.timings.as_ref().unwrap().aggregate_ms > 0.0));
        if n == 7 {
            let p = pose(results.last().unwrap());
            let e = &d.fixtures["sequence"]["expected"];
            let cell = d.width.max(d.height) / engine().spec().heatmap_size as f64;
            assert!((p.x_px - e["x_px"].as_f64().unwrap()).abs() <= cell + 1e-9, "{p:?} vs {e}");
        }
    }
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"encode\"}").await, 1.0);
    assert_eq!(server.metric("floorloc_sessions_active").await, 0.0);
    server.stop().await;

    // Restart on the same data directory: the floorplan is there and its
    // tokens come from disk, not from the encoder.
    let server = TestServer::start(data_config(bundle(), dir.path()), engine()).await;
    server.serving().await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;
    let list = fp.list_floorplans(pb::ListFloorplansRequest::default()).await.unwrap().into_inner();
    assert_eq!(list.floorplans.len(), 1);
    assert_eq!(list.floorplans[0].etag, f.etag);
    assert!(list.floorplans[0].world_transform.is_some());
    let req = pb::LocalizeRequest {
        floorplan: fref("demo", "1"),
        frame: Some(pb::Frame { image: d.frames[0].clone(), raw: None }),
        options: None,
    };
    let r = loc.localize(req).await.unwrap().into_inner();
    assert_eq!((pose(&r).x_px, pose(&r).y_px), (unary[0].x_px, unary[0].y_px));
    assert_eq!(r.timings.unwrap().floorplan_encode_ms, 0.0);
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"encode\"}").await, 0.0);
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"disk\"}").await, 1.0);
    assert_eq!(server.metric("floorloc_token_cache_misses_total").await, 0.0);
    assert_eq!(server.metric("floorloc_token_cache_hits_total").await, 1.0);

    // Replacing with the same image keeps the etag; deleting removes it all.
    let r = fp.put_floorplan(put(&d, None)).await.unwrap().into_inner();
    assert!(!r.created);
    assert!(r.floorplan.unwrap().world_transform.is_none());
    fp.delete_floorplan(pb::DeleteFloorplanRequest { floorplan: fref("demo", "1") }).await.unwrap();
    let req = pb::LocalizeRequest {
        floorplan: fref("demo", "1"),
        frame: Some(pb::Frame { image: d.frames[0].clone(), raw: None }),
        options: None,
    };
    assert_eq!(loc.localize(req).await.unwrap_err().code(), tonic::Code::NotFound);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_reflection_metrics_and_paging() {
    let d = demo();
    let dir = tempfile::tempdir().unwrap();
    let server = TestServer::start(data_config(bundle(), dir.path()), engine()).await;
    server.serving().await;

    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(server.channel().await);
    let req = tonic_reflection::pb::v1::ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection.server_reflection_info(tokio_stream::iter(vec![req])).await.unwrap().into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) = answers.next().await.unwrap().unwrap().message_response
    else {
        panic!("not a list of services");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for want in ["floorloc.v1.FloorplanService", "floorloc.v1.LocalizationService", "grpc.health.v1.Health"] {
        assert!(names.iter().any(|n| n == want), "{want} missing from {names:?}");
    }

    let mut fp = server.floorplans().await;
    for floor in ["1", "2", "3"] {
        let mut req = put(&d, None);
        req.floorplan = fref("hq", floor);
        fp.put_floorplan(req).await.unwrap();
    }
    let page = |token: String| pb::ListFloorplansRequest { building_id: "hq".into(), page_size: 2, page_token: token };
    let first = fp.list_floorplans(page(String::new())).await.unwrap().into_inner();
    assert_eq!(first.floorplans.len(), 2);
    let second = fp.list_floorplans(page(first.next_page_token)).await.unwrap().into_inner();
    assert_eq!(second.floorplans.len(), 1);
    assert!(second.next_page_token.is_empty());
    let got = fp
        .get_floorplan(pb::GetFloorplanRequest { floorplan: fref("hq", "2"), include_image: true })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got.image, d.plan);

    let spec = engine().spec().clone();
    // each cached floorplan: its tokens, and its folded fusion plan (engine::tract:
    // counted as the fusion file's weights plus the tokens' packed copy)
    let floats = spec.floorplan_tokens * spec.floorplan_dim * 4;
    let fusion_file = std::fs::metadata(bundle().join("fusion.onnx")).unwrap().len() as usize;
    let cache_bytes = format!("floorloc_token_cache_bytes {}", 3 * (2 * floats + fusion_file));
    let text = scrape(server.metrics_addr).await;
    for name in [
        "grpc_server_handled_total{grpc_code=\"OK\",grpc_method=\"PutFloorplan\"",
        "grpc_server_handling_seconds_bucket",
        "floorloc_stage_duration_seconds_bucket{stage=\"floorplan_encoder\"",
        "floorloc_inference_queue_depth 0",
        cache_bytes.as_str(),
        "floorloc_floorplans 3",
        "floorloc_model_info{model=",
    ] {
        assert!(text.contains(name), "{name} missing from /metrics");
    }
    server.stop().await;
}

/// `--plan-turns`: the answers name the mode, the turned tokens persist under
/// it and come back from disk after a restart with the same answer, and a
/// server without it does not read them (it encodes its own).
#[tokio::test]
async fn plan_turns_persist_under_their_own_model_id() {
    use floorloc::engine::turns::PlanTurns;

    let d = demo();
    let dir = tempfile::tempdir().unwrap();
    let turned = || -> SharedEngine { Arc::new(PlanTurns::new(engine(), 2).unwrap()) };
    let frame0 = || pb::LocalizeRequest {
        floorplan: fref("demo", "1"),
        frame: Some(pb::Frame { image: d.frames[0].clone(), raw: None }),
        options: None,
    };
    let id = format!("{}+turns2", engine().spec().id);

    let server = TestServer::start(data_config(bundle(), dir.path()), turned()).await;
    server.serving().await;
    let r = server.floorplans().await.put_floorplan(put(&d, None)).await.unwrap().into_inner();
    assert_eq!(r.floorplan.unwrap().model, id);
    let first = server.localization().await.localize(frame0()).await.unwrap().into_inner();
    assert_eq!(first.model, id);
    let p = pose(&first);
    assert!((0.0..d.width).contains(&p.x_px) && (0.0..d.height).contains(&p.y_px), "{p:?}");
    server.stop().await;

    // the same mode after a restart: the turns' tokens from disk, the same answer
    let server = TestServer::start(data_config(bundle(), dir.path()), turned()).await;
    server.serving().await;
    let again = server.localization().await.localize(frame0()).await.unwrap().into_inner();
    assert_eq!((pose(&again).x_px, pose(&again).y_px, again.model.as_str()), (p.x_px, p.y_px, id.as_str()));
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"disk\"}").await, 1.0);
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"encode\"}").await, 0.0);
    server.stop().await;

    // without turns: those tokens are not this model's, so it encodes its own
    let server = TestServer::start(data_config(bundle(), dir.path()), engine()).await;
    server.serving().await;
    let plain = server.localization().await.localize(frame0()).await.unwrap().into_inner();
    assert_eq!(plain.model, engine().spec().id);
    assert_eq!(server.metric("floorloc_token_loads_total{source=\"encode\"}").await, 1.0);
    server.stop().await;
}
