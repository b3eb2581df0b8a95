//! What every handler shares ([`AppState`]: the options, the served [`Models`], the
//! metrics, the streaming sessions), and the one path from a parsed request to its model:
//! [`run_batch`] (queue, then wait), or its two halves for a caller that does something
//! between them (the streaming sessions answer in order while forwards run).
//! Each failure on that path is its [`ApiError`] here, so `POST /predict`, the v2 `infer`
//! and `/v1/stream` answer a full queue, a closed batcher or a failed device alike.

use std::sync::Arc;

use super::batcher::{self, SubmitError};
use super::error::ApiError;
use super::metrics::Metrics;
use super::models::{Model, Models};
use super::options::ServerOptions;
use super::stream;
#[cfg(test)]
use crate::config::ModelConfig;

/// The state behind every route: built once by [`super::Server::new`], shared as an `Arc`.
pub(super) struct AppState {
    pub(super) opts: ServerOptions,
    pub(super) models: Models,
    pub(super) metrics: Arc<Metrics>,
    pub(super) sessions: stream::Sessions,
}

/// Queue a batch input with `model`'s batcher and wait for its output.
pub(super) async fn run_batch(st: &AppState, model: &Model, input: Vec<f32>, sequences: usize) -> Result<Vec<f32>, ApiError> {
    await_batch(submit_batch(st, model, input, sequences)?).await
}

/// The first half of [`run_batch`]: queue the input.
pub(super) fn submit_batch(st: &AppState, model: &Model, input: Vec<f32>, sequences: usize) -> Result<batcher::Reply, ApiError> {
    model.batcher.submit(input, sequences).map_err(|e| match e {
        SubmitError::QueueFull => ApiError::queue_full(st.opts.queue),
        SubmitError::Closed => ApiError::ShuttingDown,
    })
}

/// The second half of [`run_batch`]: wait for the output (a dropped reply means the batcher
/// stopped: [`ApiError::ShuttingDown`]).
pub(super) async fn await_batch(reply: batcher::Reply) -> Result<Vec<f32>, ApiError> {
    Ok(reply.await??)
}

/// A server on random weights of the paper's model (CPU backend), not yet warmed up, for
/// the unit tests of the extractors.
#[cfg(test)]
pub(super) fn test_server() -> super::Server {
    let weights = crate::ModelWeights::random(&ModelConfig::paper(10, 25), 1);
    let backend = Box::new(crate::CpuBackend::new(&weights));
    match super::Server::new(backend, None, ServerOptions::default()) {
        Ok(server) => server,
        Err(e) => panic!("a test server: {e}"),
    }
}
