//! The live page (`GET /`) and its demo data (`GET /v1/demo/windows...`), on in-process
//! servers on ephemeral 127.0.0.1 ports. The page in a real browser: tests/browser/run.sh.

mod common;

use std::sync::{Arc, OnceLock};

use common::TestServer;
use posecast::client::{Connection, HttpResponse};
use posecast::config::ModelConfig;
use posecast::server::demo::DemoSet;
use posecast::server::ServerOptions;
use posecast::{CpuBackend, ModelWeights};
use serde_json::{json, Value};

fn weights() -> &'static ModelWeights {
    static W: OnceLock<ModelWeights> = OnceLock::new();
    W.get_or_init(|| ModelWeights::random(&ModelConfig::paper(10, 25), 3))
}

async fn start(opts: ServerOptions) -> TestServer {
    TestServer::start(Box::new(CpuBackend::new(weights())), None, opts, true).await
}

impl TestServer {
    async fn get(&self, path: &str, headers: &[(&str, &str)]) -> HttpResponse {
        self.conn().await.get(path, headers).await.unwrap()
    }
}

fn error_code(r: &HttpResponse) -> (String, String) {
    let v = r.json().unwrap();
    (v["error"]["code"].as_str().unwrap_or("").into(), v["error"]["message"].as_str().unwrap_or("").into())
}

#[tokio::test]
async fn the_page_comes_whole_from_the_binary_and_opens_without_the_key() {
    let s = start(ServerOptions { api_key: Some("page-key".into()), ..Default::default() }).await;
    let r = s.get("/", &[]).await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("text/html; charset=utf-8"));
    let csp = r.header("content-security-policy").unwrap_or("");
    assert!(csp.contains("default-src 'none'") && csp.contains("connect-src 'self'"), "{csp}");
    let html = r.text();
    for part in ["<canvas id=\"scene\"", "id=\"time\"", "const SKELETON", "data-forecasts=\"0\"", "/v1/demo/windows", "/predict"] {
        assert!(html.contains(part), "the page lacks {part}");
    }
    // The API behind it still needs the key.
    assert_eq!(s.get("/v1/demo/windows", &[]).await.status, 401);
    assert_eq!(s.get("/v1/demo/windows", &[("x-api-key", "page-key")]).await.status, 200);
    s.stop().await;
}

#[tokio::test]
async fn without_demo_data_the_list_is_empty_and_a_window_is_404() {
    let s = start(ServerOptions::default()).await;
    let r = s.get("/v1/demo/windows", &[]).await;
    assert_eq!(r.status, 200);
    let v = r.json().unwrap();
    assert_eq!(v["available"], json!(false));
    assert_eq!(v["actions"], json!([]));
    assert_eq!((v["input_n"].as_u64(), v["output_n"].as_u64()), (Some(10), Some(25)));
    let r = s.get("/v1/demo/windows/walking/0", &[]).await;
    assert_eq!(r.status, 404);
    let (code, message) = error_code(&r);
    assert_eq!(code, "not_found");
    assert!(message.contains("--demo-data"), "{message}");
    s.stop().await;
}

fn demo_set() -> Option<Arc<DemoSet>> {
    static SET: OnceLock<Option<Arc<DemoSet>>> = OnceLock::new();
    let sh = common::shared()?;
    SET.get_or_init(|| Some(Arc::new(DemoSet::load(&sh.join("data/h36m"), 10, 25).unwrap()))).clone()
}

#[tokio::test]
async fn demo_windows_are_the_eval_windows_and_forecast_through_predict() {
    let Some(demo) = demo_set() else { return };
    let s = start(ServerOptions { demo: Some(demo), ..Default::default() }).await;
    let list = s.get("/v1/demo/windows", &[]).await.json().unwrap();
    assert_eq!(list["available"], json!(true));
    let actions = list["actions"].as_array().unwrap();
    // Every action whose two S5 recordings are there (../shared lacks a few, e.g. discussion).
    let data = common::shared().unwrap().join("data/h36m");
    let complete: Vec<&str> = posecast::data::ACTIONS
        .iter()
        .copied()
        .filter(|a| [1, 2].iter().all(|&sub| posecast::data::h36m::sequence_path(&data, 5, a, sub).is_some()))
        .collect();
    let listed: Vec<&str> = actions.iter().map(|a| a["action"].as_str().unwrap()).collect();
    assert_eq!(listed, complete);
    assert!(actions.iter().all(|a| a["windows"].as_array().unwrap().len() == 8), "8 standard windows each");
    // The protocol's first walking window (srnn_window_starts: 1127 in subaction 1).
    assert_eq!(actions[0]["action"], "walking");
    assert_eq!(actions[0]["windows"][0], json!({ "index": 0, "subaction": 1, "start_frame": 1127 }));
    assert_eq!(actions[0]["windows"][4]["subaction"], 2);

    let r = s.get("/v1/demo/windows/walking/0", &[]).await;
    assert_eq!(r.status, 200, "{}", r.text());
    let w = r.json().unwrap();
    let frames = |k: &str| -> Vec<Vec<f64>> { serde_json::from_value(w[k].clone()).unwrap() };
    let (observed, truth) = (frames("observed"), frames("truth"));
    assert_eq!((observed.len(), truth.len()), (10, 25));
    assert!(observed.iter().chain(&truth).all(|f| f.len() == 96));
    // The same poses `posecast render` and the evaluation take from the recording.
    let windows = posecast::render::test_windows(&data, "walking", 10, 35).unwrap();
    for (got, want) in observed.iter().chain(&truth).zip(&windows[0].poses) {
        assert!(got.iter().zip(want.iter()).all(|(a, b)| (a - *b as f64).abs() < 1e-3));
    }
    // The poses move: a real recording, not a constant.
    assert!(observed[0].iter().zip(&truth[24]).any(|(a, b)| (a - b).abs() > 10.0));

    // What the page does with it: POST /predict as it came.
    let body = json!({ "frames": observed }).to_string();
    let r = Connection::open(&s.url).await.unwrap().post_json("/predict", &[], body).await.unwrap();
    assert_eq!(r.status, 200, "{}", r.text());
    let forecast: Value = r.json().unwrap();
    assert_eq!(forecast["frames"].as_array().unwrap().len(), 25);
    assert_eq!(forecast["frames"][0].as_array().unwrap().len(), 96);

    for (path, needle) in [
        ("/v1/demo/windows/flying/0", "walking, eating"),
        ("/v1/demo/windows/walking/8", "0 to 7"),
        ("/v1/demo/windows/walking/x", "0 to 7"),
    ] {
        let r = s.get(path, &[]).await;
        assert_eq!(r.status, 404, "{path}");
        let (code, message) = error_code(&r);
        assert_eq!(code, "not_found");
        assert!(message.contains(needle), "{path}: {message}");
    }
    s.stop().await;
}
