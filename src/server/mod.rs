//! The HTTP server: `posecast serve`.
//!
//! [`Server`] (here) holds the state, hands out its [`Router`] and [`Server::serve`]s it
//! with graceful shutdown. Each module has one job:
//!
//! - [`options`]: [`ServerOptions`], their defaults and validation, [`ServerError`].
//! - `state`: the `AppState` every handler shares, and the one path from a parsed
//!   request to its model through the [`batcher`] (`run_batch`).
//! - [`models`]: the served models (one or several weight files), each with its own batcher
//!   and metrics, and the rule that picks the model of a request.
//! - `router`: the route table (method, path, handler, open or behind the key), the
//!   [`Router`] built from it with its layers and fallbacks, [`routes`].
//! - `handlers`: `POST /predict`, `/healthz`, `/readyz`, `/metrics`, `/v1/models`,
//!   `/openapi.json`.
//! - `body`: the typed extractor of the forecast body (`ForecastBody`: content type,
//!   readiness, body limit and deadline, parsed with [`crate::forecast::parse_request`], the
//!   same code as `posecast predict`) and the JSON response.
//! - `auth`: the API key; `observe`: request ids, the access log, the request metrics.
//! - [`error`]: [`error::ApiError`] maps every failure to its status and JSON body, in one
//!   place; the other errors (a failed forward, a dropped reply, a failed worker task) come
//!   into it through `From`, so handlers are a few lines of `?`.
//! - [`v2`]: the Open Inference Protocol (KServe v2) routes, through the same batcher and
//!   validation; errors under `/v2` in that protocol's body ([`error::V2Error`]).
//! - [`stream`]: `GET /v1/stream`, streaming sessions over WebSocket, through the same
//!   validation and the same batcher.
//! - [`page`]: the live page at `GET /`; [`demo`]: the S5 windows it replays (`--demo-data`).
//! - [`conn`] accepts connections and holds each to its header-read and idle deadlines and
//!   the cap on open connections; the body deadline is the body extractors' (`body`).
//! - [`metrics`]: the Prometheus metrics; [`openapi`]: the served document.
//!
//! Policy: handlers are thin (check, parse, submit, answer); every check a body gets is in
//! its extractor, every status and error code in [`error`], every route in the table.
//!
//! Tests and embedders build a [`Server`] from any [`Backend`], serve it on their own
//! listener, and decide when it warms up.

mod auth;
pub mod batcher;
mod body;
pub mod conn;
pub mod demo;
pub mod error;
mod handlers;
pub mod metrics;
pub mod models;
mod observe;
pub mod openapi;
pub mod options;
pub mod page;
mod router;
mod state;
pub mod stream;
pub mod v2;
pub mod watch;

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use tokio::net::TcpListener;

use crate::backend::Backend;
use crate::config::ModelConfig;
use batcher::{Fallback, ForwardError};
use metrics::Metrics;
use models::{ModelBackend, Models};
use state::AppState;

pub use error::ERROR_CODES;
pub use observe::REQUEST_ID;
pub use options::{ServerError, ServerOptions};
pub use router::routes;

/// A server: build it, take its [`Server::router`] or [`Server::serve`] it, warm it up.
#[derive(Clone)]
pub struct Server {
    state: Arc<AppState>,
}

impl Server {
    /// A server on `backend`, not yet ready (see [`Server::warm_up`]). `fallback` builds the
    /// backend to switch to after a device failure.
    pub fn new(backend: Box<dyn Backend>, fallback: Option<Fallback>, opts: ServerOptions) -> Result<Self, ServerError> {
        Self::with_models(vec![ModelBackend { backend, fallback }], opts)
    }

    /// A server of several models, the first the default (see [`models`] for which one
    /// answers a request); their names must differ.
    pub fn with_models(backends: Vec<ModelBackend>, opts: ServerOptions) -> Result<Self, ServerError> {
        opts.validate()?;
        let metrics = Arc::new(Metrics::new());
        let models = Models::start(backends, &opts, &metrics)?;
        let sessions = stream::Sessions::new(opts.max_sessions);
        Ok(Server { state: Arc::new(AppState { opts, models, metrics, sessions }) })
    }

    /// The default model (the first served).
    pub fn model(&self) -> &ModelConfig {
        &self.state.models.default_model().config
    }

    /// Every served model, the default first.
    pub fn models(&self) -> Vec<&ModelConfig> {
        self.state.models.iter().map(|m| &m.config).collect()
    }

    pub fn options(&self) -> &ServerOptions {
        &self.state.opts
    }

    /// Run one forecast through each model's batcher, one model after the other; `/readyz`
    /// answers 200 once every one succeeded.
    pub async fn warm_up(&self) -> Result<(), ForwardError> {
        for m in self.state.models.iter() {
            let started = Instant::now();
            if let Err(e) = m.batcher.warm_up().await {
                tracing::error!(model = %m.config.name, error = %e, "warm-up failed");
                return Err(e);
            }
            let (backend, adapter) = m.batcher.backend();
            let ms = started.elapsed().as_secs_f64() * 1e3;
            tracing::info!(model = %m.config.name, %backend, %adapter, ms, "warm-up done: model ready");
        }
        Ok(())
    }

    /// Whether every model is ready.
    pub fn is_ready(&self) -> bool {
        self.state.models.all_ready()
    }

    /// Sequences waiting for a forward, all models together.
    pub fn queue_depth(&self) -> usize {
        self.state.models.iter().map(|m| m.batcher.queue_depth()).sum()
    }

    /// The Prometheus text of this server's metrics.
    pub fn metrics_text(&self) -> String {
        self.state.metrics.render()
    }

    /// The OpenAPI document of this server.
    pub fn openapi(&self) -> serde_json::Value {
        openapi::document(&self.models(), &self.state.opts)
    }

    /// The router: every route of [`routes`], with the fallbacks, body limit, request ids,
    /// logging, metrics and (for protected routes) the API key check.
    pub fn router(&self) -> Router {
        router::build(self.state.clone())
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
        // Joining the batcher threads blocks; each returns once every queued job is answered.
        if tokio::task::spawn_blocking(move || state.models.iter().for_each(|m| m.batcher.close())).await.is_err() {
            tracing::error!("closing the batcher failed");
        }
        tracing::info!("server stopped");
        result
    }
}
