//! Prometheus metrics for `GET /metrics`.
//!
//! One registry per server (not the process-global default), so tests can run several servers in
//! one process without clashing registrations.

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounter, IntCounterVec, IntGauge, Opts, Registry,
    TextEncoder,
};

/// Latency buckets in seconds, dense around one frame's time (tens of milliseconds).
const LATENCY_BUCKETS: &[f64] = &[
    0.001, 0.0025, 0.005, 0.01, 0.02, 0.03, 0.04, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0,
    10.0,
];

/// Every metric the server records.
pub struct Metrics {
    registry: Registry,
    /// Requests by route template, method and status.
    pub http_requests: IntCounterVec,
    /// Request latency by route template (WebSocket routes: the upgrade only).
    pub http_duration: HistogramVec,
    /// Time per stage of one frame: queue wait, decode, the core's stages, encode.
    pub frame_stage: HistogramVec,
    /// Frames waiting for a worker right now.
    pub queue_depth: IntGauge,
    /// Frames refused because the queue was full (answered 503).
    pub queue_rejected: IntCounter,
    /// Frames received on WebSocket streams.
    pub stream_frames: IntCounter,
    /// Frames a `latest`-policy stream dropped because a newer one arrived first.
    pub stream_dropped: IntCounter,
    /// Open WebSocket streams.
    pub streams_active: IntGauge,
}

impl Metrics {
    pub fn new() -> Result<Metrics, prometheus::Error> {
        let registry = Registry::new_custom(Some("derain".to_owned()), None)?;
        let http_requests = IntCounterVec::new(
            Opts::new(
                "http_requests_total",
                "HTTP requests by route, method and status",
            ),
            &["route", "method", "status"],
        )?;
        let http_duration = HistogramVec::new(
            HistogramOpts::new(
                "http_request_duration_seconds",
                "HTTP request latency by route (WebSocket: the upgrade only)",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["route"],
        )?;
        let frame_stage = HistogramVec::new(
            HistogramOpts::new(
                "frame_stage_seconds",
                "Time per frame by stage: queue, decode, preprocess, derain, steer_derained, \
                 steer_raw, encode, and inference (the core's whole run)",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )?;
        let queue_depth = IntGauge::new("queue_depth", "Frames waiting for an inference worker")?;
        let queue_rejected = IntCounter::new(
            "queue_rejected_total",
            "Frames refused with 503 because the queue was full",
        )?;
        let stream_frames = IntCounter::new(
            "stream_frames_total",
            "Frames received on WebSocket streams",
        )?;
        let stream_dropped = IntCounter::new(
            "stream_dropped_frames_total",
            "Stale frames dropped by latest-policy WebSocket streams",
        )?;
        let streams_active = IntGauge::new("streams_active", "Open WebSocket streams")?;

        registry.register(Box::new(http_requests.clone()))?;
        registry.register(Box::new(http_duration.clone()))?;
        registry.register(Box::new(frame_stage.clone()))?;
        registry.register(Box::new(queue_depth.clone()))?;
        registry.register(Box::new(queue_rejected.clone()))?;
        registry.register(Box::new(stream_frames.clone()))?;
        registry.register(Box::new(stream_dropped.clone()))?;
        registry.register(Box::new(streams_active.clone()))?;

        Ok(Metrics {
            registry,
            http_requests,
            http_duration,
            frame_stage,
            queue_depth,
            queue_rejected,
            stream_frames,
            stream_dropped,
            streams_active,
        })
    }

    /// Records one stage's duration.
    pub fn observe_stage(&self, stage: &str, duration: std::time::Duration) {
        self.frame_stage
            .with_label_values(&[stage])
            .observe(duration.as_secs_f64());
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> Result<String, prometheus::Error> {
        let mut buffer = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut buffer)?;
        String::from_utf8(buffer).map_err(|err| prometheus::Error::Msg(err.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_recorded_values_in_text_format() {
        let metrics = Metrics::new().unwrap();
        metrics
            .http_requests
            .with_label_values(&["/derain", "POST", "200"])
            .inc();
        metrics.queue_depth.set(3);
        metrics.observe_stage("derain", std::time::Duration::from_millis(40));
        let text = metrics.render().unwrap();
        assert!(text.contains(
            r#"derain_http_requests_total{method="POST",route="/derain",status="200"} 1"#
        ));
        assert!(text.contains("derain_queue_depth 3"));
        assert!(text.contains(r#"derain_frame_stage_seconds_count{stage="derain"} 1"#));
    }
}
