//! Start-up, serving and graceful shutdown.

use std::future::Future;
use std::path::Path;
use std::sync::Arc;

use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;
use tonic::transport::Server;
use tonic_health::ServingStatus;

use crate::config::Config;
use crate::engine::tract::TractEngine;
use crate::grpc::layer::GrpcLayer;
use crate::grpc::{FloorplanApi, LocalizationApi};
use crate::metrics::Metrics;
use crate::proto::floorplan_service_server::FloorplanServiceServer;
use crate::proto::localization_service_server::LocalizationServiceServer;
use crate::service::{App, PutFloorplan};

/// Room for the other fields of a request beside its image.
const ENVELOPE: usize = 64 * 1024;
/// HTTP/2 flow-control windows the server grants: room for several frames
/// of a stream in flight, and for several streams of a connection.
const STREAM_WINDOW: u32 = 1 << 20;
const CONNECTION_WINDOW: u32 = 4 << 20;

pub struct Listeners {
    pub grpc: TcpListener,
    /// Prometheus /metrics; `None` serves no metrics port.
    pub metrics: Option<TcpListener>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    #[error("cannot bind {addr}: {source}")]
    Bind { addr: std::net::SocketAddr, source: std::io::Error },
    #[error(transparent)]
    Engine(#[from] crate::engine::EngineError),
    #[error(transparent)]
    Service(#[from] crate::service::ServiceError),
    #[error("demo floorplan: {0}")]
    Demo(String),
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

/// Serves until `shutdown` resolves, then drains within the grace period.
/// Health answers NOT_SERVING until the model has run once and persisted
/// tokens are loaded.
pub async fn serve(
    listeners: Listeners,
    app: Arc<App>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let (reporter, health) = tonic_health::server::health_reporter();
    let names = ["", "floorloc.v1.FloorplanService", "floorloc.v1.LocalizationService"];
    for name in names {
        reporter.set_service_status(name, ServingStatus::NotServing).await;
    }
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflection_builder().build_v1()?;
    // grpcurl and many other tools still speak only the v1alpha protocol
    let reflection_alpha = reflection_builder().build_v1alpha()?;
    let floorplan_limit = app.limits.floorplan.max_bytes + ENVELOPE;
    let frame_limit = app.limits.frame.max_bytes + ENVELOPE;
    let floorplans = FloorplanServiceServer::new(FloorplanApi { app: app.clone() })
        .max_decoding_message_size(floorplan_limit)
        .max_encoding_message_size(floorplan_limit);
    let localization =
        LocalizationServiceServer::new(LocalizationApi { app: app.clone() }).max_decoding_message_size(frame_limit);
    let hint = format!(
        "frames may be up to {} bytes and floorplans up to {} bytes (--max-frame-mib, --max-floorplan-mib)",
        app.limits.frame.max_bytes, app.limits.floorplan.max_bytes
    );
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let grpc = Server::builder()
        // HTTP/2's default windows (64 KiB) let a client send fewer than two
        // raw 128x96 frames before it waits for the server's window update
        .initial_stream_window_size(Some(STREAM_WINDOW))
        .initial_connection_window_size(Some(CONNECTION_WINDOW))
        .layer(GrpcLayer::new(app.metrics.clone(), hint))
        .add_service(health)
        .add_service(reflection)
        .add_service(reflection_alpha)
        .add_service(floorplans)
        .add_service(localization)
        // TCP_NODELAY: a reply is written as headers, message and trailers;
        // with Nagle on, the last small write waits for the client's delayed
        // ACK, which put a 40 ms step into the latency tail.
        .serve_with_incoming_shutdown(TcpIncoming::from(listeners.grpc).with_nodelay(Some(true)), async {
            let _ = stop_rx.await;
        });
    let mut grpc = tokio::spawn(grpc);

    tokio::spawn(app.clone().refresh_index_forever());
    let metrics_task = listeners.metrics.map(|l| tokio::spawn(serve_metrics(l, app.clone())));

    let ready = {
        let (app, reporter) = (app.clone(), reporter.clone());
        tokio::spawn(async move {
            app.warm_up().await;
            for name in names {
                reporter.set_service_status(name, ServingStatus::Serving).await;
            }
            tracing::info!(model = %app.spec.id, "ready");
        })
    };

    tokio::pin!(shutdown);
    let early = tokio::select! {
        r = &mut grpc => Some(r),
        () = &mut shutdown => None,
    };
    ready.abort();
    if let Some(result) = early {
        app.begin_shutdown();
        shutdown_pool(&app).await;
        return result.map_err(|e| ServeError::Io(std::io::Error::other(e)))?.map_err(Into::into);
    }
    tracing::info!(grace_secs = app.shutdown_grace.as_secs_f64(), "shutting down");
    for name in names {
        reporter.set_service_status(name, ServingStatus::NotServing).await;
    }
    app.begin_shutdown();
    let _ = stop_tx.send(());
    let result = match tokio::time::timeout(app.shutdown_grace, &mut grpc).await {
        Ok(joined) => joined.map_err(|e| ServeError::Io(std::io::Error::other(e)))?.map_err(Into::into),
        Err(_) => {
            tracing::warn!("grace period over: closing the remaining connections");
            grpc.abort();
            Ok(())
        }
    };
    if let Some(task) = metrics_task {
        task.abort();
    }
    shutdown_pool(&app).await;
    result
}

async fn shutdown_pool(app: &Arc<App>) {
    let app = app.clone();
    let _ = tokio::task::spawn_blocking(move || app.pool.shutdown()).await;
}

async fn serve_metrics(listener: TcpListener, app: Arc<App>) {
    use axum::routing::get;
    let router =
        axum::Router::new().route(
            "/metrics",
            get(move || {
                let app = app.clone();
                async move {
                    ([(http::header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], app.metrics.render())
                }
            }),
        );
    if let Err(e) = axum::serve(listener, router).await {
        tracing::error!(error = %e, "metrics server stopped");
    }
}

/// The whole server from a configuration: what `floorloc serve` runs.
pub async fn run(config: Config) -> Result<(), ServeError> {
    config.validate()?;
    let bind = |addr| async move { TcpListener::bind(addr).await.map_err(|source| ServeError::Bind { addr, source }) };
    let grpc = bind(config.listen).await?;
    let metrics_listener = bind(config.metrics_listen).await?;
    let model = config.model.clone();
    let started = std::time::Instant::now();
    let (threads, priority, fold) = (config.intra_op_threads, config.worker_priority(), config.fold_floorplans);
    let layout = config.cpu_layout()?;
    let cpus = layout.as_ref().map(|l| l.inference.clone());
    if let Some(cpus) = cpus.as_ref().filter(|c| c.len() < threads) {
        tracing::warn!(
            intra_op_threads = threads,
            inference_cpus = %cpus,
            "more intra-op threads than inference CPUs: they take turns on the same CPUs and gain nothing"
        );
    }
    // Loaded on a thread of its own, lowered (and kept to the model's CPUs)
    // like the inference threads: the intra-op pool's threads start here and
    // inherit both (the blocking pool's threads go on serving floorplan
    // decoding and storage at full priority, on the other CPUs).
    let (loaded_tx, loaded) = tokio::sync::oneshot::channel();
    std::thread::Builder::new().name("floorloc-load".into()).spawn(move || {
        if let Some(cpus) = &cpus {
            crate::affinity::pin_or_warn(cpus, "intra-op pool");
        }
        crate::infer::lower_priority(priority);
        let _ = loaded_tx
            .send(TractEngine::load(&model).map(|e| e.with_intra_op_threads(threads).with_folded_floorplans(fold)));
    })?;
    let engine =
        loaded.await.map_err(|_| ServeError::Io(std::io::Error::other("the model-loading thread panicked")))??;
    tracing::info!(model = %crate::engine::Engine::spec(&engine).id, load_secs = started.elapsed().as_secs_f64(), "model loaded");
    if fold && !engine.folds_floorplans() {
        tracing::info!(
            "the fusion file is too large for a folded plan per floorplan to pay; one fusion plan serves all"
        );
    }
    if threads > 1 {
        let sizes: Vec<String> = engine
            .pool_stages()
            .iter()
            .map(|s| format!("{}: {}", s.name, s.macs.map_or("unknown".into(), |m| format!("{m} MACs"))))
            .collect();
        let pooled = engine.pooled_stage_names();
        tracing::info!(intra_op_threads = threads, stages = ?pooled, sizes = ?sizes, "these stages use the intra-op pool when no other runs");
    }
    let engine: crate::engine::SharedEngine = Arc::new(engine);
    let engine: crate::engine::SharedEngine = if config.plan_turns > 1 {
        let turned =
            crate::engine::turns::PlanTurns::new(engine, config.plan_turns).map_err(crate::config::ConfigError)?;
        tracing::info!(plan_turns = config.plan_turns, model = %crate::engine::Engine::spec(&turned).id, "every frame against the turned floorplans");
        Arc::new(turned)
    } else {
        engine
    };
    let app = App::new(&config, engine, Arc::new(Metrics::new()))?;
    if config.demo {
        register_demo(&app, &config.demo_dir).await?;
    }
    tracing::info!(
        grpc = %grpc.local_addr()?,
        metrics = %metrics_listener.local_addr()?,
        workers = config.workers(),
        intra_op_threads = config.intra_op_threads,
        cpus = %layout.as_ref().map_or("unpinned".into(), |l| format!("model {}, network {}", l.inference, l.network)),
        floorplans = app.registry.len(),
        "floorloc listening"
    );
    serve(Listeners { grpc, metrics: Some(metrics_listener) }, app, crate::shutdown::os_signal()).await
}

#[derive(serde::Deserialize)]
struct DemoMeta {
    pixels_per_meter: f64,
}

/// Registers the sample floorplan as building "demo", floor "1" (default
/// tenant) unless a floorplan already has that name.
pub async fn register_demo(app: &Arc<App>, dir: &Path) -> Result<(), ServeError> {
    let principal =
        crate::auth::Principal { tenant: crate::floorplans::DEFAULT_TENANT.into(), role: crate::auth::Role::Admin };
    let key = app.key(&principal, "demo", "1")?;
    if app.registry.get(&key).is_some() {
        return Ok(());
    }
    let read = |name: &str| {
        std::fs::read(dir.join(name)).map_err(|e| ServeError::Demo(format!("{}: {e}", dir.join(name).display())))
    };
    let image = read("floorplan.png")?;
    let meta: DemoMeta = serde_json::from_slice(&read("floorplan.json")?)
        .map_err(|e| ServeError::Demo(format!("floorplan.json: {e}")))?;
    let cmd = PutFloorplan {
        building: "demo".into(),
        floor: "1".into(),
        image,
        pixels_per_meter: meta.pixels_per_meter,
        world_transform: None,
    };
    app.put_floorplan(&principal, cmd).await?;
    tracing::info!(dir = %dir.display(), "registered the demo floorplan as building demo, floor 1");
    Ok(())
}
