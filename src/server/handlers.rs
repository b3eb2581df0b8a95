//! The handlers of the posecast API's own routes (the router in [`super::router`] names
//! them): thin, each a few lines over [`AppState`], with its failures as [`ApiError`]s.
//! `POST /predict` takes its body already checked and parsed, with its model picked
//! ([`ForecastBody`]), and runs it through that model's batcher ([`run_batch`]), answering
//! [`crate::forecast::Prepared::response`].

use std::sync::Arc;

use axum::extract::State;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};

use super::body::{offload, to_json, ForecastBody, JsonBytes, OFFLOAD_SEQUENCES};
use super::error::ApiError;
use super::models::Model;
use super::openapi;
use super::state::{run_batch, AppState};
use crate::config::ModelConfig;
use crate::forecast;
use crate::pose::layout::Layout;

/// `POST /predict`: a forecast for every sequence of the body, by the model it picked.
pub(super) async fn predict(State(st): State<Arc<AppState>>, body: ForecastBody) -> Result<JsonBytes, ApiError> {
    let ForecastBody { model, prepared, incoming } = body;
    let sequences = prepared.sequences.len();
    tracing::debug!(sequences, model = %model.config.name, queued = model.batcher.queue_depth(), "submitting");
    let input = prepared.batch_input();
    // No longer "on its way" once submitted: released first, so the batcher never waits for
    // the very job it has just received.
    drop(incoming);
    let out = run_batch(&st, &model, input, sequences).await?;
    offload(sequences > OFFLOAD_SEQUENCES, move || {
        let m = &model.config;
        let outputs: Vec<&[f32]> = out.chunks(m.nodes * m.seq_len()).collect();
        to_json(&prepared.response(m, &outputs)?)
    })
    .await?
}

/// `GET /healthz`: the process answers.
pub(super) async fn healthz() -> Json<Value> {
    Json(json!({ "status": "ok" }))
}

/// `GET /readyz`: 200 once every model's warm-up forecast succeeded, 503 before and after a
/// device failure.
pub(super) async fn readyz(State(st): State<Arc<AppState>>) -> Result<Json<Value>, ApiError> {
    if st.models.all_ready() {
        Ok(Json(json!({ "status": "ready" })))
    } else {
        Err(ApiError::NotReady)
    }
}

/// `GET /metrics`: the Prometheus text format.
pub(super) async fn metrics(State(st): State<Arc<AppState>>) -> Response {
    let content_type = HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8");
    ([(header::CONTENT_TYPE, content_type)], st.metrics.render()).into_response()
}

/// `GET /v1/models`: every served model, the default first: what it takes and where it runs.
pub(super) async fn models(State(st): State<Arc<AppState>>) -> Json<Value> {
    let models: Vec<Value> = st.models.iter().map(|model| describe(&st, model)).collect();
    Json(json!({ "models": models }))
}

/// One model's entry in `/v1/models`.
fn describe(st: &AppState, model: &Model) -> Value {
    let m = &model.config;
    let (backend, adapter) = model.batcher.backend();
    json!({
        "name": m.name,
        "input_n": m.input_n,
        "output_n": m.output_n,
        "fps": m.fps,
        "horizon_ms": m.horizon_ms(),
        "frame_layouts": frame_layouts(m),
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
        "max_batch": st.opts.max_batch,
        "root_forecast": root_forecast(st, m)
    })
}

/// How this model's world-frame requests forecast the root: held, constant velocity, or the
/// server's learned map where it fits the model (`RootForecast::kind_for` and `learned_for`,
/// which `forecast::prepare_with` follows).
fn root_forecast(st: &AppState, m: &ModelConfig) -> Value {
    let root = st.opts.root_forecast.as_ref();
    match root.learned_for(m) {
        Some(r) => json!({
            "kind": root.kind_for(m), "steps": r.steps, "fps": r.fps,
            "jitter_limit_deg": r.jitter_limit_deg.is_finite().then_some(r.jitter_limit_deg)
        }),
        None => json!({ "kind": root.kind_for(m) }),
    }
}

/// The frame layouts a model takes, as [`forecast::served_layouts`] decides them (the one
/// place that does). Human3.6M's 22- and 32-joint layouts keep their first names (`joints22`,
/// `joints32`); the others are named by their request `layout` value.
fn frame_layouts(config: &ModelConfig) -> Value {
    let layouts: Vec<Value> = forecast::served_layouts(config)
        .into_iter()
        .map(|l| {
            let name = match l {
                Layout::Joints22 => "joints22",
                Layout::Joints32 => "joints32",
                _ => l.name(),
            };
            json!({ "name": name, "layout": l.name(), "values_per_frame": l.width(), "joints": l.joints().len() })
        })
        .collect();
    Value::Array(layouts)
}

/// `GET /openapi.json`: this server's OpenAPI document.
pub(super) async fn openapi(State(st): State<Arc<AppState>>) -> Json<Value> {
    let models: Vec<&ModelConfig> = st.models.iter().map(|m| &m.config).collect();
    Json(openapi::document(&models, &st.opts))
}
