//! The API key (`--api-key`): a middleware on every route the router does not mark open.
//!
//! Policy: the key comes as `Authorization: Bearer KEY` or `x-api-key: KEY`, compared in
//! constant time; a request without it gets 401 `unauthorized` (with `WWW-Authenticate`),
//! in the body shape of the API its path belongs to. Without `--api-key` every route is open.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::Response;

use super::error::ApiError;
use super::router::error_for_path;
use super::state::AppState;

pub(super) async fn require_api_key(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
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

/// Constant-time comparison, so the key cannot be guessed byte by byte from timings.
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_secret_matches_only_itself() {
        assert!(same_secret(b"s3cret", b"s3cret"));
        assert!(!same_secret(b"s3cret", b"s3creT"));
        assert!(!same_secret(b"s3cret", b"s3cre"));
        assert!(!same_secret(b"", b"x"));
    }
}
