//! Command line and its validation into a [`Plan`]: every run is bounded in
//! count and in time before it starts.

use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

use crate::frames::{FrameForm, RawFormat};

/// The longest run allowed, whatever is asked.
pub const MAX_DURATION: Duration = Duration::from_secs(600);
/// The time bound of a run that names none.
pub const DEFAULT_DURATION: Duration = Duration::from_secs(60);
/// The request count of a run that names neither a count nor a duration.
pub const DEFAULT_REQUESTS: u64 = 200;
/// Largest --frame-side (the server's default frame limit is 4096 a side).
pub const MAX_FRAME_SIDE: u32 = 4096;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Localize, one frame per call.
    Unary,
    /// LocalizeStream in SINGLE mode: one long-lived stream per worker.
    Stream,
    /// LocalizeStream in SEQUENCE mode: each frame with the stream's last
    /// frames as context, sent in file-name order.
    Sequence,
}

/// Load generator for floorloc's gRPC API, ghz-style report. Sends to
/// loopback only.
#[derive(Debug, Parser)]
#[command(name = "floorloc-loadtest", version)]
pub struct Args {
    /// Server address: http://HOST:PORT with HOST in 127.0.0.0/8, ::1 or
    /// localhost. Anything else is refused.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    pub target: String,

    #[arg(long, value_enum, default_value_t = Mode::Unary)]
    pub mode: Mode,

    /// Closed loop: workers, each with one request outstanding. Open loop
    /// (--rate): streams the frames are spread over (stream and sequence
    /// modes); ignored by unary open loop but for the connection spread.
    #[arg(long, default_value_t = 1)]
    pub concurrency: usize,

    /// Open loop: start this many requests per second whatever the answers.
    /// Latency counts from the planned send time, so server queueing cannot
    /// hide behind a slow client. Without it: closed loop.
    #[arg(long)]
    pub rate: Option<f64>,

    /// Stop after this many measured requests (frames). Default 200 unless
    /// --duration is given.
    #[arg(long)]
    pub requests: Option<u64>,

    /// Stop after this long: 30s, 500ms, 2m or plain seconds. At most 10m;
    /// 60s when not given.
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<Duration>,

    /// Deadline of each request (sent to the server as grpc-timeout too).
    #[arg(long, value_parser = parse_duration, default_value = "10s")]
    pub timeout: Duration,

    /// Open loop: most requests outstanding at once. Planned sends beyond
    /// it are not sent and are counted as client_skipped.
    #[arg(long, default_value_t = 512)]
    pub max_in_flight: usize,

    /// HTTP/2 connections the workers are spread over.
    #[arg(long, default_value_t = 1)]
    pub connections: usize,

    /// Requests sent one by one before measuring, not counted.
    #[arg(long, default_value_t = 0)]
    pub warmup: u64,

    /// Folder of frames (.jpg, .jpeg, .png, used in name order). Default:
    /// models/sloft-tiny/fixtures/*.jpg, else examples/demo/frames.
    #[arg(long)]
    pub frames: Option<PathBuf>,

    /// Send each frame as raw pixels (decoded once before the run, RGB8
    /// unless --raw-format says otherwise), which the server does not have
    /// to decode, instead of its file's bytes.
    #[arg(long)]
    pub raw: bool,

    /// With --raw: the pixel format.
    #[arg(long, value_enum, default_value = "rgb8")]
    pub raw_format: RawFormat,

    /// Resize each frame once before the run so that its longer side is this
    /// many pixels (the shipped model's input: 128); without --raw it is
    /// sent re-encoded (JPEG quality 90, or PNG).
    #[arg(long)]
    pub frame_side: Option<u32>,

    #[arg(long, default_value = "demo")]
    pub building: String,

    #[arg(long, default_value = "1")]
    pub floor: String,

    /// Register this floorplan image (PNG or JPEG) as --building/--floor
    /// before the run; needs --ppm.
    #[arg(long)]
    pub put_floorplan: Option<PathBuf>,

    /// Pixels per meter of --put-floorplan.
    #[arg(long)]
    pub ppm: Option<f64>,

    /// Frames aggregated per answer: sequence mode 1..7 (default 7); stream
    /// mode 0 or 1.
    #[arg(long)]
    pub sequence_length: Option<u32>,

    /// Ask for this many candidates per answer (server-side cost).
    #[arg(long, default_value_t = 0)]
    pub top_k: u32,

    /// Ask for a heatmap picture of this size per answer.
    #[arg(long, default_value_t = 0)]
    pub heatmap_size: u32,

    /// Bearer token, when the server checks tokens.
    #[arg(long, env = "FLOORLOC_TOKEN", hide_env_values = true)]
    pub token: Option<String>,

    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,

    /// No progress line.
    #[arg(long)]
    pub quiet: bool,
}

/// A validated run.
#[derive(Debug, Clone)]
pub struct Plan {
    pub target: String,
    pub mode: Mode,
    pub concurrency: usize,
    pub rate: Option<f64>,
    pub requests: Option<u64>,
    pub duration: Duration,
    pub timeout: Duration,
    pub max_in_flight: usize,
    pub connections: usize,
    pub warmup: u64,
    pub frames: Option<PathBuf>,
    pub frame_form: FrameForm,
    pub building: String,
    pub floor: String,
    pub put_floorplan: Option<(PathBuf, f64)>,
    pub sequence_length: u32,
    pub top_k: u32,
    pub heatmap_size: u32,
    pub token: Option<String>,
    pub json: bool,
    pub quiet: bool,
}

impl Args {
    pub fn plan(self) -> Result<Plan, String> {
        if !(1..=1024).contains(&self.concurrency) {
            return Err(format!("--concurrency {}: must be 1..=1024", self.concurrency));
        }
        if !(1..=64).contains(&self.connections) {
            return Err(format!("--connections {}: must be 1..=64", self.connections));
        }
        if let Some(r) = self.rate {
            if !(r.is_finite() && r > 0.0 && r <= 100_000.0) {
                return Err(format!("--rate {r}: must be > 0 and <= 100000 requests/s"));
            }
        }
        if let Some(n) = self.requests {
            if !(1..=10_000_000).contains(&n) {
                return Err(format!("--requests {n}: must be 1..=10000000"));
            }
        }
        if let Some(d) = self.duration {
            if d.is_zero() || d > MAX_DURATION {
                return Err(format!("--duration {d:?}: must be > 0 and <= 10m"));
            }
        }
        if self.timeout.is_zero() || self.timeout > Duration::from_secs(120) {
            return Err(format!("--timeout {:?}: must be > 0 and <= 120s", self.timeout));
        }
        if !(1..=100_000).contains(&self.max_in_flight) {
            return Err(format!("--max-in-flight {}: must be 1..=100000", self.max_in_flight));
        }
        if self.warmup > 10_000 {
            return Err(format!("--warmup {}: must be <= 10000", self.warmup));
        }
        if self.building.is_empty() || self.floor.is_empty() {
            return Err("--building and --floor must not be empty".into());
        }
        let put_floorplan = match (self.put_floorplan, self.ppm) {
            (Some(p), Some(ppm)) if ppm.is_finite() && ppm > 0.0 => Some((p, ppm)),
            (Some(_), Some(ppm)) => return Err(format!("--ppm {ppm}: must be > 0 and finite")),
            (Some(_), None) => return Err("--put-floorplan needs --ppm (pixels per meter of the image)".into()),
            (None, Some(_)) => return Err("--ppm is only used with --put-floorplan".into()),
            (None, None) => None,
        };
        let sequence_length = match (self.mode, self.sequence_length) {
            (Mode::Sequence, None) => 7,
            (Mode::Sequence, Some(n)) if (1..=7).contains(&n) => n,
            (Mode::Sequence, Some(n)) => return Err(format!("--sequence-length {n}: must be 1..=7")),
            (Mode::Stream, None) => 1,
            (Mode::Stream, Some(n)) if n <= 1 => n,
            (Mode::Stream, Some(n)) => {
                return Err(format!("--sequence-length {n}: stream (SINGLE) mode takes 0 or 1; use --mode sequence"))
            }
            (Mode::Unary, None) => 0,
            (Mode::Unary, Some(_)) => return Err("--sequence-length needs --mode stream or sequence".into()),
        };
        if let Some(side) = self.frame_side {
            if !(1..=MAX_FRAME_SIDE).contains(&side) {
                return Err(format!("--frame-side {side}: must be 1..={MAX_FRAME_SIDE}"));
            }
        }
        let requests = match (self.requests, self.duration) {
            (None, None) => Some(DEFAULT_REQUESTS),
            (r, _) => r,
        };
        Ok(Plan {
            target: self.target,
            mode: self.mode,
            concurrency: self.concurrency,
            rate: self.rate,
            requests,
            duration: self.duration.unwrap_or(DEFAULT_DURATION),
            timeout: self.timeout,
            max_in_flight: self.max_in_flight,
            connections: self.connections,
            warmup: self.warmup,
            frames: self.frames,
            frame_form: FrameForm { raw: self.raw.then_some(self.raw_format), side: self.frame_side },
            building: self.building,
            floor: self.floor,
            put_floorplan,
            sequence_length,
            top_k: self.top_k,
            heatmap_size: self.heatmap_size,
            token: self.token,
            json: self.json,
            quiet: self.quiet,
        })
    }
}

/// `500ms`, `30s`, `2m`, `1.5s` or plain seconds.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let s = s.trim();
    let (num, unit) = match s.find(|c: char| c.is_ascii_alphabetic()) {
        Some(i) => s.split_at(i),
        None => (s, "s"),
    };
    let value: f64 = num.trim().parse().map_err(|_| format!("{s:?} is not a duration (e.g. 30s, 500ms, 2m)"))?;
    let seconds = match unit {
        "ms" => value / 1000.0,
        "s" => value,
        "m" => value * 60.0,
        _ => return Err(format!("{s:?}: unit must be ms, s or m")),
    };
    if !(seconds.is_finite() && (0.0..=86_400.0).contains(&seconds)) {
        return Err(format!("{s:?} is out of range"));
    }
    Ok(Duration::from_secs_f64(seconds))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(args: &[&str]) -> Result<Plan, String> {
        let mut v = vec!["floorloc-loadtest"];
        v.extend_from_slice(args);
        Args::try_parse_from(v).map_err(|e| e.to_string())?.plan()
    }

    #[test]
    fn defaults_are_bounded() {
        let p = plan(&[]).unwrap();
        assert_eq!(p.mode, Mode::Unary);
        assert_eq!(p.requests, Some(DEFAULT_REQUESTS));
        assert_eq!(p.duration, DEFAULT_DURATION);
        assert_eq!(p.rate, None);
        assert_eq!((p.building.as_str(), p.floor.as_str()), ("demo", "1"));
        // A duration alone lifts the default count.
        let p = plan(&["--duration", "5s"]).unwrap();
        assert_eq!((p.requests, p.duration), (None, Duration::from_secs(5)));
    }

    #[test]
    fn durations_parse() {
        assert_eq!(parse_duration("500ms").unwrap(), Duration::from_millis(500));
        assert_eq!(parse_duration("2m").unwrap(), Duration::from_secs(120));
        assert_eq!(parse_duration("1.5s").unwrap(), Duration::from_millis(1500));
        assert_eq!(parse_duration("7").unwrap(), Duration::from_secs(7));
        assert!(parse_duration("5h").is_err());
        assert!(parse_duration("-1s").is_err());
        assert!(parse_duration("fast").is_err());
    }

    #[test]
    fn limits_are_enforced() {
        assert!(plan(&["--concurrency", "0"]).is_err());
        assert!(plan(&["--concurrency", "5000"]).is_err());
        assert!(plan(&["--rate", "0"]).is_err());
        assert!(plan(&["--rate", "NaN"]).is_err());
        assert!(plan(&["--requests", "0"]).is_err());
        assert!(plan(&["--duration", "11m"]).is_err());
        assert!(plan(&["--duration", "0s"]).is_err());
        assert!(plan(&["--connections", "0"]).is_err());
        assert!(plan(&["--timeout", "0s"]).is_err());
        assert!(plan(&["--building", ""]).is_err());
        assert!(plan(&["--rate", "50", "--concurrency", "4"]).is_ok());
    }

    #[test]
    fn sequence_length_follows_the_mode() {
        assert_eq!(plan(&["--mode", "sequence"]).unwrap().sequence_length, 7);
        assert_eq!(plan(&["--mode", "sequence", "--sequence-length", "3"]).unwrap().sequence_length, 3);
        assert!(plan(&["--mode", "sequence", "--sequence-length", "8"]).is_err());
        assert!(plan(&["--mode", "sequence", "--sequence-length", "0"]).is_err());
        assert_eq!(plan(&["--mode", "stream"]).unwrap().sequence_length, 1);
        assert!(plan(&["--mode", "stream", "--sequence-length", "4"]).is_err());
        assert!(plan(&["--sequence-length", "2"]).is_err());
    }

    #[test]
    fn put_floorplan_needs_a_scale() {
        assert!(plan(&["--put-floorplan", "plan.png"]).unwrap_err().contains("--ppm"));
        assert!(plan(&["--ppm", "20"]).is_err());
        assert!(plan(&["--put-floorplan", "plan.png", "--ppm", "-1"]).is_err());
        let p = plan(&["--put-floorplan", "plan.png", "--ppm", "20"]).unwrap();
        assert_eq!(p.put_floorplan, Some((PathBuf::from("plan.png"), 20.0)));
    }
}
