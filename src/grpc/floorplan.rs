//! floorloc.v1.FloorplanService.

use std::sync::Arc;
use std::time::Instant;

use tonic::{Request, Response, Status};
use tracing::Span;

use super::convert::timings;
use super::{authorize, Failing};
use crate::proto as pb;
use crate::proto::floorplan_service_server::FloorplanService;
use crate::service::{App, PutFloorplan, ServiceError, Timings};

pub struct FloorplanApi {
    pub app: Arc<App>,
}

const DEFAULT_PAGE: usize = 100;
const MAX_PAGE: usize = 1000;

fn make_page_token(building: &str, floor: &str) -> String {
    hex::encode(format!("{building}/{floor}"))
}

fn parse_page_token(token: &str) -> Result<Option<(String, String)>, ServiceError> {
    if token.is_empty() {
        return Ok(None);
    }
    let bad = || ServiceError::invalid("page_token", "is not a token this server gave out");
    let text = String::from_utf8(hex::decode(token).map_err(|_| bad())?).map_err(|_| bad())?;
    let (b, f) = text.split_once('/').ok_or_else(bad)?;
    Ok(Some((b.to_string(), f.to_string())))
}

fn required_ref(r: Option<pb::FloorplanRef>) -> Result<pb::FloorplanRef, ServiceError> {
    r.ok_or_else(|| ServiceError::invalid("floorplan", "is required (building_id and floor_id)"))
}

#[tonic::async_trait]
impl FloorplanService for FloorplanApi {
    #[tracing::instrument(skip_all, fields(building = tracing::field::Empty, floor = tracing::field::Empty))]
    async fn put_floorplan(
        &self,
        request: Request<pb::PutFloorplanRequest>,
    ) -> Result<Response<pb::PutFloorplanResponse>, Status> {
        let app = &self.app;
        let started = Instant::now();
        let principal = authorize(app, &request, Some("put floorplans"))?;
        let cmd = PutFloorplan::try_from(request.into_inner()).failing(app)?;
        Span::current().record("building", cmd.building.as_str()).record("floor", cmd.floor.as_str());
        let out = app.put_floorplan(&principal, cmd).await.failing(app)?;
        let t = Timings { stages: out.times, total: started.elapsed() };
        Ok(Response::new(pb::PutFloorplanResponse {
            floorplan: Some(out.info.into()),
            created: out.created,
            timings: Some(timings(&t)),
        }))
    }

    #[tracing::instrument(skip_all)]
    async fn get_floorplan(
        &self,
        request: Request<pb::GetFloorplanRequest>,
    ) -> Result<Response<pb::GetFloorplanResponse>, Status> {
        let app = &self.app;
        let principal = authorize(app, &request, None)?;
        let pb::GetFloorplanRequest { floorplan, include_image } = request.into_inner();
        let pb::FloorplanRef { building_id, floor_id } = required_ref(floorplan).failing(app)?;
        let (info, image) = app.get_floorplan(&principal, &building_id, &floor_id, include_image).await.failing(app)?;
        Ok(Response::new(pb::GetFloorplanResponse { floorplan: Some(info.into()), image }))
    }

    #[tracing::instrument(skip_all)]
    async fn list_floorplans(
        &self,
        request: Request<pb::ListFloorplansRequest>,
    ) -> Result<Response<pb::ListFloorplansResponse>, Status> {
        let app = &self.app;
        let principal = authorize(app, &request, None)?;
        let pb::ListFloorplansRequest { building_id, page_size, page_token } = request.into_inner();
        let after = parse_page_token(&page_token).failing(app)?;
        let limit = match page_size as usize {
            0 => DEFAULT_PAGE,
            n => n.min(MAX_PAGE),
        };
        let building = (!building_id.is_empty()).then_some(building_id.as_str());
        let after_ref = after.as_ref().map(|(b, f)| (b.as_str(), f.as_str()));
        let page = app.list_floorplans(&principal, building, after_ref, limit).failing(app)?;
        Ok(Response::new(pb::ListFloorplansResponse {
            next_page_token: page.next_after.map(|(b, f)| make_page_token(&b, &f)).unwrap_or_default(),
            floorplans: page.floorplans.into_iter().map(Into::into).collect(),
        }))
    }

    #[tracing::instrument(skip_all)]
    async fn delete_floorplan(
        &self,
        request: Request<pb::DeleteFloorplanRequest>,
    ) -> Result<Response<pb::DeleteFloorplanResponse>, Status> {
        let app = &self.app;
        let principal = authorize(app, &request, Some("delete floorplans"))?;
        let pb::DeleteFloorplanRequest { floorplan } = request.into_inner();
        let pb::FloorplanRef { building_id, floor_id } = required_ref(floorplan).failing(app)?;
        app.delete_floorplan(&principal, &building_id, &floor_id).await.failing(app)?;
        Ok(Response::new(pb::DeleteFloorplanResponse {}))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_tokens_round_trip_and_garbage_is_refused() {
        let t = make_page_token("hq", "B1");
        assert_eq!(parse_page_token(&t).unwrap(), Some(("hq".into(), "B1".into())));
        assert_eq!(parse_page_token("").unwrap(), None);
        assert!(parse_page_token("zz").is_err());
        assert!(parse_page_token(&hex::encode("noslash")).is_err());
    }
}
