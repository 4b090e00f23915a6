//! Client subcommands of the `floorloc` binary: register floorplans,
//! localize an image or a folder of frames, print JSON, draw an overlay.

mod json;
mod overlay;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use tokio_stream::StreamExt;
use tonic::metadata::MetadataValue;
use tonic::transport::{Channel, Endpoint};

use crate::proto as pb;
use crate::proto::floorplan_service_client::FloorplanServiceClient;
use crate::proto::localization_service_client::LocalizationServiceClient;

const CLIENT_MESSAGE_LIMIT: usize = 1 << 30;

#[derive(Debug, Clone, Args)]
pub struct Connection {
    /// Server address.
    #[arg(long, env = "FLOORLOC_TARGET", default_value = "http://127.0.0.1:50051", global = true)]
    pub target: String,
    /// Bearer token, when the server checks them.
    #[arg(long, env = "FLOORLOC_TOKEN", global = true, hide_env_values = true)]
    pub token: Option<String>,
}

#[derive(Debug, Clone, Args)]
pub struct FloorplanName {
    /// Building id.
    #[arg(long, short = 'b', default_value = "demo")]
    pub building: String,
    /// Floor id.
    #[arg(long, short = 'f', default_value = "1")]
    pub floor: String,
}

#[derive(Debug, Subcommand)]
pub enum ClientCommand {
    /// Register (or replace) a floorplan image.
    PutFloorplan {
        #[command(flatten)]
        name: FloorplanName,
        /// PNG or JPEG of the plan.
        image: PathBuf,
        /// Scale of the plan image.
        #[arg(long)]
        pixels_per_meter: f64,
        /// World coordinates (meters) of the image's top-left corner: X,Y.
        #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
        world_origin: Option<(f64, f64)>,
        /// Counter-clockwise rotation of the plan in the world, degrees.
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        world_rotation_deg: f64,
    },
    /// Show a floorplan's metadata (and save its image with --output).
    GetFloorplan {
        #[command(flatten)]
        name: FloorplanName,
        #[arg(long)]
        output: Option<PathBuf>,
    },
    /// List registered floorplans.
    ListFloorplans {
        /// Only this building.
        #[arg(long)]
        building: Option<String>,
    },
    /// Delete a floorplan.
    DeleteFloorplan {
        #[command(flatten)]
        name: FloorplanName,
    },
    /// Localize one image, or every PNG/JPEG of a folder in name order.
    Localize {
        #[command(flatten)]
        name: FloorplanName,
        /// An image file or a folder of frames.
        input: PathBuf,
        /// Localize the frames as a sequence using the last N frames (1..7).
        #[arg(long)]
        sequence: Option<u32>,
        /// Also list this many candidate positions.
        #[arg(long, default_value_t = 0)]
        top_k: u32,
        /// Write a picture: plan, heatmap, pose arrows, 68 % circle.
        #[arg(long)]
        overlay: Option<PathBuf>,
    },
}

fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s.split_once(',').ok_or("expected X,Y")?;
    Ok((a.trim().parse().map_err(|e| format!("{e}"))?, b.trim().parse().map_err(|e| format!("{e}"))?))
}

struct Clients {
    floorplans: FloorplanServiceClient<tonic::service::interceptor::InterceptedService<Channel, Auth>>,
    localization: LocalizationServiceClient<tonic::service::interceptor::InterceptedService<Channel, Auth>>,
}

#[derive(Clone)]
struct Auth(Option<MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

async fn connect(c: &Connection) -> Result<Clients> {
    let channel = Endpoint::from_shared(c.target.clone())
        .with_context(|| format!("--target {}", c.target))?
        .connect()
        .await
        .with_context(|| format!("cannot connect to {}", c.target))?;
    let auth = Auth(match &c.token {
        Some(t) => Some(format!("Bearer {t}").parse().context("--token has characters a header cannot hold")?),
        None => None,
    });
    Ok(Clients {
        floorplans: FloorplanServiceClient::with_interceptor(channel.clone(), auth.clone())
            .max_decoding_message_size(CLIENT_MESSAGE_LIMIT)
            .max_encoding_message_size(CLIENT_MESSAGE_LIMIT),
        localization: LocalizationServiceClient::with_interceptor(channel, auth)
            .max_decoding_message_size(CLIENT_MESSAGE_LIMIT)
            .max_encoding_message_size(CLIENT_MESSAGE_LIMIT),
    })
}

fn floorplan_ref(n: &FloorplanName) -> Option<pb::FloorplanRef> {
    Some(pb::FloorplanRef { building_id: n.building.clone(), floor_id: n.floor.clone() })
}

fn print(value: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(value).unwrap_or_default());
}

/// Frames of an input: the file itself, or a folder's images by name.
pub fn frames_of(input: &Path) -> Result<Vec<PathBuf>> {
    if input.is_file() {
        return Ok(vec![input.to_owned()]);
    }
    let mut frames: Vec<PathBuf> = std::fs::read_dir(input)
        .with_context(|| format!("{}", input.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            matches!(ext.as_str(), "png" | "jpg" | "jpeg")
        })
        .collect();
    frames.sort();
    if frames.is_empty() {
        bail!("{} has no .png, .jpg or .jpeg files", input.display());
    }
    Ok(frames)
}

pub async fn run(conn: &Connection, command: ClientCommand) -> Result<()> {
    let mut c = connect(conn).await?;
    match command {
        ClientCommand::PutFloorplan { name, image, pixels_per_meter, world_origin, world_rotation_deg } => {
            let bytes = std::fs::read(&image).with_context(|| format!("{}", image.display()))?;
            let world_transform = world_origin.map(|(x, y)| pb::WorldTransform {
                origin_x_m: x,
                origin_y_m: y,
                rotation_deg: world_rotation_deg,
            });
            let r = c
                .floorplans
                .put_floorplan(pb::PutFloorplanRequest {
                    floorplan: floorplan_ref(&name),
                    image: bytes,
                    pixels_per_meter,
                    world_transform,
                })
                .await?
                .into_inner();
            let mut v = r.floorplan.as_ref().map(json::floorplan).unwrap_or_default();
            v["created"] = r.created.into();
            v["timings"] = r.timings.as_ref().map(json::timings).unwrap_or_default();
            print(&v);
        }
        ClientCommand::GetFloorplan { name, output } => {
            let r = c
                .floorplans
                .get_floorplan(pb::GetFloorplanRequest {
                    floorplan: floorplan_ref(&name),
                    include_image: output.is_some(),
                })
                .await?
                .into_inner();
            if let Some(path) = output {
                std::fs::write(&path, &r.image).with_context(|| format!("{}", path.display()))?;
            }
            print(&r.floorplan.as_ref().map(json::floorplan).unwrap_or_default());
        }
        ClientCommand::ListFloorplans { building } => {
            let mut all = Vec::new();
            let mut page_token = String::new();
            loop {
                let r = c
                    .floorplans
                    .list_floorplans(pb::ListFloorplansRequest {
                        building_id: building.clone().unwrap_or_default(),
                        page_size: 0,
                        page_token,
                    })
                    .await?
                    .into_inner();
                all.extend(r.floorplans.iter().map(json::floorplan));
                if r.next_page_token.is_empty() {
                    break;
                }
                page_token = r.next_page_token;
            }
            print(&serde_json::Value::Array(all));
        }
        ClientCommand::DeleteFloorplan { name } => {
            c.floorplans.delete_floorplan(pb::DeleteFloorplanRequest { floorplan: floorplan_ref(&name) }).await?;
            print(&serde_json::json!({"deleted": {"building_id": name.building, "floor_id": name.floor}}));
        }
        ClientCommand::Localize { name, input, sequence, top_k, overlay } => {
            localize(&mut c, &name, &input, sequence, top_k, overlay.as_deref()).await?;
        }
    }
    Ok(())
}

async fn localize(
    c: &mut Clients,
    name: &FloorplanName,
    input: &Path,
    sequence: Option<u32>,
    top_k: u32,
    overlay: Option<&Path>,
) -> Result<()> {
    let frames = frames_of(input)?;
    let options = Some(pb::LocalizeOptions { top_k, heatmap_size: if overlay.is_some() { 256 } else { 0 } });
    let (mode, sequence_length) = match sequence {
        Some(n) => (pb::Mode::Sequence, n),
        None => (pb::Mode::Single, 0),
    };
    let config = pb::StreamConfig { floorplan: floorplan_ref(name), mode: mode as i32, sequence_length, options };
    let mut messages =
        vec![pb::LocalizeStreamRequest { message: Some(pb::localize_stream_request::Message::Config(config)) }];
    for f in &frames {
        let image = std::fs::read(f).with_context(|| format!("{}", f.display()))?;
        messages.push(pb::LocalizeStreamRequest {
            message: Some(pb::localize_stream_request::Message::Frame(pb::Frame { image, raw: None })),
        });
    }
    let mut answers = c.localization.localize_stream(tokio_stream::iter(messages)).await?.into_inner();
    let mut results = Vec::new();
    while let Some(answer) = answers.next().await {
        let answer = answer?;
        let index = answer.frame_index as usize;
        let result = answer.result.unwrap_or_default();
        let mut v = json::localization(&result);
        v["file"] = frames.get(index).map(|p| p.display().to_string()).unwrap_or_default().into();
        v["frame_index"] = index.into();
        results.push((v, result));
    }
    if let Some(path) = overlay {
        let plan = c
            .floorplans
            .get_floorplan(pb::GetFloorplanRequest { floorplan: floorplan_ref(name), include_image: true })
            .await?
            .into_inner();
        let meta = plan.floorplan.unwrap_or_default();
        let answers: Vec<&pb::LocalizeResponse> = results.iter().map(|(_, r)| r).collect();
        overlay::draw(&plan.image, meta.pixels_per_meter, &answers, path)?;
    }
    let values: Vec<serde_json::Value> = results.into_iter().map(|(v, _)| v).collect();
    match <[_; 1]>::try_from(values) {
        Ok([one]) => print(&one),
        Err(many) => print(&serde_json::Value::Array(many)),
    }
    Ok(())
}
