//! Watching a streaming session: `GET /v1/stream/sessions` and `GET /v1/stream/watch/{session}`.
//!
//! A robot streams to `GET /v1/stream`; anyone else (the live page, a dashboard, a logger) can
//! watch that session, read-only, without the robot doing anything: every frame the session
//! takes and every forecast it is sent go to its watchers too, as the very messages the session
//! exchanges (`{"t_ms", "frame"}` and `{"t_ms", "forecast"}`).
//!
//! - **Listing**: `GET /v1/stream/sessions` gives every configured session: its id, the name
//!   its config gave (`"name"`, optional), its model, its config, the layout of its frames, how many frames
//!   it has taken, its watchers, and how long it has been open.
//! - **Watching**: `GET /v1/stream/watch/{session}` (a WebSocket upgrade; `{session}` is the id
//!   the session's `ready` message gave, or its name) answers
//!   `{"watching": {"session", "name", "config", "model", "layout"}}`, then the session's
//!   messages as they happen, and closes with 1000 when the session ends (1001 on shutdown).
//!   What the watcher sends is ignored, but a close.
//!
//! Policy:
//! - **A watcher never slows its session.** Messages go to watchers through a broadcast of
//!   [`WATCH_CAPACITY`] messages; a watcher that reads slower than the session runs skips what it
//!   missed (counted, `posecast_stream_forecasts_dropped_total{reason="watch_lagged"}`) and goes
//!   on from the newest. A session without watchers serialises nothing for them.
//! - **Watchers count as sessions** for `--max-sessions`, and the API key applies to the
//!   upgrade, as for `GET /v1/stream`.
//! - **Names are unique** among open sessions: a config naming one in use is `invalid_config`.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{close_code, CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::response::Response;
use axum::Json;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use tokio::sync::broadcast;

use super::state::AppState;
use crate::server::error::ApiError;

/// Messages a watcher may fall behind its session before it skips ahead.
pub const WATCH_CAPACITY: usize = 64;
/// The longest session name.
pub const MAX_NAME_LEN: usize = 64;

/// The configured sessions that can be watched.
#[derive(Default)]
pub struct Registry {
    inner: Mutex<RegistryInner>,
}

#[derive(Default)]
struct RegistryInner {
    next_id: u64,
    open: BTreeMap<u64, Arc<Entry>>,
}

/// One watchable session.
pub struct Entry {
    id: u64,
    name: Option<String>,
    /// The name of the model that answers the session.
    model: String,
    config: Value,
    opened: Instant,
    frames: AtomicU64,
    layout: Mutex<Option<&'static str>>,
    tx: broadcast::Sender<Utf8Bytes>,
}

impl Entry {
    fn describe(&self) -> Value {
        json!({
            "session": self.id.to_string(),
            "name": self.name,
            "model": self.model,
            "config": self.config,
            "layout": *lock(&self.layout),
            "frames": self.frames.load(Ordering::Relaxed),
            "watchers": self.tx.receiver_count(),
            "open_s": (self.opened.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        })
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Why a session cannot be registered.
#[derive(Debug, thiserror::Error)]
pub enum NameError {
    #[error("`name` {0:?} is in use by another open session")]
    InUse(String),
    #[error(
        "`name` must be 1 to {MAX_NAME_LEN} characters of A-Z, a-z, 0-9, `.`, `_` and `-`, and not all digits (those are session ids)"
    )]
    Invalid,
}

impl Registry {
    /// Register a configured session answered by `model`; it is listed and watchable until
    /// the handle drops.
    pub fn register(self: &Arc<Self>, name: Option<String>, model: &str, config: Value) -> Result<Watched, NameError> {
        if let Some(n) = &name {
            let valid_char = |c: char| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-');
            if n.is_empty() || n.len() > MAX_NAME_LEN || !n.chars().all(valid_char) || n.chars().all(|c| c.is_ascii_digit()) {
                return Err(NameError::Invalid);
            }
        }
        let mut inner = lock(&self.inner);
        if let Some(n) = &name {
            if inner.open.values().any(|e| e.name.as_deref() == Some(n)) {
                return Err(NameError::InUse(n.clone()));
            }
        }
        inner.next_id += 1;
        let id = inner.next_id;
        let entry = Arc::new(Entry {
            id,
            name,
            model: model.to_string(),
            config,
            opened: Instant::now(),
            frames: AtomicU64::new(0),
            layout: Mutex::new(None),
            tx: broadcast::channel(WATCH_CAPACITY).0,
        });
        inner.open.insert(id, entry.clone());
        Ok(Watched { registry: self.clone(), entry })
    }

    /// The open session with this id or name.
    fn find(&self, session: &str) -> Option<Arc<Entry>> {
        let inner = lock(&self.inner);
        match session.parse::<u64>() {
            Ok(id) => inner.open.get(&id).cloned(),
            Err(_) => inner.open.values().find(|e| e.name.as_deref() == Some(session)).cloned(),
        }
    }

    fn list(&self) -> Vec<Value> {
        lock(&self.inner).open.values().map(|e| e.describe()).collect()
    }
}

/// A session's side of the registry: what it tells its watchers. Dropping it ends the watch.
pub struct Watched {
    registry: Arc<Registry>,
    entry: Arc<Entry>,
}

impl Watched {
    pub fn id(&self) -> u64 {
        self.entry.id
    }

    pub fn name(&self) -> Option<&str> {
        self.entry.name.as_deref()
    }

    /// A frame the session took. `message` builds the watchers' copy, only when there are any.
    pub fn frame(&self, layout: &'static str, message: impl FnOnce() -> String) {
        self.entry.frames.fetch_add(1, Ordering::Relaxed);
        *lock(&self.entry.layout) = Some(layout);
        self.send(message);
    }

    /// A forecast (or any other message) the session's client is sent.
    pub fn send(&self, message: impl FnOnce() -> String) {
        if self.entry.tx.receiver_count() > 0 {
            // An error means the last watcher left meanwhile: nobody to tell.
            let _ = self.entry.tx.send(Utf8Bytes::from(message()));
        }
    }

    /// A sender for a task that outlives this borrow (a forecast in flight).
    pub fn sender(&self) -> WatchSender {
        WatchSender(self.entry.tx.clone())
    }
}

impl Drop for Watched {
    fn drop(&mut self) {
        lock(&self.registry.inner).open.remove(&self.entry.id);
    }
}

/// The watchers of one session, for a forecast task.
#[derive(Clone)]
pub struct WatchSender(broadcast::Sender<Utf8Bytes>);

impl WatchSender {
    pub fn send(&self, message: &str) {
        if self.0.receiver_count() > 0 {
            let _ = self.0.send(Utf8Bytes::from(message));
        }
    }
}

/// `GET /v1/stream/sessions`.
pub(super) async fn sessions(State(st): State<Arc<AppState>>) -> Json<Value> {
    Json(json!({ "sessions": st.sessions.registry.list() }))
}

/// `GET /v1/stream/watch/{session}`: check, find the session, take a session slot, upgrade.
pub(super) async fn watch(
    State(st): State<Arc<AppState>>,
    Path(session): Path<String>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|r| ApiError::UpgradeRequired(r.body_text()))?;
    if st.sessions.stopping() {
        return Err(ApiError::ShuttingDown);
    }
    let Some(entry) = st.sessions.registry.find(&session) else {
        return Err(ApiError::NotFound(format!(
            "no open streaming session {session:?} (GET /v1/stream/sessions lists them, by id and name)"
        )));
    };
    let permit = st.sessions.permit().ok_or_else(|| {
        st.metrics.stream_session_closed("too_many_sessions");
        ApiError::TooManySessions { max: st.sessions.max() }
    })?;
    // Subscribed before the upgrade, so no message between the answer and the first read is lost.
    let rx = entry.tx.subscribe();
    Ok(ws.on_failed_upgrade(|e| tracing::debug!(error = %e, "WebSocket upgrade failed")).on_upgrade(move |socket| async move {
        run(st, socket, entry, rx).await;
        drop(permit);
    }))
}

async fn run(st: Arc<AppState>, socket: WebSocket, entry: Arc<Entry>, mut rx: broadcast::Receiver<Utf8Bytes>) {
    st.metrics.stream_watchers_open.increment(1.0);
    let (mut sink, mut stream) = socket.split();
    let mut stop = st.sessions.stop_signal();
    // The guard `wait_for` returns must not live across the loop's awaits.
    let stopping = async move {
        let _ = stop.wait_for(|stopping| *stopping).await;
    };
    tokio::pin!(stopping);
    let hello = json!({ "watching": {
        "session": entry.id.to_string(),
        "name": entry.name,
        "config": entry.config,
        "model": entry.model,
        "layout": *lock(&entry.layout),
    }});
    let mut close = None;
    if sink.send(Message::Text(Utf8Bytes::from(hello.to_string()))).await.is_ok() {
        drop(entry);
        close = loop {
            tokio::select! {
                msg = rx.recv() => match msg {
                    Ok(text) => {
                        if sink.send(Message::Text(text)).await.is_err() {
                            break None;
                        }
                    }
                    Err(broadcast::error::RecvError::Lagged(n)) => st.metrics.stream_dropped("watch_lagged", n),
                    Err(broadcast::error::RecvError::Closed) => {
                        break Some(CloseFrame { code: close_code::NORMAL, reason: "the session ended".into() })
                    }
                },
                msg = stream.next() => match msg {
                    None | Some(Ok(Message::Close(_))) | Some(Err(_)) => break None,
                    // A watcher only listens.
                    Some(Ok(_)) => {}
                },
                _ = &mut stopping => {
                    break Some(CloseFrame { code: close_code::AWAY, reason: "the server is shutting down".into() })
                }
            }
        };
    }
    if let Some(frame) = close {
        let _ = tokio::time::timeout(super::stream::FLUSH_LIMIT, sink.send(Message::Close(Some(frame)))).await;
    }
    let _ = sink.close().await;
    st.metrics.stream_watchers_open.decrement(1.0);
}

/// The OpenAPI operations (without the common parameters and responses) of these routes, for
/// [`super::openapi`].
pub(super) fn openapi_operations(error: &dyn Fn(&str, &[u16], bool) -> Value) -> Vec<(&'static str, Value)> {
    let list = json!({
        "operationId": "streamSessions",
        "summary": "The open streaming sessions that can be watched: id, name, config, frame layout, frames taken, watchers, seconds open.",
        "tags": ["Streaming"],
        "responses": { "200": {
            "description": "The sessions.",
            "headers": { "x-request-id": { "$ref": "#/components/headers/RequestId" } },
            "content": { "application/json": { "schema": {
                "type": "object", "required": ["sessions"],
                "properties": { "sessions": { "type": "array", "items": {
                    "type": "object", "required": ["session", "name", "model", "config", "layout", "frames", "watchers", "open_s"],
                    "properties": {
                        "session": { "type": "string" },
                        "name": { "type": ["string", "null"] },
                        "model": { "type": "string" },
                        "config": { "type": "object" },
                        "layout": { "type": ["string", "null"] },
                        "frames": { "type": "integer", "minimum": 0 },
                        "watchers": { "type": "integer", "minimum": 0 },
                        "open_s": { "type": "number", "minimum": 0 }
                    }
                } } }
            } } }
        } }
    });
    let watch = json!({
        "operationId": "streamWatch",
        "summary": "Watch a streaming session over WebSocket, read-only: every frame it takes and every forecast it is sent.",
        "description": format!(
            "Upgrade with the WebSocket handshake. `{{session}}` is the id of the session's `ready` message or the `name` of its config. \
             Answered `{{\"watching\": {{\"session\", \"name\", \"config\", \"model\", \"layout\"}}}}`, then the session's `{{\"t_ms\", \"frame\"}}` \
             and `{{\"t_ms\", \"forecast\"}}` messages as they happen; closed with 1000 when the session ends. A watcher more than \
             {WATCH_CAPACITY} messages behind skips ahead. Watchers count towards --max-sessions."
        ),
        "tags": ["Streaming"],
        "parameters": [{ "name": "session", "in": "path", "required": true, "schema": { "type": "string" } }],
        "responses": {
            "101": { "description": "Switching protocols: the watch runs over the WebSocket." },
            "404": error("No open session with this id or name.", &[404], false),
            "426": error("Not a WebSocket upgrade request (a plain GET).", &[426], false),
            "503": error("Too many open sessions (--max-sessions), or the server is shutting down.", &[503], true)
        }
    });
    vec![("/v1/stream/sessions", list), ("/v1/stream/watch/{session}", watch)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked_and_unique_and_free_again_once_the_session_ends() {
        let r = Arc::new(Registry::default());
        let a = r.register(Some("robot-1".into()), "m", json!({})).unwrap();
        assert!(matches!(r.register(Some("robot-1".into()), "m", json!({})), Err(NameError::InUse(_))));
        for bad in ["", "12", "a b", "é", &"x".repeat(MAX_NAME_LEN + 1)] {
            assert!(matches!(r.register(Some(bad.into()), "m", json!({})), Err(NameError::Invalid)), "{bad:?}");
        }
        let b = r.register(None, "m", json!({"fps": 30})).unwrap();
        assert_ne!(a.id(), b.id());
        assert_eq!(r.find("robot-1").map(|e| e.id), Some(a.id()));
        assert_eq!(r.find(&b.id().to_string()).map(|e| e.id), Some(b.id()));
        assert_eq!(r.list().len(), 2);
        drop(a);
        assert!(r.find("robot-1").is_none());
        assert!(r.register(Some("robot-1".into()), "m", json!({})).is_ok());
    }

    #[test]
    fn a_session_without_watchers_builds_no_messages_and_a_lagging_watcher_skips_ahead() {
        let r = Arc::new(Registry::default());
        let w = r.register(None, "m", json!({})).unwrap();
        w.frame("h36m-32", || unreachable!("no watcher, no message"));
        let mut rx = w.entry.tx.subscribe();
        for k in 0..WATCH_CAPACITY + 5 {
            w.send(|| k.to_string());
        }
        assert!(matches!(rx.try_recv(), Err(broadcast::error::TryRecvError::Lagged(5))));
        assert_eq!(rx.try_recv().ok().as_deref(), Some("5"));
        assert_eq!(w.entry.describe()["frames"], 1);
        assert_eq!(w.entry.describe()["layout"], "h36m-32");
    }
}
