//! The HTTP server: `posecast serve`.
//!
//! - [`Server`]: the state (model, [`batcher::Batcher`], metrics, options), its [`Router`]
//!   and [`Server::serve`] with graceful shutdown.
//! - Handlers are thin: check, parse with [`crate::forecast::parse_request`] (the same code as
//!   `posecast predict`), submit to the batcher, answer with [`crate::forecast::Prepared::response`].
//! - [`error::ApiError`] maps every failure to its status and JSON body, in one place.
//! - [`v2`]: the Open Inference Protocol (KServe v2) routes, through the same batcher and
//!   validation; errors under `/v2` in that protocol's body ([`error::V2Error`]).
//! - [`stream`]: `GET /v1/stream`, streaming sessions over WebSocket, through the same
//!   validation and the same batcher.
//! - [`page`]: the live page at `GET /`; [`demo`]: the S5 windows it replays (`--demo-data`).
//! - [`conn`] accepts connections and holds each to its header-read and idle deadlines and
//!   the cap on open connections; the body deadline is `predict`'s.
//!
//! Tests and embedders build a [`Server`] from any [`Backend`], serve it on their own
//! listener, and decide when it warms up.

pub mod batcher;
pub mod conn;
pub mod demo;
pub mod error;
pub mod metrics;
pub mod openapi;
pub mod page;
pub mod stream;
pub mod v2;

use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Request, State};
use axum::http::{header, HeaderMap, HeaderName, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{on, MethodFilter, MethodRouter};
use axum::{Json, Router};
use serde_json::json;
use tokio::net::TcpListener;
use tracing::Instrument;

use crate::backend::Backend;
use crate::config::ModelConfig;
use crate::forecast;
use batcher::{Batcher, BatcherOptions, Fallback, ForwardError, SubmitError};
use error::ApiError;
use metrics::Metrics;

pub use error::ERROR_CODES;

/// The header that carries a request's id, in and out.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

#[derive(Clone, Debug)]
pub struct ServerOptions {
    /// Most sequences in one forward.
    pub max_batch: usize,
    /// Longest a queued sequence waits for others to share its forward.
    pub max_delay: Duration,
    /// Sequences that may wait for a forward; beyond that requests get 503 at once.
    pub queue: usize,
    pub max_body_bytes: usize,
    /// Most sequences in one request (larger ones get 422). May exceed `max_batch`: such a
    /// request is split across forwards.
    pub max_sequences: usize,
    /// When set, every route but the health checks needs it.
    pub api_key: Option<String>,
    /// The `--adapter` the server was started with, for `/v1/models`.
    pub requested_adapter: Option<String>,
    /// From a request head's first byte to its last, at most (see [`conn`]).
    pub header_read_timeout: Duration,
    /// From a handler's start until the whole body has arrived, at most (then 408).
    pub body_read_timeout: Duration,
    /// A connection with no request in a handler and no byte moving is closed after this.
    pub idle_timeout: Duration,
    /// Open connections at most; one more is answered 503 at once and closed.
    pub max_connections: usize,
    /// Streaming sessions (`GET /v1/stream`) open at most; one more upgrade is refused (503).
    pub max_sessions: usize,
    /// A session with no message from its client for this long is closed.
    pub session_idle_timeout: Duration,
    /// Messages a session may send per second (a one-second burst); more are refused.
    pub session_max_fps: f64,
    /// The windows the live page replays (`--demo-data`).
    pub demo: Option<Arc<demo::DemoSet>>,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            max_batch: 256,
            max_delay: Duration::from_millis(2),
            queue: 1024,
            max_body_bytes: 4 << 20,
            max_sequences: 256,
            api_key: None,
            requested_adapter: None,
            header_read_timeout: Duration::from_secs(10),
            body_read_timeout: Duration::from_secs(30),
            idle_timeout: Duration::from_secs(60),
            max_connections: 1024,
            max_sessions: 256,
            session_idle_timeout: Duration::from_secs(60),
            session_max_fps: 250.0,
            demo: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    #[error("invalid server options: {0}")]
    Options(String),
    #[error("cannot start the batcher thread: {0}")]
    Thread(#[from] std::io::Error),
}

impl ServerOptions {
    pub fn validate(&self) -> Result<(), ServerError> {
        let fail = |m: String| Err(ServerError::Options(m));
        if self.max_batch == 0 || self.queue == 0 || self.max_sequences == 0 {
            return fail("--max-batch, --queue and --max-sequences must be at least 1".into());
        }
        if self.max_sequences > self.queue {
            return fail(format!(
                "--max-sequences {} exceeds --queue {}: such a request could never be queued",
                self.max_sequences, self.queue
            ));
        }
        if self.max_delay > Duration::from_secs(10) {
            return fail("--max-delay-ms must be at most 10000".into());
        }
        if self.max_body_bytes < 64 {
            return fail("--max-body-bytes must be at least 64".into());
        }
        let timeouts = [self.header_read_timeout, self.body_read_timeout, self.idle_timeout];
        if timeouts.iter().any(|t| t.is_zero() || *t > Duration::from_secs(86_400)) {
            return fail("--header-read-timeout-s, --body-read-timeout-s and --idle-timeout-s must be above 0 and at most 86400".into());
        }
        if self.max_connections == 0 {
            return fail("--max-connections must be at least 1".into());
        }
        if self.max_sessions == 0 || self.max_sessions > 65_536 {
            return fail("--max-sessions must be 1 to 65536".into());
        }
        if self.session_idle_timeout.is_zero() || self.session_idle_timeout > Duration::from_secs(86_400) {
            return fail("--session-idle-s must be above 0 and at most 86400".into());
        }
        if !(self.session_max_fps >= 1.0 && self.session_max_fps <= 10_000.0) {
            return fail("--session-max-fps must be 1 to 10000".into());
        }
        if self.api_key.as_deref().is_some_and(|k| k.is_empty() || HeaderValue::from_str(k).is_err()) {
            return fail("--api-key must be non-empty visible ASCII".into());
        }
        Ok(())
    }
}

struct AppState {
    opts: ServerOptions,
    model: ModelConfig,
    batcher: Batcher,
    metrics: Arc<Metrics>,
    sessions: stream::Sessions,
}

/// A server: build it, take its [`Server::router`] or [`Server::serve`] it, warm it up.
#[derive(Clone)]
pub struct Server {
    state: Arc<AppState>,
}

impl Server {
    /// A server on `backend`, not yet ready (see [`Server::warm_up`]). `fallback` builds the
    /// backend to switch to after a device failure.
    pub fn new(backend: Box<dyn Backend>, fallback: Option<Fallback>, opts: ServerOptions) -> Result<Self, ServerError> {
        opts.validate()?;
        let model = backend.config().clone();
        let metrics = Arc::new(Metrics::new(&model, opts.queue));
        let batcher_opts = BatcherOptions { max_batch: opts.max_batch, max_delay: opts.max_delay, queue_capacity: opts.queue };
        let batcher = Batcher::start(backend, fallback, batcher_opts, metrics.clone())?;
        let sessions = stream::Sessions::new(opts.max_sessions);
        Ok(Server { state: Arc::new(AppState { opts, model, batcher, metrics, sessions }) })
    }

    pub fn model(&self) -> &ModelConfig {
        &self.state.model
    }

    pub fn options(&self) -> &ServerOptions {
        &self.state.opts
    }

    /// Run one forecast through the batcher; `/readyz` answers 200 once it succeeded.
    pub async fn warm_up(&self) -> Result<(), ForwardError> {
        let started = Instant::now();
        self.state.batcher.warm_up().await?;
        let (backend, adapter) = self.state.batcher.backend();
        tracing::info!(%backend, %adapter, ms = started.elapsed().as_secs_f64() * 1e3, "warm-up done: ready");
        Ok(())
    }

    pub fn is_ready(&self) -> bool {
        self.state.batcher.is_ready()
    }

    /// Sequences waiting for a forward.
    pub fn queue_depth(&self) -> usize {
        self.state.batcher.queue_depth()
    }

    /// The Prometheus text of this server's metrics.
    pub fn metrics_text(&self) -> String {
        self.state.metrics.render()
    }

    /// The OpenAPI document of this server.
    pub fn openapi(&self) -> serde_json::Value {
        openapi::document(&self.state.model, &self.state.opts)
    }

    /// The router: every route of [`routes`], with the fallbacks, body limit, request ids,
    /// logging, metrics and (for protected routes) the API key check.
    pub fn router(&self) -> Router {
        let st = self.state.clone();
        let mut protected = Router::new();
        let mut open = Router::new();
        for r in route_table() {
            let filter = match MethodFilter::try_from(r.method.clone()) {
                Ok(f) => f,
                Err(_) => continue,
            };
            let endpoint = (r.handler)(filter);
            if r.open {
                open = open.route(r.path, endpoint);
            } else {
                protected = protected.route(r.path, endpoint);
            }
        }
        let protected = protected.route_layer(middleware::from_fn_with_state(st.clone(), require_api_key));
        Router::new()
            .merge(protected)
            .merge(open)
            .fallback(not_found)
            .method_not_allowed_fallback(method_not_allowed)
            .layer(DefaultBodyLimit::max(st.opts.max_body_bytes))
            .layer(middleware::from_fn_with_state(st.clone(), observe))
            .with_state(st)
    }

    /// Serve on `listener` until `shutdown` resolves, then stop accepting, finish every
    /// request in flight (the batcher drains its queue) and return.
    pub async fn serve<F>(self, listener: TcpListener, shutdown: F) -> std::io::Result<()>
    where
        F: Future<Output = ()> + Send + 'static,
    {
        let upkeep = {
            let metrics = self.state.metrics.clone();
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs(5));
                loop {
                    tick.tick().await;
                    metrics.upkeep();
                }
            })
        };
        let limits = conn::ConnectionLimits {
            header_read_timeout: self.state.opts.header_read_timeout,
            idle_timeout: self.state.opts.idle_timeout,
            max_connections: self.state.opts.max_connections,
        };
        let st = self.state.clone();
        let shutdown = async move {
            shutdown.await;
            st.sessions.stop();
        };
        let result = conn::serve(listener, self.router(), limits, self.state.metrics.clone(), shutdown).await;
        // Sessions send their forecasts in flight, which needs the batcher, then close.
        self.state.sessions.drained().await;
        upkeep.abort();
        let state = self.state.clone();
        // Joining the batcher thread blocks; it returns once every queued job is answered.
        if tokio::task::spawn_blocking(move || state.batcher.close()).await.is_err() {
            tracing::error!("closing the batcher failed");
        }
        tracing::info!("server stopped");
        result
    }
}

/// One route: its method and path, whether it is open without the API key, its handler.
struct RouteDef {
    method: Method,
    path: &'static str,
    open: bool,
    handler: fn(MethodFilter) -> MethodRouter<Arc<AppState>>,
}

/// Every route the server has. The router is built from this table, and the OpenAPI test
/// checks the document against it.
fn route_table() -> Vec<RouteDef> {
    vec![
        RouteDef { method: Method::POST, path: "/predict", open: false, handler: |f| on(f, predict) },
        RouteDef { method: Method::GET, path: "/healthz", open: true, handler: |f| on(f, healthz) },
        RouteDef { method: Method::GET, path: "/readyz", open: true, handler: |f| on(f, readyz) },
        RouteDef { method: Method::GET, path: "/metrics", open: false, handler: |f| on(f, metrics_handler) },
        RouteDef { method: Method::GET, path: "/v1/models", open: false, handler: |f| on(f, models) },
        RouteDef { method: Method::GET, path: "/openapi.json", open: false, handler: |f| on(f, openapi_handler) },
        RouteDef { method: Method::GET, path: "/v1/stream", open: false, handler: |f| on(f, stream::stream) },
        // The live page (open: a browser cannot send the key to load it; its API calls can).
        RouteDef { method: Method::GET, path: "/", open: true, handler: |f| on(f, page::index) },
        RouteDef { method: Method::GET, path: "/v1/demo/windows", open: false, handler: |f| on(f, demo::list) },
        RouteDef { method: Method::GET, path: "/v1/demo/windows/{action}/{index}", open: false, handler: |f| on(f, demo::window) },
        // The Open Inference Protocol (KServe v2): see `v2`.
        RouteDef { method: Method::GET, path: "/v2", open: false, handler: |f| on(f, v2::server_metadata) },
        RouteDef { method: Method::GET, path: "/v2/health/live", open: true, handler: |f| on(f, v2::live) },
        RouteDef { method: Method::GET, path: "/v2/health/ready", open: true, handler: |f| on(f, v2::ready) },
        RouteDef { method: Method::GET, path: "/v2/models/{model_name}", open: false, handler: |f| on(f, v2::model_metadata) },
        RouteDef { method: Method::GET, path: "/v2/models/{model_name}/ready", open: false, handler: |f| on(f, v2::model_ready) },
        RouteDef { method: Method::POST, path: "/v2/models/{model_name}/infer", open: false, handler: |f| on(f, v2::infer) },
    ]
}

/// `(method, path)` of every route the router serves.
pub fn routes() -> Vec<(String, &'static str)> {
    route_table().into_iter().map(|r| (r.method.to_string(), r.path)).collect()
}

fn is_json(headers: &HeaderMap) -> Result<(), ApiError> {
    let found = headers.get(header::CONTENT_TYPE).map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
    let Some(ct) = found else { return Err(ApiError::UnsupportedMediaType("no Content-Type".into())) };
    let essence = ct.split(';').next().unwrap_or("").trim();
    if essence.eq_ignore_ascii_case("application/json") {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMediaType(ct))
    }
}

/// Bodies and responses above these sizes are parsed or built on a blocking thread, so a
/// large request never stalls the runtime's workers.
const OFFLOAD_BODY_BYTES: usize = 64 << 10;
const OFFLOAD_SEQUENCES: usize = 16;

/// Run `f` here when it is small work, on the blocking pool when it is not.
async fn offload<T: Send + 'static>(big: bool, f: impl FnOnce() -> T + Send + 'static) -> Result<T, ApiError> {
    if big {
        tokio::task::spawn_blocking(f).await.map_err(|e| ApiError::Internal(format!("worker task: {e}")))
    } else {
        Ok(f())
    }
}

/// Queue a batch input with the batcher and wait for its output: the one path from a parsed
/// request to the model, for `POST /predict` and the v2 `infer` alike, with each failure as
/// its [`ApiError`].
async fn run_batch(st: &AppState, input: Vec<f32>, sequences: usize) -> Result<Vec<f32>, ApiError> {
    await_batch(submit_batch(st, input, sequences)?).await
}

/// The first half of [`run_batch`]: queue the input.
fn submit_batch(st: &AppState, input: Vec<f32>, sequences: usize) -> Result<batcher::Reply, ApiError> {
    st.batcher.submit(input, sequences).map_err(|e| match e {
        SubmitError::QueueFull => ApiError::queue_full(st.opts.queue),
        SubmitError::Closed => ApiError::ShuttingDown,
    })
}

/// The second half of [`run_batch`]: wait for the output.
async fn await_batch(reply: batcher::Reply) -> Result<Vec<f32>, ApiError> {
    match reply.await {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(ForwardError::Device(m))) => Err(ApiError::Device(m)),
        Ok(Err(ForwardError::OutOfMemory(m))) => Err(ApiError::OutOfMemory(m)),
        Ok(Err(e)) => Err(ApiError::Internal(e.to_string())),
        Err(_) => Err(ApiError::ShuttingDown),
    }
}

async fn predict(State(st): State<Arc<AppState>>, req: Request) -> Result<Response, ApiError> {
    is_json(req.headers())?;
    if !st.batcher.is_ready() {
        return Err(ApiError::NotReady);
    }
    let limit = st.opts.max_body_bytes;
    let timeout = st.opts.body_read_timeout;
    let body = tokio::time::timeout(timeout, Bytes::from_request(req, &()))
        .await
        .map_err(|_| ApiError::BodyTimeout { limit_s: timeout.as_secs_f64() })?
        .map_err(|r| ApiError::from_body_rejection(r, limit))?;
    // Counted from here, once the body is in, until submitted: the batcher waits for a
    // request being parsed, never for an upload that may stall for as long as the body
    // deadline.
    let incoming = st.batcher.incoming();
    let s = st.clone();
    let prepared =
        offload(body.len() > OFFLOAD_BODY_BYTES, move || forecast::parse_request(&body, &s.model, s.opts.max_sequences)).await??;
    let sequences = prepared.sequences.len();
    tracing::debug!(sequences, queued = st.batcher.queue_depth(), "submitting");
    let input = prepared.batch_input();
    // No longer "on its way" once submitted: released first, so the batcher never waits for
    // the very job it has just received.
    drop(incoming);
    let out = run_batch(&st, input, sequences).await?;
    let s = st.clone();
    let json = offload(sequences > OFFLOAD_SEQUENCES, move || {
        let m = &s.model;
        let outputs: Vec<&[f32]> = out.chunks(m.nodes * m.seq_len()).collect();
        let response = prepared.response(m, &outputs)?;
        serde_json::to_vec(&response).map_err(|e| ApiError::Internal(format!("serialising the response: {e}")))
    })
    .await??;
    Ok(([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], json).into_response())
}

async fn healthz() -> Json<serde_json::Value> {
    Json(json!({ "status": "ok" }))
}

async fn readyz(State(st): State<Arc<AppState>>) -> Result<Json<serde_json::Value>, ApiError> {
    if st.batcher.is_ready() {
        Ok(Json(json!({ "status": "ready" })))
    } else {
        Err(ApiError::NotReady)
    }
}

async fn metrics_handler(State(st): State<Arc<AppState>>) -> Response {
    let content_type = HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8");
    ([(header::CONTENT_TYPE, content_type)], st.metrics.render()).into_response()
}

async fn models(State(st): State<Arc<AppState>>) -> Json<serde_json::Value> {
    let m = &st.model;
    let (backend, adapter) = st.batcher.backend();
    Json(json!({
        "models": [{
            "name": m.name,
            "input_n": m.input_n,
            "output_n": m.output_n,
            "fps": m.fps,
            "horizon_ms": m.horizon_ms(),
            "frame_layouts": frame_layouts(m.skeleton),
            "skeleton": m.skeleton.name,
            "dataset": m.skeleton.dataset,
            "tim": {
                "layout": m.tim_layout().map(|l| l.name()),
                "raw_frames": m.raw_frames,
                "banks": m.banks
            },
            "backend": backend,
            "adapter": adapter,
            "requested_adapter": st.opts.requested_adapter,
            "max_sequences": st.opts.max_sequences,
            "max_batch": st.opts.max_batch
        }]
    }))
}

/// The frame layouts a model takes: its predicted joints and the full skeleton. Human3.6M's
/// keep their first names (`joints22`, `joints32`); each names the request `layout` value too.
fn frame_layouts(s: &crate::data::skeleton::Skeleton) -> serde_json::Value {
    let (model, full) = if s.name == "h36m" { ("joints22", "joints32") } else { (s.model_layout, s.full_layout) };
    json!([
        { "name": model, "layout": s.model_layout, "values_per_frame": s.model_dim(), "joints": s.predicted.len() },
        { "name": full, "layout": s.full_layout, "values_per_frame": s.full_dim(), "joints": s.joints() }
    ])
}

async fn openapi_handler(State(st): State<Arc<AppState>>) -> Json<serde_json::Value> {
    Json(openapi::document(&st.model, &st.opts))
}

/// `e` in the body shape of the API `path` belongs to (the Open Inference Protocol's under `/v2`).
fn error_for_path(path: &str, e: ApiError) -> Response {
    if path == "/v2" || path.starts_with("/v2/") {
        error::V2Error(e).into_response()
    } else {
        e.into_response()
    }
}

async fn not_found(req: Request) -> Response {
    let path = req.uri().path();
    error_for_path(path, ApiError::NotFound(path.to_string()))
}

async fn method_not_allowed(req: Request) -> Response {
    let path = req.uri().path();
    error_for_path(path, ApiError::MethodNotAllowed { method: req.method().to_string(), path: path.to_string() })
}

/// Constant-time comparison, so the key cannot be guessed byte by byte from timings.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn require_api_key(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let Some(key) = st.opts.api_key.as_deref() else { return next.run(req).await };
    let h = req.headers();
    let bearer = h
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer ").or_else(|| v.strip_prefix("bearer ")))
        .map(str::trim);
    let x_api_key = h.get("x-api-key").map(|v| v.as_bytes());
    let ok = bearer.is_some_and(|b| same_secret(b.as_bytes(), key.as_bytes())) || x_api_key.is_some_and(|k| same_secret(k, key.as_bytes()));
    if ok {
        next.run(req).await
    } else {
        error_for_path(req.uri().path(), ApiError::Unauthorized)
    }
}

static REQUEST_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh id: this process's salt and a counter, 24 hex digits.
fn new_request_id() -> String {
    use std::sync::OnceLock;
    static SALT: OnceLock<u32> = OnceLock::new();
    let salt = SALT.get_or_init(|| {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let mut mt = rand_mt::Mt::new((nanos as u32) ^ ((nanos >> 32) as u32) ^ std::process::id().rotate_left(16));
        mt.next_u32()
    });
    format!("{salt:08x}{:016x}", REQUEST_COUNTER.fetch_add(1, Ordering::Relaxed))
}

fn incoming_request_id(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(&REQUEST_ID)?.to_str().ok()?;
    (!v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_graphic())).then(|| v.to_string())
}

/// Outermost layer: the request id (taken from `x-request-id` or generated, echoed back), a
/// tracing span holding it for every log line of the request, the access log line, and the
/// request metrics by matched route.
async fn observe(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let id = incoming_request_id(req.headers()).unwrap_or_else(new_request_id);
    let route = req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string());
    let method = req.method().clone();
    let span = tracing::info_span!("request", request_id = %id, method = %method, path = %req.uri().path());
    let mut response = next.run(req).instrument(span.clone()).await;
    let status = response.status();
    let seconds = started.elapsed().as_secs_f64();
    let route = route.as_deref().unwrap_or("unmatched");
    st.metrics.http_request(route, method.as_str(), status.as_u16(), seconds);
    if let Ok(v) = HeaderValue::from_str(&id) {
        response.headers_mut().insert(REQUEST_ID, v);
    }
    let _enter = span.enter();
    let ms = seconds * 1e3;
    if status.is_server_error() {
        tracing::warn!(status = status.as_u16(), ms, "request failed");
    } else if status == StatusCode::OK && matches!(route, "/healthz" | "/readyz" | "/metrics") {
        tracing::debug!(status = status.as_u16(), ms, "request");
    } else {
        tracing::info!(status = status.as_u16(), ms, "request");
    }
    response
}
