//! Shared test helpers: a real server on 127.0.0.1:0, generated clients,
//! a fake engine for transport-level behaviour, and test images.
#![allow(dead_code)]

pub mod fake;
mod png;

#[allow(unused_imports)] // not every test file uses it
pub use png::png_claiming;

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use floorloc::config::Config;
use floorloc::engine::SharedEngine;
use floorloc::metrics::Metrics;
use floorloc::proto as pb;
use floorloc::proto::floorplan_service_client::FloorplanServiceClient;
use floorloc::proto::localization_service_client::LocalizationServiceClient;
use floorloc::service::App;
use floorloc::{serve, Listeners, ServeError};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::transport::{Channel, Endpoint};

pub struct TestServer {
    pub addr: SocketAddr,
    pub metrics_addr: SocketAddr,
    pub app: Arc<App>,
    stop: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

impl TestServer {
    /// Binds both ports before the server task exists, so clients can
    /// connect at once: no sleeps, no fixed ports.
    pub async fn start(config: Config, engine: SharedEngine) -> Self {
        let grpc = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let metrics = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let (addr, metrics_addr) = (grpc.local_addr().unwrap(), metrics.local_addr().unwrap());
        let app = App::new(&config, engine, Arc::new(Metrics::new())).unwrap();
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(serve(Listeners { grpc, metrics: Some(metrics) }, app.clone(), async {
            let _ = stopped.await;
        }));
        TestServer { addr, metrics_addr, app, stop: Some(stop), task }
    }

    pub async fn channel(&self) -> Channel {
        Endpoint::from_shared(format!("http://{}", self.addr)).unwrap().connect().await.unwrap()
    }

    /// Waits until the health service reports SERVING: the warm-up run on
    /// blank inputs is over, so the pipeline's places are all free (a test
    /// counting them that starts before would find one taken).
    pub async fn serving(&self) {
        use futures_util::StreamExt;
        use tonic_health::pb::health_check_response::ServingStatus;
        let mut health = tonic_health::pb::health_client::HealthClient::new(self.channel().await);
        let req = tonic_health::pb::HealthCheckRequest { service: String::new() };
        let mut watch = health.watch(req).await.unwrap().into_inner();
        while let Some(update) = watch.next().await {
            if update.unwrap().status == ServingStatus::Serving as i32 {
                return;
            }
        }
        panic!("health watch ended before SERVING");
    }

    pub async fn floorplans(&self) -> FloorplanServiceClient<Channel> {
        FloorplanServiceClient::new(self.channel().await).max_encoding_message_size(256 << 20)
    }

    pub async fn localization(&self) -> LocalizationServiceClient<Channel> {
        LocalizationServiceClient::new(self.channel().await).max_encoding_message_size(256 << 20)
    }

    /// Begins the graceful shutdown without waiting for it.
    pub fn trigger_stop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    pub async fn stop(mut self) {
        self.trigger_stop();
        self.task.await.unwrap().unwrap();
    }

    /// Value of a metric line (exact name with labels) in the /metrics text,
    /// scraped over HTTP like Prometheus does.
    pub async fn metric(&self, name: &str) -> f64 {
        let text = scrape(self.metrics_addr).await;
        text.lines()
            .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')))
            .map_or(0.0, |v| v.trim().parse().unwrap())
    }
}

pub async fn scrape(addr: SocketAddr) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /metrics HTTP/1.0\r\nHost: localhost\r\n\r\n").await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    assert!(out.starts_with("HTTP/1.0 200") || out.starts_with("HTTP/1.1 200"), "{out}");
    out
}

pub fn data_config(model: PathBuf, data: &std::path::Path) -> Config {
    let mut c = Config::for_paths(model, data);
    c.workers = Some(2);
    c
}

pub fn fref(building: &str, floor: &str) -> Option<pb::FloorplanRef> {
    Some(pb::FloorplanRef { building_id: building.into(), floor_id: floor.into() })
}

pub fn png(width: u32, height: u32, colour: [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(width, height, image::Rgb(colour));
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(img).write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
    out
}

pub fn config_msg(building: &str, floor: &str, mode: pb::Mode, n: u32) -> pb::LocalizeStreamRequest {
    pb::LocalizeStreamRequest {
        message: Some(pb::localize_stream_request::Message::Config(pb::StreamConfig {
            floorplan: fref(building, floor),
            mode: mode as i32,
            sequence_length: n,
            options: None,
        })),
    }
}

pub fn frame_msg(image: Vec<u8>) -> pb::LocalizeStreamRequest {
    pb::LocalizeStreamRequest {
        message: Some(pb::localize_stream_request::Message::Frame(pb::Frame { image, raw: None })),
    }
}

/// One unary gRPC call over a bare HTTP/2 connection, for what the tonic
/// client hides: it enforces grpc-timeout itself (answering CANCELLED) before
/// the server's DEADLINE_EXCEEDED can arrive. Returns grpc-status.
pub async fn raw_unary(addr: SocketAddr, path: &str, message: &impl prost::Message, headers: &[(&str, &str)]) -> i32 {
    use http_body_util::BodyExt;
    let io = hyper_util::rt::TokioIo::new(tokio::net::TcpStream::connect(addr).await.unwrap());
    let (mut sender, conn) =
        hyper::client::conn::http2::handshake(hyper_util::rt::TokioExecutor::new(), io).await.unwrap();
    tokio::spawn(conn);
    let payload = message.encode_to_vec();
    let mut body = vec![0u8];
    body.extend((payload.len() as u32).to_be_bytes());
    body.extend(payload);
    let mut req = http::Request::post(format!("http://{addr}{path}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers");
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    let req = req.body(http_body_util::Full::new(prost::bytes::Bytes::from(body))).unwrap();
    let response = sender.send_request(req).await.unwrap();
    let status = |h: &http::HeaderMap| h.get("grpc-status").map(|v| v.to_str().unwrap().parse::<i32>().unwrap());
    if let Some(code) = status(response.headers()) {
        return code;
    }
    let collected = response.into_body().collect().await.unwrap();
    collected.trailers().and_then(status).expect("a grpc-status")
}
