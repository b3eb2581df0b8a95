//! The live page's replay source: `posecast serve --demo-data DIR` loads the standard S5 test
//! windows of every action (the ones `posecast eval` scores and `posecast render` draws) once at
//! start, and serves them read-only:
//!
//! - `GET /v1/demo/windows`: what there is (`available` is false without `--demo-data`);
//! - `GET /v1/demo/windows/{action}/{index}`: one window, its observed frames and the truth
//!   that followed, 96 values a frame (mm, root at the origin, y up), ready to be sent to
//!   `POST /predict` as they are.
//!
//! The page forecasts through `POST /predict` like any client; nothing here runs the model.

use std::path::Path;
use std::sync::Arc;

use axum::extract::{Path as UrlPath, State};
use axum::Json;
use rayon::prelude::*;
use serde_json::{json, Value};

use super::error::ApiError;
use super::state::AppState;
use crate::data::h36m::ACTIONS;
use crate::render::{test_windows, RenderError, TestWindow};

/// The windows of every action that has them, loaded once.
pub struct DemoSet {
    input_n: usize,
    actions: Vec<(&'static str, Vec<TestWindow>)>,
}

impl std::fmt::Debug for DemoSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let windows: usize = self.actions.iter().map(|(_, w)| w.len()).sum();
        write!(f, "DemoSet({} actions, {windows} windows)", self.actions.len())
    }
}

impl DemoSet {
    /// Every action's standard test windows in `dir`, `input_n + output_n` frames each. An
    /// action without them is left out with a warning; a directory that yields none is an error.
    pub fn load(dir: &Path, input_n: usize, output_n: usize) -> Result<Self, RenderError> {
        let loaded: Vec<Result<Vec<TestWindow>, RenderError>> =
            ACTIONS.as_slice().par_iter().map(|a| test_windows(dir, a, input_n, input_n + output_n)).collect();
        let mut actions = Vec::new();
        for (action, windows) in ACTIONS.iter().zip(loaded) {
            match windows {
                Ok(w) => actions.push((*action, w)),
                Err(e @ RenderError::Skipped { .. }) => tracing::warn!("demo data: {e}"),
                Err(e) => return Err(e),
            }
        }
        if actions.is_empty() {
            return Err(RenderError::Skipped { action: "every action".into(), why: format!("no S5 recordings in {}", dir.display()) });
        }
        Ok(DemoSet { input_n, actions })
    }

    /// How many windows of how many actions.
    pub fn summary(&self) -> String {
        format!("{self:?}")
    }

    fn window(&self, action: &str, index: &str) -> Result<&TestWindow, ApiError> {
        let (_, windows) = self.actions.iter().find(|(a, _)| *a == action).ok_or_else(|| {
            let known: Vec<&str> = self.actions.iter().map(|(a, _)| *a).collect();
            ApiError::NotFound(format!("demo action `{action}` (the demo data has {})", known.join(", ")))
        })?;
        index.parse::<usize>().ok().and_then(|i| windows.get(i)).ok_or_else(|| {
            ApiError::NotFound(format!("demo window `{index}` of {action} (it has windows 0 to {})", windows.len().saturating_sub(1)))
        })
    }
}

/// `GET /v1/demo/windows`.
pub(super) async fn list(State(st): State<Arc<AppState>>) -> Json<Value> {
    let m = &st.models.default_model().config;
    let actions: Vec<Value> = st
        .opts
        .demo
        .iter()
        .flat_map(|d| &d.actions)
        .map(|(action, windows)| {
            let w: Vec<Value> =
                windows.iter().map(|w| json!({ "index": w.index, "subaction": w.subaction, "start_frame": w.start_frame })).collect();
            json!({ "action": action, "windows": w })
        })
        .collect();
    Json(json!({
        "available": st.opts.demo.is_some(),
        "subject": "S5",
        "fps": m.fps,
        "input_n": m.input_n,
        "output_n": m.output_n,
        "actions": actions
    }))
}

/// `GET /v1/demo/windows/{action}/{index}`.
pub(super) async fn window(
    State(st): State<Arc<AppState>>,
    UrlPath((action, index)): UrlPath<(String, String)>,
) -> Result<Json<Value>, ApiError> {
    let demo =
        st.opts.demo.as_deref().ok_or_else(|| ApiError::NotFound("demo windows: this server was started without --demo-data".into()))?;
    let w = demo.window(&action, &index)?;
    let (observed, truth) = w.poses.split_at(demo.input_n.min(w.poses.len()));
    Ok(Json(json!({
        "action": w.action,
        "index": w.index,
        "subaction": w.subaction,
        "start_frame": w.start_frame,
        "fps": st.models.default_model().config.fps,
        "layout": "h36m-32",
        "observed": observed.iter().map(|p| p.to_vec()).collect::<Vec<_>>(),
        "truth": truth.iter().map(|p| p.to_vec()).collect::<Vec<_>>()
    })))
}

/// Named OpenAPI fragments: (path, operation) or (schema name, schema).
type Named = Vec<(&'static str, Value)>;

/// The OpenAPI operations (without the common parameters and responses) and schemas of these
/// routes, for [`super::openapi`].
pub(super) fn openapi_operations(error: &dyn Fn(&str, &[u16]) -> Value) -> (Named, Named) {
    let ok = |description: &str, schema: &str| {
        json!({
            "description": description,
            "headers": { "x-request-id": { "$ref": "#/components/headers/RequestId" } },
            "content": { "application/json": { "schema": { "$ref": format!("#/components/schemas/{schema}") } } }
        })
    };
    let list = json!({
        "operationId": "demoWindows",
        "summary": "The replay data of the live page: the standard S5 test windows of each action (`available` is false unless the server was started with --demo-data).",
        "tags": ["Live page"],
        "responses": { "200": ok("The actions and their windows.", "DemoWindowList") }
    });
    let window = json!({
        "operationId": "demoWindow",
        "summary": "One demo window: its observed frames and the truth that followed (96 values a frame, mm, root at the origin, y up), to send to POST /predict as they are.",
        "tags": ["Live page"],
        "parameters": [
            { "name": "action", "in": "path", "required": true, "schema": { "type": "string", "enum": ACTIONS } },
            { "name": "index", "in": "path", "required": true, "schema": { "type": "integer", "minimum": 0, "maximum": 7 } }
        ],
        "responses": {
            "200": ok("The window.", "DemoWindow"),
            "404": error("No such action or window in the demo data, or no --demo-data.", &[404])
        }
    });
    let frames = json!({ "type": "array", "items": { "type": "array", "items": { "type": "number" }, "minItems": 96, "maxItems": 96 } });
    let schemas = vec![
        (
            "DemoWindowList",
            json!({
                "type": "object", "required": ["available", "fps", "input_n", "output_n", "actions"],
                "properties": {
                    "available": { "type": "boolean" },
                    "subject": { "type": "string" },
                    "fps": { "type": "integer" }, "input_n": { "type": "integer" }, "output_n": { "type": "integer" },
                    "actions": { "type": "array", "items": {
                        "type": "object", "required": ["action", "windows"],
                        "properties": {
                            "action": { "type": "string" },
                            "windows": { "type": "array", "items": {
                                "type": "object", "required": ["index", "subaction", "start_frame"],
                                "properties": { "index": { "type": "integer" }, "subaction": { "type": "integer" }, "start_frame": { "type": "integer" } }
                            } }
                        }
                    } }
                }
            }),
        ),
        (
            "DemoWindow",
            json!({
                "type": "object", "required": ["action", "index", "subaction", "start_frame", "fps", "layout", "observed", "truth"],
                "properties": {
                    "action": { "type": "string" }, "index": { "type": "integer" }, "subaction": { "type": "integer" },
                    "start_frame": { "type": "integer" }, "fps": { "type": "integer" },
                    "layout": { "type": "string", "enum": ["h36m-32"] },
                    "observed": frames, "truth": frames
                }
            }),
        ),
    ];
    (vec![("/v1/demo/windows", list), ("/v1/demo/windows/{action}/{index}", window)], schemas)
}
