//! The outermost layer, around every request: its id, its log lines, its metrics.
//!
//! Policy: a request's id is its `x-request-id` when that is 1 to 128 visible ASCII
//! characters, else a fresh one (this process's salt and a counter, 24 hex digits); it is
//! echoed in the response and held by a tracing span, so every log line of the request
//! carries it. One access-log line per request: `warn` for a 5xx, `debug` for a successful
//! health check or scrape (they come every few seconds), `info` for the rest. The request
//! metrics are counted by matched route, `unmatched` for a 404, so a scan of random paths
//! cannot grow the label set.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Instant;

use axum::extract::{MatchedPath, Request, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

use super::state::AppState;

/// The header that carries a request's id, in and out.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

static REQUEST_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh id: this process's salt and a counter, 24 hex digits.
fn new_request_id() -> String {
    static SALT: OnceLock<u32> = OnceLock::new();
    let salt = SALT.get_or_init(|| {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let mut mt = rand_mt::Mt::new((nanos as u32) ^ ((nanos >> 32) as u32) ^ std::process::id().rotate_left(16));
        mt.next_u32()
    });
    format!("{salt:08x}{:016x}", REQUEST_COUNTER.fetch_add(1, Ordering::Relaxed))
}

/// The caller's id, when it is one we can echo and log as it is.
fn incoming_request_id(headers: &HeaderMap) -> Option<String> {
    let v = headers.get(&REQUEST_ID)?.to_str().ok()?;
    (!v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_graphic())).then(|| v.to_string())
}

/// The request id (taken from `x-request-id` or generated, echoed back), a tracing span
/// holding it for every log line of the request, the access log line, and the request
/// metrics by matched route.
pub(super) async fn observe(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_callers_id_is_kept_only_when_it_can_be_echoed_as_it_is() {
        let with = |v: &str| {
            let mut h = HeaderMap::new();
            h.insert(REQUEST_ID, HeaderValue::from_str(v).unwrap());
            incoming_request_id(&h)
        };
        assert_eq!(with("abc-123").as_deref(), Some("abc-123"));
        assert_eq!(with(""), None);
        assert_eq!(with("has space"), None);
        assert_eq!(with(&"x".repeat(129)), None);
        assert_eq!(incoming_request_id(&HeaderMap::new()), None);
    }

    #[test]
    fn fresh_ids_are_24_hex_digits_and_differ() {
        let (a, b) = (new_request_id(), new_request_id());
        assert_ne!(a, b);
        for id in [a, b] {
            assert!(id.len() == 24 && id.bytes().all(|c| c.is_ascii_hexdigit()), "{id}");
        }
    }
}
