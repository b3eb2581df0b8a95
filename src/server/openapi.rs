//! The OpenAPI 3 document served at `/openapi.json`, built for the running server: its
//! limits, its model's shapes, and whether an API key is required. A test checks that its
//! paths and methods are exactly the router's.

use serde_json::{json, Map, Value};

use crate::config::ModelConfig;
use crate::data::skeleton::{FULL_DIM, MODEL_DIM};
use crate::server::error::ERROR_CODES;
use crate::server::ServerOptions;

fn error_response(description: &str, statuses: &[u16], retry_after: bool) -> Value {
    let codes: Vec<&str> = ERROR_CODES.iter().filter(|(s, _)| statuses.contains(s)).map(|(_, c)| *c).collect();
    let mut r = json!({
        "description": format!("{description} Codes: {}.", codes.join(", ")),
        "headers": { "x-request-id": { "$ref": "#/components/headers/RequestId" } },
        "content": { "application/json": { "schema": { "$ref": "#/components/schemas/Error" } } }
    });
    if retry_after {
        r["headers"]["Retry-After"] = json!({ "$ref": "#/components/headers/RetryAfter" });
    }
    r
}

fn ok_json(description: &str, schema: &str) -> Value {
    json!({
        "description": description,
        "headers": { "x-request-id": { "$ref": "#/components/headers/RequestId" } },
        "content": { "application/json": { "schema": { "$ref": format!("#/components/schemas/{schema}") } } }
    })
}

/// The document for a server with these options and model.
pub fn document(model: &ModelConfig, opts: &ServerOptions) -> Value {
    let keyed = opts.api_key.is_some();
    let frame_ms = model.frame_ms();
    let number = json!({ "type": "number", "description": "mm; must be finite as a 32-bit float" });
    let frame = json!({
        "type": "array",
        "description": format!("One frame: {MODEL_DIM} values (22 predicted joints x xyz) or {FULL_DIM} (all 32 joints x xyz)."),
        "minItems": MODEL_DIM, "maxItems": FULL_DIM, "items": number
    });
    let sequence = json!({
        "type": "array",
        "description": format!("Frames oldest first, one layout throughout; the last {} are observed.", model.input_n),
        "minItems": model.input_n, "items": frame
    });
    let out_frame = json!({ "type": "array", "description": "One forecast frame, in the layout of the request's sequence.", "items": { "type": "number" } });
    let out_sequence = json!({ "type": "array", "items": out_frame });

    let with_common = |mut op: Value, open: bool| -> Value {
        op["parameters"] = json!([{ "$ref": "#/components/parameters/RequestId" }]);
        let responses = op["responses"].as_object_mut().map(std::mem::take).unwrap_or_default();
        let mut all = responses;
        all.insert("405".into(), error_response("Method not allowed.", &[405], false));
        if keyed && !open {
            all.insert("401".into(), error_response("Missing or wrong API key.", &[401], false));
        }
        op["responses"] = Value::Object(all);
        if keyed {
            op["security"] = if open { json!([]) } else { json!([{ "bearer": [] }, { "apiKey": [] }]) };
        }
        op
    };

    let predict = with_common(
        json!({
            "operationId": "predict",
            "summary": "Forecast one sequence (`frames`) or several (`sequences`).",
            "description": format!(
                "Validates the request, queues its sequences for a batched forward shared with concurrent requests, \
                 and answers with the forecast after the last observed frame. At most {} sequences per request; \
                 bodies up to {} bytes.",
                opts.max_sequences, opts.max_body_bytes
            ),
            "requestBody": {
                "required": true,
                "content": { "application/json": { "schema": { "$ref": "#/components/schemas/ForecastRequest" } } }
            },
            "responses": {
                "200": ok_json("The forecast.", "ForecastResponse"),
                "400": error_response("The body is not valid JSON or cannot be read.", &[400], false),
                "413": error_response("The body is larger than the limit.", &[413], false),
                "415": error_response("The content type is not application/json.", &[415], false),
                "422": error_response("Valid JSON that is not a valid request.", &[422], false),
                "500": error_response("The forward failed unexpectedly.", &[500], false),
                "503": error_response("The queue is full, the model is not ready, the device failed, or the server is shutting down.", &[503], true)
            }
        }),
        false,
    );
    let healthz = with_common(
        json!({
            "operationId": "healthz",
            "summary": "Liveness: 200 while the process runs.",
            "responses": { "200": ok_json("Alive.", "Status") }
        }),
        true,
    );
    let readyz = with_common(
        json!({
            "operationId": "readyz",
            "summary": "Readiness: 200 once the weights are loaded and a warm-up forecast ran; 503 before that and after a device failure.",
            "responses": {
                "200": ok_json("Ready.", "Status"),
                "503": error_response("Not ready.", &[503], true)
            }
        }),
        true,
    );
    let metrics = with_common(
        json!({
            "operationId": "metrics",
            "summary": "Prometheus metrics in the text exposition format.",
            "responses": {
                "200": {
                    "description": "Metrics.",
                    "content": { "text/plain; version=0.0.4": { "schema": { "type": "string" } } }
                }
            }
        }),
        false,
    );
    let models = with_common(
        json!({
            "operationId": "listModels",
            "summary": "The served model: shapes, frame layouts, backend and adapter.",
            "responses": { "200": ok_json("The model.", "ModelList") }
        }),
        false,
    );
    let openapi = with_common(
        json!({
            "operationId": "openapi",
            "summary": "This document.",
            "responses": { "200": { "description": "OpenAPI 3 document.", "content": { "application/json": { "schema": { "type": "object" } } } } }
        }),
        false,
    );

    let all_codes: Vec<&str> = ERROR_CODES.iter().map(|(_, c)| *c).collect();
    let mut components = json!({
        "schemas": {
            "ForecastRequest": {
                "type": "object",
                "additionalProperties": false,
                "description": "Exactly one of `frames` and `sequences`.",
                "properties": {
                    "frames": sequence,
                    "sequences": {
                        "type": "array", "minItems": 1, "maxItems": opts.max_sequences, "items": sequence
                    },
                    "horizon_ms": {
                        "type": "integer", "minimum": frame_ms, "maximum": model.horizon_ms(), "multipleOf": frame_ms,
                        "description": format!("Forecast length; default {} ms ({} frames).", model.horizon_ms(), model.output_n)
                    }
                },
                "oneOf": [ { "required": ["frames"] }, { "required": ["sequences"] } ]
            },
            "ForecastResponse": {
                "type": "object",
                "required": ["model", "fps", "horizon_ms"],
                "description": "`frames` answers a request with `frames`, `sequences` one with `sequences`.",
                "properties": {
                    "model": { "type": "string" },
                    "fps": { "type": "integer" },
                    "horizon_ms": { "type": "integer" },
                    "frames": out_sequence,
                    "sequences": { "type": "array", "items": out_sequence }
                }
            },
            "Error": {
                "type": "object",
                "required": ["error"],
                "properties": {
                    "error": {
                        "type": "object",
                        "required": ["code", "message"],
                        "properties": {
                            "code": { "type": "string", "enum": all_codes },
                            "message": { "type": "string" }
                        }
                    }
                }
            },
            "Status": {
                "type": "object", "required": ["status"],
                "properties": { "status": { "type": "string", "enum": ["ok", "ready"] } }
            },
            "FrameLayout": {
                "type": "object", "required": ["name", "values_per_frame", "joints"],
                "properties": {
                    "name": { "type": "string" }, "values_per_frame": { "type": "integer" }, "joints": { "type": "integer" }
                }
            },
            "Model": {
                "type": "object",
                "required": ["name", "input_n", "output_n", "fps", "horizon_ms", "frame_layouts", "backend", "adapter", "max_sequences", "max_batch"],
                "properties": {
                    "name": { "type": "string" },
                    "input_n": { "type": "integer" },
                    "output_n": { "type": "integer" },
                    "fps": { "type": "integer" },
                    "horizon_ms": { "type": "integer" },
                    "frame_layouts": { "type": "array", "items": { "$ref": "#/components/schemas/FrameLayout" } },
                    "backend": { "type": "string", "enum": ["cpu", "gpu"] },
                    "adapter": { "type": "string", "description": "The device that runs the forward." },
                    "requested_adapter": { "type": ["string", "null"], "description": "--adapter as given." },
                    "max_sequences": { "type": "integer" },
                    "max_batch": { "type": "integer" }
                }
            },
            "ModelList": {
                "type": "object", "required": ["models"],
                "properties": { "models": { "type": "array", "items": { "$ref": "#/components/schemas/Model" } } }
            }
        },
        "parameters": {
            "RequestId": {
                "name": "x-request-id", "in": "header", "required": false,
                "description": "Correlates logs; echoed back. Generated when absent or not 1 to 128 visible ASCII characters.",
                "schema": { "type": "string", "maxLength": 128 }
            }
        },
        "headers": {
            "RequestId": { "description": "The request's id.", "schema": { "type": "string" } },
            "RetryAfter": { "description": "Seconds to wait before retrying.", "schema": { "type": "integer" } }
        }
    });
    if keyed {
        components["securitySchemes"] = json!({
            "bearer": { "type": "http", "scheme": "bearer" },
            "apiKey": { "type": "apiKey", "in": "header", "name": "x-api-key" }
        });
    }

    let mut paths = Map::new();
    paths.insert("/predict".into(), json!({ "post": predict }));
    paths.insert("/healthz".into(), json!({ "get": healthz }));
    paths.insert("/readyz".into(), json!({ "get": readyz }));
    paths.insert("/metrics".into(), json!({ "get": metrics }));
    paths.insert("/v1/models".into(), json!({ "get": models }));
    paths.insert("/openapi.json".into(), json!({ "get": openapi }));

    json!({
        "openapi": "3.1.0",
        "info": {
            "title": "posecast",
            "version": env!("CARGO_PKG_VERSION"),
            "description": format!(
                "Human motion forecasting with TIM-GCN ({}: {} observed frames, {} forecast at {} fps). \
                 Every error, including 404 for unknown paths, has the `Error` body.",
                model.name, model.input_n, model.output_n, model.fps
            )
        },
        "paths": paths,
        "components": components
    })
}
