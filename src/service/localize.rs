//! Localizing frames: one at a time (unary) or as a stream whose session
//! keeps the floorplan's tokens and, in SEQUENCE mode, a ring of what the
//! engine keeps of the last frames (their summaries, or their image tokens).

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{App, ServiceError, SessionSlot};
use crate::auth::Principal;
use crate::engine::decode::FrameImage;
use crate::engine::postprocess::{Estimate, Options};
use crate::engine::Tokens;
use crate::floorplans::Record;
use crate::infer::{FrameInput, FrameJob, InferError, PostInput, StageTimes};
use crate::session::TokenRing;
use crate::world::WorldPose;

pub const MAX_TOP_K: usize = 32;
pub const MAX_HEATMAP_SIZE: usize = 512;

pub struct LocalizeCommand {
    pub building: String,
    pub floor: String,
    pub image: FrameImage,
    pub options: Options,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamMode {
    Single,
    Sequence,
}

pub struct StreamConfig {
    pub building: String,
    pub floor: String,
    pub mode: StreamMode,
    pub sequence_length: usize,
    pub options: Options,
}

/// Server-side time per stage, for the client and the load generator.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Per stage, decode included.
    pub stages: StageTimes,
    pub total: Duration,
}

pub struct Localization {
    pub estimate: Estimate,
    pub pixels_per_meter: f64,
    pub world: Option<WorldPose>,
    pub frames_used: usize,
    pub etag: String,
    pub model: String,
    pub timings: Timings,
}

pub fn check_options(options: &Options) -> Result<(), ServiceError> {
    if options.top_k > MAX_TOP_K {
        return Err(ServiceError::invalid(
            "options.top_k",
            format!("{} is over the limit of {MAX_TOP_K}", options.top_k),
        ));
    }
    if options.heatmap_size > MAX_HEATMAP_SIZE {
        return Err(ServiceError::invalid(
            "options.heatmap_size",
            format!("{} is over the limit of {MAX_HEATMAP_SIZE}", options.heatmap_size),
        ));
    }
    Ok(())
}

/// A stream's state between frames.
pub struct Session {
    app: Arc<App>,
    _slot: SessionSlot,
    record: Record,
    floorplan: Arc<Tokens>,
    mode: StreamMode,
    ring: TokenRing,
    options: Options,
}

impl App {
    pub async fn localize(
        self: &Arc<Self>,
        principal: &Principal,
        cmd: LocalizeCommand,
    ) -> Result<Localization, ServiceError> {
        let started = Instant::now();
        check_options(&cmd.options)?;
        let key = self.key(principal, &cmd.building, &cmd.floor)?;
        let record = self.record(&key)?;
        let permit = self.pool.admit()?;
        let (floorplan, floorplan_encode) = self.floorplan_tokens(&permit, &key, &record).await?;
        let (mut out, _) =
            self.run_frame(&permit, &record, floorplan, cmd.image, Vec::new(), false, cmd.options).await?;
        out.timings.stages.floorplan_encode = floorplan_encode;
        out.timings.total = started.elapsed();
        Ok(out)
    }

    #[allow(clippy::too_many_arguments)]
    async fn run_frame(
        self: &Arc<Self>,
        permit: &crate::infer::Permit,
        record: &Record,
        floorplan: Arc<Tokens>,
        image: FrameImage,
        history: Vec<Arc<Tokens>>,
        aggregate: bool,
        options: Options,
    ) -> Result<(Localization, Arc<Tokens>), ServiceError> {
        let frames_used = history.len() + 1;
        let plan = crate::engine::preprocess::Geometry::new(record.width, record.height, self.spec.floorplan_size);
        let frame = FrameInput::Sent {
            image,
            limits: self.limits.frame,
            size: self.spec.image_size,
            normalize: self.spec.normalize.clone(),
        };
        let job = FrameJob {
            frame,
            history,
            aggregate,
            floorplan,
            post: PostInput { plan, pixels_per_meter: record.pixels_per_meter, params: self.post, options },
        };
        let out = self.pool.localize(permit, job).await.map_err(|e| match e {
            InferError::Decode(source) => ServiceError::Decode { what: "frame image", source },
            other => other.into(),
        })?;
        let e = &out.estimate;
        self.metrics.peak_probability.observe(e.peak_probability);
        self.metrics.radius_68_meters.observe(e.radius_68_m);
        self.metrics.yaw_std_degrees.observe(e.yaw_std_deg);
        if e.ambiguous {
            self.metrics.ambiguous.inc();
        }
        let world = record
            .world_transform
            .map(|w| w.apply(e.x_px / record.pixels_per_meter, e.y_px / record.pixels_per_meter, e.yaw_deg));
        let localization = Localization {
            estimate: out.estimate,
            pixels_per_meter: record.pixels_per_meter,
            world,
            frames_used,
            etag: record.etag.clone(),
            model: self.spec.id.clone(),
            timings: Timings { stages: out.times, total: Duration::ZERO },
        };
        Ok((localization, out.tokens))
    }

    /// Checks a stream's config and opens its session.
    pub async fn open_stream(
        self: &Arc<Self>,
        principal: &Principal,
        config: StreamConfig,
    ) -> Result<Session, ServiceError> {
        check_options(&config.options)?;
        let capacity = match config.mode {
            StreamMode::Single if config.sequence_length <= 1 => 1,
            StreamMode::Single => {
                return Err(ServiceError::invalid(
                    "sequence_length",
                    format!("{} makes no sense in MODE_SINGLE: use 0 or 1, or MODE_SEQUENCE", config.sequence_length),
                ))
            }
            StreamMode::Sequence if !self.spec.has_aggregator() => {
                return Err(ServiceError::FailedPrecondition(format!(
                    "the model {} has no sequence aggregator: use MODE_SINGLE",
                    self.spec.id
                )))
            }
            StreamMode::Sequence if (1..=self.spec.max_frames).contains(&config.sequence_length) => {
                config.sequence_length
            }
            StreamMode::Sequence => {
                return Err(ServiceError::invalid(
                    "sequence_length",
                    format!(
                        "{} is outside 1..={} (the model's longest sequence)",
                        config.sequence_length, self.spec.max_frames
                    ),
                ))
            }
        };
        let key = self.key(principal, &config.building, &config.floor)?;
        let record = self.record(&key)?;
        let slot = self.open_session()?;
        let permit = self.pool.admit()?;
        let (floorplan, _) = self.floorplan_tokens(&permit, &key, &record).await?;
        Ok(Session {
            app: self.clone(),
            _slot: slot,
            record,
            floorplan,
            mode: config.mode,
            ring: TokenRing::new(capacity),
            options: config.options,
        })
    }
}

impl Session {
    pub async fn frame(&mut self, image: FrameImage) -> Result<Localization, ServiceError> {
        let started = Instant::now();
        let permit = self.app.pool.admit()?;
        let aggregate = self.mode == StreamMode::Sequence;
        let history = self.ring.history();
        let (mut out, tokens) = self
            .app
            .run_frame(&permit, &self.record, self.floorplan.clone(), image, history, aggregate, self.options)
            .await?;
        self.ring.push(tokens);
        out.timings.total = started.elapsed();
        Ok(out)
    }
}
