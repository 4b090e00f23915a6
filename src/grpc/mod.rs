//! The gRPC transport: services, conversions, the status mapping and a
//! layer for standard metrics, deadlines and size limits.

mod convert;
mod floorplan;
pub mod layer;
mod localization;
mod status;

use std::sync::Arc;

use tonic::{Request, Status};

pub use floorplan::FloorplanApi;
pub use localization::LocalizationApi;

use crate::auth::Principal;
use crate::service::{App, ServiceError};

/// Counts the error by type and turns it into a status.
trait Failing<T> {
    fn failing(self, app: &App) -> Result<T, Status>;
}

impl<T> Failing<T> for Result<T, ServiceError> {
    fn failing(self, app: &App) -> Result<T, Status> {
        self.map_err(|e| {
            app.metrics.errors.with_label_values(&[e.error_type()]).inc();
            Status::from(e)
        })
    }
}

fn authorize<T>(app: &Arc<App>, request: &Request<T>, action: Option<&'static str>) -> Result<Principal, Status> {
    let header = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
    app.auth.check(header, action).map_err(ServiceError::from).failing(app)
}
