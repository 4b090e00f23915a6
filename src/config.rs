//! The server's one configuration: command-line flags, each also settable
//! by an environment variable. Checked as a whole before any port is bound.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, ValueEnum};

use crate::engine::decode::ImageLimits;
use crate::engine::postprocess::PostParams;

const MIB: usize = 1 << 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// How the inference threads yield the CPU to the rest of the process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum WorkerScheduling {
    /// Linux SCHED_IDLE: any other runnable thread of the server (or of the
    /// host, within the same cgroup) runs first, at once.
    Idle,
    /// The normal policy, `--worker-niceness` steps lower.
    Nice,
}

#[derive(Debug, Clone, Args)]
pub struct Config {
    /// gRPC address. Use 0.0.0.0:50051 to serve other machines.
    #[arg(long, env = "FLOORLOC_LISTEN", default_value = "127.0.0.1:50051")]
    pub listen: SocketAddr,

    /// Prometheus /metrics address (plain HTTP, separate from gRPC so it can
    /// stay private to the cluster).
    #[arg(long, env = "FLOORLOC_METRICS_LISTEN", default_value = "127.0.0.1:9464")]
    pub metrics_listen: SocketAddr,

    /// Where floorplans, their images and their encoded tokens are kept.
    /// Survives restarts; a restart on the same directory is warm.
    #[arg(long, env = "FLOORLOC_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,

    /// Model bundle folder (manifest.json + one ONNX file per stage).
    #[arg(long, env = "FLOORLOC_MODEL", default_value = "models/sloft-tiny")]
    pub model: PathBuf,

    /// Inference threads. Each runs one frame (or batch) at a time on one
    /// core; default: the number of cores (with `--inference-cpus`, of
    /// those CPUs).
    #[arg(long, env = "FLOORLOC_WORKERS")]
    pub workers: Option<usize>,

    /// CPUs for the model alone (Linux), as `taskset -c` writes them: `1`,
    /// `2-15`. Each inference worker is kept to one of them in turn, the
    /// intra-op pool to all of them, and the threads that answer requests
    /// (network, refusals, health, metrics, floorplan decoding) to the
    /// other CPUs this process may use, so a storm of requests it refuses
    /// does not take the CPU from the frames it took. Measured on 2 cores
    /// with `1` and the load generator on CPU 0 (docs/performance.md,
    /// twenty-third round): at 10x the sustainable rate the accepted
    /// frames' p99 was 0.74-1.25x the unloaded p99 against 5.7-5.9x
    /// unpinned, with more of them answered (129-178 frames/s against
    /// 108-122), but one core runs the model: a closed loop of 4 streams
    /// got 144-212 frames/s against 326-334. Default: unpinned.
    #[arg(long, env = "FLOORLOC_INFERENCE_CPUS")]
    pub inference_cpus: Option<crate::affinity::CpuList>,

    /// CPUs for the threads that answer requests (Linux), as a list, or
    /// `auto` (the default), or `all`. They may overlap the model's, which
    /// keeps every CPU: an inference worker on a CPU the network threads
    /// share runs frames as the others do, and stands aside while the
    /// server sheds load (`--shed-ms`), so that under a storm of requests
    /// it refuses only the workers with a CPU of their own take frames.
    /// `auto`: the first eighth of the CPUs this process may use, one at
    /// least (CPU 0 of 2), where it may use two or more and no CPU quota
    /// allows fewer than its mask holds; otherwise nothing pinned. `all`:
    /// nothing pinned. With `--inference-cpus`, `auto` and `all` give the
    /// network the other CPUs. Measured with `0` on 2 cores, the load
    /// generator on CPU 0 too (docs/performance.md, twenty-third round):
    /// a closed loop of 4 streams got 271-338 frames/s (unpinned in the
    /// same runs: 277-293), and at 10x that rate the accepted frames' p99
    /// was 1.00-1.28x the unloaded p99 (unpinned 1.87-3.81x).
    #[arg(long, env = "FLOORLOC_NETWORK_CPUS", default_value = "auto")]
    pub network_cpus: crate::affinity::NetworkCpus,

    /// Threads of one pool for the model's larger matrix products, shared
    /// by all workers; 1 (the default) runs every stage on its worker's own
    /// thread. A stage uses the pool only while no other stage runs and only
    /// if it is large enough to gain (the tiny bundle's two encoders, not its
    /// fusion stage or aggregator), so a lone stream gets the cores and a
    /// busy server keeps one frame per core. Measured on 2 cores
    /// (docs/performance.md, sixteenth round): 2 took a lone stream's p50
    /// from 7.7-8.5 to 5.7-7.0 ms, with the same frames/s at concurrency 4.
    /// The aggregator does not use it, so the SEQUENCE / SINGLE ratio rises
    /// (1.37 against 1.09-1.21 in 300-frame runs).
    #[arg(long, env = "FLOORLOC_INTRA_OP_THREADS", default_value_t = 1)]
    pub intra_op_threads: usize,

    /// Give each registered floorplan its own fusion plan with its tokens
    /// folded in: tract then packs them once instead of on every frame and
    /// computes the plan-only part once. Measured on the tiny bundle
    /// (docs/performance.md, tenth round): fusion 7.8 ms against 11.4 ms a
    /// frame, for ~170 ms more per PutFloorplan there (~50 ms on the AMD EPYC
    /// host of the sixteenth round) and ~2.8 MiB more per cached
    /// floorplan (estimated as the fusion file plus the tokens, counted against
    /// --cache-mib). Only for a fusion file of at most 16 MiB: with the paper
    /// size's (112 MB) a folded plan ran no faster and counted 116 MB a
    /// floorplan, so its floorplans share one plan either way. `false`: one
    /// plan for all.
    #[arg(long, env = "FLOORLOC_FOLD_FLOORPLANS", default_value_t = true, action = clap::ArgAction::Set)]
    pub fold_floorplans: bool,

    /// Test-time plan rotation: localize every frame against the floorplan
    /// turned by 2 (0 and 180 deg) or 4 (every quarter) turns and combine
    /// the answers, brought back to the plan's own frame (engine/turns.rs).
    /// On the tiny bundle's test floors (0.11.0; README, "Test-time
    /// rotation") 4 turns found 2.4-2.9 points more frames within 1 m and
    /// cut the median error by 16-17 %, for N fusion stages a frame (the
    /// stage 2.5-2.7 ms alone, 5.7-6.0 with 2 turns, 9.9-11.6 with 4 on the
    /// AMD EPYC host), N floorplan encodes a PutFloorplan and about 2.5x /
    /// 5x the bytes counted per cached floorplan (against --cache-mib).
    /// Answers name the model `name@version+turnsN`. 1: the model alone.
    #[arg(long, env = "FLOORLOC_PLAN_TURNS", default_value_t = 1)]
    pub plan_turns: usize,

    /// Frames that may wait for a worker beyond those running. Past it,
    /// requests are refused at once with RESOURCE_EXHAUSTED: a longer queue
    /// only trades refusals for latency. Measured at 10x overload on 2
    /// workers: a queue of 16 let accepted frames' p99 reach 10.8x the
    /// unloaded p99, a queue of 2 kept it at 2.3x with the same throughput.
    #[arg(long, env = "FLOORLOC_QUEUE_CAPACITY", default_value_t = 2)]
    pub queue_capacity: usize,

    /// After a request finds every worker and queue place taken, for this
    /// many milliseconds only frames that a worker can start at once are
    /// taken (the rest are refused as at capacity): under sustained overload
    /// the queue only adds its wait to every accepted frame. The hold is
    /// renewed by running full again, or when it ends with more requests
    /// refused during it than taken (and than the pipeline has places):
    /// demand still above twice what the workers finish. A burst, or
    /// streams that back off when refused, get the queue back. 0 turns
    /// shedding off.
    #[arg(long, env = "FLOORLOC_SHED_MS", default_value_t = 1000)]
    pub shed_ms: u64,

    /// The scheduling of the inference threads and the intra-op pool's
    /// (Linux). They can fill every core, and the threads that answer
    /// refusals, health checks and metrics scrapes must not wait behind them
    /// for a time slice. `idle` (SCHED_IDLE) lets every other thread run
    /// first, at once: at 10x overload a refusal's p99 was 3.2-3.7 ms
    /// against 5.7-5.8 ms at nice 5 (docs/performance.md, twelfth round). In
    /// a container or a systemd unit the policy acts within its own cgroup,
    /// so the model still gets the cgroup's share of the host; on a host
    /// shared with other CPU-bound processes in one cgroup, `nice` keeps
    /// the threads competing for the CPU.
    #[arg(long, env = "FLOORLOC_WORKER_SCHEDULING", value_enum, default_value_t = WorkerScheduling::Idle)]
    pub worker_scheduling: WorkerScheduling,

    /// With `--worker-scheduling nice`: nice steps added to the inference
    /// threads (0..=19; capped at nice 19; 0 leaves them at the server's
    /// priority). Unused with `idle`.
    #[arg(long, env = "FLOORLOC_WORKER_NICENESS", default_value_t = 5)]
    pub worker_niceness: i32,

    /// Most queued frames one worker runs together (1 = no batching).
    #[arg(long, env = "FLOORLOC_MAX_BATCH", default_value_t = 1)]
    pub max_batch: usize,

    /// Memory for cached floorplan tokens, in MiB (the tiny model needs
    /// under 1 MiB per floorplan, the paper-size one about 4 MiB).
    #[arg(long, env = "FLOORLOC_CACHE_MIB", default_value_t = 512)]
    pub cache_mib: usize,

    /// Load persisted tokens of every floorplan into memory at start (up
    /// to the cache size), so the first frame after a restart is warm.
    #[arg(long, env = "FLOORLOC_PRELOAD_TOKENS", default_value_t = true, action = clap::ArgAction::Set)]
    pub preload_tokens: bool,

    /// Re-read the floorplan index from the data directory this often, in
    /// seconds (0 = never). Set it when several replicas share one data
    /// directory, so each sees the others' new and replaced floorplans.
    #[arg(long, env = "FLOORLOC_INDEX_REFRESH_SECS", default_value_t = 0)]
    pub index_refresh_secs: u64,

    /// Largest floorplan upload, in MiB.
    #[arg(long, env = "FLOORLOC_MAX_FLOORPLAN_MIB", default_value_t = 32)]
    pub max_floorplan_mib: usize,

    /// Largest floorplan side, in pixels (checked from the header, before decoding).
    #[arg(long, env = "FLOORLOC_MAX_FLOORPLAN_SIDE", default_value_t = 16384)]
    pub max_floorplan_side: u32,

    /// Largest floorplan, in megapixels.
    #[arg(long, env = "FLOORLOC_MAX_FLOORPLAN_MEGAPIXELS", default_value_t = 100)]
    pub max_floorplan_megapixels: u64,

    /// Largest camera frame, in MiB.
    #[arg(long, env = "FLOORLOC_MAX_FRAME_MIB", default_value_t = 8)]
    pub max_frame_mib: usize,

    /// Largest frame side, in pixels.
    #[arg(long, env = "FLOORLOC_MAX_FRAME_SIDE", default_value_t = 8192)]
    pub max_frame_side: u32,

    /// Largest frame, in megapixels.
    #[arg(long, env = "FLOORLOC_MAX_FRAME_MEGAPIXELS", default_value_t = 40)]
    pub max_frame_megapixels: u64,

    /// Open LocalizeStream streams at most. A SEQUENCE stream holds up to
    /// seven frames of tokens (about 0.7 MiB on the tiny model, 43 MiB on
    /// the paper-size one).
    #[arg(long, env = "FLOORLOC_MAX_SESSIONS", default_value_t = 256)]
    pub max_sessions: usize,

    /// Two heatmap peaks closer than this (meters) count as one.
    #[arg(long, env = "FLOORLOC_SUPPRESSION_RADIUS_M", default_value_t = 2.0)]
    pub suppression_radius_m: f64,

    /// An answer is ambiguous when its second distinct peak holds at least
    /// this fraction of the first peak's mass.
    #[arg(long, env = "FLOORLOC_AMBIGUITY_RATIO", default_value_t = 0.5)]
    pub ambiguity_ratio: f64,

    /// File of API tokens, one per line: `<token> <tenant> <admin|client>`
    /// (admin may also put and delete floorplans). Without it every caller is
    /// admin of the tenant "default".
    #[arg(long, env = "FLOORLOC_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,

    /// At start, register <demo-dir>/floorplan.png as building "demo", floor
    /// "1" of the default tenant, unless it is already there.
    #[arg(long, env = "FLOORLOC_DEMO")]
    pub demo: bool,

    /// Folder of the demo floorplan (floorplan.png + floorplan.json with its
    /// pixels_per_meter).
    #[arg(long, env = "FLOORLOC_DEMO_DIR", default_value = "examples/demo")]
    pub demo_dir: PathBuf,

    /// On SIGTERM, how long in-flight requests may finish, in seconds.
    #[arg(long, env = "FLOORLOC_SHUTDOWN_GRACE_SECS", default_value_t = 10.0)]
    pub shutdown_grace_secs: f64,

    /// Log format on stderr.
    #[arg(long, env = "FLOORLOC_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
}

#[derive(Debug, thiserror::Error)]
#[error("invalid configuration: {0}")]
pub struct ConfigError(pub String);

/// Cores this process may use (the cgroup quota where there is one).
fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Config {
    /// All defaults, with a model and data directory: handy for tests.
    pub fn for_paths(model: impl Into<PathBuf>, data_dir: impl Into<PathBuf>) -> Self {
        use clap::Parser;
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            config: Config,
        }
        let mut config = Wrapper::parse_from(["floorloc"]).config;
        config.model = model.into();
        config.data_dir = data_dir.into();
        config
    }

    /// What the inference threads run at.
    pub fn worker_priority(&self) -> crate::infer::WorkerPriority {
        match self.worker_scheduling {
            WorkerScheduling::Idle => crate::infer::WorkerPriority::Idle,
            WorkerScheduling::Nice => crate::infer::WorkerPriority::Nice(self.worker_niceness),
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let fail = |m: &str| Err(ConfigError(m.to_string()));
        if self.intra_op_threads == 0 {
            return fail("--intra-op-threads must be at least 1");
        }
        if crate::engine::turns::turns_of(self.plan_turns).is_none() {
            return fail("--plan-turns must be 1, 2 or 4");
        }
        if self.workers == Some(0) {
            return fail("--workers must be at least 1");
        }
        if !(0..=19).contains(&self.worker_niceness) {
            return fail("--worker-niceness must be 0..=19 (a lower priority only)");
        }
        if !(1..=256).contains(&self.max_batch) {
            return fail("--max-batch must be 1..=256");
        }
        if self.max_floorplan_mib == 0
            || self.max_frame_mib == 0
            || self.max_floorplan_mib > 1024
            || self.max_frame_mib > 1024
        {
            return fail("--max-floorplan-mib and --max-frame-mib must be 1..=1024");
        }
        if self.max_floorplan_side == 0 || self.max_frame_side == 0 {
            return fail("--max-floorplan-side and --max-frame-side must be > 0");
        }
        if !(self.suppression_radius_m.is_finite() && self.suppression_radius_m > 0.0) {
            return fail("--suppression-radius-m must be > 0");
        }
        if !(self.ambiguity_ratio > 0.0 && self.ambiguity_ratio <= 1.0) {
            return fail("--ambiguity-ratio must be in (0, 1]");
        }
        if !(self.shutdown_grace_secs.is_finite() && self.shutdown_grace_secs >= 0.0) {
            return fail("--shutdown-grace-secs must be >= 0");
        }
        self.cpu_layout()?;
        if !self.model.join("manifest.json").is_file() {
            return Err(ConfigError(format!("--model {}: no manifest.json there", self.model.display())));
        }
        Ok(())
    }

    pub fn workers(&self) -> usize {
        self.workers.unwrap_or_else(|| match self.cpu_layout() {
            Ok(Some(layout)) => layout.inference.len(),
            _ => cores(),
        })
    }

    /// Where the server's threads run (`--inference-cpus`,
    /// `--network-cpus`); None: nothing pinned.
    pub fn cpu_layout(&self) -> Result<Option<crate::affinity::CpuLayout>, ConfigError> {
        use crate::affinity::{auto_network, CpuLayout, NetworkCpus};
        let network = match (&self.inference_cpus, &self.network_cpus) {
            (_, NetworkCpus::List(list)) => Some(list.clone()),
            (Some(_), _) => None,
            (None, NetworkCpus::All) => return Ok(None),
            (None, NetworkCpus::Auto) => {
                let Ok(allowed) = crate::affinity::allowed() else { return Ok(None) };
                match auto_network(&allowed, cores()) {
                    Some(network) => Some(network),
                    None => return Ok(None),
                }
            }
        };
        CpuLayout::for_this_process(self.inference_cpus.as_ref(), network.as_ref()).map(Some).map_err(ConfigError)
    }

    pub fn floorplan_limits(&self) -> ImageLimits {
        ImageLimits {
            max_bytes: self.max_floorplan_mib * MIB,
            max_side: self.max_floorplan_side,
            max_pixels: self.max_floorplan_megapixels * 1_000_000,
        }
    }

    pub fn frame_limits(&self) -> ImageLimits {
        ImageLimits {
            max_bytes: self.max_frame_mib * MIB,
            max_side: self.max_frame_side,
            max_pixels: self.max_frame_megapixels * 1_000_000,
        }
    }

    pub fn post_params(&self) -> PostParams {
        PostParams { suppression_radius_m: self.suppression_radius_m, ambiguity_ratio: self.ambiguity_ratio }
    }

    pub fn shutdown_grace(&self) -> Duration {
        Duration::from_secs_f64(self.shutdown_grace_secs)
    }

    pub fn cache_bytes(&self) -> usize {
        self.cache_mib.saturating_mul(MIB)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_the_documented_ones() {
        let c = Config::for_paths("m", "d");
        assert_eq!(c.listen.to_string(), "127.0.0.1:50051");
        assert_eq!(c.metrics_listen.to_string(), "127.0.0.1:9464");
        assert_eq!(c.queue_capacity, 2);
        assert_eq!(c.shed_ms, 1000);
        assert_eq!(c.intra_op_threads, 1);
        assert_eq!(c.plan_turns, 1);
        assert_eq!(c.worker_niceness, 5);
        assert_eq!(c.worker_scheduling, WorkerScheduling::Idle);
        assert_eq!(c.worker_priority(), crate::infer::WorkerPriority::Idle);
        assert!(c.preload_tokens);
        assert_eq!(c.frame_limits().max_bytes, 8 * MIB);
    }

    #[test]
    fn validation_names_the_flag() {
        let mut c = Config::for_paths("/nonexistent", "d");
        assert!(c.validate().unwrap_err().to_string().contains("--model"));
        c.workers = Some(0);
        assert!(c.validate().unwrap_err().to_string().contains("--workers"));
        c.workers = None;
        c.intra_op_threads = 0;
        assert!(c.validate().unwrap_err().to_string().contains("--intra-op-threads"));
        c.intra_op_threads = 1;
        c.plan_turns = 3;
        assert!(c.validate().unwrap_err().to_string().contains("--plan-turns"));
        c.plan_turns = 4;
        c.worker_niceness = -1;
        assert!(c.validate().unwrap_err().to_string().contains("--worker-niceness"));
        c.worker_niceness = 20;
        assert!(c.validate().unwrap_err().to_string().contains("--worker-niceness"));
        c.worker_niceness = 5;
        c.ambiguity_ratio = 0.0;
        assert!(c.validate().unwrap_err().to_string().contains("--ambiguity-ratio"));
        c.ambiguity_ratio = 0.5;
        c.inference_cpus = Some(crate::affinity::CpuList::new(vec![crate::affinity::MAX_CPUS - 1]));
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("--inference-cpus 1023: CPU 1023 is not one this process may run on"), "{err}");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn inference_cpus_set_the_default_worker_count_and_split_the_cpus() {
        let allowed = crate::affinity::allowed().unwrap();
        let mut c = Config::for_paths("m", "d");
        let auto = crate::affinity::auto_network(&allowed, cores());
        assert_eq!(c.network_cpus, crate::affinity::NetworkCpus::Auto);
        assert_eq!(c.cpu_layout().unwrap().map(|l| (l.inference, l.network)), auto.map(|n| (allowed.clone(), n)));
        assert_eq!(c.workers(), cores());
        c.network_cpus = crate::affinity::NetworkCpus::All;
        assert_eq!(c.cpu_layout().unwrap(), None, "`all`: nothing pinned");
        assert_eq!(c.workers(), cores());
        c.inference_cpus = Some(allowed.clone());
        assert!(c.cpu_layout().unwrap_err().to_string().contains("takes every CPU"));
        if allowed.len() >= 2 {
            let last = allowed.nth_wrapping(allowed.len() - 1);
            c.inference_cpus = Some(last.clone());
            let layout = c.cpu_layout().unwrap().unwrap();
            assert_eq!((layout.inference, layout.network), (last.clone(), allowed.without(&last)));
            assert_eq!(c.workers(), 1, "one worker per CPU of the model's");
            c.workers = Some(3);
            assert_eq!(c.workers(), 3, "an explicit count wins");
            c.workers = None;
            c.network_cpus = crate::affinity::NetworkCpus::Auto;
            let layout = c.cpu_layout().unwrap().unwrap();
            assert_eq!(
                layout.network,
                allowed.without(&last),
                "with --inference-cpus, auto gives the network the rest"
            );
            c.inference_cpus = None;
            c.network_cpus = crate::affinity::NetworkCpus::List(allowed.nth_wrapping(0));
            let layout = c.cpu_layout().unwrap().unwrap();
            assert_eq!((layout.inference.clone(), layout.network), (allowed.clone(), allowed.nth_wrapping(0)));
            assert_eq!(c.workers(), allowed.len(), "the model keeps every CPU, the network's too");
        }
    }
}
