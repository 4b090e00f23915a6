//! What a run measured: client latencies, status codes and the server-side
//! stage timings the answers carry. Pure code, no I/O.

use std::collections::BTreeMap;
use std::time::Duration;

/// Server-side time of one answer, in milliseconds (floorloc.v1.Timings).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    pub decode: f64,
    pub queue: f64,
    pub encode: f64,
    pub aggregate: f64,
    pub fuse: f64,
    pub postprocess: f64,
    pub floorplan_encode: f64,
    pub total: f64,
}

impl StageTimes {
    fn add(&mut self, o: &StageTimes) {
        self.decode += o.decode;
        self.queue += o.queue;
        self.encode += o.encode;
        self.aggregate += o.aggregate;
        self.fuse += o.fuse;
        self.postprocess += o.postprocess;
        self.floorplan_encode += o.floorplan_encode;
        self.total += o.total;
    }

    fn scaled(&self, k: f64) -> StageTimes {
        StageTimes {
            decode: self.decode * k,
            queue: self.queue * k,
            encode: self.encode * k,
            aggregate: self.aggregate * k,
            fuse: self.fuse * k,
            postprocess: self.postprocess * k,
            floorplan_encode: self.floorplan_encode * k,
            total: self.total * k,
        }
    }
}

/// One finished request.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub latency: Duration,
    /// Canonical gRPC code name, e.g. "OK", "RESOURCE_EXHAUSTED".
    pub code: &'static str,
    pub message: Option<String>,
    pub server: Option<StageTimes>,
}

/// Accumulates outcomes; workers share one behind a mutex.
#[derive(Debug, Default)]
pub struct Recorder {
    ok_us: Vec<u64>,
    err_us: Vec<u64>,
    codes: BTreeMap<&'static str, u64>,
    first_message: BTreeMap<&'static str, String>,
    server_sum: StageTimes,
    server_n: u64,
    // Client latency minus the server's total: transport, (de)serialisation.
    outside_sum_ms: f64,
    pub client_skipped: u64,
    /// Open loop: how long after its planned time each request was sent.
    send_lag_us: Vec<u64>,
}

impl Recorder {
    pub fn send_lag(&mut self, lag: Duration) {
        self.send_lag_us.push(u64::try_from(lag.as_micros()).unwrap_or(u64::MAX));
    }

    /// Send lags of the open loop, sorted, in microseconds (empty when closed).
    pub fn sorted_send_lag(&self) -> Vec<u64> {
        let mut v = self.send_lag_us.clone();
        v.sort_unstable();
        v
    }

    pub fn record(&mut self, o: Outcome) {
        let us = u64::try_from(o.latency.as_micros()).unwrap_or(u64::MAX);
        *self.codes.entry(o.code).or_default() += 1;
        if o.code == "OK" {
            self.ok_us.push(us);
        } else {
            self.err_us.push(us);
            if let Some(m) = o.message {
                self.first_message.entry(o.code).or_insert(m);
            }
        }
        if let Some(s) = o.server {
            self.server_sum.add(&s);
            self.server_n += 1;
            self.outside_sum_ms += us as f64 / 1000.0 - s.total;
        }
    }

    pub fn done(&self) -> u64 {
        self.codes.values().sum()
    }

    pub fn errors(&self) -> u64 {
        self.err_us.len() as u64
    }

    pub fn codes(&self) -> &BTreeMap<&'static str, u64> {
        &self.codes
    }

    pub fn first_messages(&self) -> &BTreeMap<&'static str, String> {
        &self.first_message
    }

    /// Mean server stage times and mean time outside the server, over the
    /// answers that carried timings.
    pub fn server_means(&self) -> Option<(StageTimes, f64, u64)> {
        (self.server_n > 0).then(|| {
            let k = 1.0 / self.server_n as f64;
            (self.server_sum.scaled(k), self.outside_sum_ms * k, self.server_n)
        })
    }

    /// Latencies of OK answers and of errors, each sorted, in microseconds.
    pub fn sorted(&self) -> (Vec<u64>, Vec<u64>) {
        let mut ok = self.ok_us.clone();
        let mut err = self.err_us.clone();
        ok.sort_unstable();
        err.sort_unstable();
        (ok, err)
    }
}

/// Nearest-rank percentile of sorted samples: the smallest sample with at
/// least p % of the samples at or below it.
pub fn percentile(sorted: &[u64], p: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    Some(sorted[rank.clamp(1, sorted.len()) - 1])
}

pub fn mean(samples: &[u64]) -> Option<f64> {
    (!samples.is_empty()).then(|| samples.iter().map(|&v| v as f64).sum::<f64>() / samples.len() as f64)
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Bucket {
    /// Upper edge in milliseconds (inclusive).
    pub le_ms: f64,
    pub count: u64,
}

/// ghz's latency histogram: `n` equal-width buckets from the fastest to the
/// slowest sample, each labelled by its upper edge.
pub fn histogram(sorted: &[u64], n: usize) -> Vec<Bucket> {
    let (Some(&lo), Some(&hi)) = (sorted.first(), sorted.last()) else { return Vec::new() };
    let n = if hi == lo { 1 } else { n.max(1) };
    let width = (hi - lo) as f64 / n as f64;
    let mut counts = vec![0u64; n];
    for &v in sorted {
        let i = if width == 0.0 { 0 } else { (((v - lo) as f64) / width) as usize };
        counts[i.min(n - 1)] += 1;
    }
    counts
        .into_iter()
        .enumerate()
        .map(|(i, count)| Bucket { le_ms: (lo as f64 + width * (i + 1) as f64) / 1000.0, count })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile(&v, 50.0), Some(50));
        assert_eq!(percentile(&v, 90.0), Some(90));
        assert_eq!(percentile(&v, 99.0), Some(99));
        assert_eq!(percentile(&v, 100.0), Some(100));
        assert_eq!(percentile(&v, 0.0), Some(1));
        assert_eq!(percentile(&[7], 99.0), Some(7));
        assert_eq!(percentile(&[1, 2, 3, 4], 50.0), Some(2));
        assert_eq!(percentile(&[1, 2, 3, 4], 51.0), Some(3));
        assert_eq!(percentile(&[], 50.0), None);
    }

    #[test]
    fn histogram_spans_min_to_max() {
        let v: Vec<u64> = (0..=1000).step_by(10).map(|x| x * 10).collect(); // 0..10 ms
        let h = histogram(&v, 10);
        assert_eq!(h.len(), 10);
        assert_eq!(h.iter().map(|b| b.count).sum::<u64>(), v.len() as u64);
        assert!((h[9].le_ms - 10.0).abs() < 1e-9);
        assert!((h[0].le_ms - 1.0).abs() < 1e-9);
        // The maximum lands in the last bucket, not past it.
        assert!(h[9].count >= 1);
        assert_eq!(histogram(&[5000, 5000], 10), vec![Bucket { le_ms: 5.0, count: 2 }]);
        assert!(histogram(&[], 10).is_empty());
    }

    #[test]
    fn recorder_splits_codes_and_averages_server_times() {
        let mut r = Recorder::default();
        let st = |total| StageTimes { encode: 4.0, fuse: 2.0, total, ..Default::default() };
        r.record(Outcome { latency: Duration::from_millis(10), code: "OK", message: None, server: Some(st(8.0)) });
        r.record(Outcome { latency: Duration::from_millis(14), code: "OK", message: None, server: Some(st(12.0)) });
        let busy = |m: &str| Outcome {
            latency: Duration::from_micros(300),
            code: "RESOURCE_EXHAUSTED",
            message: Some(m.into()),
            server: None,
        };
        r.record(busy("queue full"));
        r.record(busy("second message"));
        assert_eq!(r.done(), 4);
        assert_eq!(r.errors(), 2);
        assert_eq!(r.codes()["OK"], 2);
        assert_eq!(r.codes()["RESOURCE_EXHAUSTED"], 2);
        assert_eq!(r.first_messages()["RESOURCE_EXHAUSTED"], "queue full");
        let (means, outside, n) = r.server_means().unwrap();
        assert_eq!(n, 2);
        assert!((means.total - 10.0).abs() < 1e-9);
        assert!((means.encode - 4.0).abs() < 1e-9);
        assert!((outside - 2.0).abs() < 1e-9);
        let (ok, err) = r.sorted();
        assert_eq!(ok, vec![10_000, 14_000]);
        assert_eq!(err, vec![300, 300]);
    }
}
