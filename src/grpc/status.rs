//! The one mapping from what went wrong to a gRPC status. The match is
//! exhaustive on purpose: a new error kind does not compile until it has a
//! code.

use tonic::{Code, Status};

use crate::auth::AuthError;
use crate::infer::InferError;
use crate::service::ServiceError;

impl From<ServiceError> for Status {
    fn from(err: ServiceError) -> Self {
        let code = match &err {
            ServiceError::Decode { .. }
            | ServiceError::Infer(InferError::Decode(_))
            | ServiceError::InvalidId(_)
            | ServiceError::InvalidArgument { .. } => Code::InvalidArgument,
            ServiceError::NotFound { .. } => Code::NotFound,
            ServiceError::FailedPrecondition(_) => Code::FailedPrecondition,
            ServiceError::Infer(InferError::Overloaded { .. })
            | ServiceError::TooManySessions { .. }
            | ServiceError::MessageTooLarge(_) => Code::ResourceExhausted,
            ServiceError::Infer(InferError::ShuttingDown) => Code::Unavailable,
            ServiceError::Infer(InferError::Engine(_) | InferError::Worker(_))
            | ServiceError::Store(_)
            | ServiceError::Internal(_) => Code::Internal,
            ServiceError::Auth(AuthError::Missing | AuthError::Invalid) => Code::Unauthenticated,
            ServiceError::Auth(AuthError::Forbidden(_)) => Code::PermissionDenied,
        };
        if code == Code::Internal {
            // The details are for the operator's log, not the client.
            tracing::error!(error = %err, error_type = err.error_type(), "request failed");
            return Status::new(code, format!("internal error ({}); the server log has the details", err.error_type()));
        }
        let message = match &err {
            ServiceError::Infer(InferError::ShuttingDown) => {
                "the server is shutting down; retry on another replica".to_string()
            }
            other => other.to_string(),
        };
        Status::new(code, message)
    }
}

/// Statuses that tonic produces itself, rewritten to the codes clients of
/// this API are promised (see `layer`).
pub fn message_too_large(tonic_message: &str, limit_hint: &str) -> Status {
    Status::resource_exhausted(format!("{tonic_message}; {limit_hint}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::decode::DecodeError;

    #[test]
    fn codes_follow_the_design() {
        let cases: Vec<(ServiceError, Code)> = vec![
            (ServiceError::Decode { what: "frame image", source: DecodeError::Empty }, Code::InvalidArgument),
            (ServiceError::invalid("pixels_per_meter", "NaN"), Code::InvalidArgument),
            (ServiceError::NotFound { building: "b".into(), floor: "f".into() }, Code::NotFound),
            (ServiceError::FailedPrecondition("config first".into()), Code::FailedPrecondition),
            (ServiceError::Infer(InferError::Overloaded { in_flight: 3 }), Code::ResourceExhausted),
            (ServiceError::TooManySessions { limit: 1 }, Code::ResourceExhausted),
            (ServiceError::Infer(InferError::ShuttingDown), Code::Unavailable),
            (ServiceError::Auth(AuthError::Missing), Code::Unauthenticated),
            (ServiceError::Auth(AuthError::Forbidden("put floorplans")), Code::PermissionDenied),
            (ServiceError::Internal("disk on fire".into()), Code::Internal),
        ];
        for (err, code) in cases {
            let status = Status::from(err);
            assert_eq!(status.code(), code, "{}", status.message());
        }
        let s = Status::from(ServiceError::Internal("disk on fire".into()));
        assert!(!s.message().contains("fire"));
        let s = Status::from(ServiceError::Decode { what: "frame image", source: DecodeError::Empty });
        assert_eq!(s.message(), "frame image: the image is empty");
    }
}
