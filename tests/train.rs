//! The trainer on small generated data: the loss falls, resume equals an uninterrupted run,
//! exports load into the CPU path and give the candle model's eval output.
#![cfg(feature = "train")]

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use candle_core::Device;
use common::max_abs_diff;
use posecast::backend::Backend;
use posecast::config::ModelConfig;
use posecast::train::model::TimGcn;
use posecast::train::{load_checkpoint, train, EngineKind, TrainOptions};
use posecast::{CpuBackend, ModelWeights};

/// Smooth synthetic motion: each rotation a sinusoid of its own phase and frequency, different
/// for every subject and subaction (the data audit would take equal files for copies).
fn write_fixture(dir: &Path, subject: u8, action: &str, sub: u8, lines: usize) {
    let d = dir.join(format!("S{subject}"));
    std::fs::create_dir_all(&d).unwrap();
    let mut text = String::new();
    for i in 0..lines {
        let row: Vec<String> = (0..99)
            .map(|c| {
                let v = if c < 6 {
                    0.3
                } else {
                    0.3 * ((i as f32) * 0.01 * (1.0 + (c % 7) as f32 * 0.3) + c as f32 + sub as f32 + subject as f32 * 0.37).sin()
                };
                format!("{v:.6}")
            })
            .collect();
        text += &row.join(",");
        text.push('\n');
    }
    std::fs::write(d.join(format!("{action}_{sub}.txt")), text).unwrap();
}

fn fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for sub in [1, 2] {
        write_fixture(dir.path(), 1, "walking", sub, 300);
        write_fixture(dir.path(), 11, "walking", sub, 120);
    }
    dir
}

fn options(data: &Path, out: &Path) -> TrainOptions {
    let mut o = TrainOptions::paper(data.to_path_buf(), 10, 10, out.join("m.safetensors"));
    o.actions = vec!["walking"];
    o.train_subjects = vec![1];
    o.validation_subjects = vec![11];
    o.test_each_epoch = false;
    o.progress = false;
    o.batch = 8;
    o.epochs = 1;
    o
}

#[test]
fn candle_eval_forward_equals_cpu_backend() {
    let w = ModelWeights::random(&ModelConfig::paper(10, 25), 11);
    let mut m = TimGcn::from_weights(&w, &Device::Cpu).unwrap();
    let batch = 3;
    let input = common::random_input(batch * 66 * 10, 5);
    // Node-major rows for candle.
    let mut rows = vec![0f32; input.len()];
    for b in 0..batch {
        for k in 0..66 {
            rows[(k * batch + b) * 10..(k * batch + b + 1) * 10].copy_from_slice(&input[(b * 66 + k) * 10..(b * 66 + k + 1) * 10]);
        }
    }
    let x = candle_core::Tensor::from_vec(rows, (66 * batch, 10), &Device::Cpu).unwrap();
    let y = m.forward(&x, batch, None).unwrap().to_vec3::<f32>().unwrap();
    let cpu = CpuBackend::new(&w).forward(&input, batch).unwrap();
    let mut candle_out = vec![0f32; cpu.len()];
    for k in 0..66 {
        for b in 0..batch {
            for t in 0..35 {
                candle_out[(b * 66 + k) * 35 + t] = y[k][b][t];
            }
        }
    }
    let err = max_abs_diff(&candle_out, &cpu);
    assert!(err < 1e-3, "candle vs CPU backend: {err} mm");
}

#[test]
fn training_lowers_the_loss_and_exports_a_loadable_model() {
    let data = fixture();
    let out = tempfile::tempdir().unwrap();
    // No dropout and a larger step, so 30 steps show a clear fall on this small set.
    let mut o = options(data.path(), out.path());
    o.dropout = 0.0;
    o.lr = 2e-3;
    o.max_samples = Some(8);
    let first = train(&o, Arc::new(AtomicBool::new(false))).unwrap();
    let mut o2 = o.clone();
    o2.resume = Some(o.checkpoint.clone());
    o2.max_samples = None;
    let later = train(&o2, Arc::new(AtomicBool::new(false))).unwrap();
    assert!(later.last_loss < first.last_loss * 0.8, "loss {} -> {}", first.last_loss, later.last_loss);
    // The epoch finished, so the best-on-validation weights were exported; they load into
    // the CPU path and give what the candle model gives in eval mode.
    let exported = ModelWeights::load(&o.out).unwrap();
    assert_eq!(exported.metadata.get("input_n").map(String::as_str), Some("10"));
    assert!(exported.metadata.contains_key("licence"));
    let log = std::fs::read_to_string(&o.log_csv).unwrap();
    assert!(log.starts_with("epoch,lr,t_l,v_3d") && log.lines().count() == 2, "{log}");
    let mut m = TimGcn::from_weights(&exported, &Device::Cpu).unwrap();
    let round = m.export().unwrap();
    for ((n, _, a), (_, _, b)) in exported.named_tensors().iter().zip(round.named_tensors().iter()) {
        assert_eq!(a, b, "{n} changed in the export/import round trip");
    }
    let input = common::random_input(66 * 10, 9);
    let x = candle_core::Tensor::from_vec(input.clone(), (66, 10), &Device::Cpu).unwrap();
    let y = m.forward(&x, 1, None).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let cpu = CpuBackend::new(&exported).forward(&input, 1).unwrap();
    assert!(max_abs_diff(&y, &cpu) < 1e-3);
}

#[test]
fn resume_equals_an_uninterrupted_run() {
    let data = fixture();
    let a_dir = tempfile::tempdir().unwrap();
    let b_dir = tempfile::tempdir().unwrap();
    // A: 3 steps, stop, resume for 3 more. B: 6 steps at once.
    let mut a = options(data.path(), a_dir.path());
    a.max_samples = Some(24);
    train(&a, Arc::new(AtomicBool::new(false))).unwrap();
    let mut a2 = options(data.path(), a_dir.path());
    a2.resume = Some(a.checkpoint.clone());
    a2.max_samples = Some(24);
    train(&a2, Arc::new(AtomicBool::new(false))).unwrap();
    let mut b = options(data.path(), b_dir.path());
    b.max_samples = Some(48);
    train(&b, Arc::new(AtomicBool::new(false))).unwrap();
    let wa = ModelWeights::from_bytes_with(&std::fs::read(&a.checkpoint).unwrap(), &|n| n.starts_with("optim.")).unwrap();
    let wb = ModelWeights::from_bytes_with(&std::fs::read(&b.checkpoint).unwrap(), &|n| n.starts_with("optim.")).unwrap();
    let sa: serde_json::Value = serde_json::from_str(&wa.metadata["train_state"]).unwrap();
    let sb: serde_json::Value = serde_json::from_str(&wb.metadata["train_state"]).unwrap();
    assert_eq!(sa["step"], sb["step"]);
    assert_eq!(sa["position"], sb["position"]);
    for ((n, _, x), (_, _, y)) in wa.named_tensors().iter().zip(wb.named_tensors().iter()) {
        let d = max_abs_diff(x, y);
        assert!(d <= 1e-6, "{n} differs by {d} between resumed and uninterrupted runs");
    }
}

/// `posecast train --layout h36m-17` on the small data, with an S5 walking pair so the
/// per-epoch test runs: the run resumes bit-exactly, its export names the 17-joint skeleton,
/// loads back through `ModelWeights` and answers a 51-value request through the CPU backend,
/// and the log's test columns are the standard protocol over the 17 joints.
#[test]
fn an_h36m17_run_resumes_exactly_exports_the_17_joint_model_and_serves_it() {
    use posecast::data::skeleton::H36M17;
    use posecast::eval;
    let data = fixture();
    for sub in [1, 2] {
        write_fixture(data.path(), 5, "walking", sub, 400);
    }
    let options17 = |out: &Path| {
        let mut o = options(data.path(), out);
        o.dataset = &H36M17;
        o
    };
    let (a_dir, b_dir) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    // A: 3 steps, stop, resume for 3 more. B: 6 steps at once.
    let mut a = options17(a_dir.path());
    a.max_samples = Some(24);
    train(&a, Arc::new(AtomicBool::new(false))).unwrap();
    let mut a2 = options17(a_dir.path());
    a2.resume = Some(a.checkpoint.clone());
    a2.max_samples = Some(24);
    train(&a2, Arc::new(AtomicBool::new(false))).unwrap();
    let mut b = options17(b_dir.path());
    b.max_samples = Some(48);
    train(&b, Arc::new(AtomicBool::new(false))).unwrap();
    let (ca, cb) = (load_checkpoint(&a.checkpoint).unwrap(), load_checkpoint(&b.checkpoint).unwrap());
    assert_eq!(ca.weights.config.nodes, 42);
    assert_eq!((ca.state.step, ca.state.position, ca.state.samples_seen), (cb.state.step, cb.state.position, cb.state.samples_seen));
    assert_eq!(ca.state.step, 6);
    for ((n, _, x), (_, _, y)) in ca.weights.named_tensors().iter().zip(cb.weights.named_tensors().iter()) {
        assert_eq!(x, y, "{n} differs between the resumed and the uninterrupted run");
    }
    assert_eq!((ca.adam_m, ca.adam_v, ca.adam_step), (cb.adam_m, cb.adam_v, cb.adam_step), "Adam's state");
    // A 22-joint checkpoint cannot continue as a 17-joint run, nor the other way round.
    let mut wrong = options(data.path(), a_dir.path());
    wrong.resume = Some(a.checkpoint.clone());
    let e = train(&wrong, Arc::new(AtomicBool::new(false))).unwrap_err().to_string();
    assert!(e.contains("skeleton `h36m-17`") && e.contains("asks for skeleton `h36m`"), "{e}");

    // A whole epoch with the per-epoch test: the export and the log.
    let out = tempfile::tempdir().unwrap();
    let mut o = options17(out.path());
    o.test_each_epoch = true;
    train(&o, Arc::new(AtomicBool::new(false))).unwrap();
    let exported = ModelWeights::load(&o.out).unwrap();
    assert_eq!(exported.config.skeleton, &H36M17);
    assert_eq!(exported.config.name, "tim-h36m17-10-10");
    assert_eq!(exported.metadata.get("skeleton").map(String::as_str), Some("h36m-17"));
    assert!(exported.metadata["dataset"].contains("h36m-17"), "{}", exported.metadata["dataset"]);
    assert!(exported.metadata["train_recordings"].contains("S1/walking_1"));
    let cpu = CpuBackend::new(&exported);
    let report = eval::evaluate(&cpu, data.path(), posecast::data::Protocol::Standard, &["walking"]).unwrap();
    assert_eq!((report.scored, report.horizons_ms.as_slice()), ("h36m-17", &[80, 160, 320, 400][..]));
    let log = std::fs::read_to_string(&o.log_csv).unwrap();
    let row: Vec<f64> = log.lines().nth(1).unwrap().split(',').skip(6).map(|v| v.parse().unwrap()).collect();
    assert_eq!(row, report.action("walking").unwrap(), "{log}");
    // A 17-joint model is scored on its 17 joints only.
    let all32 =
        eval::evaluate_on(&cpu, data.path(), posecast::data::Protocol::Standard, &["walking"], Some(posecast::forecast::Layout::Joints32));
    assert!(all32.unwrap_err().to_string().contains("cannot be scored on the joints of h36m-32"));
    // It serves 51-value frames.
    let frames: Vec<Vec<f64>> = (0..10).map(|i| (0..51).map(|k| ((i + k) as f64 * 0.2).cos() * 300.0).collect()).collect();
    let body = serde_json::json!({"frames": frames}).to_string();
    let p = posecast::forecast::parse_request(body.as_bytes(), cpu.config(), 4).unwrap();
    let r = posecast::forecast::forecast(&cpu, &p).unwrap();
    let f = r.frames.unwrap();
    assert_eq!((f.len(), f[0].len(), r.model.as_str()), (10, 51, "tim-h36m17-10-10"));
    assert!(f.iter().flatten().all(|v| v.is_finite()));
}

#[test]
fn lr_schedule_matches_the_reference_log() {
    let o = TrainOptions::paper("x".into(), 10, 25, "m.safetensors".into());
    // The official log: epochs 1..4 at 5e-4, 4.8e-4, 4.8e-4, 4.608e-4.
    let got: Vec<f64> = (0..4).map(|e| o.lr_at(e)).collect();
    for (g, w) in got.iter().zip([5e-4, 4.8e-4, 4.8e-4, 4.608e-4]) {
        assert!((g - w).abs() < 1e-12, "{got:?}");
    }
}

#[test]
fn native_gradients_equal_candle_autograd() {
    use posecast::train::model::{dropout_mask_values, masks_to_tensors};
    use posecast::train::native::NativeModel;
    let mut c = ModelConfig::paper(10, 25);
    c.blocks = 3;
    let w = ModelWeights::random(&c, 21);
    let batch = 4;
    let x = common::random_input(66 * batch * 10, 1);
    let target: Vec<f32> = common::random_input(66 * batch * 35, 2);
    let masks = dropout_mask_values(&c, batch, 0.5, 7, 3);

    let mut native = NativeModel::new(&w);
    let pred = native.forward_train(&x, batch, &masks);
    let (loss, dpred) = native.loss(&pred, &target, batch);
    let grads = native.backward(&x, batch, &dpred, &masks);

    let dev = Device::Cpu;
    let mut cm = TimGcn::from_weights(&w, &dev).unwrap();
    let xt = candle_core::Tensor::from_vec(x.clone(), (66 * batch, 10), &dev).unwrap();
    let tt = candle_core::Tensor::from_vec(target, (66, batch, 35), &dev).unwrap();
    let mt = masks_to_tensors(&c, batch, masks, &dev).unwrap();
    let cpred = cm.forward(&xt, batch, Some(&mt)).unwrap();
    let closs = TimGcn::loss(&cpred, &tt).unwrap();
    assert!((closs.to_scalar::<f32>().unwrap() as f64 - loss).abs() < 1e-3 * loss.abs(), "loss {loss} vs {closs}");
    let cg = closs.backward().unwrap();
    for (i, var) in cm.vars().iter().enumerate() {
        let want = cg.get(var.as_tensor()).map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let want = want.unwrap_or_else(|| vec![0.0; grads[i].len()]);
        let scale = want.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let err = max_abs_diff(&grads[i], &want);
        assert!(err <= 2e-3 * scale + 1e-7, "parameter {i}: gradient differs by {err} (scale {scale})");
    }
    // The running statistics move the same way.
    let exported = native.export();
    let cexp = cm.export().unwrap();
    assert!(max_abs_diff(&exported.blocks[2].bn2.running_var, &cexp.blocks[2].bn2.running_var) < 1e-4);
}

/// The native engine hands its activation buffers from step to step without zeroing them, so
/// a step must not see anything of the one before: after a larger batch, a smaller one gives
/// what a fresh model gives.
#[test]
fn native_steps_reuse_buffers_without_leaking() {
    use posecast::train::model::dropout_mask_values;
    use posecast::train::native::NativeModel;
    let mut c = ModelConfig::paper(10, 25);
    c.blocks = 2;
    let w = ModelWeights::random(&c, 5);
    let step = |model: &mut NativeModel, batch: usize, seed: u32| {
        let x = common::random_input(66 * batch * 10, seed);
        let target = common::random_input(66 * batch * 35, seed + 1);
        let masks = dropout_mask_values(&c, batch, 0.5, 9, seed as u64);
        let pred = model.forward_train(&x, batch, &masks);
        let (_, dpred) = model.loss(&pred, &target, batch);
        let grads = model.backward(&x, batch, &dpred, &masks);
        (pred, grads)
    };
    let mut used = NativeModel::new(&w);
    step(&mut used, 5, 1);
    let (pred, grads) = step(&mut used, 3, 11);
    let (want_pred, want_grads) = step(&mut NativeModel::new(&w), 3, 11);
    assert!(max_abs_diff(&pred, &want_pred) <= 1e-5, "prediction differs by {}", max_abs_diff(&pred, &want_pred));
    for (i, (g, want)) in grads.iter().zip(&want_grads).enumerate() {
        let scale = want.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        assert!(max_abs_diff(g, want) <= 1e-5 * scale, "parameter {i}: gradient differs by {}", max_abs_diff(g, want));
    }
}

#[test]
fn a_candle_checkpoint_resumes_in_the_native_engine() {
    let data = fixture();
    let dir = tempfile::tempdir().unwrap();
    let mut a = options(data.path(), dir.path());
    a.engine = EngineKind::Candle;
    a.max_samples = Some(8);
    let first = train(&a, Arc::new(AtomicBool::new(false))).unwrap();
    let mut b = options(data.path(), dir.path());
    b.resume = Some(a.checkpoint.clone());
    b.max_samples = Some(8);
    let second = train(&b, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(second.state.step, first.state.step + 1);
    assert_eq!(second.state.samples_seen, 16);
}

/// The data audit before every run: a training recording that is a copy of a test (S5)
/// recording is left out, named, and absent from the export's `train_recordings`; with
/// `allow_test_duplicates` it is kept and the export says so.
#[test]
fn a_copy_of_a_test_recording_is_left_out_of_training() {
    let data = fixture();
    write_fixture(data.path(), 5, "walking", 1, 300);
    write_fixture(data.path(), 5, "walking", 2, 300);
    // The planted copy: S5 walking_1's file under S6, compressed (the audit compares numbers).
    let text = std::fs::read(data.path().join("S5/walking_1.txt")).unwrap();
    std::fs::create_dir_all(data.path().join("S6")).unwrap();
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &text).unwrap();
    std::fs::write(data.path().join("S6/walking_1.txt.gz"), gz.finish().unwrap()).unwrap();

    let run = |allow: bool| {
        let out = tempfile::tempdir().unwrap();
        let mut o = options(data.path(), out.path());
        o.train_subjects = vec![1, 6];
        o.allow_test_duplicates = allow;
        let outcome = train(&o, Arc::new(AtomicBool::new(false))).unwrap();
        let exported = ModelWeights::load(&o.out).unwrap();
        (outcome, exported, out)
    };
    let files = |w: &ModelWeights| -> Vec<String> {
        w.train_recordings().unwrap().expect("train_recordings in the metadata").into_iter().map(|r| r.file).collect()
    };

    let (dropped, weights, _dir) = run(false);
    assert_eq!(dropped.data.test_duplicates.len(), 1);
    assert_eq!(dropped.data.test_duplicates[0].file, "S6/walking_1");
    assert_eq!(dropped.data.test_duplicates[0].test_file, "S5/walking_1");
    // 300 lines at 50 Hz are 150 frames: 150 - 20 + 1 windows of 10 + 10 frames.
    assert_eq!(dropped.data.windows_removed, 131);
    assert_eq!(files(&weights), vec!["S1/walking_1", "S1/walking_2"]);
    let validation: Vec<serde_json::Value> = serde_json::from_str(&weights.metadata["validation_recordings"]).unwrap();
    assert_eq!(validation.len(), 2);
    assert_eq!(validation[0]["file"], "S11/walking_1");
    assert_eq!(validation[0]["sha256"].as_str().map(str::len), Some(64));
    assert!(!weights.metadata.contains_key("test_duplicates_kept"));
    assert_eq!(dropped.state.train_windows, 2 * 131);

    let (kept, weights, _dir) = run(true);
    assert!(kept.data.test_duplicates_kept);
    assert_eq!(kept.state.train_windows, 3 * 131);
    assert_eq!(files(&weights), vec!["S1/walking_1", "S1/walking_2", "S6/walking_1"]);
    let noted: serde_json::Value = serde_json::from_str(&weights.metadata["test_duplicates_kept"]).unwrap();
    assert_eq!(noted, serde_json::json!([{"file": "S6/walking_1", "test_file": "S5/walking_1"}]));
    // The copy's hash is the test recording's.
    let recs = weights.train_recordings().unwrap().unwrap();
    let audit = posecast::data::audit::audit(data.path()).unwrap();
    assert_eq!(recs[2].sha256, audit.recording("S5/walking_1").unwrap().sha256);
}

/// A checkpoint remembers how many windows its run had: resuming on data that gives another
/// number (a recording added, removed or left out by the audit) is refused, not silently
/// continued in another order.
#[test]
fn resume_on_changed_data_is_refused() {
    let data = fixture();
    let dir = tempfile::tempdir().unwrap();
    let mut a = options(data.path(), dir.path());
    a.max_samples = Some(8);
    train(&a, Arc::new(AtomicBool::new(false))).unwrap();
    write_fixture(data.path(), 1, "walking", 2, 200);
    let mut b = options(data.path(), dir.path());
    b.resume = Some(a.checkpoint.clone());
    let err = train(&b, Arc::new(AtomicBool::new(false))).unwrap_err().to_string();
    assert!(err.contains("training windows per epoch") && err.contains("changed"), "{err}");
}
