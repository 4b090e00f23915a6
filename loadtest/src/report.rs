//! The summary of a run, as ghz-style text or as one JSON object.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::time::Duration;

use serde::Serialize;

use crate::args::{Mode, Plan};
use crate::stats::{histogram, mean, percentile, Bucket, Recorder, StageTimes};

#[derive(Debug, Serialize)]
pub struct Latency {
    pub min: f64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

impl Latency {
    fn of(sorted_us: &[u64]) -> Option<Latency> {
        let ms = |p: f64| percentile(sorted_us, p).map_or(0.0, |v| v as f64 / 1000.0);
        Some(Latency {
            min: *sorted_us.first()? as f64 / 1000.0,
            mean: mean(sorted_us)? / 1000.0,
            p50: ms(50.0),
            p90: ms(90.0),
            p95: ms(95.0),
            p99: ms(99.0),
            max: *sorted_us.last()? as f64 / 1000.0,
        })
    }
}

#[derive(Debug, Serialize)]
pub struct ServerTimings {
    /// Answers that carried timings.
    pub answers: u64,
    /// Mean per stage, milliseconds.
    pub mean_ms: StageTimes,
    /// Mean client latency minus the server's total: transport and
    /// (de)serialisation on both sides.
    pub outside_server_ms: f64,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub target: String,
    pub mode: Mode,
    pub loop_kind: &'static str,
    pub concurrency: usize,
    pub connections: usize,
    pub offered_rate: Option<f64>,
    pub sequence_length: u32,
    pub frames: usize,
    /// "encoded" (the files' PNG / JPEG bytes), "raw_rgb8" or "raw_nv12".
    pub frame_format: &'static str,
    /// The longer side the frames were resized to before the run, if asked.
    pub frame_side: Option<u32>,
    /// Mean image bytes per frame.
    pub frame_bytes: f64,
    pub count: u64,
    pub ok: u64,
    pub errors: u64,
    pub client_skipped: u64,
    pub duration_s: f64,
    /// Finished requests per second (every code).
    pub rate: f64,
    /// OK answers per second.
    pub ok_rate: f64,
    /// Latency of OK answers, milliseconds.
    pub latency_ms: Option<Latency>,
    /// Latency of failed requests (how fast a refusal comes back).
    pub error_latency_ms: Option<Latency>,
    /// Open loop: how late after its planned time the generator sent each
    /// request (part of every latency above, as latencies count from the
    /// planned time).
    pub send_lag_ms: Option<Latency>,
    pub histogram: Vec<Bucket>,
    pub status_codes: BTreeMap<&'static str, u64>,
    /// The first message seen for each failing code.
    pub error_messages: BTreeMap<&'static str, String>,
    pub server_timings: Option<ServerTimings>,
    pub floorplan_put_ms: Option<StageTimes>,
}

impl Report {
    pub fn new(
        plan: &Plan,
        (frames, frame_bytes): (usize, f64),
        rec: &Recorder,
        elapsed: Duration,
        put: Option<StageTimes>,
    ) -> Report {
        let (ok, err) = rec.sorted();
        let secs = elapsed.as_secs_f64().max(1e-9);
        Report {
            target: plan.target.clone(),
            mode: plan.mode,
            loop_kind: if plan.rate.is_some() { "open" } else { "closed" },
            concurrency: plan.concurrency,
            connections: plan.connections,
            offered_rate: plan.rate,
            sequence_length: plan.sequence_length,
            frames,
            frame_format: plan.frame_form.label(),
            frame_side: plan.frame_form.side,
            frame_bytes,
            count: rec.done(),
            ok: ok.len() as u64,
            errors: rec.errors(),
            client_skipped: rec.client_skipped,
            duration_s: secs,
            rate: rec.done() as f64 / secs,
            ok_rate: ok.len() as f64 / secs,
            latency_ms: Latency::of(&ok),
            error_latency_ms: Latency::of(&err),
            send_lag_ms: Latency::of(&rec.sorted_send_lag()),
            histogram: histogram(&ok, 10),
            status_codes: rec.codes().clone(),
            error_messages: rec.first_messages().clone(),
            server_timings: rec.server_means().map(|(mean_ms, outside_server_ms, answers)| ServerTimings {
                answers,
                mean_ms,
                outside_server_ms,
            }),
            floorplan_put_ms: put,
        }
    }

    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = self.write_text(&mut s);
        s
    }

    fn write_text(&self, s: &mut String) -> std::fmt::Result {
        writeln!(s, "\nSummary:")?;
        writeln!(s, "  Target:\t{}", self.target)?;
        let mode = match self.mode {
            Mode::Unary => "unary (Localize)".to_owned(),
            Mode::Stream => "stream (LocalizeStream SINGLE)".to_owned(),
            Mode::Sequence => format!("sequence (LocalizeStream SEQUENCE, length {})", self.sequence_length),
        };
        writeln!(s, "  Mode:\t\t{mode}, {} loop", self.loop_kind)?;
        let side = self.frame_side.map(|n| format!(", longer side {n}")).unwrap_or_default();
        writeln!(s, "  Frames:\t{} {}{side}, {:.0} bytes each", self.frames, self.frame_format, self.frame_bytes)?;
        match self.offered_rate {
            Some(r) => writeln!(s, "  Offered:\t{r:.1} req/s over {} streams/workers", self.concurrency)?,
            None => writeln!(s, "  Concurrency:\t{}", self.concurrency)?,
        }
        writeln!(s, "  Count:\t{}", self.count)?;
        writeln!(s, "  Total:\t{:.2} s", self.duration_s)?;
        writeln!(s, "  Requests/sec:\t{:.2} ({:.2} OK/s)", self.rate, self.ok_rate)?;
        if self.client_skipped > 0 {
            writeln!(s, "  Skipped:\t{} (client in-flight cap)", self.client_skipped)?;
        }
        if let Some(l) = &self.latency_ms {
            writeln!(s, "  Slowest:\t{:.2} ms", l.max)?;
            writeln!(s, "  Fastest:\t{:.2} ms", l.min)?;
            writeln!(s, "  Average:\t{:.2} ms", l.mean)?;
        }
        if !self.histogram.is_empty() {
            writeln!(s, "\nResponse time histogram (OK):")?;
            let top = self.histogram.iter().map(|b| b.count).max().unwrap_or(1).max(1);
            for b in &self.histogram {
                let bar = "∎".repeat(((b.count * 40).div_ceil(top)) as usize);
                writeln!(s, "  {:>9.3} [{:>6}]\t|{bar}", b.le_ms, b.count)?;
            }
        }
        if let Some(l) = &self.latency_ms {
            writeln!(s, "\nLatency distribution (OK):")?;
            for (p, v) in [("50", l.p50), ("90", l.p90), ("95", l.p95), ("99", l.p99)] {
                writeln!(s, "  {p} % in {v:.2} ms")?;
            }
            writeln!(s, "  max  in {:.2} ms", l.max)?;
        }
        if let Some(l) = &self.error_latency_ms {
            writeln!(s, "\nLatency of failed requests: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms", l.p50, l.p99, l.max)?;
        }
        if let Some(l) = &self.send_lag_ms {
            writeln!(
                s,
                "Sent after the planned time (in every latency): p50 {:.3} ms, p99 {:.3} ms, max {:.2} ms",
                l.p50, l.p99, l.max
            )?;
        }
        writeln!(s, "\nStatus code distribution:")?;
        for (code, n) in &self.status_codes {
            writeln!(s, "  [{code}]\t{n} responses")?;
        }
        for (code, m) in &self.error_messages {
            writeln!(s, "  {code}: {m}")?;
        }
        if let Some(t) = &self.server_timings {
            let m = &t.mean_ms;
            writeln!(s, "\nServer-side timings (mean of {} answers, ms):", t.answers)?;
            writeln!(
                s,
                "  decode {:.2}  queue {:.2}  encode {:.2}  aggregate {:.2}  fuse {:.2}  postprocess {:.2}  \
                 floorplan_encode {:.2}  total {:.2}",
                m.decode, m.queue, m.encode, m.aggregate, m.fuse, m.postprocess, m.floorplan_encode, m.total
            )?;
            writeln!(s, "  outside the server (client latency - total): {:.2}", t.outside_server_ms)?;
        }
        if let Some(p) = &self.floorplan_put_ms {
            writeln!(s, "\nPutFloorplan: floorplan_encode {:.2} ms, total {:.2} ms", p.floorplan_encode, p.total)?;
        }
        Ok(())
    }
}
