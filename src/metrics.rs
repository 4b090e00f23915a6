//! Every metric, built once against a private registry (tests run several
//! servers in one process). Units are in the names; labels are bounded
//! (never a building id). The gRPC names follow go-grpc-prometheus so
//! existing dashboards work.

use prometheus::{
    exponential_buckets, Encoder, Histogram, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge,
    IntGaugeVec, Opts, Registry, TextEncoder,
};

pub struct Metrics {
    registry: Registry,
    pub grpc_started: IntCounterVec,
    pub grpc_handled: IntCounterVec,
    pub grpc_handling_seconds: HistogramVec,
    pub stage_seconds: HistogramVec,
    pub queue_depth: IntGauge,
    pub in_flight: IntGauge,
    pub rejected: IntCounterVec,
    pub batch_size: Histogram,
    pub sessions_active: IntGauge,
    pub cache_hits: IntCounter,
    pub cache_misses: IntCounter,
    pub cache_bytes: IntGauge,
    pub cache_entries: IntGauge,
    pub token_loads: IntCounterVec,
    pub floorplans: IntGauge,
    pub peak_probability: Histogram,
    pub radius_68_meters: Histogram,
    pub yaw_std_degrees: Histogram,
    pub ambiguous: IntCounter,
    pub errors: IntCounterVec,
    pub model_info: IntGaugeVec,
}

/// Stage names of `floorloc_stage_duration_seconds`.
pub mod stage {
    pub const DECODE: &str = "decode";
    pub const QUEUE: &str = "queue";
    pub const IMAGE_ENCODER: &str = "image_encoder";
    pub const SEQUENCE_AGGREGATOR: &str = "sequence_aggregator";
    pub const FUSION: &str = "fusion";
    pub const POSTPROCESS: &str = "postprocess";
    pub const FLOORPLAN_ENCODER: &str = "floorplan_encoder";
}

fn buckets(start: f64, factor: f64, count: usize) -> Vec<f64> {
    exponential_buckets(start, factor, count).unwrap_or_default()
}

impl Metrics {
    pub fn new() -> Self {
        let registry = Registry::new();
        macro_rules! reg {
            ($m:expr) => {{
                let m = $m.expect("metric definitions are static and valid");
                registry.register(Box::new(m.clone())).expect("metric names are unique");
                m
            }};
        }
        let grpc = ["grpc_service", "grpc_method", "grpc_type"];
        let latency = buckets(0.0005, 2.0, 16); // 0.5 ms .. 16 s
        Metrics {
            grpc_started: reg!(IntCounterVec::new(
                Opts::new("grpc_server_started_total", "RPCs started on the server."),
                &grpc
            )),
            grpc_handled: reg!(IntCounterVec::new(
                Opts::new("grpc_server_handled_total", "RPCs completed on the server, by status code."),
                &["grpc_service", "grpc_method", "grpc_type", "grpc_code"]
            )),
            grpc_handling_seconds: reg!(HistogramVec::new(
                HistogramOpts::new(
                    "grpc_server_handling_seconds",
                    "RPC latency until the last message (streams: their whole life)."
                )
                .buckets(latency.clone()),
                &grpc
            )),
            stage_seconds: reg!(HistogramVec::new(
                HistogramOpts::new("floorloc_stage_duration_seconds", "Time per request in each stage.")
                    .buckets(buckets(0.0001, 2.0, 18)),
                &["stage"]
            )),
            queue_depth: reg!(IntGauge::new("floorloc_inference_queue_depth", "Jobs waiting for a worker.")),
            in_flight: reg!(IntGauge::new(
                "floorloc_inference_in_flight",
                "Admitted frames and floorplans not yet answered (decode, queue, compute)."
            )),
            rejected: reg!(IntCounterVec::new(
                Opts::new("floorloc_inference_rejected_total", "Work refused or dropped, by reason."),
                &["reason"]
            )),
            batch_size: reg!(Histogram::with_opts(
                HistogramOpts::new("floorloc_inference_batch_size", "Frames run together by a worker.")
                    .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0])
            )),
            sessions_active: reg!(IntGauge::new("floorloc_sessions_active", "Open LocalizeStream streams.")),
            cache_hits: reg!(IntCounter::new(
                "floorloc_token_cache_hits_total",
                "Floorplan token lookups served from memory."
            )),
            cache_misses: reg!(IntCounter::new(
                "floorloc_token_cache_misses_total",
                "Floorplan token lookups not in memory (then loaded from disk or encoded)."
            )),
            cache_bytes: reg!(IntGauge::new("floorloc_token_cache_bytes", "Bytes of floorplan tokens held in memory.")),
            cache_entries: reg!(IntGauge::new(
                "floorloc_token_cache_entries",
                "Floorplans whose tokens are in memory."
            )),
            token_loads: reg!(IntCounterVec::new(
                Opts::new(
                    "floorloc_token_loads_total",
                    "Floorplan tokens produced on a cache miss or a put, by source (disk, encode)."
                ),
                &["source"]
            )),
            floorplans: reg!(IntGauge::new("floorloc_floorplans", "Registered floorplans.")),
            peak_probability: reg!(Histogram::with_opts(
                HistogramOpts::new("floorloc_confidence_peak_probability", "Heatmap peak probability of answers.")
                    .buckets(buckets(0.001, 2.0, 10))
            )),
            radius_68_meters: reg!(Histogram::with_opts(
                HistogramOpts::new("floorloc_confidence_radius_68_meters", "68 % position radius of answers.")
                    .buckets(vec![0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0])
            )),
            yaw_std_degrees: reg!(Histogram::with_opts(
                HistogramOpts::new("floorloc_confidence_yaw_std_degrees", "Yaw standard deviation of answers.")
                    .buckets(vec![2.0, 5.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0, 180.0])
            )),
            ambiguous: reg!(IntCounter::new("floorloc_ambiguous_answers_total", "Answers flagged ambiguous.")),
            errors: reg!(IntCounterVec::new(
                Opts::new("floorloc_errors_total", "Errors answered, by type."),
                &["error_type"]
            )),
            model_info: reg!(IntGaugeVec::new(
                Opts::new("floorloc_model_info", "The loaded model (value 1)."),
                &["model"]
            )),
            registry,
        }
    }

    pub fn observe_stage(&self, stage: &str, seconds: f64) {
        self.stage_seconds.with_label_values(&[stage]).observe(seconds);
    }

    /// Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut out = Vec::new();
        // Encoding into a Vec cannot fail for well-formed families.
        let _ = TextEncoder::new().encode(&self.registry.gather(), &mut out);
        String::from_utf8(out).unwrap_or_default()
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_with_units_in_names() {
        let m = Metrics::new();
        m.observe_stage(stage::FUSION, 0.01);
        m.grpc_handled.with_label_values(&["floorloc.v1.LocalizationService", "Localize", "unary", "OK"]).inc();
        let text = m.render();
        assert!(text.contains("floorloc_stage_duration_seconds_bucket{stage=\"fusion\""));
        assert!(text.contains("grpc_server_handled_total{grpc_code=\"OK\""));
    }
}
