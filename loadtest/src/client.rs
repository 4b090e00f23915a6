//! The gRPC calls the load is made of, each turned into an [`Outcome`].

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Request, Status, Streaming};

use crate::args::{Mode, Plan};
use crate::proto as pb;
use crate::proto::floorplan_service_client::FloorplanServiceClient;
use crate::proto::localization_service_client::LocalizationServiceClient;
use crate::stats::{Outcome, StageTimes};
use crate::target::Target;

/// Canonical upper-case name of a gRPC code, as status-code tables print it.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

pub fn stage_times(t: pb::Timings) -> StageTimes {
    // Destructured whole: a new server timing does not compile until the
    // report knows about it.
    let pb::Timings {
        decode_ms,
        queue_ms,
        encode_ms,
        aggregate_ms,
        fuse_ms,
        postprocess_ms,
        floorplan_encode_ms,
        total_ms,
    } = t;
    StageTimes {
        decode: decode_ms,
        queue: queue_ms,
        encode: encode_ms,
        aggregate: aggregate_ms,
        fuse: fuse_ms,
        postprocess: postprocess_ms,
        floorplan_encode: floorplan_encode_ms,
        total: total_ms,
    }
}

fn failed(since: Instant, status: &Status) -> Outcome {
    Outcome {
        latency: since.elapsed(),
        code: code_name(status.code()),
        message: Some(status.message().to_owned()),
        server: None,
    }
}

pub fn client_timeout(since: Instant) -> Outcome {
    Outcome {
        latency: since.elapsed(),
        code: "DEADLINE_EXCEEDED",
        message: Some("no answer within the client's --timeout".into()),
        server: None,
    }
}

/// One connection's clients plus what every request carries.
#[derive(Clone)]
pub struct Client {
    loc: LocalizationServiceClient<Channel>,
    plans: FloorplanServiceClient<Channel>,
    auth: Option<MetadataValue<tonic::metadata::Ascii>>,
    floorplan: pb::FloorplanRef,
    options: pb::LocalizeOptions,
    mode: Mode,
    sequence_length: u32,
    pub timeout: Duration,
}

impl Client {
    pub async fn connect(target: &Target, plan: &Plan) -> anyhow::Result<Client> {
        let channel = Endpoint::from_shared(target.endpoint_uri())?
            .connect_timeout(Duration::from_secs(5))
            .tcp_nodelay(true)
            .connect()
            .await
            .with_context(|| format!("connecting to {}", target.shown))?;
        let auth = match &plan.token {
            Some(t) => Some(format!("Bearer {t}").parse().context("--token is not a valid header value")?),
            None => None,
        };
        // Frames of a few MiB must pass; the server sets its own limits.
        let loc = LocalizationServiceClient::new(channel.clone()).max_encoding_message_size(64 << 20);
        let plans = FloorplanServiceClient::new(channel).max_encoding_message_size(256 << 20);
        Ok(Client {
            loc,
            plans,
            auth,
            floorplan: pb::FloorplanRef { building_id: plan.building.clone(), floor_id: plan.floor.clone() },
            options: pb::LocalizeOptions { top_k: plan.top_k, heatmap_size: plan.heatmap_size },
            mode: plan.mode,
            sequence_length: plan.sequence_length,
            timeout: plan.timeout,
        })
    }

    fn request<T>(&self, msg: T, deadline: bool) -> Request<T> {
        let mut r = Request::new(msg);
        if deadline {
            r.set_timeout(self.timeout);
        }
        if let Some(a) = &self.auth {
            r.metadata_mut().insert("authorization", a.clone());
        }
        r
    }

    pub async fn put_floorplan(&mut self, image: Vec<u8>, ppm: f64) -> anyhow::Result<StageTimes> {
        let req = pb::PutFloorplanRequest {
            floorplan: Some(self.floorplan.clone()),
            image,
            pixels_per_meter: ppm,
            world_transform: None,
        };
        let resp = self.plans.put_floorplan(self.request(req, false)).await.context("PutFloorplan")?;
        Ok(resp.into_inner().timings.map(stage_times).unwrap_or_default())
    }

    /// One Localize; latency counts from `since` (the planned send time in
    /// open loop).
    pub async fn unary(&mut self, frame: pb::Frame, since: Instant) -> Outcome {
        let req = pb::LocalizeRequest {
            floorplan: Some(self.floorplan.clone()),
            frame: Some(frame),
            options: Some(self.options),
        };
        let req = self.request(req, true);
        match tokio::time::timeout(self.timeout, self.loc.localize(req)).await {
            Err(_) => client_timeout(since),
            Ok(Err(status)) => failed(since, &status),
            Ok(Ok(resp)) => Outcome {
                latency: since.elapsed(),
                code: "OK",
                message: None,
                server: resp.into_inner().timings.map(stage_times),
            },
        }
    }

    /// Opens a LocalizeStream and sends its config.
    pub async fn open_stream(&mut self, depth: usize) -> Result<Live, Status> {
        let (tx, rx) = mpsc::channel(depth.max(1) + 1);
        let mode = if self.mode == Mode::Sequence { pb::Mode::Sequence } else { pb::Mode::Single };
        let config = pb::StreamConfig {
            floorplan: Some(self.floorplan.clone()),
            mode: mode.into(),
            sequence_length: self.sequence_length,
            options: Some(self.options),
        };
        let first = pb::LocalizeStreamRequest { message: Some(pb::localize_stream_request::Message::Config(config)) };
        tx.send(first).await.map_err(|_| Status::internal("stream channel closed"))?;
        let req = self.request(ReceiverStream::new(rx), false);
        let answers = self.loc.localize_stream(req).await?.into_inner();
        Ok(Live { tx, answers })
    }
}

/// An open LocalizeStream.
pub struct Live {
    tx: mpsc::Sender<pb::LocalizeStreamRequest>,
    pub answers: Streaming<pb::LocalizeStreamResponse>,
}

impl Live {
    pub async fn send(&self, frame: pb::Frame) -> bool {
        let msg = pb::LocalizeStreamRequest { message: Some(pb::localize_stream_request::Message::Frame(frame)) };
        self.tx.send(msg).await.is_ok()
    }

    /// The next answer as an outcome, and whether the stream is still usable.
    pub fn outcome(answer: Result<Option<pb::LocalizeStreamResponse>, Status>, since: Instant) -> (Outcome, bool) {
        match answer {
            Ok(Some(r)) => (
                Outcome {
                    latency: since.elapsed(),
                    code: "OK",
                    message: None,
                    server: r.result.and_then(|r| r.timings).map(stage_times),
                },
                true,
            ),
            Ok(None) => (
                Outcome {
                    latency: since.elapsed(),
                    code: "UNKNOWN",
                    message: Some("the server ended the stream without an answer".into()),
                    server: None,
                },
                false,
            ),
            Err(status) => (failed(since, &status), false),
        }
    }

    /// Sends one frame and waits for its answer (closed loop).
    pub async fn frame(&mut self, frame: pb::Frame, timeout: Duration) -> (Outcome, bool) {
        let since = Instant::now();
        if !self.send(frame).await {
            return Live::outcome(Ok(None), since);
        }
        match tokio::time::timeout(timeout, self.answers.message()).await {
            Err(_) => (client_timeout(since), false),
            Ok(r) => Live::outcome(r, since),
        }
    }
}

pub type Frames = Arc<Vec<pb::Frame>>;
