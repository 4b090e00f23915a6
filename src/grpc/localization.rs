//! floorloc.v1.LocalizationService.

use std::pin::Pin;
use std::sync::Arc;

use futures_util::Stream;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Request, Response, Status, Streaming};
use tracing::{Instrument, Span};

use super::convert::frame_image;
use super::{authorize, Failing};
use crate::auth::Principal;
use crate::proto as pb;
use crate::proto::localization_service_server::LocalizationService;
use crate::proto::localize_stream_request::Message;
use crate::service::{App, LocalizeCommand, ServiceError, StreamConfig};

pub struct LocalizationApi {
    pub app: Arc<App>,
}

type ResponseStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl LocalizationService for LocalizationApi {
    #[tracing::instrument(skip_all, fields(building = tracing::field::Empty, floor = tracing::field::Empty))]
    async fn localize(&self, request: Request<pb::LocalizeRequest>) -> Result<Response<pb::LocalizeResponse>, Status> {
        let app = &self.app;
        let principal = authorize(app, &request, None)?;
        let cmd = LocalizeCommand::try_from(request.into_inner()).failing(app)?;
        Span::current().record("building", cmd.building.as_str()).record("floor", cmd.floor.as_str());
        let out = app.localize(&principal, cmd).await.failing(app)?;
        Ok(Response::new(out.into()))
    }

    type LocalizeStreamStream = ResponseStream;

    #[tracing::instrument(skip_all)]
    async fn localize_stream(
        &self,
        request: Request<Streaming<pb::LocalizeStreamRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let app = self.app.clone();
        let principal = authorize(&app, &request, None)?;
        let inbound = request.into_inner();
        // Room for one answer in flight while the next frame computes.
        let (tx, rx) = mpsc::channel(2);
        tokio::spawn(
            async move {
                if let Err(err) = run_stream(&app, principal, inbound, &tx).await {
                    let status = match err {
                        StreamEnd::Service(e) => {
                            app.metrics.errors.with_label_values(&[e.error_type()]).inc();
                            Status::from(e)
                        }
                        StreamEnd::Status(s) => s,
                    };
                    let _ = tx.send(Err(status)).await;
                }
            }
            .instrument(Span::current()),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }
}

enum StreamEnd {
    Service(ServiceError),
    Status(Status),
}

impl From<ServiceError> for StreamEnd {
    fn from(e: ServiceError) -> Self {
        StreamEnd::Service(e)
    }
}

/// tonic reports an oversized message as OUT_OF_RANGE; this API promises
/// RESOURCE_EXHAUSTED.
fn inbound(status: Status) -> StreamEnd {
    if status.code() == Code::OutOfRange && status.message().contains("too large") {
        return StreamEnd::Service(ServiceError::MessageTooLarge(format!(
            "{}: send frames within the server's --max-frame-mib",
            status.message()
        )));
    }
    StreamEnd::Status(status)
}

fn shutting_down() -> StreamEnd {
    StreamEnd::Status(Status::unavailable("the server is shutting down; reconnect (to another replica) and resend"))
}

async fn run_stream(
    app: &Arc<App>,
    principal: Principal,
    mut inbound_stream: Streaming<pb::LocalizeStreamRequest>,
    tx: &mpsc::Sender<Result<pb::LocalizeStreamResponse, Status>>,
) -> Result<(), StreamEnd> {
    let mut shutdown = app.shutdown_signal();
    let first = tokio::select! {
        biased;
        () = shutdown.wait() => return Err(shutting_down()),
        () = tx.closed() => return Ok(()),
        m = inbound_stream.message() => m.map_err(inbound)?,
    };
    let Some(first) = first else { return Ok(()) };
    let config =
        match first.message {
            Some(Message::Config(c)) => StreamConfig::try_from(c)?,
            Some(Message::Frame(_)) => return Err(ServiceError::FailedPrecondition(
                "the first message of LocalizeStream must be a config (floorplan, mode, sequence_length), not a frame"
                    .into(),
            )
            .into()),
            None => return Err(ServiceError::invalid("message", "is empty: set config or frame").into()),
        };
    let mut session = app.open_stream(&principal, config).await?;
    for frame_index in 0u64.. {
        let next = tokio::select! {
            biased;
            () = shutdown.wait() => return Err(shutting_down()),
            () = tx.closed() => return Ok(()),
            m = inbound_stream.message() => m.map_err(inbound)?,
        };
        let Some(next) = next else { return Ok(()) };
        let image = match next.message {
            Some(Message::Frame(frame)) => frame_image(frame)?,
            Some(Message::Config(_)) => {
                return Err(ServiceError::FailedPrecondition(
                    "the stream is already configured: open a new stream to change it".into(),
                )
                .into())
            }
            None => return Err(ServiceError::invalid("message", "is empty: set frame").into()),
        };
        // A client that goes away cancels the frame's work.
        let result = tokio::select! {
            r = session.frame(image) => r?,
            () = tx.closed() => return Ok(()),
        };
        let answer = pb::LocalizeStreamResponse { frame_index, result: Some(result.into()) };
        if tx.send(Ok(answer)).await.is_err() {
            return Ok(());
        }
    }
    Ok(())
}
