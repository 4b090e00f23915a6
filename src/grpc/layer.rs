//! A tower layer around every gRPC service (ours, health, reflection):
//!
//! - standard server metrics (grpc_server_started_total,
//!   grpc_server_handled_total, grpc_server_handling_seconds), with the code
//!   read from the response headers or, for streams and successes, the
//!   trailers at the end of the body;
//! - the client's deadline (grpc-timeout) answered as DEADLINE_EXCEEDED.
//!   tonic's own timeout, outside this layer, would answer CANCELLED; ours
//!   starts first, so it fires first;
//! - tonic's OUT_OF_RANGE for an oversized request rewritten to
//!   RESOURCE_EXHAUSTED, with the limit in words.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http_body::{Body as HttpBody, Frame, SizeHint};
use tonic::body::Body;
use tonic::{Code, Status};

use prost::bytes::Bytes;

use crate::metrics::Metrics;

#[derive(Clone)]
pub struct GrpcLayer {
    metrics: Arc<Metrics>,
    limit_hint: Arc<str>,
}

impl GrpcLayer {
    /// `limit_hint` tells a client what to do about an oversized message.
    pub fn new(metrics: Arc<Metrics>, limit_hint: impl Into<Arc<str>>) -> Self {
        GrpcLayer { metrics, limit_hint: limit_hint.into() }
    }
}

impl<S> tower::Layer<S> for GrpcLayer {
    type Service = GrpcService<S>;
    fn layer(&self, inner: S) -> Self::Service {
        GrpcService { inner, layer: self.clone() }
    }
}

#[derive(Clone)]
pub struct GrpcService<S> {
    inner: S,
    layer: GrpcLayer,
}

/// Labels of one call; bounded: unknown paths become "unknown".
#[derive(Clone)]
struct CallLabels {
    service: String,
    method: String,
    kind: &'static str,
}

fn labels(path: &str) -> CallLabels {
    let mut parts = path.trim_start_matches('/').splitn(2, '/');
    let (service, method) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let kind = match (service, method) {
        ("floorloc.v1.LocalizationService", "LocalizeStream") => "bidi_stream",
        ("grpc.health.v1.Health", "Watch") => "server_stream",
        ("grpc.reflection.v1.ServerReflection" | "grpc.reflection.v1alpha.ServerReflection", _) => "bidi_stream",
        ("floorloc.v1.LocalizationService" | "floorloc.v1.FloorplanService" | "grpc.health.v1.Health", _) => "unary",
        _ => return CallLabels { service: "unknown".into(), method: "unknown".into(), kind: "unknown" },
    };
    CallLabels { service: service.into(), method: method.into(), kind }
}

fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "Canceled",
        Code::Unknown => "Unknown",
        Code::InvalidArgument => "InvalidArgument",
        Code::DeadlineExceeded => "DeadlineExceeded",
        Code::NotFound => "NotFound",
        Code::AlreadyExists => "AlreadyExists",
        Code::PermissionDenied => "PermissionDenied",
        Code::ResourceExhausted => "ResourceExhausted",
        Code::FailedPrecondition => "FailedPrecondition",
        Code::Aborted => "Aborted",
        Code::OutOfRange => "OutOfRange",
        Code::Unimplemented => "Unimplemented",
        Code::Internal => "Internal",
        Code::Unavailable => "Unavailable",
        Code::DataLoss => "DataLoss",
        Code::Unauthenticated => "Unauthenticated",
    }
}

/// Records the end of a call exactly once, when the body ends or is dropped.
struct Recorder {
    metrics: Arc<Metrics>,
    labels: CallLabels,
    started: Instant,
    done: bool,
}

impl Recorder {
    fn finish(&mut self, code: Code) {
        if std::mem::replace(&mut self.done, true) {
            return;
        }
        let l = &self.labels;
        self.metrics.grpc_handled.with_label_values(&[&l.service, &l.method, l.kind, code_name(code)]).inc();
        self.metrics
            .grpc_handling_seconds
            .with_label_values(&[&l.service, &l.method, l.kind])
            .observe(self.started.elapsed().as_secs_f64());
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // A body dropped before its trailers: the client went away.
        self.finish(Code::Cancelled);
    }
}

/// Parses the grpc-timeout header (gRPC over HTTP/2 spec).
fn grpc_timeout(headers: &http::HeaderMap) -> Option<Duration> {
    let v = headers.get("grpc-timeout")?.to_str().ok()?;
    if v.len() < 2 || v.len() > 9 {
        return None;
    }
    let (digits, unit) = v.split_at(v.len() - 1);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

type BoxFuture<T> = Pin<Box<dyn Future<Output = T> + Send>>;

impl<S, B, ResBody> tower::Service<http::Request<B>> for GrpcService<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    ResBody: HttpBody<Data = Bytes> + Send + 'static,
    ResBody::Error: Into<tonic::codegen::StdError>,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = BoxFuture<Result<Self::Response, Self::Error>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let labels = labels(request.uri().path());
        let metrics = self.layer.metrics.clone();
        metrics.grpc_started.with_label_values(&[&labels.service, &labels.method, labels.kind]).inc();
        // Created now, before tonic's own timer: see the module comment.
        let deadline = grpc_timeout(request.headers()).map(tokio::time::sleep);
        let future = self.inner.call(request);
        let hint = self.layer.limit_hint.clone();
        let mut recorder = Recorder { metrics, labels, started: Instant::now(), done: false };
        Box::pin(async move {
            let response = match deadline {
                None => future.await?,
                Some(sleep) => tokio::select! {
                    biased;
                    r = future => r?,
                    () = sleep => {
                        recorder.finish(Code::DeadlineExceeded);
                        return Ok(Status::deadline_exceeded(
                            "the deadline passed before the server could answer; allow more time or retry later",
                        )
                        .into_http());
                    }
                },
            };
            if let Some(status) = Status::from_header_map(response.headers()) {
                // A trailers-only answer: the call is over.
                if status.code() == Code::OutOfRange && status.message().contains("too large") {
                    recorder.finish(Code::ResourceExhausted);
                    return Ok(super::status::message_too_large(status.message(), &hint).into_http());
                }
                recorder.finish(status.code());
                return Ok(response.map(Body::new));
            }
            Ok(response.map(|body| Body::new(MeteredBody { inner: body, recorder })))
        })
    }
}

pin_project_lite::pin_project! {
    struct MeteredBody<B> {
        #[pin]
        inner: B,
        recorder: Recorder,
    }
}

impl<B> HttpBody for MeteredBody<B>
where
    B: HttpBody<Data = Bytes>,
{
    type Data = Bytes;
    type Error = B::Error;

    fn poll_frame(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = self.project();
        let polled = this.inner.poll_frame(cx);
        match &polled {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(trailers) = frame.trailers_ref() {
                    let code = Status::from_header_map(trailers).map_or(Code::Ok, |s| s.code());
                    this.recorder.finish(code);
                }
            }
            Poll::Ready(Some(Err(_))) => this.recorder.finish(Code::Internal),
            Poll::Ready(None) => this.recorder.finish(Code::Ok),
            Poll::Pending => {}
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_grpc_timeouts() {
        let mut h = http::HeaderMap::new();
        for (v, d) in
            [("5m", Duration::from_millis(5)), ("2S", Duration::from_secs(2)), ("100u", Duration::from_micros(100))]
        {
            h.insert("grpc-timeout", v.parse().unwrap());
            assert_eq!(grpc_timeout(&h), Some(d));
        }
        h.insert("grpc-timeout", "5x".parse().unwrap());
        assert_eq!(grpc_timeout(&h), None);
    }

    #[test]
    fn labels_are_bounded() {
        let l = labels("/floorloc.v1.LocalizationService/Localize");
        assert_eq!(
            (l.service.as_str(), l.method.as_str(), l.kind),
            ("floorloc.v1.LocalizationService", "Localize", "unary")
        );
        assert_eq!(labels("/evil.Service/x").service, "unknown");
    }
}
