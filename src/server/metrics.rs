//! The server's Prometheus metrics.
//!
//! Each [`Metrics`] owns its own `PrometheusRecorder` and registers its series on it directly,
//! rather than installing a process-wide recorder: several servers can live in one process
//! (the tests start many) and each one's `/metrics` shows only its own traffic. Nothing here
//! touches the global `metrics` recorder, so an embedding program may install its own.
//!
//! A server serves several models, each with its own batcher: the series of a model's
//! batcher (forward, batch, queue, backend) are its [`ModelMetrics`], labelled
//! `model="<name>"`; the rest (HTTP, connections, streaming, `posecast_ready`) are the
//! server's. `posecast_ready` is 1 when every model is ready, as `/readyz` answers.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use metrics::{Counter, Gauge, Histogram, Key, KeyName, Label, Level, Metadata, Recorder, SharedString, Unit};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle, PrometheusRecorder};

use crate::config::ModelConfig;

pub const HTTP_REQUESTS: &str = "posecast_http_requests_total";
pub const HTTP_DURATION: &str = "posecast_http_request_duration_seconds";
pub const FORWARD_DURATION: &str = "posecast_forward_duration_seconds";
pub const BATCH_SIZE: &str = "posecast_batch_size";
pub const QUEUE_WAIT: &str = "posecast_queue_wait_seconds";
pub const QUEUE_DEPTH: &str = "posecast_queue_depth";
pub const QUEUE_CAPACITY: &str = "posecast_queue_capacity";
pub const QUEUE_REJECTIONS: &str = "posecast_queue_rejections_total";
pub const FORECASTS: &str = "posecast_forecasts_total";
pub const FORWARD_ERRORS: &str = "posecast_forward_errors_total";
pub const BACKEND_FALLBACKS: &str = "posecast_backend_fallbacks_total";
pub const READY: &str = "posecast_ready";
pub const MODEL_INFO: &str = "posecast_model_info";
pub const BACKEND_INFO: &str = "posecast_backend_info";
pub const CONNECTIONS_OPEN: &str = "posecast_connections_open";
pub const CONNECTIONS_CLOSED: &str = "posecast_connections_closed_total";
pub const STREAM_SESSIONS_OPEN: &str = "posecast_stream_sessions_open";
pub const STREAM_WATCHERS_OPEN: &str = "posecast_stream_watchers_open";
pub const STREAM_SESSIONS_CLOSED: &str = "posecast_stream_sessions_closed_total";
pub const STREAM_FRAMES: &str = "posecast_stream_frames_total";
pub const STREAM_FORECASTS: &str = "posecast_stream_forecasts_total";
pub const STREAM_DROPPED: &str = "posecast_stream_forecasts_dropped_total";
pub const STREAM_ERRORS: &str = "posecast_stream_errors_total";

const SECONDS_BUCKETS: &[f64] = &[0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0];

static METADATA: Metadata<'static> = Metadata::new(module_path!(), Level::INFO, Some(module_path!()));

/// The server's series, and the recorder every [`ModelMetrics`] registers on.
pub struct Metrics {
    recorder: PrometheusRecorder,
    handle: PrometheusHandle,
    ready: Gauge,
    /// Models registered ([`ModelMetrics::new`]) and, of those, ready now.
    models: AtomicUsize,
    models_ready: AtomicUsize,
    connections_open: Gauge,
    pub stream_sessions_open: Gauge,
    pub stream_watchers_open: Gauge,
    /// Frames a session took into its history.
    pub stream_frames: Counter,
    /// Forecasts a session sent to its client.
    pub stream_forecasts: Counter,
}

impl Metrics {
    pub fn new() -> Self {
        let builder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Full(HTTP_DURATION.into()), SECONDS_BUCKETS)
            .and_then(|b| b.set_buckets_for_metric(Matcher::Full(FORWARD_DURATION.into()), SECONDS_BUCKETS))
            .and_then(|b| b.set_buckets_for_metric(Matcher::Full(QUEUE_WAIT.into()), SECONDS_BUCKETS))
            .and_then(|b| b.set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS));
        // Only an empty bucket list is refused, and these are constants.
        let recorder = match builder {
            Ok(b) => b.build_recorder(),
            Err(_) => PrometheusBuilder::new().build_recorder(),
        };
        let describe = |name: &'static str, unit: Option<Unit>, help: &'static str, kind: char| {
            let (n, h) = (KeyName::from_const_str(name), SharedString::const_str(help));
            match kind {
                'c' => recorder.describe_counter(n, unit, h),
                'g' => recorder.describe_gauge(n, unit, h),
                _ => recorder.describe_histogram(n, unit, h),
            }
        };
        describe(HTTP_REQUESTS, None, "HTTP requests answered, by route, method and status.", 'c');
        describe(HTTP_DURATION, Some(Unit::Seconds), "HTTP request latency, by route.", 'h');
        describe(FORWARD_DURATION, Some(Unit::Seconds), "Model forward latency (one batch).", 'h');
        describe(BATCH_SIZE, None, "Sequences per model forward.", 'h');
        describe(QUEUE_WAIT, Some(Unit::Seconds), "Time from a request's submission to the start of its first forward.", 'h');
        describe(QUEUE_DEPTH, None, "Sequences queued for a forward.", 'g');
        describe(QUEUE_CAPACITY, None, "Sequences the queue holds at most (--queue).", 'g');
        describe(QUEUE_REJECTIONS, None, "Requests refused with 503 because the queue was full.", 'c');
        describe(FORECASTS, None, "Sequences forecast.", 'c');
        describe(FORWARD_ERRORS, None, "Failed forwards, by reason.", 'c');
        describe(BACKEND_FALLBACKS, None, "Switches to the CPU backend after a device failure.", 'c');
        describe(READY, None, "1 when the server accepts forecasts (/readyz is 200).", 'g');
        describe(MODEL_INFO, None, "The served model.", 'g');
        describe(BACKEND_INFO, None, "The backend and adapter in use (1), or used before (0).", 'g');
        describe(CONNECTIONS_OPEN, None, "Client connections open now (at most --max-connections).", 'g');
        describe(STREAM_SESSIONS_OPEN, None, "Streaming sessions (GET /v1/stream) open now (at most --max-sessions).", 'g');
        describe(
            STREAM_WATCHERS_OPEN,
            None,
            "Watchers of streaming sessions (GET /v1/stream/watch/{session}) open now; with the sessions, at most --max-sessions.",
            'g',
        );
        describe(
            STREAM_SESSIONS_CLOSED,
            None,
            "Streaming sessions ended, by reason: client (closed by it), idle_timeout, shutdown, error (the socket failed), too_many_sessions (refused with 503).",
            'c',
        );
        describe(STREAM_FRAMES, None, "Frames streaming sessions took into their history.", 'c');
        describe(STREAM_FORECASTS, None, "Forecasts sent to streaming clients.", 'c');
        describe(
            STREAM_DROPPED,
            None,
            "Streaming forecasts never sent, by reason: superseded (a newer one replaced it before a slow client read it), in_flight (a due frame replaced while it waited for the session's forecast in flight, or left waiting when the session ended), watch_lagged (messages a watcher of a session skipped, being too far behind).",
            'c',
        );
        describe(STREAM_ERRORS, None, "Error messages sent to streaming clients, by code.", 'c');
        describe(
            CONNECTIONS_CLOSED,
            None,
            "Client connections closed, by reason: closed (by either side), header_read_timeout, idle_timeout, too_many_connections (refused at once).",
            'c',
        );

        let key = |name: &'static str| Key::from_name(name);
        let m = Metrics {
            ready: recorder.register_gauge(&key(READY), &METADATA),
            models: AtomicUsize::new(0),
            models_ready: AtomicUsize::new(0),
            connections_open: recorder.register_gauge(&key(CONNECTIONS_OPEN), &METADATA),
            stream_sessions_open: recorder.register_gauge(&key(STREAM_SESSIONS_OPEN), &METADATA),
            stream_watchers_open: recorder.register_gauge(&key(STREAM_WATCHERS_OPEN), &METADATA),
            stream_frames: recorder.register_counter(&key(STREAM_FRAMES), &METADATA),
            stream_forecasts: recorder.register_counter(&key(STREAM_FORECASTS), &METADATA),
            handle: recorder.handle(),
            recorder,
        };
        m.ready.set(0.0);
        m.connections_open.set(0.0);
        m.stream_sessions_open.set(0.0);
        m.stream_watchers_open.set(0.0);
        m.stream_frames.absolute(0);
        m.stream_forecasts.absolute(0);
        for reason in ["superseded", "in_flight", "watch_lagged"] {
            m.stream_dropped(reason, 0);
        }
        m
    }

    /// `posecast_ready`: 1 when every registered model is ready.
    fn update_ready(&self) {
        let (ready, all) = (self.models_ready.load(Ordering::SeqCst), self.models.load(Ordering::SeqCst));
        self.ready.set(if all > 0 && ready == all { 1.0 } else { 0.0 });
    }

    /// Count one answered HTTP request. `route` is the matched route pattern (never the raw
    /// path, which would let clients create series without bound).
    pub fn http_request(&self, route: &str, method: &str, status: u16, seconds: f64) {
        let labels = vec![
            Label::new("route", route.to_string()),
            Label::new("method", method.to_string()),
            Label::new("status", status.to_string()),
        ];
        self.recorder.register_counter(&Key::from_parts(HTTP_REQUESTS, labels), &METADATA).increment(1);
        let key = Key::from_parts(HTTP_DURATION, vec![Label::new("route", route.to_string())]);
        self.recorder.register_histogram(&key, &METADATA).record(seconds);
    }

    pub fn connection_opened(&self) {
        self.connections_open.increment(1.0);
    }

    /// Count a connection's end. `reason` is `too_many_connections` for one refused at once
    /// (never counted as open), else why an open one closed.
    pub fn connection_closed(&self, reason: &'static str) {
        if reason != "too_many_connections" {
            self.connections_open.decrement(1.0);
        }
        let key = Key::from_parts(CONNECTIONS_CLOSED, vec![Label::new("reason", reason)]);
        self.recorder.register_counter(&key, &METADATA).increment(1);
    }

    /// Count `n` streaming forecasts dropped for `reason` (see [`STREAM_DROPPED`]).
    pub fn stream_dropped(&self, reason: &'static str, n: u64) {
        let key = Key::from_parts(STREAM_DROPPED, vec![Label::new("reason", reason)]);
        self.recorder.register_counter(&key, &METADATA).increment(n);
    }

    pub fn stream_session_closed(&self, reason: &'static str) {
        let key = Key::from_parts(STREAM_SESSIONS_CLOSED, vec![Label::new("reason", reason)]);
        self.recorder.register_counter(&key, &METADATA).increment(1);
    }

    pub fn stream_error(&self, code: &'static str) {
        let key = Key::from_parts(STREAM_ERRORS, vec![Label::new("code", code)]);
        self.recorder.register_counter(&key, &METADATA).increment(1);
    }

    /// The Prometheus text exposition of every series.
    pub fn render(&self) -> String {
        self.handle.render()
    }

    /// Fold recent histogram samples into their buckets, so memory stays flat between scrapes.
    pub fn upkeep(&self) {
        self.handle.run_upkeep();
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Metrics::new()
    }
}

/// One served model's series: those of its batcher, each labelled `model="<name>"`, on the
/// server's recorder.
pub struct ModelMetrics {
    server: Arc<Metrics>,
    /// The `model` label.
    name: String,
    ready: AtomicBool,
    pub forward_seconds: Histogram,
    pub batch_size: Histogram,
    pub queue_wait: Histogram,
    pub queue_depth: Gauge,
    pub queue_rejections: Counter,
    pub forecasts: Counter,
    pub fallbacks: Counter,
}

impl ModelMetrics {
    /// Register `model`'s series (its queue holds `queue_capacity` sequences) on `server`.
    pub fn new(server: &Arc<Metrics>, model: &ModelConfig, queue_capacity: usize) -> Self {
        let name = model.name.clone();
        let key = |metric: &'static str| Key::from_parts(metric, vec![Label::new("model", name.clone())]);
        let r = &server.recorder;
        let m = ModelMetrics {
            forward_seconds: r.register_histogram(&key(FORWARD_DURATION), &METADATA),
            batch_size: r.register_histogram(&key(BATCH_SIZE), &METADATA),
            queue_wait: r.register_histogram(&key(QUEUE_WAIT), &METADATA),
            queue_depth: r.register_gauge(&key(QUEUE_DEPTH), &METADATA),
            queue_rejections: r.register_counter(&key(QUEUE_REJECTIONS), &METADATA),
            forecasts: r.register_counter(&key(FORECASTS), &METADATA),
            fallbacks: r.register_counter(&key(BACKEND_FALLBACKS), &METADATA),
            ready: AtomicBool::new(false),
            server: server.clone(),
            name: name.clone(),
        };
        m.queue_depth.set(0.0);
        r.register_gauge(&key(QUEUE_CAPACITY), &METADATA).set(queue_capacity as f64);
        let labels = vec![
            Label::new("name", model.name.clone()),
            Label::new("input_n", model.input_n.to_string()),
            Label::new("output_n", model.output_n.to_string()),
            Label::new("fps", model.fps.to_string()),
        ];
        r.register_gauge(&Key::from_parts(MODEL_INFO, labels), &METADATA).set(1.0);
        server.models.fetch_add(1, Ordering::SeqCst);
        server.update_ready();
        m
    }

    fn labels(&self, more: Vec<Label>) -> Vec<Label> {
        let mut labels = vec![Label::new("model", self.name.clone())];
        labels.extend(more);
        labels
    }

    /// Mark `backend` on `adapter` as the one in use (1); a previous one drops to 0.
    pub fn set_backend(&self, backend: &str, adapter: &str, previous: Option<(&str, &str)>) {
        let gauge = |b: &str, a: &str| {
            let labels = self.labels(vec![Label::new("backend", b.to_string()), Label::new("adapter", a.to_string())]);
            self.server.recorder.register_gauge(&Key::from_parts(BACKEND_INFO, labels), &METADATA)
        };
        if let Some((b, a)) = previous {
            gauge(b, a).set(0.0);
        }
        gauge(backend, adapter).set(1.0);
    }

    /// This model's readiness; the server's `posecast_ready` follows all of them.
    pub fn set_ready(&self, ready: bool) {
        if self.ready.swap(ready, Ordering::SeqCst) != ready {
            if ready {
                self.server.models_ready.fetch_add(1, Ordering::SeqCst);
            } else {
                self.server.models_ready.fetch_sub(1, Ordering::SeqCst);
            }
        }
        self.server.update_ready();
    }

    pub fn forward_error(&self, reason: &'static str) {
        let key = Key::from_parts(FORWARD_ERRORS, self.labels(vec![Label::new("reason", reason)]));
        self.server.recorder.register_counter(&key, &METADATA).increment(1);
    }
}
