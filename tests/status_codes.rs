//! Every status code of the design, provoked through the real server and
//! the generated client, with the fake engine (the model is not the point
//! here). After each failure the server still answers. Also where
//! `--inference-cpus` runs the frames.

mod common;

use std::time::Duration;

use common::fake::{FakeEngine, SIZE};
use common::*;
use floorloc::proto as pb;
use futures_util::StreamExt;
use tonic::{Code, Request};

async fn server(dir: &std::path::Path) -> (TestServer, std::sync::Arc<common::fake::Gate>) {
    server_shedding(dir, 1000).await
}

async fn server_shedding(dir: &std::path::Path, shed_ms: u64) -> (TestServer, std::sync::Arc<common::fake::Gate>) {
    let (engine, gate) = FakeEngine::new();
    let mut config = data_config("unused".into(), dir);
    config.shed_ms = shed_ms;
    config.workers = Some(1);
    config.queue_capacity = 1;
    config.max_frame_mib = 1;
    config.max_frame_side = 4096;
    config.max_frame_megapixels = 4;
    let server = TestServer::start(config, engine).await;
    server.serving().await;
    (server, gate)
}

fn put(image: Vec<u8>, ppm: f64) -> pb::PutFloorplanRequest {
    pb::PutFloorplanRequest { floorplan: fref("b", "1"), image, pixels_per_meter: ppm, world_transform: None }
}

fn localize(image: Vec<u8>) -> pb::LocalizeRequest {
    pb::LocalizeRequest { floorplan: fref("b", "1"), frame: Some(pb::Frame { image, raw: None }), options: None }
}

#[tokio::test]
async fn invalid_argument_for_bad_images_ids_and_scales() {
    let dir = tempfile::tempdir().unwrap();
    let (server, _gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;

    let ok = png(64, 48, [200, 200, 200]);
    for ppm in [0.0, -1.0, f64::NAN, f64::INFINITY] {
        let err = fp.put_floorplan(put(ok.clone(), ppm)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "ppm {ppm}: {}", err.message());
        assert!(err.message().contains("pixels_per_meter"), "{}", err.message());
    }
    for (image, words) in [
        (Vec::new(), "empty"),
        (b"GIF89a not a png".to_vec(), "not PNG or JPEG"),
        (ok[..ok.len() / 2].to_vec(), "cannot be decoded"),
        (png_claiming(100_000), "pixels a side"),
    ] {
        let err = fp.put_floorplan(put(image, 20.0)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(err.message().contains(words), "{} lacks {words}", err.message());
    }
    let mut bad_id = put(ok.clone(), 20.0);
    bad_id.floorplan = fref("../etc", "1");
    let err = fp.put_floorplan(bad_id).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("building_id"));

    fp.put_floorplan(put(ok.clone(), 20.0)).await.unwrap();
    for image in [Vec::new(), b"junk".to_vec(), png_claiming(5000)] {
        let err = loc.localize(localize(image)).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(err.message().starts_with("frame image:"), "{}", err.message());
    }
    let mut no_frame = localize(Vec::new());
    no_frame.frame = None;
    assert_eq!(loc.localize(no_frame).await.unwrap_err().code(), Code::InvalidArgument);
    // raw frames: both forms, no format, a length that does not match, a
    // claimed size past the limits; each names what is wrong
    let raw = |image: Vec<u8>, format: pb::PixelFormat, width: u32, data: Vec<u8>| pb::LocalizeRequest {
        frame: Some(pb::Frame { image, raw: Some(pb::RawImage { width, height: 2, format: format.into(), data }) }),
        ..localize(Vec::new())
    };
    for (req, words) in [
        (raw(png(4, 2, [1, 2, 3]), pb::PixelFormat::Rgb8, 4, vec![0; 24]), "has both image and raw"),
        (raw(Vec::new(), pb::PixelFormat::Unspecified, 4, vec![0; 24]), "frame.raw.format: is not set"),
        (raw(Vec::new(), pb::PixelFormat::Rgb8, 4, vec![0; 23]), "needs width * height * 3 = 24"),
        (raw(Vec::new(), pb::PixelFormat::Rgb8, 5000, vec![0; 24]), "pixels a side"),
        (raw(Vec::new(), pb::PixelFormat::Nv12, 4, vec![0; 24]), "NV12 image is 24 bytes; it needs"),
    ] {
        let err = loc.localize(req).await.unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "{}", err.message());
        assert!(err.message().contains(words), "{} lacks {words}", err.message());
    }
    // NV12 of 4x2: 8 bytes of luma, then 2x1 chroma pairs
    for (format, len) in [(pb::PixelFormat::Rgb8, 24), (pb::PixelFormat::Nv12, 4 * 2 + 4)] {
        let ok_raw = loc.localize(raw(Vec::new(), format, 4, vec![9; len])).await;
        assert!(ok_raw.is_ok(), "a well-formed {format:?} frame is answered: {ok_raw:?}");
    }
    let mut big_k = localize(png(16, 16, [1, 2, 3]));
    big_k.options = Some(pb::LocalizeOptions { top_k: 33, heatmap_size: 0 });
    assert_eq!(loc.localize(big_k).await.unwrap_err().code(), Code::InvalidArgument);

    // Still serving.
    let r = loc.localize(localize(png(16, 16, [1, 2, 3]))).await.unwrap().into_inner();
    assert_eq!(r.frames_used, 1);
    server.stop().await;
}

#[tokio::test]
async fn not_found_and_stream_preconditions() {
    let dir = tempfile::tempdir().unwrap();
    let (server, _gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;

    let err = loc.localize(localize(png(8, 8, [0, 0, 0]))).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    assert!(err.message().contains("PutFloorplan"), "{}", err.message());
    let get = pb::GetFloorplanRequest { floorplan: fref("b", "1"), include_image: false };
    assert_eq!(fp.get_floorplan(get).await.unwrap_err().code(), Code::NotFound);
    let del = pb::DeleteFloorplanRequest { floorplan: fref("b", "1") };
    assert_eq!(fp.delete_floorplan(del).await.unwrap_err().code(), Code::NotFound);
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();

    // A frame before the config.
    let msgs = vec![frame_msg(png(8, 8, [0, 0, 0]))];
    let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
    let err = answers.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition);
    assert!(err.message().contains("first message"), "{}", err.message());

    // Sequence lengths 0 and 8 are refused; so is a second config.
    for n in [0, 8] {
        let msgs = vec![config_msg("b", "1", pb::Mode::Sequence, n), frame_msg(png(8, 8, [0, 0, 0]))];
        let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
        let err = answers.next().await.unwrap().unwrap_err();
        assert_eq!(err.code(), Code::InvalidArgument, "n={n}: {}", err.message());
        assert!(err.message().contains("sequence_length"));
    }
    let msgs = vec![config_msg("b", "1", pb::Mode::Single, 0), config_msg("b", "1", pb::Mode::Single, 0)];
    let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
    assert_eq!(answers.next().await.unwrap().unwrap_err().code(), Code::FailedPrecondition);
    // Unknown floorplan in a stream config.
    let msgs = vec![config_msg("b", "2", pb::Mode::Single, 0)];
    let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
    assert_eq!(answers.next().await.unwrap().unwrap_err().code(), Code::NotFound);
    // An unknown mode number.
    let mut bad_mode = config_msg("b", "1", pb::Mode::Single, 0);
    if let Some(pb::localize_stream_request::Message::Config(c)) = &mut bad_mode.message {
        c.mode = 42;
    }
    let mut answers = loc.localize_stream(tokio_stream::iter(vec![bad_mode])).await.unwrap().into_inner();
    assert_eq!(answers.next().await.unwrap().unwrap_err().code(), Code::InvalidArgument);
    server.stop().await;
}

#[tokio::test]
async fn oversize_messages_are_resource_exhausted() {
    let dir = tempfile::tempdir().unwrap();
    let (server, _gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let huge = vec![0u8; 2 << 20]; // the frame limit is 1 MiB
    let err = loc.localize(localize(huge.clone())).await.unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(err.message().contains("--max-frame-mib"), "{}", err.message());
    let msgs = vec![config_msg("b", "1", pb::Mode::Single, 0), frame_msg(huge)];
    let mut answers = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner();
    let err = answers.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert!(loc.localize(localize(png(16, 16, [1, 2, 3]))).await.is_ok());
    server.stop().await;
}

#[tokio::test]
async fn a_full_queue_answers_resource_exhausted_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let (server, gate) = server(dir.path()).await; // 1 worker + 1 queued
    let mut fp = server.floorplans().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let closed = gate.close();
    let mut calls = futures_util::stream::FuturesUnordered::new();
    // The first is at the worker before the others are sent: sent together,
    // the second can reach a queue the worker has not emptied yet on a busy
    // host, and be refused with the rest.
    let mut first = server.localization().await;
    calls.push(tokio::spawn(async move { first.localize(localize(png(16, 16, [5, 5, 5]))).await }));
    until("the first frame is at the worker", async || gate.inside() == 1).await;
    for _ in 0..5 {
        let mut loc = server.localization().await;
        calls.push(tokio::spawn(async move { loc.localize(localize(png(16, 16, [5, 5, 5]))).await }));
    }
    // Exactly two are admitted (and held at the gate); four are refused
    // while the gate is still closed, so none of them waited. The first
    // refusal finds every place taken; those after it may be the shedding
    // that follows.
    let mut refused = 0;
    while refused < 4 {
        let err = calls.next().await.unwrap().unwrap().unwrap_err();
        assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
        assert!(err.message().contains("retry"), "{}", err.message());
        refused += 1;
    }
    let full = server.metric("floorloc_inference_rejected_total{reason=\"overloaded\"}").await;
    let shed = server.metric("floorloc_inference_rejected_total{reason=\"shedding\"}").await;
    assert!(full >= 1.0 && full + shed >= 4.0, "overloaded {full}, shedding {shed}");
    drop(closed);
    while let Some(done) = calls.next().await {
        assert_eq!(done.unwrap().unwrap().into_inner().frames_used, 1);
    }
    server.stop().await;
}

async fn until(what: &str, mut done: impl AsyncFnMut() -> bool) {
    for _ in 0..400 {
        if done().await {
            return;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    panic!("timed out waiting until {what}");
}

#[tokio::test]
async fn after_running_full_only_frames_a_worker_can_start_are_taken_for_the_hold() {
    let dir = tempfile::tempdir().unwrap();
    let hold = Duration::from_millis(3000);
    let (server, gate) = server_shedding(dir.path(), hold.as_millis() as u64).await; // 1 worker + 1 queued
    let mut fp = server.floorplans().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let frame = || localize(png(16, 16, [5, 5, 5]));
    // Run full: one frame at the worker, one queued, the third refused. Each
    // sent once the one before is where it should be: sent together, the
    // second can reach a queue the worker has not emptied yet on a busy host.
    let closed = gate.close();
    let mut first = server.localization().await;
    let first = tokio::spawn(async move { first.localize(frame()).await });
    until("the first frame is at the worker", async || gate.inside() == 1).await;
    let mut second = server.localization().await;
    let second = tokio::spawn(async move { second.localize(frame()).await });
    until("the second frame is queued", async || server.metric("floorloc_inference_queue_depth").await == 1.0).await;
    let mut third = server.localization().await;
    assert_eq!(third.localize(frame()).await.unwrap_err().code(), Code::ResourceExhausted);
    let ran_full = std::time::Instant::now();
    drop(closed);
    assert!(first.await.unwrap().is_ok());
    let s = second.await.unwrap();
    assert!(s.is_ok(), "{s:?}");
    // Within the hold: with the worker busy, a frame that would wait is refused.
    let closed = gate.close();
    let mut loc = server.localization().await;
    let running = tokio::spawn(async move { loc.localize(frame()).await });
    until("a frame is at the worker", async || gate.inside() == 1).await;
    let mut loc = server.localization().await;
    let err = loc.localize(frame()).await.unwrap_err();
    assert!(ran_full.elapsed() < hold, "the test itself took longer than the hold");
    assert_eq!(err.code(), Code::ResourceExhausted, "{}", err.message());
    assert_eq!(server.metric("floorloc_inference_rejected_total{reason=\"shedding\"}").await, 1.0);
    // After the hold, the queue takes it again.
    tokio::time::sleep(hold.saturating_sub(ran_full.elapsed()) + Duration::from_millis(50)).await;
    let queued = tokio::spawn(async move { loc.localize(frame()).await });
    until("a frame is queued", async || server.metric("floorloc_inference_queue_depth").await == 1.0).await;
    drop(closed);
    assert!(running.await.unwrap().is_ok());
    assert!(queued.await.unwrap().is_ok());
    server.stop().await;
}

#[tokio::test]
async fn deadline_exceeded_when_the_answer_cannot_come_in_time() {
    let dir = tempfile::tempdir().unwrap();
    let (server, gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let closed = gate.close();
    let code = raw_unary(
        server.addr,
        "/floorloc.v1.LocalizationService/Localize",
        &localize(png(16, 16, [5, 5, 5])),
        &[("grpc-timeout", "50m")],
    )
    .await;
    assert_eq!(Code::from(code), Code::DeadlineExceeded);
    // (The tonic client enforces the deadline itself and reports CANCELLED.)
    let mut req = Request::new(localize(png(16, 16, [5, 5, 5])));
    req.set_timeout(Duration::from_millis(20));
    assert!(matches!(loc.localize(req).await.unwrap_err().code(), Code::DeadlineExceeded | Code::Cancelled));
    drop(closed);
    // the two frames whose callers gave up: their places are free once the
    // callers are gone, but the second stays in the queue until the worker
    // takes it (it runs the first, drops the second); a frame sent before
    // then finds the queue full and is refused as at capacity
    until("the abandoned frames are out", async || {
        server.metric("floorloc_inference_in_flight").await == 0.0
            && server.metric("floorloc_inference_queue_depth").await == 0.0
    })
    .await;
    let after = loc.localize(localize(png(16, 16, [5, 5, 5]))).await;
    assert!(after.is_ok(), "{after:?}");
    assert!(
        server
            .metric("grpc_server_handled_total{grpc_code=\"DeadlineExceeded\",grpc_method=\"Localize\",grpc_service=\"floorloc.v1.LocalizationService\",grpc_type=\"unary\"}")
            .await
            >= 1.0
    );
    server.stop().await;
}

#[tokio::test]
async fn unauthenticated_and_permission_denied() {
    let dir = tempfile::tempdir().unwrap();
    let tokens = dir.path().join("tokens");
    std::fs::write(&tokens, "admin-0123456789abcdef acme admin\nclient-0123456789abcdef acme client\n").unwrap();
    let (engine, _gate) = FakeEngine::new();
    let mut config = data_config("unused".into(), &dir.path().join("data"));
    config.auth_tokens_file = Some(tokens);
    let server = TestServer::start(config, engine).await;
    let mut fp = server.floorplans().await;
    let with = |token: &str, body: pb::PutFloorplanRequest| {
        let mut r = Request::new(body);
        r.metadata_mut().insert("authorization", format!("Bearer {token}").parse().unwrap());
        r
    };
    let body = || put(png(64, 64, [1, 1, 1]), 10.0);
    let err = fp.put_floorplan(body()).await.unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    assert!(err.message().contains("authorization"));
    assert_eq!(
        fp.put_floorplan(with("wrong-token-000000000", body())).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let err = fp.put_floorplan(with("client-0123456789abcdef", body())).await.unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied);
    assert!(err.message().contains("admin"));
    fp.put_floorplan(with("admin-0123456789abcdef", body())).await.unwrap();
    let mut list = Request::new(pb::ListFloorplansRequest::default());
    list.metadata_mut().insert("authorization", "Bearer client-0123456789abcdef".parse().unwrap());
    assert_eq!(fp.list_floorplans(list).await.unwrap().into_inner().floorplans.len(), 1);
    server.stop().await;
}

#[tokio::test]
async fn unavailable_for_open_streams_on_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let (mut server, _gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(config_msg("b", "1", pb::Mode::Single, 0)).await.unwrap();
    tx.send(frame_msg(png(16, 16, [5, 5, 5]))).await.unwrap();
    let mut answers = loc.localize_stream(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap().into_inner();
    let first = answers.next().await.unwrap().unwrap();
    assert_eq!(first.frame_index, 0);
    server.trigger_stop();
    let err = answers.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), Code::Unavailable, "{}", err.message());
    assert!(err.message().contains("shutting down"));
    drop(tx);
    server.stop().await;
}

#[tokio::test]
async fn sequence_frames_used_grows_and_is_capped() {
    let dir = tempfile::tempdir().unwrap();
    let (server, _gate) = server(dir.path()).await;
    let mut fp = server.floorplans().await;
    let mut loc = server.localization().await;
    fp.put_floorplan(put(png(SIZE as u32, SIZE as u32, [9, 9, 9]), 10.0)).await.unwrap();
    let mut msgs = vec![config_msg("b", "1", pb::Mode::Sequence, 3)];
    msgs.extend((0..6).map(|_| frame_msg(png(16, 16, [5, 5, 5]))));
    let answers: Vec<_> = loc.localize_stream(tokio_stream::iter(msgs)).await.unwrap().into_inner().collect().await;
    let answers: Vec<_> = answers.into_iter().map(|a| a.unwrap()).collect();
    assert_eq!(answers.iter().map(|a| a.frame_index).collect::<Vec<_>>(), [0, 1, 2, 3, 4, 5]);
    let used: Vec<u32> = answers.iter().map(|a| a.result.as_ref().unwrap().frames_used).collect();
    assert_eq!(used, [1, 2, 3, 3, 3, 3]);
    // The fake aggregator writes the frame count into the peak's column.
    let xs: Vec<f64> = answers.iter().map(|a| a.result.as_ref().unwrap().pose.as_ref().unwrap().x_px).collect();
    assert_eq!(xs, [1.5, 2.5, 3.5, 3.5, 3.5, 3.5]);
    server.stop().await;
}

/// The CPUs this test may use, if there are two at least to lay out.
#[cfg(target_os = "linux")]
fn cpus_to_lay_out() -> Option<floorloc::affinity::CpuList> {
    let allowed = floorloc::affinity::allowed().unwrap();
    if allowed.len() < 2 {
        eprintln!("one CPU here: nothing to lay out");
        return None;
    }
    Some(allowed)
}

#[cfg(target_os = "linux")]
#[tokio::test]
async fn with_inference_cpus_the_frames_run_on_those_cpus() {
    let Some(allowed) = cpus_to_lay_out() else { return };
    let last = allowed.nth_wrapping(allowed.len() - 1);
    let dir = tempfile::tempdir().unwrap();
    let (engine, _gate) = FakeEngine::new();
    let mut config = data_config("unused".into(), dir.path());
    config.inference_cpus = Some(last.clone());
    config.workers = None;
    assert_eq!(config.workers(), 1, "one worker per CPU of the model's");
    let server = TestServer::start(config, engine.clone()).await;
    server.serving().await;
    let mut fp = server.floorplans().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let mut loc = server.localization().await;
    loc.localize(localize(png(16, 16, [5, 5, 5]))).await.unwrap();
    assert_eq!(engine.frame_cpus.lock().unwrap().clone(), Some(last));
    assert_eq!(floorloc::affinity::allowed().unwrap(), allowed, "the test's own thread is not pinned");
    server.stop().await;
}

#[cfg(target_os = "linux")]
#[tokio::test]
async fn while_shedding_a_worker_on_a_network_cpu_stands_aside() {
    let Some(allowed) = cpus_to_lay_out() else { return };
    let network = allowed.nth_wrapping(0);
    let dir = tempfile::tempdir().unwrap();
    let (engine, gate) = FakeEngine::new();
    let mut config = data_config("unused".into(), dir.path());
    config.network_cpus = floorloc::affinity::NetworkCpus::List(network.clone());
    config.workers = Some(2); // one on a CPU of its own, one on the network's
    config.queue_capacity = 1;
    let hold = Duration::from_millis(5000);
    config.shed_ms = hold.as_millis() as u64;
    let server = TestServer::start(config, engine.clone()).await;
    server.serving().await;
    let mut fp = server.floorplans().await;
    fp.put_floorplan(put(png(64, 64, [9, 9, 9]), 10.0)).await.unwrap();
    let frame = || localize(png(16, 16, [5, 5, 5]));
    // Before any overload both workers take frames: sent together, two
    // frames are at the gate at once.
    let closed = gate.close();
    let mut running = Vec::new();
    for _ in 0..2 {
        let mut loc = server.localization().await;
        running.push(tokio::spawn(async move { loc.localize(frame()).await }));
    }
    until("both workers hold a frame", async || gate.inside() == 2).await;
    // then one queued, and the next finds every place taken: the hold starts
    let mut loc = server.localization().await;
    running.push(tokio::spawn(async move { loc.localize(frame()).await }));
    until("a frame is queued", async || server.metric("floorloc_inference_queue_depth").await == 1.0).await;
    let mut loc = server.localization().await;
    assert_eq!(loc.localize(frame()).await.unwrap_err().code(), Code::ResourceExhausted);
    let ran_full = std::time::Instant::now();
    drop(closed);
    for r in running {
        assert!(r.await.unwrap().is_ok());
    }
    // During the hold every frame runs on the worker with a CPU of its own.
    for i in 0..20 {
        loc.localize(frame()).await.unwrap();
        let cpus = engine.frame_cpus.lock().unwrap().clone().unwrap();
        assert!(!cpus.contains(network.cpus()[0]), "frame {i} ran on a worker that may use the network's CPU ({cpus})");
    }
    assert!(ran_full.elapsed() < hold, "the test itself took longer than the hold");
    server.stop().await;
}
