//! Streaming sessions: `GET /v1/stream`, one WebSocket per session.
//!
//! A robot with a camera loop opens one connection, sends a config, then one message per
//! observed frame, and gets the current forecast back as its history allows:
//!
//! - **Config** (the first message): the fields of `POST /predict`'s request but the frames,
//!   `{"model", "layout", "coordinates", "fps", "horizon_ms", "output_fps", "smoothing_ms"}`,
//!   all optional, plus `"every": N` (a forecast every Nth frame, default 1) or
//!   `"on_request": true` (only when asked), and `"name"` for [`watch`](super::watch)ers to
//!   find the session by.
//!   Checked by [`forecast::check_options`], the same code as `POST /predict`; answered with
//!   `{"ready": {...}}`, which holds the session's id and its model's name. The config picks
//!   the session's model by `POST /predict`'s rule ([`super::models`]) with the config's
//!   `layout` (the frames have not come yet): a session of 51-value frames on a server whose
//!   first model takes 22 joints names its `layout` (or its `model`).
//! - **Frames**: `{"t_ms": 1234.5, "frame": [...]}`. Each is checked on its own by
//!   [`forecast::check_frame`] and kept in a bounded history: the last 360 ms (`(input_n - 1)`
//!   frames at 25 fps), and with smoothing as much before it as the fit reaches
//!   ([`smooth::reach_ms`] of `smoothing_ms`, the config's or the server's), and no
//!   more: the ready message's `history_ms`. Without `fps` in the config the frames' `t_ms`
//!   are their timestamps (`timestamps_ms` of a request); with `fps` they are taken as evenly
//!   spaced at that rate and `t_ms` only labels them.
//! - **Forecasts**: once the history covers the model's input, a due frame builds the request
//!   `POST /predict` would get for the history (`frames` plus `timestamps_ms` or `fps`, and the
//!   config's fields), runs it through [`forecast::prepare`] and its model's shared batcher
//!   (frames of every session and `POST /predict` requests forecast in one batch), and answers
//!   `{"t_ms": ..., "forecast": <POST /predict's response body>}`. `{"type": "forecast_now"}`
//!   asks for one at once (in either mode).
//! - **Errors**: a bad message gets `{"error": {"code", "message"}}` (with `t_ms` when it is
//!   about a frame) and the session goes on; the frame is not kept.
//!
//! Policy:
//! - **Slow consumers**: forecasts go to the client through a latest-value slot ([`Outbox`]),
//!   never a queue: a forecast that a newer one replaces before the client has read it is
//!   dropped and counted (`superseded`). A session has one forecast in the batcher at a time;
//!   a frame that falls due meanwhile waits, and a newer due frame replaces the waiting one
//!   (dropped and counted, `in_flight`). When the forecast in flight is done, the waiting
//!   frame's starts at once. So under overload a session's forecasts are always of its newest
//!   history and never queue behind its own older ones, and one session cannot take more than
//!   one row of a batch. Memory per session is the history, one forecast in flight, one
//!   waiting and one unsent, whatever the client does.
//! - **Limits**: a message over `--max-body-bytes` closes the session (close code 1009); more
//!   than `--session-max-fps` messages a second (a one-second burst) get `rate_limited` and
//!   are dropped; at most `--max-sessions` sessions (then the upgrade is refused with 503
//!   `too_many_sessions`); no message for `--session-idle-s` closes the session (1000). The
//!   API key, when set, applies to the upgrade request.
//! - **Timestamps**: not after the previous frame's is `bad_timestamps` and the frame is
//!   dropped; more than [`resample::MAX_GAP_MS`] after it (the camera stalled) is
//!   `bad_timestamps` too, but the frame is kept as the start of a new history: the old one
//!   cannot be bridged.
//! - **Shutdown**: [`Sessions::stop`] makes every session stop reading, wait for its forecasts
//!   in flight, send them and close with 1001; the server waits for that
//!   ([`Sessions::drained`]) before it closes the batcher.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use serde::{Deserialize, Serialize};
use serde_json::json;
use tokio::sync::{mpsc, watch, Notify, OwnedSemaphorePermit, Semaphore};
use tokio::task::JoinSet;

use super::models::Model;
use super::state::{await_batch, submit_batch, AppState};
use super::watch::{Registry, WatchSender, Watched};
use crate::config::ModelConfig;
use crate::forecast::{self, Coordinates, ForecastRequest, ForecastResponse, Layout, RawFrame, RequestError, Timestamps};
use crate::pose::{resample, smooth};
use crate::server::error::ApiError;
use crate::server::metrics::Metrics;

/// Error and control messages waiting for the writer; more are dropped (a client that floods
/// bad messages and never reads does not grow the server's memory).
const CONTROL_CAPACITY: usize = 16;
/// After a session ends, how long its last forecasts and its close frame may take to go out.
pub(super) const FLUSH_LIMIT: Duration = Duration::from_secs(5);

/// The open sessions of a server: the cap (sessions and their watchers), the shutdown signal,
/// and the configured sessions that can be watched.
pub struct Sessions {
    permits: Arc<Semaphore>,
    max: usize,
    stop: watch::Sender<bool>,
    pub(super) registry: Arc<Registry>,
}

impl Sessions {
    pub fn new(max: usize) -> Self {
        Sessions { permits: Arc::new(Semaphore::new(max)), max, stop: watch::channel(false).0, registry: Arc::default() }
    }

    /// A session slot, if one is free.
    pub(super) fn permit(&self) -> Option<OwnedSemaphorePermit> {
        self.permits.clone().try_acquire_owned().ok()
    }

    pub(super) fn max(&self) -> usize {
        self.max
    }

    pub(super) fn stopping(&self) -> bool {
        *self.stop.borrow()
    }

    /// Changes to true when the server starts to shut down.
    pub(super) fn stop_signal(&self) -> watch::Receiver<bool> {
        self.stop.subscribe()
    }

    /// Ask every session to finish: stop reading, send the forecasts in flight, close.
    pub fn stop(&self) {
        self.stop.send_replace(true);
    }

    /// Resolves once every session has ended (after [`Sessions::stop`]).
    pub async fn drained(&self) {
        // Every permit back means no session holds one; none can start once stopped.
        if let Ok(all) = self.permits.acquire_many(self.max as u32).await {
            drop(all);
        }
    }
}

/// The session's config: `POST /predict`'s fields but the frames, and when to forecast.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamConfig {
    pub model: Option<String>,
    pub layout: Option<Layout>,
    pub coordinates: Option<Coordinates>,
    pub fps: Option<f64>,
    pub horizon_ms: Option<f64>,
    pub output_fps: Option<u32>,
    /// As `POST /predict`'s: the observed frames smoothed over time first (ms).
    pub smoothing_ms: Option<f64>,
    /// A forecast every Nth frame (default 1).
    pub every: Option<u64>,
    /// Forecast only on `{"type": "forecast_now"}`.
    pub on_request: Option<bool>,
    /// A name to list and watch the session by (`GET /v1/stream/watch/{name}`), unique
    /// among open sessions.
    pub name: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameMessage {
    t_ms: f64,
    frame: RawFrame,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, tag = "type", rename_all = "snake_case")]
enum ControlMessage {
    ForecastNow,
}

#[derive(Serialize)]
struct ForecastMessage<'a> {
    t_ms: f64,
    forecast: &'a ForecastResponse,
}

/// Why a message could not be taken (the session goes on).
#[derive(Debug, thiserror::Error)]
enum StreamError {
    #[error("{0}")]
    Api(#[from] ApiError),
    /// A frame or the history, as `POST /predict` would refuse it.
    #[error("{0}")]
    Request(#[from] RequestError),
    #[error("not a stream message: {0}")]
    InvalidMessage(String),
    #[error("not a stream config: {0}")]
    InvalidConfig(String),
    #[error("more than {max} messages per second (--session-max-fps); this one was dropped")]
    RateLimited { max: f64 },
    #[error("{0}")]
    Timestamp(String),
}

impl StreamError {
    fn code(&self) -> &'static str {
        match self {
            StreamError::Api(e) => e.code(),
            StreamError::Request(e) => e.code(),
            StreamError::InvalidMessage(_) => "invalid_message",
            StreamError::InvalidConfig(_) => "invalid_config",
            StreamError::RateLimited { .. } => "rate_limited",
            StreamError::Timestamp(_) => "bad_timestamps",
        }
    }
}

/// Every code a session's error messages can carry beyond those of `POST /predict`.
pub const STREAM_ERROR_CODES: &[&str] = &["invalid_message", "invalid_config", "rate_limited", "bad_timestamps"];

/// The newest forecast not yet sent: a latest-value slot between the session and its writer.
struct Outbox {
    slot: Mutex<Slot>,
    ready: Notify,
}

#[derive(Default)]
struct Slot {
    pending: Option<String>,
    /// The sequence number of the newest forecast put, so that an older one finishing late
    /// never replaces it.
    newest: u64,
}

impl Outbox {
    fn new() -> Self {
        Outbox { slot: Mutex::new(Slot::default()), ready: Notify::new() }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Offer forecast number `seq`; whichever of it and the unsent one is older is dropped.
    fn put(&self, seq: u64, text: String, metrics: &Metrics) {
        let mut slot = self.lock();
        if seq <= slot.newest {
            metrics.stream_dropped("superseded", 1);
            return;
        }
        if slot.pending.replace(text).is_some() {
            metrics.stream_dropped("superseded", 1);
        }
        slot.newest = seq;
        drop(slot);
        self.ready.notify_one();
    }

    fn take(&self) -> Option<String> {
        self.lock().pending.take()
    }
}

/// Messages per second, with a one-second burst.
struct RateLimit {
    per_s: f64,
    tokens: f64,
    at: Instant,
}

impl RateLimit {
    fn new(per_s: f64) -> Self {
        RateLimit { per_s, tokens: per_s.max(1.0), at: Instant::now() }
    }

    fn allow(&mut self) -> bool {
        let now = Instant::now();
        self.tokens = (self.tokens + now.duration_since(self.at).as_secs_f64() * self.per_s).min(self.per_s.max(1.0));
        self.at = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// `GET /v1/stream`: check, take a session slot, upgrade.
pub(super) async fn stream(
    State(st): State<Arc<AppState>>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|r| ApiError::UpgradeRequired(r.body_text()))?;
    if st.sessions.stopping() {
        return Err(ApiError::ShuttingDown);
    }
    if !st.models.any_ready() {
        return Err(ApiError::NotReady);
    }
    let Some(permit) = st.sessions.permit() else {
        st.metrics.stream_session_closed("too_many_sessions");
        return Err(ApiError::TooManySessions { max: st.sessions.max });
    };
    let limit = st.opts.max_body_bytes;
    Ok(ws
        .max_message_size(limit)
        .max_frame_size(limit)
        .on_failed_upgrade(|e| tracing::debug!(error = %e, "WebSocket upgrade failed"))
        .on_upgrade(move |socket| run(st, socket, permit)))
}

async fn run(st: Arc<AppState>, socket: WebSocket, permit: OwnedSemaphorePermit) {
    let metrics = st.metrics.clone();
    metrics.stream_sessions_open.increment(1.0);
    tracing::debug!("stream session opened");
    let (sink, stream) = socket.split();
    let outbox = Arc::new(Outbox::new());
    let (control, control_rx) = mpsc::channel(CONTROL_CAPACITY);
    let mut writer = tokio::spawn(write_loop(sink, outbox.clone(), control_rx, metrics.clone()));
    let mut session = Session::new(st, outbox, control.clone());
    let (reason, close) = session.read_loop(stream).await;
    // A frame still waiting for the forecast in flight is not started once the session ends.
    if session.waiting.take().is_some() {
        metrics.stream_dropped("in_flight", 1);
    }
    // The forecasts in flight go out before the close frame.
    let drain = async { while session.in_flight.join_next().await.is_some() {} };
    if tokio::time::timeout(FLUSH_LIMIT, drain).await.is_err() {
        session.in_flight.abort_all();
    }
    // Not `try_send`: the close frame must not be lost behind a full channel of errors.
    let _ = tokio::time::timeout(FLUSH_LIMIT, control.send(Message::Close(close))).await;
    drop(control);
    drop(session);
    if tokio::time::timeout(FLUSH_LIMIT, &mut writer).await.is_err() {
        writer.abort();
    }
    metrics.stream_sessions_open.decrement(1.0);
    metrics.stream_session_closed(reason);
    tracing::debug!(reason, "stream session closed");
    drop(permit);
}

/// Send control messages first and the newest forecast when there is one; on a close frame,
/// the forecast still in the slot goes first.
async fn write_loop(
    mut sink: SplitSink<WebSocket, Message>,
    outbox: Arc<Outbox>,
    mut control: mpsc::Receiver<Message>,
    metrics: Arc<Metrics>,
) {
    loop {
        tokio::select! {
            biased;
            msg = control.recv() => {
                let Some(msg) = msg else { break };
                let closing = matches!(msg, Message::Close(_));
                if closing && !send_forecast(&mut sink, &outbox, &metrics).await {
                    break;
                }
                if sink.send(msg).await.is_err() || closing {
                    break;
                }
            }
            _ = outbox.ready.notified() => {
                if !send_forecast(&mut sink, &outbox, &metrics).await {
                    break;
                }
            }
        }
    }
    let _ = sink.close().await;
}

/// Send the forecast in the slot, if any; false when the socket failed.
async fn send_forecast(sink: &mut SplitSink<WebSocket, Message>, outbox: &Outbox, metrics: &Metrics) -> bool {
    let Some(text) = outbox.take() else { return true };
    let ok = sink.send(Message::Text(Utf8Bytes::from(text))).await.is_ok();
    if ok {
        metrics.stream_forecasts.increment(1);
    }
    ok
}

/// When a session forecasts.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Schedule {
    Every(u64),
    OnRequest,
}

/// A config, checked.
struct Config {
    request: StreamConfig,
    schedule: Schedule,
}

struct Session {
    st: Arc<AppState>,
    /// The model that answers: the default until the config picks one.
    model: Arc<Model>,
    outbox: Arc<Outbox>,
    control: mpsc::Sender<Message>,
    config: Option<Config>,
    /// The frames' layout: the config's, or the first frame's.
    layout: Option<Layout>,
    history: VecDeque<(f64, RawFrame)>,
    /// Frames taken since the config.
    frames: u64,
    /// Forecasts started (their sequence numbers).
    started: u64,
    rate: RateLimit,
    /// The forecast in the batcher (at most one).
    in_flight: JoinSet<()>,
    /// The newest due frame's request, waiting for the one in flight.
    waiting: Option<(f64, ForecastRequest)>,
    /// Its entry for watchers, once configured.
    watched: Option<Watched>,
    /// The model's input span, ms: the history must reach back this far.
    span_ms: f64,
    /// How far smoothing's fit reaches (ms; 0 without smoothing): the history keeps that much
    /// before the frame the model's first sample is interpolated from.
    reach_ms: f64,
}

/// The span of a model's input, ms: a session's history must reach back this far.
fn span_ms(model: &ModelConfig) -> f64 {
    ((model.input_n - 1) as u32 * model.frame_ms()) as f64
}

/// Frames a history in timestamp mode holds at most: the span at 1000 fps, the fastest rate a
/// request may give.
fn history_cap(span_ms: f64) -> usize {
    resample::frames_needed(span_ms, 1000.0) + 1
}

impl Session {
    fn new(st: Arc<AppState>, outbox: Arc<Outbox>, control: mpsc::Sender<Message>) -> Self {
        let model = st.models.default_model().clone();
        let span_ms = span_ms(&model.config);
        let rate = RateLimit::new(st.opts.session_max_fps);
        Session {
            st,
            model,
            outbox,
            control,
            config: None,
            layout: None,
            history: VecDeque::new(),
            frames: 0,
            started: 0,
            rate,
            in_flight: JoinSet::new(),
            waiting: None,
            watched: None,
            span_ms,
            reach_ms: 0.0,
        }
    }

    /// Read until the client closes, the session idles, the socket fails or the server stops.
    /// Returns the reason (a metric label) and the close frame to send.
    async fn read_loop(&mut self, mut stream: SplitStream<WebSocket>) -> (&'static str, Option<CloseFrame>) {
        let idle = self.st.opts.session_idle_timeout;
        let mut stop = self.st.sessions.stop_signal();
        let mut deadline = tokio::time::Instant::now() + idle;
        loop {
            tokio::select! {
                msg = stream.next() => {
                    deadline = tokio::time::Instant::now() + idle;
                    match msg {
                        None | Some(Ok(Message::Close(_))) => return ("client", None),
                        Some(Ok(Message::Text(text))) => self.on_text(text.as_str()),
                        Some(Ok(Message::Binary(_))) => {
                            self.send_error(StreamError::InvalidMessage("binary messages are not taken: send JSON text".into()), None)
                        }
                        // Pings are answered by the protocol layer.
                        Some(Ok(_)) => {}
                        Some(Err(e)) => return self.socket_error(e),
                    }
                }
                Some(_) = self.in_flight.join_next(), if !self.in_flight.is_empty() => {
                    if let Some((t_ms, request)) = self.waiting.take() {
                        self.start(t_ms, request);
                    }
                }
                _ = tokio::time::sleep_until(deadline) => {
                    let reason = format!("no message for {} s (--session-idle-s)", idle.as_secs_f64());
                    return ("idle_timeout", Some(CloseFrame { code: close_code::NORMAL, reason: reason.into() }));
                }
                _ = stop.wait_for(|stopping| *stopping) => {
                    return ("shutdown", Some(CloseFrame { code: close_code::AWAY, reason: "the server is shutting down".into() }));
                }
            }
        }
    }

    fn socket_error(&self, e: axum::Error) -> (&'static str, Option<CloseFrame>) {
        let inner = e.into_inner();
        let too_big = matches!(
            inner.downcast_ref::<tokio_tungstenite::tungstenite::Error>(),
            Some(tokio_tungstenite::tungstenite::Error::Capacity(_))
        );
        if too_big {
            let reason = format!("a message over {} bytes (--max-body-bytes)", self.st.opts.max_body_bytes);
            return ("message_too_big", Some(CloseFrame { code: close_code::SIZE, reason: reason.into() }));
        }
        tracing::debug!(error = %inner, "stream socket failed");
        ("error", None)
    }

    fn send(&self, value: serde_json::Value) {
        // A full channel means the client is not reading: the message is dropped, like a
        // superseded forecast.
        let _ = self.control.try_send(Message::Text(Utf8Bytes::from(value.to_string())));
    }

    fn send_error(&self, e: StreamError, t_ms: Option<f64>) {
        self.st.metrics.stream_error(e.code());
        let mut body = json!({ "error": { "code": e.code(), "message": e.to_string() } });
        if let Some(t) = t_ms {
            body["error"]["t_ms"] = json!(t);
        }
        self.send(body);
    }

    fn on_text(&mut self, text: &str) {
        if !self.rate.allow() {
            return self.send_error(StreamError::RateLimited { max: self.st.opts.session_max_fps }, None);
        }
        if self.config.is_none() {
            return match self.configure(text) {
                Ok(ready) => self.send(ready),
                Err(e) => self.send_error(e, None),
            };
        }
        let value: serde_json::Value = match serde_json::from_str(text) {
            Ok(v) => v,
            Err(e) => return self.send_error(StreamError::InvalidMessage(format!("malformed JSON: {e}")), None),
        };
        if value.get("type").is_some() {
            return match serde_json::from_value::<ControlMessage>(value) {
                Ok(ControlMessage::ForecastNow) => {
                    let t = self.history.back().map(|(t, _)| *t);
                    match t {
                        Some(t) => self.forecast(t),
                        None => self.send_error(
                            StreamError::Request(RequestError::TooFewFrames { sequence: 0, found: 0, needed: self.model.config.input_n }),
                            None,
                        ),
                    }
                }
                Err(e) => self.send_error(StreamError::InvalidMessage(format!("{e} (the one `type` is `forecast_now`)")), None),
            };
        }
        match serde_json::from_value::<FrameMessage>(value) {
            Ok(f) => self.on_frame(f),
            Err(e) => self.send_error(
                StreamError::InvalidMessage(format!("{e}; a frame is {{\"t_ms\": number, \"frame\": [numbers or null]}}")),
                None,
            ),
        }
    }

    /// Check the config with `POST /predict`'s own checks; the answer to send.
    fn configure(&mut self, text: &str) -> Result<serde_json::Value, StreamError> {
        let c: StreamConfig = serde_json::from_str(text).map_err(|e| {
            StreamError::InvalidConfig(format!(
                "{e}; the first message is the config: {{\"model\", \"layout\", \"coordinates\", \"fps\", \"horizon_ms\", \"output_fps\", \"smoothing_ms\", \"every\" | \"on_request\", \"name\"}}, all optional"
            ))
        })?;
        let schedule = match (c.every, c.on_request) {
            (Some(_), Some(true)) => return Err(StreamError::InvalidConfig("give at most one of `every` and `on_request`".into())),
            (Some(0), _) => return Err(StreamError::InvalidConfig("`every` must be at least 1".into())),
            (_, Some(true)) => Schedule::OnRequest,
            (every, _) => Schedule::Every(every.unwrap_or(1)),
        };
        // The model is picked as for `POST /predict`, from the config's layout (the frames
        // have not come yet).
        let request = self.request(&c, Vec::new(), Vec::new());
        let picked = self.st.models.pick_for(&request, c.layout)?.clone();
        let model = &picked.config;
        let options = forecast::check_options(&request, model)?;
        if let Some(l) = c.layout {
            forecast::check_layout(l, model)?;
        }
        if !picked.batcher.is_ready() {
            return Err(StreamError::Api(ApiError::NotReady));
        }
        let span_ms = span_ms(model);
        let reach_ms = smooth::reach_ms(request.smoothing_ms.unwrap_or(0.0));
        // The config as sent (it parsed as a config, so as JSON), for the watchers.
        let as_sent = serde_json::from_str(text).unwrap_or(serde_json::Value::Null);
        let watched = self
            .st
            .sessions
            .registry
            .register(c.name.clone(), &model.name, as_sent)
            .map_err(|e| StreamError::InvalidConfig(e.to_string()))?;
        let ready = json!({ "ready": {
            "session": watched.id().to_string(),
            "name": watched.name(),
            "model": model.name,
            "input_n": model.input_n,
            "history_ms": span_ms + reach_ms,
            "frames_needed": c.fps.map(|fps| resample::frames_needed(span_ms, fps)),
            "horizon_ms": options.horizon_frames as u32 * model.frame_ms(),
            "output_fps": options.output_fps,
            "every": match schedule { Schedule::Every(n) => Some(n), Schedule::OnRequest => None },
            "on_request": schedule == Schedule::OnRequest,
        }});
        self.layout = c.layout;
        self.span_ms = span_ms;
        self.reach_ms = reach_ms;
        self.model = picked;
        self.config = Some(Config { request: c, schedule });
        self.watched = Some(watched);
        Ok(ready)
    }

    /// `POST /predict`'s request for these frames under config `c`.
    fn request(&self, c: &StreamConfig, frames: Vec<RawFrame>, times: Vec<f64>) -> ForecastRequest {
        ForecastRequest {
            frames: Some(frames),
            sequences: None,
            horizon_ms: c.horizon_ms,
            layout: c.layout,
            coordinates: c.coordinates,
            fps: c.fps,
            timestamps_ms: c.fps.is_none().then_some(Timestamps::One(times)),
            output_fps: c.output_fps,
            model: c.model.clone(),
            smoothing_ms: self.st.opts.smoothing_for(c.smoothing_ms),
        }
    }

    fn on_frame(&mut self, f: FrameMessage) {
        let t = f.t_ms;
        if !t.is_finite() {
            return self.send_error(StreamError::Timestamp("`t_ms` must be a finite number".into()), None);
        }
        let layout = match forecast::check_frame(&f.frame, self.layout, &self.model.config) {
            Ok(l) => l,
            Err(e) => return self.send_error(StreamError::Request(e), Some(t)),
        };
        let Some(config) = &self.config else { return };
        let (fps, schedule) = (config.request.fps, config.schedule);
        if fps.is_none() {
            if let Some(&(last, _)) = self.history.back() {
                if t <= last {
                    let e = StreamError::Timestamp(format!("t_ms {t} is not after the previous frame's {last}; the frame was dropped"));
                    return self.send_error(e, Some(t));
                }
                if t - last > resample::MAX_GAP_MS {
                    self.history.clear();
                    let e = StreamError::Timestamp(format!(
                        "{:.1} ms since the previous frame, more than the {} ms interpolation may bridge: the history starts again from this frame",
                        t - last,
                        resample::MAX_GAP_MS
                    ));
                    self.send_error(e, Some(t));
                }
            }
        }
        self.layout = Some(layout);
        if let Some(w) = &self.watched {
            w.frame(layout.name(), || json!({ "t_ms": t, "frame": &f.frame }).to_string());
        }
        self.history.push_back((t, f.frame));
        self.trim(fps);
        self.frames += 1;
        self.st.metrics.stream_frames.increment(1);
        if let Schedule::Every(n) = schedule {
            if self.frames.is_multiple_of(n) && self.enough(fps) {
                self.forecast(t);
            }
        }
    }

    /// Keep the history to what the model's input needs.
    fn trim(&mut self, fps: Option<f64>) {
        match fps {
            Some(fps) => {
                let keep = resample::frames_needed(self.span_ms, fps) + (self.reach_ms * fps / 1000.0).ceil() as usize;
                while self.history.len() > keep {
                    self.history.pop_front();
                }
            }
            None => {
                let Some(&(last, _)) = self.history.back() else { return };
                // The frame the model's first sample is interpolated from (the newest at or
                // before the span's start), and before it what smoothing's fit reaches.
                let first = (0..self.history.len()).rev().find(|&i| resample::covers(&[self.history[i].0, last], self.span_ms));
                if let Some(from) = first.map(|i| self.history[i].0 - self.reach_ms) {
                    while self.history.len() > 1 && self.history[0].0 < from {
                        self.history.pop_front();
                    }
                }
                while self.history.len() > history_cap(self.span_ms + self.reach_ms) {
                    self.history.pop_front();
                }
            }
        }
    }

    fn enough(&self, fps: Option<f64>) -> bool {
        match fps {
            Some(fps) => self.history.len() >= resample::frames_needed(self.span_ms, fps),
            None => match (self.history.front(), self.history.back()) {
                (Some(a), Some(b)) => resample::covers(&[a.0, b.0], self.span_ms),
                _ => false,
            },
        }
    }

    /// Forecast from the history as it is now; `t_ms` labels the answer. With a forecast in
    /// flight, the request waits for it, replacing (and counting) one that was waiting.
    fn forecast(&mut self, t_ms: f64) {
        let Some(config) = &self.config else { return };
        let (times, frames): (Vec<f64>, Vec<RawFrame>) = self.history.iter().cloned().unzip();
        let request = self.request(&config.request, frames, times);
        if self.in_flight.is_empty() {
            self.start(t_ms, request);
        } else if self.waiting.replace((t_ms, request)).is_some() {
            self.st.metrics.stream_dropped("in_flight", 1);
        }
    }

    /// Put `request` into its model's shared batcher; its answer goes to the outbox.
    fn start(&mut self, t_ms: f64, request: ForecastRequest) {
        let incoming = self.model.batcher.incoming();
        let prepared = match forecast::prepare_with(request, &self.model.config, 1, &self.st.opts.root_forecast) {
            Ok(p) => p,
            Err(e) => return self.send_error(StreamError::Request(e), Some(t_ms)),
        };
        let reply = submit_batch(&self.st, &self.model, prepared.batch_input(), 1);
        drop(incoming);
        let reply = match reply {
            Ok(r) => r,
            Err(e) => return self.send_error(StreamError::Api(e), Some(t_ms)),
        };
        self.started += 1;
        let seq = self.started;
        let (st, model, outbox, control) = (self.st.clone(), self.model.clone(), self.outbox.clone(), self.control.clone());
        let watchers: Option<WatchSender> = self.watched.as_ref().map(Watched::sender);
        self.in_flight.spawn(async move {
            let answer = async {
                let out = await_batch(reply).await?;
                let response = prepared.response(&model.config, &[out.as_slice()])?;
                serde_json::to_string(&ForecastMessage { t_ms, forecast: &response })
                    .map_err(|e| StreamError::Api(ApiError::Internal(format!("serialising the forecast: {e}"))))
            };
            match answer.await {
                Ok(text) => {
                    if let Some(w) = &watchers {
                        w.send(&text);
                    }
                    outbox.put(seq, text, &st.metrics)
                }
                Err(e) => {
                    st.metrics.stream_error(e.code());
                    let body = json!({ "error": { "code": e.code(), "message": e.to_string(), "t_ms": t_ms } });
                    let _ = control.try_send(Message::Text(Utf8Bytes::from(body.to_string())));
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_outbox_keeps_the_newest_and_counts_the_rest() {
        let m = Metrics::new();
        let o = Outbox::new();
        o.put(1, "a".into(), &m);
        o.put(3, "c".into(), &m);
        o.put(2, "b".into(), &m); // older than the one waiting: dropped
        assert_eq!(o.take().as_deref(), Some("c"));
        assert_eq!(o.take(), None);
        let dropped = crate::client::load::metric_sum(&m.render(), "posecast_stream_forecasts_dropped_total{reason=\"superseded\"}");
        assert_eq!(dropped, 2.0);
    }

    #[test]
    fn the_rate_limit_allows_a_one_second_burst() {
        let mut r = RateLimit::new(5.0);
        assert_eq!((0..8).filter(|_| r.allow()).count(), 5);
        std::thread::sleep(Duration::from_millis(220));
        assert!(r.allow());
    }
}
