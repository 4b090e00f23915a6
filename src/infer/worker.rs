//! One inference thread: takes a job, opportunistically gathers more frames
//! already waiting (up to `max_batch`, never waiting for them), runs the
//! stages and replies.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::{FrameJob, FrameOutput, InferError, Job, StageTimes, Work};
use crate::engine::postprocess::postprocess;
use crate::engine::{SharedEngine, Tokens};
use crate::metrics::{stage, Metrics};

pub(super) struct Worker {
    pub engine: SharedEngine,
    pub rx: crossbeam_channel::Receiver<Job>,
    pub metrics: Arc<Metrics>,
    pub max_batch: usize,
    /// For a worker on a CPU the network threads share: takes no job while
    /// the pool sheds load.
    pub stand_aside: Option<StandAside>,
}

pub(super) struct StandAside {
    pub shed: Arc<super::shed::Shedder>,
    /// The pool's places: closed at shutdown.
    pub permits: Arc<tokio::sync::Semaphore>,
}

/// How often a worker standing aside looks again; also the longest it can
/// be waiting for a job when a hold starts, and so take one at its start.
const STAND_ASIDE_POLL: Duration = Duration::from_millis(2);

type FrameReply = tokio::sync::oneshot::Sender<Result<FrameOutput, InferError>>;

impl Worker {
    pub fn run(self) {
        let mut held: Option<Job> = None;
        loop {
            let job = match held.take() {
                Some(job) => job,
                None => match self.next_job() {
                    Some(job) => self.dequeued(job),
                    None => return, // the pool is shutting down and the queue is empty
                },
            };
            match job.work {
                Work::Floorplan(plan, reply) => {
                    if reply.is_closed() {
                        self.dropped();
                        continue;
                    }
                    let _enter = job.span.enter();
                    let queue = job.enqueued.elapsed();
                    let started = Instant::now();
                    let result = guard(|| self.engine.encode_floorplan(&plan));
                    let floorplan_encode = started.elapsed();
                    self.metrics.observe_stage(stage::QUEUE, queue.as_secs_f64());
                    self.metrics.observe_stage(stage::FLOORPLAN_ENCODER, floorplan_encode.as_secs_f64());
                    let _ =
                        reply.send(result.map(|t| (t, StageTimes { queue, floorplan_encode, ..Default::default() })));
                }
                Work::Frame(frame, reply) => {
                    let mut batch = vec![(*frame, reply, job.enqueued, job.span)];
                    while batch.len() < self.max_batch {
                        let Ok(next) = self.rx.try_recv() else { break };
                        let next = self.dequeued(next);
                        match next.work {
                            Work::Frame(f, r) => batch.push((*f, r, next.enqueued, next.span)),
                            other => {
                                held = Some(Job { work: other, ..next });
                                break;
                            }
                        }
                    }
                    self.frames(batch);
                }
            }
        }
    }

    /// The next job; None once the pool shuts down (and, for a worker that
    /// takes frames, once the queue is empty).
    fn next_job(&self) -> Option<Job> {
        let Some(aside) = &self.stand_aside else { return self.rx.recv().ok() };
        loop {
            if aside.shed.holding() {
                if aside.permits.is_closed() {
                    return None; // the workers of their own CPUs empty the queue
                }
                std::thread::sleep(STAND_ASIDE_POLL);
                continue;
            }
            match self.rx.recv_timeout(STAND_ASIDE_POLL) {
                Ok(job) => return Some(job),
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => return None,
            }
        }
    }

    fn dequeued(&self, job: Job) -> Job {
        self.metrics.queue_depth.dec();
        job
    }

    fn dropped(&self) {
        self.metrics.rejected.with_label_values(&["caller_gone"]).inc();
    }

    fn frames(&self, batch: Vec<(FrameJob, FrameReply, Instant, tracing::Span)>) {
        let mut live = Vec::with_capacity(batch.len());
        for (job, reply, enqueued, span) in batch {
            if reply.is_closed() {
                self.dropped();
            } else {
                live.push((job, reply, enqueued.elapsed(), span));
            }
        }
        let Some(span) = live.first().map(|l| l.3.clone()) else { return };
        let _enter = span.enter();
        // decode each frame first; one that does not decode is answered alone
        let mut ready = Vec::with_capacity(live.len());
        for (mut job, reply, queue, _) in live {
            self.metrics.observe_stage(stage::QUEUE, queue.as_secs_f64());
            let t = Instant::now();
            match guard(|| job.frame.prepare()) {
                Ok(()) => {
                    let decode = t.elapsed();
                    self.metrics.observe_stage(stage::DECODE, decode.as_secs_f64());
                    ready.push((job, reply, queue, decode));
                }
                Err(err) => {
                    let _ = reply.send(Err(err));
                }
            }
        }
        if ready.is_empty() {
            return;
        }
        self.metrics.batch_size.observe(ready.len() as f64);
        let result = guard(|| self.run_frames(ready.iter().map(|(j, _, _, _)| j).collect()));
        match result {
            Ok(outputs) => {
                for ((_, reply, queue, decode), (tokens, estimate, mut times)) in ready.into_iter().zip(outputs) {
                    times.queue = queue;
                    times.decode = decode;
                    let _ = reply.send(Ok(FrameOutput { tokens, estimate, times }));
                }
            }
            Err(err) => {
                let text = err.to_string();
                for (_, reply, _, _) in ready {
                    let _ = reply.send(Err(InferError::Worker(text.clone())));
                }
            }
        }
    }

    fn run_frames(
        &self,
        jobs: Vec<&FrameJob>,
    ) -> Result<Vec<(Arc<Tokens>, crate::engine::postprocess::Estimate, StageTimes)>, InferError> {
        let engine = &*self.engine;
        let t = Instant::now();
        let frames = jobs
            .iter()
            .map(|j| j.frame.ready().ok_or_else(|| InferError::Worker("a frame reached the stages undecoded".into())))
            .collect::<Result<Vec<_>, _>>()?;
        let tokens: Vec<Arc<Tokens>> = engine.encode_images(&frames)?.into_iter().map(Arc::new).collect();
        let encode = t.elapsed();
        self.metrics.observe_stage(stage::IMAGE_ENCODER, encode.as_secs_f64());

        let t = Instant::now();
        let mut fused_inputs: Vec<Arc<Tokens>> = Vec::with_capacity(jobs.len());
        // what a session keeps of each frame: its sequence memory in SEQUENCE mode
        let mut kept: Vec<Arc<Tokens>> = Vec::with_capacity(jobs.len());
        let mut aggregated_any = false;
        for (job, own) in jobs.iter().zip(&tokens) {
            if job.aggregate {
                let memory = Arc::new(engine.sequence_memory(own)?);
                let history: Vec<&Tokens> = job.history.iter().map(|t| &**t).collect();
                fused_inputs.push(Arc::new(engine.aggregate_sequence(&history, own, &memory)?));
                kept.push(memory);
                aggregated_any = true;
            } else {
                fused_inputs.push(own.clone());
                kept.push(own.clone());
            }
        }
        let aggregate = if aggregated_any { t.elapsed() } else { Default::default() };
        if aggregated_any {
            self.metrics.observe_stage(stage::SEQUENCE_AGGREGATOR, aggregate.as_secs_f64());
        }

        let t = Instant::now();
        let pairs: Vec<(&Tokens, &Tokens)> =
            fused_inputs.iter().zip(&jobs).map(|(i, j)| (&**i, &*j.floorplan)).collect();
        let heads = engine.fuse(&pairs)?;
        let fuse = t.elapsed();
        self.metrics.observe_stage(stage::FUSION, fuse.as_secs_f64());

        let spec = engine.spec();
        Ok(jobs
            .iter()
            .zip(heads)
            .zip(kept)
            .map(|((job, head), tokens)| {
                let t = Instant::now();
                let p = &job.post;
                let estimate = postprocess(&head, spec, &p.plan, p.pixels_per_meter, &p.params, &p.options);
                let postprocess = t.elapsed();
                self.metrics.observe_stage(stage::POSTPROCESS, postprocess.as_secs_f64());
                let times = StageTimes { encode, aggregate, fuse, postprocess, ..Default::default() };
                (tokens, estimate, times)
            })
            .collect())
    }
}

/// A panic inside the engine fails the job, not the worker thread.
fn guard<T, E: Into<InferError>>(f: impl FnOnce() -> Result<T, E>) -> Result<T, InferError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(result) => result.map_err(Into::into),
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(InferError::Worker(format!("engine panicked: {what}")))
        }
    }
}
