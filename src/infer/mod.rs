//! Inference off the async runtime: admission control, a bounded queue and
//! a fixed pool of worker threads sharing one engine.
//!
//! A request first takes a permit (`admit`); there are `workers +
//! queue_capacity` of them, so a request that could only wait is refused at
//! once (RESOURCE_EXHAUSTED) before any decoding is spent on it. With its
//! permit it sends a job holding the encoded frame; the worker decodes it,
//! runs the stages and replies on a oneshot, so a frame makes one hop off
//! the async runtime and decoding never runs beside the inference threads.
//! Jobs whose caller went away (client cancel, deadline) are dropped before
//! compute. Once every place has been taken, for a hold time only frames a
//! worker can start at once are admitted (`shed`): under sustained overload
//! the queue would only add its wait to every accepted frame.

mod shed;
mod worker;

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::{oneshot, OwnedSemaphorePermit, Semaphore};

use crate::engine::decode::{DecodeError, FrameImage, ImageLimits};
use crate::engine::manifest::Normalize;
use crate::engine::postprocess::{Estimate, Options, PostParams};
use crate::engine::preprocess::{preprocess, Geometry};
use crate::engine::{EngineError, Preprocessed, SharedEngine, Tokens};
use crate::metrics::Metrics;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PoolConfig {
    pub workers: usize,
    pub queue_capacity: usize,
    /// Most frames one worker runs through a stage together (1 = no batching).
    pub max_batch: usize,
    /// What each inference thread runs at (Linux).
    pub worker_priority: WorkerPriority,
    /// After a request finds every place taken, how long only frames that a
    /// worker can start at once are admitted (zero: never).
    pub shed_hold: Duration,
    /// Worker `i` is kept to the `i`-th CPU of the model's, in turn; one on
    /// a CPU the network threads share stands aside while shedding (None:
    /// unpinned).
    pub layout: Option<crate::affinity::CpuLayout>,
}

#[derive(Debug, thiserror::Error)]
pub enum InferError {
    #[error("the server is at capacity ({in_flight} frames in flight); retry with backoff")]
    Overloaded { in_flight: usize },
    #[error("the server is shutting down")]
    ShuttingDown,
    #[error(transparent)]
    Engine(#[from] EngineError),
    #[error("an inference worker failed: {0}")]
    Worker(String),
    /// The frame's bytes are not an image the server takes.
    #[error(transparent)]
    Decode(#[from] DecodeError),
}

/// Proof of admission; released when the request is answered or dropped.
pub struct Permit {
    permit: Option<OwnedSemaphorePermit>,
    metrics: Arc<Metrics>,
}

impl Drop for Permit {
    fn drop(&mut self) {
        // the place first, then the gauge: it never reads lower than the
        // places taken (a caller that sees it fall may count on the place)
        drop(self.permit.take());
        self.metrics.in_flight.dec();
    }
}

/// Wall-clock time of each stage of one job.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimes {
    /// Decode + resize + normalise of the frame, on the worker.
    pub decode: Duration,
    pub queue: Duration,
    pub encode: Duration,
    pub aggregate: Duration,
    pub fuse: Duration,
    pub postprocess: Duration,
    pub floorplan_encode: Duration,
}

/// How to turn the heads into an answer.
#[derive(Debug, Clone)]
pub struct PostInput {
    pub plan: Geometry,
    pub pixels_per_meter: f64,
    pub params: PostParams,
    pub options: Options,
}

/// A frame as a worker receives it.
pub enum FrameInput {
    /// Already a model input (the warm-up's blank frame).
    Ready(Preprocessed),
    /// The image the client sent (encoded or raw), decoded and
    /// preprocessed by the worker.
    Sent { image: FrameImage, limits: ImageLimits, size: usize, normalize: Normalize },
}

impl FrameInput {
    /// Decodes, resizes, pads and normalises a sent frame in place; a
    /// ready one is left as it is.
    pub fn prepare(&mut self) -> Result<(), DecodeError> {
        if let FrameInput::Sent { image, limits, size, normalize } = self {
            let rgb = std::mem::take(image).into_rgb(limits)?;
            *self = FrameInput::Ready(preprocess(&rgb, *size, normalize));
        }
        Ok(())
    }

    /// The model input, once prepared.
    pub fn ready(&self) -> Option<&Preprocessed> {
        match self {
            FrameInput::Ready(p) => Some(p),
            FrameInput::Sent { .. } => None,
        }
    }
}

/// One frame to localize.
pub struct FrameJob {
    pub frame: FrameInput,
    /// What the stream kept of its earlier frames (`Engine::sequence_memory`),
    /// oldest first (SEQUENCE mode).
    pub history: Vec<Arc<Tokens>>,
    /// Run the sequence aggregator over history + this frame.
    pub aggregate: bool,
    pub floorplan: Arc<Tokens>,
    pub post: PostInput,
}

pub struct FrameOutput {
    /// What a session's ring keeps of this frame: in SEQUENCE mode its
    /// sequence memory (`Engine::sequence_memory`: its summaries, where the
    /// bundle makes them), otherwise its image tokens.
    pub tokens: Arc<Tokens>,
    pub estimate: Estimate,
    pub times: StageTimes,
}

enum Work {
    Floorplan(Preprocessed, oneshot::Sender<Result<(Tokens, StageTimes), InferError>>),
    Frame(Box<FrameJob>, oneshot::Sender<Result<FrameOutput, InferError>>),
}

struct Job {
    work: Work,
    enqueued: Instant,
    span: tracing::Span,
}

pub struct Pool {
    engine: SharedEngine,
    tx: std::sync::Mutex<Option<crossbeam_channel::Sender<Job>>>,
    permits: Arc<Semaphore>,
    capacity: usize,
    /// Workers with a CPU of their own: while shedding, a frame is taken
    /// only if fewer are in flight.
    standing: usize,
    shed: Arc<shed::Shedder>,
    metrics: Arc<Metrics>,
    workers: std::sync::Mutex<Vec<JoinHandle<()>>>,
}

impl Pool {
    pub fn start(engine: SharedEngine, config: PoolConfig, metrics: Arc<Metrics>) -> Self {
        let workers = config.workers.max(1);
        let capacity = workers + config.queue_capacity;
        let priority = config.worker_priority;
        let (tx, rx) = crossbeam_channel::bounded(capacity);
        let shed = Arc::new(shed::Shedder::new(config.shed_hold, capacity, Instant::now()));
        let permits = Arc::new(Semaphore::new(capacity));
        let cpus: Vec<Option<(crate::affinity::CpuList, bool)>> =
            (0..workers).map(|i| config.layout.as_ref().map(|l| l.worker_cpu(i))).collect();
        let standing = cpus.iter().filter(|c| !matches!(c, Some((_, true)))).count();
        let handles = cpus
            .into_iter()
            .enumerate()
            .map(|(i, cpu)| {
                let shared = matches!(cpu, Some((_, true)));
                let ctx = worker::Worker {
                    engine: engine.clone(),
                    rx: rx.clone(),
                    metrics: metrics.clone(),
                    max_batch: config.max_batch.max(1),
                    stand_aside: shared.then(|| worker::StandAside { shed: shed.clone(), permits: permits.clone() }),
                };
                std::thread::Builder::new()
                    .name(format!("floorloc-infer-{i}"))
                    .spawn(move || {
                        if let Some((cpu, _)) = &cpu {
                            crate::affinity::pin_or_warn(cpu, "inference thread");
                        }
                        lower_priority(priority);
                        ctx.run()
                    })
                    .expect("spawning an inference thread at start-up")
            })
            .collect();
        Pool {
            engine,
            tx: std::sync::Mutex::new(Some(tx)),
            permits,
            capacity,
            standing,
            shed,
            metrics,
            workers: std::sync::Mutex::new(handles),
        }
    }

    pub fn engine(&self) -> &SharedEngine {
        &self.engine
    }

    /// Takes a place in the pipeline, or says at once that there is none.
    pub fn admit(&self) -> Result<Permit, InferError> {
        let now = Instant::now();
        let available = self.permits.available_permits();
        // every worker that takes frames while shedding busy (the places
        // left are the queue's, and any stand-aside workers') while shedding
        let in_flight = self.capacity - available.min(self.capacity);
        if in_flight >= self.standing && !self.shed.may_queue(now) && !self.permits.is_closed() {
            self.shed.refused();
            self.metrics.rejected.with_label_values(&["shedding"]).inc();
            return Err(InferError::Overloaded { in_flight });
        }
        match self.permits.clone().try_acquire_owned() {
            Ok(permit) => {
                self.shed.taken();
                self.metrics.in_flight.inc();
                Ok(Permit { permit: Some(permit), metrics: self.metrics.clone() })
            }
            Err(tokio::sync::TryAcquireError::Closed) => Err(InferError::ShuttingDown),
            Err(tokio::sync::TryAcquireError::NoPermits) => {
                self.shed.ran_full(now);
                self.shed.refused();
                self.metrics.rejected.with_label_values(&["overloaded"]).inc();
                Err(InferError::Overloaded { in_flight: self.capacity })
            }
        }
    }

    fn send(&self, work: Work) -> Result<(), InferError> {
        let tx = self.tx.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let tx = tx.ok_or(InferError::ShuttingDown)?;
        let job = Job { work, enqueued: Instant::now(), span: tracing::Span::current() };
        // Permits bound the queue, so Full means a bug in the accounting;
        // answer it as overload rather than block the runtime.
        tx.try_send(job).map_err(|e| match e {
            crossbeam_channel::TrySendError::Full(_) => InferError::Overloaded { in_flight: self.capacity },
            crossbeam_channel::TrySendError::Disconnected(_) => InferError::ShuttingDown,
        })?;
        self.metrics.queue_depth.inc();
        Ok(())
    }

    pub async fn encode_floorplan(
        &self,
        _permit: &Permit,
        plan: Preprocessed,
    ) -> Result<(Tokens, StageTimes), InferError> {
        let (reply, rx) = oneshot::channel();
        self.send(Work::Floorplan(plan, reply))?;
        rx.await.map_err(|_| InferError::Worker("the worker dropped the job".into()))?
    }

    pub async fn localize(&self, _permit: &Permit, job: FrameJob) -> Result<FrameOutput, InferError> {
        let (reply, rx) = oneshot::channel();
        self.send(Work::Frame(Box::new(job), reply))?;
        rx.await.map_err(|_| InferError::Worker("the worker dropped the job".into()))?
    }

    /// Refuses new work, lets the workers finish what is queued, joins them.
    pub fn shutdown(&self) {
        self.permits.close();
        self.tx.lock().unwrap_or_else(|e| e.into_inner()).take();
        let handles = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|e| e.into_inner()));
        for h in handles {
            let _ = h.join();
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// The scheduling an inference thread asks for (Linux keeps it per thread,
/// and the threads it starts inherit it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorkerPriority {
    /// SCHED_IDLE: runs only when no other thread of its cgroup wants the CPU.
    Idle,
    /// The normal policy, this many nice steps lower (0 = unchanged).
    Nice(i32),
}

/// Lowers the calling thread's scheduling priority. Inference threads can
/// keep every core busy; the async runtime's threads, which answer
/// refusals, health checks and metrics scrapes, must not queue behind them
/// for a time slice. At 10x overload a refusal's p99 was 6.2-6.8 ms at
/// equal priority, 5.7-5.8 ms at nice +5 and 3.2-3.7 ms under SCHED_IDLE
/// (docs/performance.md). Lowering needs no privilege.
pub(crate) fn lower_priority(priority: WorkerPriority) {
    #[cfg(target_os = "linux")]
    {
        let rc = match priority {
            WorkerPriority::Nice(0) => 0,
            // SAFETY: plain syscalls on the calling thread (pid 0), no memory
            // kept; errno is cleared first because -1 is a valid priority.
            WorkerPriority::Nice(niceness) => unsafe {
                let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                *libc::__errno_location() = 0;
                let current = libc::getpriority(libc::PRIO_PROCESS, tid);
                if current == -1 && *libc::__errno_location() != 0 {
                    -1
                } else {
                    libc::setpriority(libc::PRIO_PROCESS, tid, (current + niceness).min(19))
                }
            },
            // SAFETY: the parameter lives across the call; pid 0 is the calling thread.
            WorkerPriority::Idle => unsafe {
                let param = libc::sched_param { sched_priority: 0 };
                libc::sched_setscheduler(0, libc::SCHED_IDLE, &param)
            },
        };
        if rc != 0 {
            tracing::warn!(?priority, error = %std::io::Error::last_os_error(), "could not lower the inference thread's priority");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = priority;
}

#[cfg(test)]
mod frame_input_tests {
    use super::FrameInput;
    use crate::engine::decode::{DecodeError, FrameImage, ImageLimits, RawFormat};
    use crate::engine::manifest::Normalize;

    fn encoded(bytes: Vec<u8>) -> FrameInput {
        input(FrameImage::Encoded(bytes))
    }

    fn input(image: FrameImage) -> FrameInput {
        FrameInput::Sent {
            image,
            limits: ImageLimits { max_bytes: 1 << 20, max_side: 256, max_pixels: 256 * 256 },
            size: 16,
            normalize: Normalize { scale: 255.0, mean: [0.5; 3], std: [0.25; 3], pad_value: 0.0 },
        }
    }

    #[test]
    fn prepare_decodes_in_place_and_refuses_what_is_not_an_image() {
        let img = image::DynamicImage::ImageRgb8(image::RgbImage::from_pixel(32, 24, image::Rgb([255, 128, 0])));
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let mut frame = encoded(png);
        assert!(frame.ready().is_none());
        frame.prepare().unwrap();
        let p = frame.ready().expect("prepared");
        assert_eq!((p.size, p.data.len()), (16, 3 * 16 * 16));
        // red channel of a content pixel: (255 / 255 - 0.5) / 0.25
        assert!((p.data[0] - 2.0).abs() < 1e-5, "{}", p.data[0]);
        frame.prepare().unwrap(); // a ready frame stays as it is

        let mut junk = encoded(b"junk".to_vec());
        assert_eq!(junk.prepare(), Err(DecodeError::UnsupportedFormat));
        assert!(junk.ready().is_none());
    }

    #[test]
    fn a_raw_frame_prepares_to_what_its_png_prepares_to() {
        let rgb = image::RgbImage::from_fn(40, 30, |x, y| image::Rgb([(x * 6) as u8, (y * 8) as u8, 77]));
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(rgb.clone())
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let (mut a, mut b) = (
            encoded(png),
            input(FrameImage::Raw { format: RawFormat::Rgb8, width: 40, height: 30, data: rgb.into_raw() }),
        );
        a.prepare().unwrap();
        b.prepare().unwrap();
        assert_eq!(a.ready().unwrap(), b.ready().unwrap());
        let mut short = input(FrameImage::Raw { format: RawFormat::Rgb8, width: 40, height: 30, data: vec![0; 10] });
        assert!(matches!(short.prepare(), Err(DecodeError::RawLength { got: 10, .. })));
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::{lower_priority, WorkerPriority};

    fn own_niceness() -> i32 {
        // SAFETY: plain syscalls on the calling thread.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        }
    }

    #[test]
    fn lowers_only_the_calling_thread_and_by_steps() {
        let base = own_niceness();
        let lowered = std::thread::spawn(move || {
            lower_priority(WorkerPriority::Nice(3));
            let once = own_niceness();
            lower_priority(WorkerPriority::Nice(2));
            (once, own_niceness())
        })
        .join()
        .unwrap();
        assert_eq!(lowered, ((base + 3).min(19), (base + 5).min(19)));
        assert_eq!(own_niceness(), base, "the test thread kept its priority");
    }

    fn own_policy() -> libc::c_int {
        // SAFETY: a plain syscall on the calling thread.
        unsafe { libc::sched_getscheduler(0) }
    }

    #[test]
    fn idle_policy_applies_to_the_calling_thread_and_what_it_starts() {
        let base = own_policy();
        let (own, child) = std::thread::spawn(|| {
            lower_priority(WorkerPriority::Idle);
            let child = std::thread::spawn(own_policy).join().unwrap();
            (own_policy(), child)
        })
        .join()
        .unwrap();
        assert_eq!((own, child), (libc::SCHED_IDLE, libc::SCHED_IDLE));
        assert_eq!(own_policy(), base, "the test thread kept its policy");
        assert_ne!(base, libc::SCHED_IDLE);
    }
}
