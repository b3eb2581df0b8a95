//! The `posecast` binary: predict and eval end to end, and their error exits.

mod common;

use std::io::Write;
use std::process::{Command, Stdio};

use posecast::config::ModelConfig;
use posecast::forecast::{forecast, parse_request};
use posecast::{CpuBackend, ModelWeights};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_posecast"))
}

fn weights_file(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("w.safetensors");
    ModelWeights::random(&ModelConfig::paper(10, 25), 4).save(&p, 0).unwrap();
    p
}

fn request() -> String {
    let v = common::random_input(12 * 66, 8);
    let frames: Vec<Vec<f32>> = v.chunks(66).map(|c| c.to_vec()).collect();
    serde_json::json!({"frames": frames, "horizon_ms": 200}).to_string()
}

#[test]
fn predict_prints_what_the_library_computes() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights_file(dir.path());
    let mut child = bin()
        .args(["predict", "--weights", w.to_str().unwrap(), "--input", "-"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(request().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let cpu = CpuBackend::new(&ModelWeights::load(&w).unwrap());
    let want = forecast(&cpu, &parse_request(request().as_bytes(), &cpu_config(&cpu), 1 << 20).unwrap()).unwrap();
    // Compare as printed text parses: f32 values written in their shortest form.
    let want: serde_json::Value = serde_json::from_str(&serde_json::to_string(&want).unwrap()).unwrap();
    assert_eq!(got, want);
    assert_eq!(got["horizon_ms"], 200);
    assert_eq!(got["frames"].as_array().unwrap().len(), 5);
}

fn cpu_config(c: &CpuBackend) -> ModelConfig {
    use posecast::backend::Backend;
    c.config().clone()
}

#[test]
fn predict_rejects_bad_requests_and_bad_weights_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let w = weights_file(dir.path());
    let req = dir.path().join("r.json");
    std::fs::write(&req, r#"{"frames": [[1, 2, 3]]}"#).unwrap();
    let out = bin().args(["predict", "--weights", w.to_str().unwrap(), "--input", req.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("at least 10"), "{err}");
    let broken = dir.path().join("broken.safetensors");
    std::fs::write(&broken, &std::fs::read(&w).unwrap()[..1000]).unwrap();
    let out = bin().args(["predict", "--weights", broken.to_str().unwrap(), "--input", req.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.safetensors") && err.contains("safetensors"), "{err}");
}

#[test]
fn eval_reports_json_in_the_documented_shape() {
    let Some(sh) = common::shared() else { return };
    let out = bin()
        .args(["eval", "--data"])
        .arg(sh.join("data/h36m"))
        .args(["--baseline", "zero-velocity", "--actions", "walking,discussion", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    assert_eq!(keys, ["protocol", "input_n", "output_n", "horizons_ms", "actions", "average", "skipped"]);
    assert_eq!(v["protocol"], "standard");
    assert_eq!(v["skipped"], serde_json::json!(["discussion"]));
    assert_eq!(v["actions"]["walking"], v["average"]);
    assert!((v["average"][0].as_f64().unwrap() - 32.835).abs() < 0.05);
}

#[test]
fn eval_without_data_fails_clearly() {
    let out = bin().args(["eval", "--data", "/nonexistent/h36m", "--baseline", "zero-velocity"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/h36m"));
}
