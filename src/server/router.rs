//! The route table and the [`Router`] built from it.
//!
//! - [`route_table`]: every route once, with its method, path, handler and whether it is
//!   open without the API key. The router is built from it, [`routes`] lists it for the
//!   OpenAPI test, which checks the served document against it.
//! - Layers, outermost first: [`observe`] (request id, access log, metrics), the body limit
//!   (`--max-body-bytes`, `DefaultBodyLimit`), then on protected routes [`require_api_key`].
//! - An unknown path is 404 `not_found`, a known path with another method 405
//!   `method_not_allowed`; like every error the router itself answers, in the body shape of
//!   the API the path belongs to ([`error_for_path`]: the Open Inference Protocol's under `/v2`).

use std::sync::Arc;

use axum::extract::{DefaultBodyLimit, Request};
use axum::http::Method;
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::{on, MethodFilter, MethodRouter};
use axum::Router;

use super::auth::require_api_key;
use super::error::{ApiError, V2Error};
use super::handlers;
use super::observe::observe;
use super::state::AppState;
use super::{demo, page, stream, v2, watch};

/// One route: its method and path, whether it is open without the API key, its handler.
struct RouteDef {
    method: Method,
    path: &'static str,
    open: bool,
    handler: fn(MethodFilter) -> MethodRouter<Arc<AppState>>,
}

/// Every route the server has.
fn route_table() -> Vec<RouteDef> {
    vec![
        RouteDef { method: Method::POST, path: "/predict", open: false, handler: |f| on(f, handlers::predict) },
        RouteDef { method: Method::GET, path: "/healthz", open: true, handler: |f| on(f, handlers::healthz) },
        RouteDef { method: Method::GET, path: "/readyz", open: true, handler: |f| on(f, handlers::readyz) },
        RouteDef { method: Method::GET, path: "/metrics", open: false, handler: |f| on(f, handlers::metrics) },
        RouteDef { method: Method::GET, path: "/v1/models", open: false, handler: |f| on(f, handlers::models) },
        RouteDef { method: Method::GET, path: "/openapi.json", open: false, handler: |f| on(f, handlers::openapi) },
        RouteDef { method: Method::GET, path: "/v1/stream", open: false, handler: |f| on(f, stream::stream) },
        RouteDef { method: Method::GET, path: "/v1/stream/sessions", open: false, handler: |f| on(f, watch::sessions) },
        RouteDef { method: Method::GET, path: "/v1/stream/watch/{session}", open: false, handler: |f| on(f, watch::watch) },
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

/// The router over `st`: every route of [`route_table`], with the fallbacks and the layers.
pub(super) fn build(st: Arc<AppState>) -> Router {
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

/// `e` in the body shape of the API `path` belongs to (the Open Inference Protocol's under `/v2`).
pub(super) fn error_for_path(path: &str, e: ApiError) -> Response {
    if path == "/v2" || path.starts_with("/v2/") {
        V2Error(e).into_response()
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_route_is_listed_once_and_only_the_health_checks_and_the_page_are_open() {
        let table = route_table();
        let mut seen = std::collections::BTreeSet::new();
        for r in &table {
            assert!(seen.insert((r.method.to_string(), r.path)), "{} {} listed twice", r.method, r.path);
        }
        let open: Vec<&str> = table.iter().filter(|r| r.open).map(|r| r.path).collect();
        assert_eq!(open, ["/healthz", "/readyz", "/", "/v2/health/live", "/v2/health/ready"]);
    }

    #[test]
    fn errors_under_v2_take_that_protocols_body() {
        let v2 = error_for_path("/v2/models/x", ApiError::NotFound("/v2/models/x".into()));
        let ours = error_for_path("/v2x", ApiError::NotFound("/v2x".into()));
        assert_eq!((v2.status().as_u16(), ours.status().as_u16()), (404, 404));
        let body = |r: Response| async move {
            let bytes = axum::body::to_bytes(r.into_body(), 1 << 16).await.unwrap();
            serde_json::from_slice::<serde_json::Value>(&bytes).unwrap()
        };
        let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
        assert!(rt.block_on(body(v2))["error"].is_string());
        assert_eq!(rt.block_on(body(ours))["error"]["code"], "not_found");
    }
}
