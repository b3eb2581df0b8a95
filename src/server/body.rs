//! Bodies in and out of the JSON routes.
//!
//! - [`ForecastBody`]: the typed extractor of `POST /predict`. In this order, each failure
//!   as its [`ApiError`]: the content type is JSON (415), a model is ready (503), the whole
//!   body arrives within `--max-body-bytes` (413) and `--body-read-timeout-s` (408), it is a
//!   request (400, 422), its model is picked ([`super::models`]; 422 for an unknown name)
//!   and [`forecast::prepare`] (the code of `posecast predict`) accepts it for that model
//!   (422), which is ready (503).
//! - [`require_json`], [`json_content_type`], [`read_body`]: those checks one by one, for
//!   the v2 `infer` body ([`super::v2`]), whose protocol leaves the content type optional;
//!   [`read_body`] is the one body read, with its limit and deadline, of both.
//! - [`JsonBytes`]: a response serialised ahead (off the runtime when large), [`to_json`].
//! - [`offload`]: parsing and serialising above [`OFFLOAD_BODY_BYTES`] or
//!   [`OFFLOAD_SEQUENCES`] run on the blocking pool, so a large request never stalls the
//!   runtime's workers.
//!
//! Policy: the body limit itself is the router's `DefaultBodyLimit` (one limit for every
//! route, also when a chunked body has no `Content-Length`); the extractors only name it.

use std::sync::Arc;

use axum::body::Bytes;
use axum::extract::{FromRequest, Request};
use axum::http::{header, HeaderMap, HeaderValue};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use super::error::ApiError;
use super::models::{Incoming, Model};
use super::options::ServerOptions;
use super::state::AppState;
use crate::forecast::{self, ForecastRequest, Prepared};

/// Bodies above this size are parsed on the blocking pool.
pub(super) const OFFLOAD_BODY_BYTES: usize = 64 << 10;
/// Responses of more sequences than this are built on the blocking pool.
pub(super) const OFFLOAD_SEQUENCES: usize = 16;

/// A `POST /predict` body, checked and parsed, and the model it goes to.
pub(super) struct ForecastBody {
    /// The model that answers it ([`super::models`] says which).
    pub(super) model: Arc<Model>,
    pub(super) prepared: Prepared,
    /// Counts the request as on its way to the batcher from the moment its body is in; drop
    /// it once submitted. The batcher waits for a request being parsed, never for an upload
    /// that may stall for as long as the body deadline.
    pub(super) incoming: Incoming,
}

impl FromRequest<Arc<AppState>> for ForecastBody {
    type Rejection = ApiError;

    async fn from_request(req: Request, st: &Arc<AppState>) -> Result<Self, ApiError> {
        require_json(req.headers())?;
        if !st.models.any_ready() {
            return Err(ApiError::NotReady);
        }
        let body = read_body(req, &st.opts).await?;
        // On its way to every model's batcher until its model is known.
        let incoming = st.models.incoming();
        let s = st.clone();
        let (model, prepared) = offload(body.len() > OFFLOAD_BODY_BYTES, move || -> Result<_, ApiError> {
            let mut request: ForecastRequest = forecast::read_json(&body)?;
            request.smoothing_ms = s.opts.smoothing_for(request.smoothing_ms);
            let model = s.models.pick(&request)?.clone();
            let prepared = forecast::prepare_with(request, &model.config, s.opts.max_sequences, &s.opts.root_forecast)?;
            Ok((model, prepared))
        })
        .await??;
        if !model.batcher.is_ready() {
            return Err(ApiError::NotReady);
        }
        let incoming = incoming.keep(&model);
        Ok(ForecastBody { model, prepared, incoming })
    }
}

/// `Content-Type` must be `application/json` (parameters such as `charset` aside).
pub(super) fn require_json(headers: &HeaderMap) -> Result<(), ApiError> {
    match headers.get(header::CONTENT_TYPE) {
        Some(value) => json_content_type(value),
        None => Err(ApiError::UnsupportedMediaType("no Content-Type".into())),
    }
}

/// `value` is `application/json`, any parameters aside; else a 415 naming what came.
pub(super) fn json_content_type(value: &HeaderValue) -> Result<(), ApiError> {
    let ct = String::from_utf8_lossy(value.as_bytes()).into_owned();
    let essence = ct.split(';').next().unwrap_or("").trim();
    if essence.eq_ignore_ascii_case("application/json") {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMediaType(ct))
    }
}

/// The whole body, within the router's `DefaultBodyLimit` (`--max-body-bytes`, named in the
/// 413) and `--body-read-timeout-s` (408): the one body read of every route that takes a body.
pub(super) async fn read_body(req: Request, opts: &ServerOptions) -> Result<Bytes, ApiError> {
    let (limit, deadline) = (opts.max_body_bytes, opts.body_read_timeout);
    match tokio::time::timeout(deadline, Bytes::from_request(req, &())).await {
        Ok(body) => body.map_err(|r| ApiError::from_body_rejection(r, limit)),
        Err(_) => Err(ApiError::BodyTimeout { limit_s: deadline.as_secs_f64() }),
    }
}

/// Run `f` here when it is small work, on the blocking pool when it is not.
pub(super) async fn offload<T: Send + 'static>(big: bool, f: impl FnOnce() -> T + Send + 'static) -> Result<T, ApiError> {
    if big {
        Ok(tokio::task::spawn_blocking(f).await?)
    } else {
        Ok(f())
    }
}

/// A JSON response body, serialised ahead.
pub(super) struct JsonBytes(pub(super) Vec<u8>);

/// `value` serialised as a [`JsonBytes`].
pub(super) fn to_json(value: &impl Serialize) -> Result<JsonBytes, ApiError> {
    serde_json::to_vec(value).map(JsonBytes).map_err(|e| ApiError::Internal(format!("serialising the response: {e}")))
}

impl IntoResponse for JsonBytes {
    fn into_response(self) -> Response {
        ([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], self.0).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::state::test_server;
    use crate::server::Server;

    fn post(content_type: Option<&str>, body: String) -> Request {
        let mut req = Request::builder().method("POST").uri("/predict");
        if let Some(ct) = content_type {
            req = req.header(header::CONTENT_TYPE, ct);
        }
        req.body(axum::body::Body::from(body)).unwrap()
    }

    /// The extractor's answer for a body: its sequences or its error's (status, code).
    async fn extract(s: &Server, content_type: Option<&str>, body: String) -> Result<usize, (u16, &'static str)> {
        match ForecastBody::from_request(post(content_type, body), &s.state).await {
            Ok(b) => Ok(b.prepared.sequences.len()),
            Err(e) => Err((e.status().as_u16(), e.code())),
        }
    }

    fn frames(n: usize) -> String {
        serde_json::json!({ "frames": vec![vec![1.5; 66]; n] }).to_string()
    }

    #[tokio::test]
    async fn the_content_type_comes_first_then_readiness() {
        let s = test_server();
        assert_eq!(extract(&s, None, frames(10)).await, Err((415, "unsupported_media_type")));
        assert_eq!(extract(&s, Some("text/plain"), frames(10)).await, Err((415, "unsupported_media_type")));
        // Not warmed up: a JSON body waits for nothing and is not read.
        assert_eq!(extract(&s, Some("application/json"), "{".into()).await, Err((503, "not_ready")));
    }

    #[tokio::test]
    async fn a_ready_server_parses_the_body_or_says_what_is_wrong() {
        let s = test_server();
        s.warm_up().await.unwrap();
        assert_eq!(extract(&s, Some("Application/JSON; charset=utf-8"), frames(10)).await, Ok(1));
        assert_eq!(extract(&s, Some("application/json"), "{".into()).await, Err((400, "malformed_json")));
        assert_eq!(extract(&s, Some("application/json"), frames(9)).await, Err((422, "too_few_frames")));
        let two = serde_json::json!({ "sequences": [vec![vec![1.5; 66]; 10], vec![vec![2.5; 96]; 12]] }).to_string();
        assert_eq!(extract(&s, Some("application/json"), two).await, Ok(2));
        // Large enough to be parsed on the blocking pool, with the same answer.
        let big = serde_json::json!({ "sequences": vec![vec![vec![-1234.567890123_f64; 96]; 10]; 8] }).to_string();
        assert!(big.len() > OFFLOAD_BODY_BYTES);
        assert_eq!(extract(&s, Some("application/json"), big).await, Ok(8));
    }

    #[test]
    fn an_unserialisable_response_is_an_internal_error() {
        let mut map = std::collections::HashMap::new();
        map.insert(vec![1u8], 1);
        let Err(e) = to_json(&map) else { panic!("a map with non-string keys serialised") };
        assert_eq!(e.code(), "internal_error");
        assert!(e.to_string().contains("serialising the response"), "{e}");
    }
}
