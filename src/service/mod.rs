//! What floorloc does, independent of the transport: register floorplans,
//! keep their tokens warm, localize frames and streams. The gRPC layer
//! converts messages into the commands here and the answers back.

mod floorplans;
mod localize;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

pub use floorplans::{FloorplanInfo, ListPage, PutFloorplan};
pub use localize::{Localization, LocalizeCommand, Session, StreamConfig, StreamMode, Timings};

use crate::auth::{Auth, AuthError};
use crate::config::Config;
use crate::engine::decode::{DecodeError, ImageLimits};
use crate::engine::postprocess::PostParams;
use crate::engine::{ModelSpec, SharedEngine};
use crate::floorplans::{InvalidId, LocalDir, Registry, StoreError, TokenCache};
use crate::infer::{InferError, Pool, PoolConfig};
use crate::metrics::Metrics;
use crate::shutdown::{Shutdown, ShutdownSignal};

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("{what}: {source}")]
    Decode { what: &'static str, source: DecodeError },
    #[error(transparent)]
    InvalidId(#[from] InvalidId),
    #[error("{field}: {reason}")]
    InvalidArgument { field: &'static str, reason: String },
    #[error(
        "no floorplan building_id={building:?} floor_id={floor:?} is registered: register it with PutFloorplan first"
    )]
    NotFound { building: String, floor: String },
    #[error("{0}")]
    FailedPrecondition(String),
    #[error(transparent)]
    Infer(#[from] InferError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Auth(#[from] AuthError),
    #[error("too many open streams (the limit is {limit}); close one or retry later")]
    TooManySessions { limit: usize },
    #[error("{0}")]
    MessageTooLarge(String),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    pub fn invalid(field: &'static str, reason: impl Into<String>) -> Self {
        ServiceError::InvalidArgument { field, reason: reason.into() }
    }

    /// A stable name per kind of error, for metric labels.
    pub fn error_type(&self) -> &'static str {
        match self {
            ServiceError::Decode { .. } => "bad_image",
            ServiceError::InvalidId(_) => "bad_id",
            ServiceError::InvalidArgument { .. } => "invalid_argument",
            ServiceError::NotFound { .. } => "not_found",
            ServiceError::FailedPrecondition(_) => "failed_precondition",
            ServiceError::Infer(InferError::Overloaded { .. }) => "overloaded",
            ServiceError::Infer(InferError::ShuttingDown) => "shutting_down",
            ServiceError::Infer(InferError::Engine(_)) => "engine",
            ServiceError::Infer(InferError::Worker(_)) => "worker",
            ServiceError::Infer(InferError::Decode(_)) => "bad_image",
            ServiceError::Store(_) => "store",
            ServiceError::Auth(AuthError::Missing | AuthError::Invalid) => "unauthenticated",
            ServiceError::Auth(AuthError::Forbidden(_)) => "permission_denied",
            ServiceError::TooManySessions { .. } => "too_many_sessions",
            ServiceError::MessageTooLarge(_) => "message_too_large",
            ServiceError::Internal(_) => "internal",
        }
    }
}

pub struct Limits {
    pub floorplan: ImageLimits,
    pub frame: ImageLimits,
}

/// Everything a request needs, shared by all handlers.
pub struct App {
    pub spec: ModelSpec,
    pub pool: Pool,
    pub registry: Registry,
    pub cache: TokenCache,
    pub metrics: Arc<Metrics>,
    pub auth: Auth,
    pub limits: Limits,
    pub post: PostParams,
    pub max_sessions: usize,
    preload: bool,
    sessions: AtomicUsize,
    shutdown: Shutdown,
    pub shutdown_grace: Duration,
    pub index_refresh: Option<Duration>,
}

impl App {
    /// Opens the store and starts the inference pool on a loaded engine.
    pub fn new(config: &Config, engine: SharedEngine, metrics: Arc<Metrics>) -> Result<Arc<Self>, ServiceError> {
        let store = LocalDir::open(&config.data_dir).map_err(|e| {
            ServiceError::Internal(format!("cannot open --data-dir {}: {e}", config.data_dir.display()))
        })?;
        let registry = Registry::open(Arc::new(store))?;
        let auth = match &config.auth_tokens_file {
            None => Auth::Open,
            Some(path) => Auth::load(path).map_err(ServiceError::Internal)?,
        };
        let spec = engine.spec().clone();
        metrics.model_info.with_label_values(&[&spec.id]).set(1);
        metrics.floorplans.set(registry.len() as i64);
        let pool = Pool::start(
            engine,
            PoolConfig {
                workers: config.workers(),
                queue_capacity: config.queue_capacity,
                max_batch: config.max_batch,
                worker_priority: config.worker_priority(),
                shed_hold: std::time::Duration::from_millis(config.shed_ms),
                layout: config.cpu_layout().map_err(|e| ServiceError::Internal(e.to_string()))?,
            },
            metrics.clone(),
        );
        let (shutdown, _) = Shutdown::new();
        Ok(Arc::new(App {
            spec,
            pool,
            registry,
            cache: TokenCache::new(config.cache_bytes()),
            metrics,
            auth,
            limits: Limits { floorplan: config.floorplan_limits(), frame: config.frame_limits() },
            post: config.post_params(),
            max_sessions: config.max_sessions,
            preload: config.preload_tokens,
            sessions: AtomicUsize::new(0),
            shutdown,
            shutdown_grace: config.shutdown_grace(),
            index_refresh: (config.index_refresh_secs > 0).then(|| Duration::from_secs(config.index_refresh_secs)),
        }))
    }

    pub fn shutdown_signal(&self) -> ShutdownSignal {
        self.shutdown.signal()
    }

    /// Starts the drain: streams end, new work is refused.
    pub fn begin_shutdown(&self) {
        self.shutdown.trigger();
    }

    /// Loads persisted tokens (if configured) and runs every stage once on
    /// blank inputs, so the first real request does not pay for tract's
    /// first-run allocations.
    pub async fn warm_up(self: &Arc<Self>) {
        if self.preload {
            let loaded = self.preload_tokens().await;
            tracing::info!(floorplans = loaded, "persisted floorplan tokens loaded");
        }
        if let Err(e) = self.run_blank().await {
            tracing::warn!(error = %e, "warm-up run failed");
        }
    }

    async fn run_blank(self: &Arc<Self>) -> Result<(), ServiceError> {
        use crate::engine::preprocess::Geometry;
        use crate::engine::Preprocessed;
        let blank = |size: usize| Preprocessed {
            size,
            data: vec![0.0; 3 * size * size],
            geometry: Geometry::new(size as u32, size as u32, size),
        };
        let permit = self.pool.admit()?;
        let (tokens, _) = self.pool.encode_floorplan(&permit, blank(self.spec.floorplan_size)).await?;
        let job = crate::infer::FrameJob {
            frame: crate::infer::FrameInput::Ready(blank(self.spec.image_size)),
            history: Vec::new(),
            aggregate: self.spec.has_aggregator(),
            floorplan: Arc::new(tokens),
            post: crate::infer::PostInput {
                plan: Geometry::new(
                    self.spec.floorplan_size as u32,
                    self.spec.floorplan_size as u32,
                    self.spec.floorplan_size,
                ),
                pixels_per_meter: 1.0,
                params: self.post,
                options: Default::default(),
            },
        };
        self.pool.localize(&permit, job).await?;
        Ok(())
    }

    /// Re-reads the floorplan index every `index_refresh`, until shutdown.
    pub async fn refresh_index_forever(self: Arc<Self>) {
        let Some(every) = self.index_refresh else { return };
        let mut shutdown = self.shutdown_signal();
        let mut tick = tokio::time::interval(every);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await;
        loop {
            tokio::select! {
                () = shutdown.wait() => return,
                _ = tick.tick() => {}
            }
            let app = self.clone();
            match blocking(move || app.registry.refresh()).await {
                Ok(Ok(n)) => self.metrics.floorplans.set(n as i64),
                Ok(Err(e)) => tracing::warn!(error = %e, "floorplan index refresh failed"),
                Err(e) => tracing::warn!(error = %e, "floorplan index refresh failed"),
            }
        }
    }

    fn refresh_cache_gauges(&self) {
        let stats = self.cache.stats();
        self.metrics.cache_bytes.set(stats.bytes as i64);
        self.metrics.cache_entries.set(stats.entries as i64);
    }
}

/// Counts an open stream; released on drop.
pub struct SessionSlot {
    app: Arc<App>,
}

impl App {
    pub fn open_session(self: &Arc<Self>) -> Result<SessionSlot, ServiceError> {
        let prev = self.sessions.fetch_add(1, Ordering::AcqRel);
        if prev >= self.max_sessions {
            self.sessions.fetch_sub(1, Ordering::AcqRel);
            return Err(ServiceError::TooManySessions { limit: self.max_sessions });
        }
        self.metrics.sessions_active.inc();
        Ok(SessionSlot { app: self.clone() })
    }
}

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.app.sessions.fetch_sub(1, Ordering::AcqRel);
        self.app.metrics.sessions_active.dec();
    }
}

/// Runs blocking work (decoding, file I/O) off the async threads.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Result<T, ServiceError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| ServiceError::Internal(format!("a blocking task failed: {e}")))
}
