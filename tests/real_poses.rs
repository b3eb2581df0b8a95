//! Real poses (issue 24): the extended request gives the canonical forecast back transformed
//! exactly as its input was: rotated about any axis, translated, in metres, y-down, at another
//! frame rate, with a smaller or larger skeleton, with missing joints. The window is a real S5
//! recording read from `../shared/data/h36m` at test time (never copied into the repository).

mod common;

use common::{max_diff, rigid};
use nalgebra::{Matrix3, Rotation3, Vector3};
use posecast::backend::Backend;
use posecast::data::h36m::load_sequence;
use posecast::data::skeleton::FULL_DIM;
use posecast::forecast::{forecast, parse_request, ForecastResponse};
use posecast::{CpuBackend, ModelWeights};
use serde_json::{json, Value};

type Frames = Vec<Vec<f64>>;

fn model() -> CpuBackend {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/tim-h36m-10-25.safetensors");
    CpuBackend::new(&ModelWeights::load(std::path::Path::new(path)).unwrap())
}

/// S5 walking_1 at 25 fps, root frame, 32 joints (mm): frames `start..start + n`.
fn s5_walking(start: usize, n: usize) -> Option<Frames> {
    let sh = common::shared()?;
    let seq = load_sequence(&sh.join("data/h36m"), 5, "walking", 1).unwrap().expect("S5 walking_1 is in ../shared");
    Some((start..start + n).map(|i| seq.frame(i).iter().map(|v| *v as f64).collect()).collect())
}

fn run(m: &CpuBackend, req: Value) -> ForecastResponse {
    let p = parse_request(req.to_string().as_bytes(), m.config(), 8).unwrap_or_else(|e| panic!("{e}"));
    forecast(m, &p).unwrap()
}

fn err_code(m: &CpuBackend, req: Value) -> (String, String) {
    let e = parse_request(req.to_string().as_bytes(), m.config(), 8).unwrap_err();
    (e.code().to_string(), e.to_string())
}

fn rotations() -> Vec<(Matrix3<f64>, Vector3<f64>)> {
    let axes = [Vector3::x(), Vector3::y(), Vector3::z(), Vector3::new(1.0, -2.0, 0.5).normalize()];
    let angles = [0.7, -2.4, 3.0, 1.3];
    axes.iter()
        .zip(angles)
        .enumerate()
        .map(|(i, (a, t))| {
            (
                *Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(*a), t).matrix(),
                Vector3::new(1500.0 * i as f64, -700.0, 4200.0 - 900.0 * i as f64),
            )
        })
        .collect()
}

#[test]
fn a_world_frame_window_placed_anywhere_gets_the_canonical_forecast_placed_the_same_way() {
    let Some(window) = s5_walking(1127, 10) else { return };
    let m = model();
    let canonical = run(&m, json!({"frames": window})).frames.unwrap();
    for (q, d) in rotations() {
        for scale in [1.0, 0.9, 1.1] {
            let world: Frames = window.iter().map(|f| rigid(f, &q, d, scale)).collect();
            let r = run(&m, json!({"frames": world, "coordinates": {"frame": "world"}}));
            let want: Frames = canonical.iter().map(|f| rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &q, d, scale)).collect();
            let diff = max_diff(r.frames.as_ref().unwrap(), &want);
            assert!(diff < 0.5, "rotation {q}, scale {scale}: {diff} mm");
            // The root stands still (the window's root never moved), where it was placed.
            for p in r.root.as_ref().unwrap() {
                assert!((Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - d).norm() < 0.01);
            }
            assert_eq!(r.coordinates.unwrap().frame, posecast::forecast::Frame::World);
        }
    }
}

#[test]
fn metres_y_down_and_other_up_axes_come_back_in_the_callers_axes() {
    let Some(window) = s5_walking(700, 10) else { return };
    let m = model();
    let canonical = run(&m, json!({"frames": window})).frames.unwrap();
    let (q, d) = rotations()[3];
    // The caller's axes: (x, -y, -z) of posecast's for y-down, metres.
    let flips: [(&str, Matrix3<f64>); 3] = [
        ("-y", Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)),
        ("+z", Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0)),
        ("+y", Matrix3::identity()),
    ];
    for (up, to_caller) in flips {
        let world: Frames = window.iter().map(|f| rigid(&rigid(f, &q, d, 1.0), &to_caller, Vector3::zeros(), 0.001)).collect();
        let r = run(&m, json!({"frames": world, "coordinates": {"frame": "world", "units": "m", "up": up}}));
        let want: Frames = canonical
            .iter()
            .map(|f| rigid(&rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &q, d, 1.0), &to_caller, Vector3::zeros(), 0.001))
            .collect();
        let diff = max_diff(r.frames.as_ref().unwrap(), &want) * 1000.0;
        assert!(diff < 0.5, "up {up}: {diff} mm");
    }
    // Root frame, metres, y-down: the same numbers as today's request, converted.
    let flip = flips[0].1;
    let caller: Frames = window.iter().map(|f| rigid(f, &flip, Vector3::zeros(), 0.001)).collect();
    let r = run(&m, json!({"frames": caller, "coordinates": {"units": "m", "up": "-y"}}));
    let want: Frames =
        canonical.iter().map(|f| rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &flip, Vector3::zeros(), 0.001)).collect();
    assert!(max_diff(r.frames.as_ref().unwrap(), &want) * 1000.0 < 0.01);
    assert!(r.root.is_none());
}

#[test]
fn other_frame_rates_are_resampled_to_the_models_clock() {
    let Some(sh) = common::shared() else { return };
    let m = model();
    // 50 Hz: the recording's own frames; every other one is the 25 fps window, exactly.
    let raw = posecast::data::h36m::parse_expmap(
        &{
            use std::io::Read;
            let mut s = String::new();
            let bytes = std::fs::read(sh.join("data/h36m/S5/walking_1.txt.gz")).unwrap();
            flate2::read::GzDecoder::new(&bytes[..]).read_to_string(&mut s).unwrap();
            s
        },
        "walking_1",
    )
    .unwrap();
    // 25 fps frame i is 50 Hz frame 2i: 25 fps frames 1127..1137 are 50 Hz 2254..=2272; two
    // more 50 Hz frames before them leave 400 ms for the 30 fps case.
    let fifty: Vec<[f32; 99]> = raw[2252..2273].to_vec();
    let xyz = |frames: &[[f32; 99]]| -> Frames {
        let mut out = Vec::new();
        for f in frames {
            let mut g = [0f64; 99];
            for (d, s) in g.iter_mut().zip(f).skip(6) {
                *d = *s as f64;
            }
            out.push(posecast::data::fk::forward_kinematics(&g).iter().map(|v| *v as f32 as f64).collect());
        }
        out
    };
    let at50 = xyz(&fifty);
    let at25: Frames = at50[2..].iter().step_by(2).cloned().collect();
    assert_eq!(at25.len(), 10);
    let base = run(&m, json!({"frames": at25}));
    let r50 = run(&m, json!({"frames": at50, "fps": 50}));
    assert!(
        max_diff(
            r50.frames.as_ref().unwrap(),
            &base.frames.as_ref().unwrap().iter().map(|f| f.iter().map(|v| *v as f64).collect()).collect::<Vec<_>>()
        ) < 1e-6
    );
    // The same as timestamps, and the forecast at 50 fps: even frames are the 25 fps ones,
    // odd ones halfway (the first halfway from the last observed frame).
    let ts: Vec<f64> = (0..at50.len()).map(|i| 1000.0 + 20.0 * i as f64).collect();
    let r = run(&m, json!({"frames": at50, "timestamps_ms": ts, "output_fps": 50, "horizon_ms": 400}));
    assert_eq!(r.fps, 50);
    let times = r.times_ms.unwrap();
    assert_eq!(times.len(), 20);
    assert!((times[0] - 20.0).abs() < 1e-9 && (times[19] - 400.0).abs() < 1e-9);
    let out = r.frames.unwrap();
    let b = base.frames.as_ref().unwrap();
    for k in 0..10 {
        assert_eq!(out[2 * k + 1], b[k], "frame at {} ms", 40 * (k + 1));
    }
    let last = &at25[9];
    for i in 0..FULL_DIM {
        let mid = 0.5 * (last[i] + b[0][i] as f64);
        assert!((out[0][i] as f64 - mid).abs() < 1e-3);
    }
    // 30 fps: the model sees the 30 fps frames interpolated at its own times (checked against
    // the same interpolation done here), and the forecast stays close to the 25 fps one.
    let span = (at50.len() - 1) as f64 * 20.0;
    let n30 = (span * 30.0 / 1000.0).floor() as usize + 1;
    let t30: Vec<f64> = (0..n30).map(|i| span - (n30 - 1 - i) as f64 * 1000.0 / 30.0).collect();
    let lerp_at = |frames: &Frames, times: &[f64], t: f64| -> Vec<f64> {
        let i = times.iter().rposition(|&x| x <= t + 1e-9).unwrap();
        if i + 1 == times.len() {
            return frames[i].clone();
        }
        let w = (t - times[i]) / (times[i + 1] - times[i]);
        frames[i].iter().zip(&frames[i + 1]).map(|(a, b)| a + (b - a) * w).collect()
    };
    let t50: Vec<f64> = (0..at50.len()).map(|i| i as f64 * 20.0).collect();
    let at30: Frames = t30.iter().map(|&t| lerp_at(&at50, &t50, t)).collect();
    assert_eq!(at30.len(), 13, "400 ms at 30 fps");
    let r30 = run(&m, json!({"frames": at30, "fps": 30}));
    let t30_rel: Vec<f64> = (0..n30).map(|i| i as f64 * 1000.0 / 30.0).collect();
    let end = t30_rel[n30 - 1];
    let resampled: Frames = (0..10).map(|k| lerp_at(&at30, &t30_rel, end - (9 - k) as f64 * 40.0)).collect();
    let direct = run(&m, json!({"frames": resampled}));
    let direct: Frames = direct.frames.unwrap().iter().map(|f| f.iter().map(|v| *v as f64).collect()).collect();
    assert!(max_diff(r30.frames.as_ref().unwrap(), &direct) < 0.5);
    let base64: Frames = b.iter().map(|f| f.iter().map(|v| *v as f64).collect()).collect();
    let mean: f64 = r30
        .frames
        .as_ref()
        .unwrap()
        .iter()
        .zip(&base64)
        .map(|(x, y)| x.iter().zip(y).map(|(u, v)| (*u as f64 - v).abs()).sum::<f64>())
        .sum::<f64>()
        / (25.0 * FULL_DIM as f64);
    assert!(mean < 5.0, "30 fps against 25 fps: mean {mean} mm per coordinate");
    // Too short a history at 30 fps names how many frames that rate needs.
    let (code, msg) = err_code(&m, json!({"frames": at30[2..].to_vec(), "fps": 30}));
    assert_eq!(code, "too_short_history");
    assert!(msg.contains("12 frames"), "{msg}");
}

/// The root's placement `t` ms into a walk that turns at a constant rate: constant linear and
/// angular velocity from an arbitrary start.
fn walking_and_turning(t: f64) -> (Matrix3<f64>, Vector3<f64>) {
    let w = Vector3::new(0.1, 1.2, -0.2) * 1e-3; // rad/ms
    let v = Vector3::new(0.9, 0.05, -0.6); // mm/ms
    let q0 = *Rotation3::from_scaled_axis(Vector3::new(0.2, -1.0, 0.4)).matrix();
    let d0 = Vector3::new(300.0, 950.0, -2000.0);
    (*Rotation3::from_scaled_axis(w * t).matrix() * q0, d0 + v * t)
}

#[test]
fn a_root_that_walks_and_turns_is_forecast_at_constant_velocity() {
    let Some(window) = s5_walking(241, 10) else { return };
    let m = model();
    let canonical = run(&m, json!({"frames": window})).frames.unwrap();
    let world: Frames = window
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let (q, d) = walking_and_turning(40.0 * k as f64);
            rigid(f, &q, d, 1.0)
        })
        .collect();
    let r = run(&m, json!({"frames": world, "coordinates": {"frame": "world"}}));
    let want: Frames = canonical
        .iter()
        .enumerate()
        .map(|(h, f)| {
            let (q, d) = walking_and_turning(40.0 * (9 + h + 1) as f64);
            rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &q, d, 1.0)
        })
        .collect();
    let diff = max_diff(r.frames.as_ref().unwrap(), &want);
    assert!(diff < 0.5, "{diff} mm");
    let root = r.root.unwrap();
    let (_, d_end) = walking_and_turning(40.0 * 34.0);
    let p = root[24];
    assert!((Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - d_end).norm() < 0.05);
}

#[test]
fn missing_joints_are_filled_over_time_and_named_when_always_missing() {
    let Some(window) = s5_walking(372, 10) else { return };
    let m = model();
    // Joint 19 (a wrist) missing in frames 3 and 4: the same as sending it interpolated.
    let mut with_nulls: Vec<Vec<Value>> = window.iter().map(|f| f.iter().map(|v| json!(v)).collect()).collect();
    let mut filled = window.clone();
    let j = 19;
    for t in [3usize, 4] {
        let w = (t - 2) as f64 / 3.0;
        for a in 0..3 {
            filled[t][3 * j + a] = window[2][3 * j + a] + (window[5][3 * j + a] - window[2][3 * j + a]) * w;
        }
        let row = &mut with_nulls[t];
        row.splice(3 * j..3 * j + 3, [Value::Null]);
    }
    assert_eq!(with_nulls[3].len(), FULL_DIM - 2);
    let a = run(&m, json!({"frames": with_nulls}));
    let b = run(&m, json!({"frames": filled}));
    let b64: Frames = b.frames.unwrap().iter().map(|f| f.iter().map(|v| *v as f64).collect()).collect();
    assert!(max_diff(a.frames.as_ref().unwrap(), &b64) < 1e-3);
    // Missing everywhere: a clear error naming the joint.
    let mut never: Vec<Vec<Value>> = window.iter().map(|f| f.iter().map(|v| json!(v)).collect()).collect();
    for row in &mut never {
        row.splice(3 * 7..3 * 7 + 3, [Value::Null]);
    }
    let (code, msg) = err_code(&m, json!({"frames": never}));
    assert_eq!(code, "missing_joint");
    assert!(msg.contains("joint 7"), "{msg}");
}

#[test]
fn bad_timing_layouts_and_frames_are_clear_errors_naming_the_place() {
    let m = model();
    let f = |n: usize, w: usize| -> Frames { (0..n).map(|i| (0..w).map(|k| (i * w + k) as f64 % 97.0).collect()).collect() };
    let ts = |v: Vec<f64>| json!(v);
    let cases: Vec<(Value, &str, &str)> = vec![
        (
            json!({"frames": f(12, 66), "timestamps_ms": ts(vec![0., 40., 80., 80., 160., 200., 240., 280., 320., 360., 400., 440.])}),
            "bad_timestamps",
            "frame 3",
        ),
        (
            json!({"frames": f(10, 66), "timestamps_ms": ts(vec![0., 40., 80., 320., 360., 400., 440., 480., 520., 560.])}),
            "bad_timestamps",
            "frame 3",
        ),
        (json!({"frames": f(10, 66), "timestamps_ms": ts(vec![0., 40.])}), "bad_timestamps", "2 timestamps for 10 frames"),
        (json!({"frames": f(10, 66), "timestamps_ms": ts((0..10).map(|i| i as f64 * 30.0).collect())}), "too_short_history", "360 ms"),
        (json!({"frames": f(12, 66), "fps": 30, "timestamps_ms": ts(vec![0.; 12])}), "bad_fps", "at most one"),
        (json!({"frames": f(12, 66), "fps": 0}), "bad_fps", "fps 0"),
        (json!({"frames": f(10, 66), "output_fps": 0}), "bad_output_fps", "output_fps 0"),
        (json!({"frames": f(10, 51)}), "layout_needs_model", "tim-h36m17-10-25"),
        (json!({"frames": f(10, 66), "layout": "h36m-32"}), "bad_frame_width", "layout h36m-32 has 96"),
        (json!({"frames": f(10, 66), "coordinates": {"frame": "world"}}), "bad_pose", "hips"),
        (json!({"frames": vec![vec![0.0; 96]; 10], "coordinates": {"frame": "world"}}), "bad_pose", "frame 0"),
        (json!({"frames": f(10, 66), "coordinates": {"frame": "camera"}}), "invalid_request", "camera"),
        (json!({"frames": f(10, 66), "model": "tim-h36m17-10-25"}), "unknown_model", "tim-h36m-10-25"),
        (json!({"frames": [[1.0, null, 2.0]]}), "too_few_frames", "10"),
    ];
    for (req, code, text) in cases {
        let (c, msg) = err_code(&m, req.clone());
        assert_eq!(c, code, "{msg}");
        assert!(msg.contains(text), "{code}: {msg}");
    }
    let mut bad_null: Vec<Vec<Value>> = f(10, 66).iter().map(|r| r.iter().map(|v| json!(v)).collect()).collect();
    bad_null[4].splice(1..4, [Value::Null]);
    let (c, msg) = err_code(&m, json!({"frames": bad_null}));
    assert_eq!(c, "misplaced_null", "{msg}");
    assert!(msg.contains("frame 4"), "{msg}");
}

#[test]
fn todays_requests_answer_as_before_with_times_and_the_echo() {
    let m = model();
    let f: Frames = (0..10).map(|i| (0..66).map(|k| ((i * 66 + k) as f64 * 0.37).sin() * 300.0).collect()).collect();
    let plain = run(&m, json!({"frames": f}));
    let explicit = run(
        &m,
        json!({"frames": f, "layout": "h36m-22", "fps": 25, "output_fps": 25, "coordinates": {"frame": "root", "units": "mm", "up": "+y"}}),
    );
    assert_eq!(plain.frames, explicit.frames);
    let times = plain.times_ms.unwrap();
    assert_eq!(times, (1..=25).map(|k| 40.0 * k as f64).collect::<Vec<_>>());
    assert_eq!(plain.layout, Some(posecast::forecast::Layout::Joints22));
    let p = parse_request(json!({"frames": f}).to_string().as_bytes(), m.config(), 8).unwrap();
    let out = m.forward(&p.sequences[0].model_input, 1).unwrap();
    assert_eq!(plain.frames.unwrap()[0][7], out[7 * 35 + 10]);
}

fn learned_root() -> posecast::pose::learned_root::LearnedRoot {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/root/h36m-25fps.safetensors");
    posecast::pose::learned_root::LearnedRoot::load(std::path::Path::new(path)).unwrap()
}

fn run_with_root(m: &CpuBackend, req: Value, root: &posecast::pose::learned_root::LearnedRoot) -> ForecastResponse {
    let req = posecast::forecast::read_json(req.to_string().as_bytes()).unwrap();
    let root = posecast::pose::root::RootForecast::Learned(root.clone());
    let p = posecast::forecast::prepare_with(req, m.config(), 8, &root).unwrap_or_else(|e| panic!("{e}"));
    forecast(m, &p).unwrap()
}

/// Send the S5 window placed at `observed` (exact: 32-joint frames fit their placements) as a
/// world-frame request with the learned root forecast, check that the response's root and body
/// follow the map's forecast from `observed` (the canonical forecast placed on that path), and
/// return the response and the path.
fn assert_placed_on_the_maps_path(
    m: &CpuBackend,
    root: &posecast::pose::learned_root::LearnedRoot,
    window: &Frames,
    canonical: &[Vec<f32>],
    observed: &[posecast::pose::canonical::RootPose],
) -> (ForecastResponse, Vec<posecast::pose::canonical::RootPose>) {
    let world: Frames = window.iter().zip(observed).map(|(f, p)| rigid(f, &p.rotation, p.translation, 1.0)).collect();
    let r = run_with_root(m, json!({"frames": world, "coordinates": {"frame": "world"}}), root);
    let path = root.forecast(observed).unwrap();
    let got_root = r.root.as_ref().unwrap();
    for (k, p) in path.iter().enumerate() {
        let g = got_root[k];
        assert!((Vector3::new(g[0] as f64, g[1] as f64, g[2] as f64) - p.translation).norm() < 0.05, "frame {k}");
    }
    let want: Frames = canonical
        .iter()
        .zip(&path)
        .map(|(f, p)| rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &p.rotation, p.translation, 1.0))
        .collect();
    let diff = max_diff(r.frames.as_ref().unwrap(), &want);
    assert!(diff < 0.5, "{diff} mm from the canonical forecast placed on the map's path");
    (r, path)
}

#[test]
fn with_the_learned_root_forecast_the_root_follows_the_map_wherever_the_window_is_placed() {
    let Some(window) = s5_walking(241, 10) else { return };
    let (m, root) = (model(), learned_root());
    let canonical = run(&m, json!({"frames": window})).frames.unwrap();
    let observed: Vec<posecast::pose::canonical::RootPose> = (0..10)
        .map(|k| {
            let (rotation, translation) = walking_and_turning(40.0 * k as f64);
            posecast::pose::canonical::RootPose { rotation, translation }
        })
        .collect();
    // The root and the body follow the map's forecast from the placements.
    let (r, _) = assert_placed_on_the_maps_path(&m, &root, &window, &canonical, &observed);
    let got_root = r.root.as_ref().unwrap();
    let world: Frames = window.iter().zip(&observed).map(|(f, p)| rigid(f, &p.rotation, p.translation, 1.0)).collect();
    // Not the constant-velocity fallback: that one continues the walk exactly.
    let constant = run(&m, json!({"frames": world, "coordinates": {"frame": "world"}})).root.unwrap();
    let gap = (0..3).map(|a| (constant[24][a] - got_root[24][a]) as f64).map(|x| x * x).sum::<f64>().sqrt();
    assert!(gap > 1.0, "the learned root at 1000 ms is {gap} mm from constant velocity's");
    // Placed anywhere else, the same window gets the same forecast placed the same way.
    for (q, d) in rotations() {
        let moved: Frames = world.iter().map(|f| rigid(f, &q, d, 1.0)).collect();
        let r2 = run_with_root(&m, json!({"frames": moved, "coordinates": {"frame": "world"}}), &root);
        let want2: Frames =
            r.frames.as_ref().unwrap().iter().map(|f| rigid(&f.iter().map(|v| *v as f64).collect::<Vec<_>>(), &q, d, 1.0)).collect();
        let diff = max_diff(r2.frames.as_ref().unwrap(), &want2);
        assert!(diff < 0.5, "rotation {q}: {diff} mm");
    }
}

/// Pose-estimator roots jitter in orientation, real ones do not: where the observed turn
/// strays from a smooth path by more than the shipped map's limit, the learned forecast keeps
/// the last orientation and forecasts the place from the places alone, and the body is placed
/// so; the same walk without the jitter gets the whole map.
#[test]
fn with_the_learned_root_forecast_a_root_whose_turn_jitters_keeps_its_last_orientation() {
    let Some(window) = s5_walking(241, 10) else { return };
    let (m, root) = (model(), learned_root());
    assert!(root.jitter_limit_deg > 0.5 && root.jitter_limit_deg < 3.0, "limit {} degrees", root.jitter_limit_deg);
    let canonical = run(&m, json!({"frames": window})).frames.unwrap();
    // +-5 degrees about the body's vertical reads about 0.68 x 5 = 3.4 degrees of jitter.
    for jitter_deg in [5.0f64, 0.0] {
        let observed: Vec<posecast::pose::canonical::RootPose> = (0..10)
            .map(|k| {
                let (q, translation) = walking_and_turning(40.0 * k as f64);
                let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
                let turn = *Rotation3::from_scaled_axis(Vector3::new(0.0, (sign * jitter_deg).to_radians(), 0.0)).matrix();
                posecast::pose::canonical::RootPose { rotation: q * turn, translation }
            })
            .collect();
        assert_eq!(root.holds_turn(&observed), jitter_deg > 0.0);
        let (_, path) = assert_placed_on_the_maps_path(&m, &root, &window, &canonical, &observed);
        let last = observed[9];
        // The place still walks on: the person covered 0.36 m in the window.
        let travel = (path[24].translation - last.translation).norm();
        assert!(travel > 200.0, "{jitter_deg} degrees: the root moved {travel} mm in 1000 ms");
        let turned = path.iter().any(|p| (p.rotation - last.rotation).abs().max() > 1e-9);
        assert_eq!(turned, jitter_deg == 0.0, "{jitter_deg} degrees of jitter");
    }
}

/// A server given the learned root forecast (`serve --root-forecast`) answers world-frame
/// requests with it, as `forecast::prepare_with` does, and lists it in `/v1/models`; one without
/// it uses constant velocity and says so; one told `held` keeps the root where it was.
#[tokio::test]
async fn a_server_answers_world_frame_requests_with_its_root_forecast() {
    use common::TestServer;
    use posecast::server::ServerOptions;
    let Some(window) = s5_walking(241, 10) else { return };
    let root = learned_root();
    let world: Frames = window
        .iter()
        .enumerate()
        .map(|(k, f)| rigid(f, &Matrix3::identity(), Vector3::new(0.8 * 40.0 * k as f64, 0.0, 0.0), 1.0))
        .collect();
    let body = json!({"frames": world, "coordinates": {"frame": "world"}});
    let opts = ServerOptions {
        root_forecast: std::sync::Arc::new(posecast::pose::root::RootForecast::Learned(root.clone())),
        ..ServerOptions::default()
    };
    for (opts, want, listed) in [
        (
            opts,
            run_with_root(&model(), body.clone(), &root),
            json!({"kind": "learned", "steps": 25, "fps": 25, "jitter_limit_deg": root.jitter_limit_deg}),
        ),
        (ServerOptions::default(), run(&model(), body.clone()), json!({"kind": "constant-velocity"})),
    ] {
        let server = TestServer::start(Box::new(model()), None, opts, true).await;
        let r = server.conn().await.post_json("/predict", &[], body.to_string()).await.unwrap();
        assert_eq!(r.status, 200, "{}", r.text());
        assert_eq!(r.text(), serde_json::to_string(&want).unwrap());
        let models: Value = server.conn().await.get("/v1/models", &[]).await.unwrap().json().unwrap();
        assert_eq!(models["models"][0]["root_forecast"], listed);
        server.stop().await;
    }
    assert_ne!(run_with_root(&model(), body.clone(), &root).root, run(&model(), body.clone()).root);

    // `--root-forecast held`: the root stays where the last frame has it (x = 0.8 mm/ms x
    // 360 ms), and the forecast is constant velocity's moved back by the root's travel (a
    // 32-joint window without a turn: the fitted angular velocity is zero).
    let held = ServerOptions { root_forecast: std::sync::Arc::new(posecast::pose::root::RootForecast::Held), ..ServerOptions::default() };
    let server = TestServer::start(Box::new(model()), None, held, true).await;
    let r = server.conn().await.post_json("/predict", &[], body.to_string()).await.unwrap();
    assert_eq!(r.status, 200, "{}", r.text());
    let got: ForecastResponse = serde_json::from_str(&r.text()).unwrap();
    let models: Value = server.conn().await.get("/v1/models", &[]).await.unwrap().json().unwrap();
    assert_eq!(models["models"][0]["root_forecast"], json!({"kind": "held"}));
    server.stop().await;
    for p in got.root.as_ref().unwrap() {
        assert!((p[0] - 288.0).abs() < 0.01 && p[1].abs() < 0.01 && p[2].abs() < 0.01, "the held root moved: {p:?}");
    }
    let moving = run(&model(), body);
    let times = got.times_ms.as_ref().unwrap();
    for ((h, m), t) in got.frames.as_ref().unwrap().iter().zip(moving.frames.as_ref().unwrap()).zip(times) {
        for (k, (a, b)) in h.iter().zip(m).enumerate() {
            let travel = if k % 3 == 0 { 0.8 * t } else { 0.0 };
            assert!((*a as f64 + travel - *b as f64).abs() < 0.05, "at {t} ms, value {k}: held {a} + {travel} against {b}");
        }
    }
}

/// `frames` with a pose estimator's kind of jitter: every coordinate moved by up to
/// `amplitude` mm, a fixed pseudo-random draw per frame and value (`seed`: reproducible).
fn jittered(frames: &Frames, amplitude: f64, seed: u32) -> Frames {
    let mut state = 0x9e37_79b9_u32 ^ seed;
    frames
        .iter()
        .map(|f| {
            f.iter()
                .map(|v| {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    v + amplitude * (2.0 * (state as f64 / u32::MAX as f64) - 1.0)
                })
                .collect()
        })
        .collect()
}

/// The mean joint distance (mm) between two forecasts, over joints and frames.
fn forecast_gap(a: &[Vec<f32>], b: &[Vec<f32>]) -> f64 {
    let frame_gap = |x: &[f32], y: &[f32]| {
        x.chunks(3).zip(y.chunks(3)).map(|(p, q)| p.iter().zip(q).map(|(u, v)| ((u - v) as f64).powi(2)).sum::<f64>().sqrt()).sum::<f64>()
            / (x.len() / 3) as f64
    };
    a.iter().zip(b).map(|(x, y)| frame_gap(x, y)).sum::<f64>() / a.len() as f64
}

/// `smoothing_ms`: jitter on a real S5 window (24 frames sent, so the fit has context before
/// the model's 10) pulls the forecast away from the clean window's; with the frames smoothed
/// it comes back nearer, over eight draws of the jitter. Measured with the shipped model
/// (mean joint distance to the clean forecast, mm): 27.4 unsmoothed, 22.3 at 40 ms for up to
/// 15 mm of jitter; 57.8 and 45.7 at 60 ms for up to 40 mm. A motion linear in time (a still
/// pose carried across the room) passes through the smoothing exactly, so its forecast does
/// not change; 0 is no smoothing; values out of range are clear errors.
#[test]
fn smoothing_brings_a_jittered_window_back_near_the_clean_forecast_and_keeps_linear_motion() {
    let Some(window) = s5_walking(600, 24) else { return };
    let m = model();
    let clean = run(&m, json!({"frames": &window[14..]})).frames.unwrap();
    for (amplitude, smoothing_ms, at_most) in [(15.0, 40, 0.9), (40.0, 60, 0.85)] {
        let (mut raw, mut smoothed) = (0.0, 0.0);
        for seed in 0..8 {
            let noisy = jittered(&window, amplitude, seed);
            raw += forecast_gap(&run(&m, json!({"frames": noisy})).frames.unwrap(), &clean) / 8.0;
            smoothed += forecast_gap(&run(&m, json!({"frames": noisy, "smoothing_ms": smoothing_ms})).frames.unwrap(), &clean) / 8.0;
        }
        assert!(
            smoothed < at_most * raw,
            "jitter up to {amplitude} mm: {raw:.1} mm from the clean forecast unsmoothed, {smoothed:.1} mm smoothed at {smoothing_ms} ms"
        );
    }
    // 0 is no smoothing: the same answer as without the field.
    let noisy = jittered(&window, 15.0, 0);
    assert_eq!(run(&m, json!({"frames": noisy, "smoothing_ms": 0})).frames, run(&m, json!({"frames": noisy})).frames);

    // A still pose carried at 1.2 mm/ms along x and 0.3 along z, sent at 30 fps in the world
    // frame: every joint moves linearly, so the smoothed frames are the frames.
    let pose = &window[0];
    let carried: Frames =
        (0..16).map(|k| rigid(pose, &Matrix3::identity(), Vector3::new(1.2, 0.0, 0.3) * (1000.0 / 30.0 * k as f64), 1.0)).collect();
    let req = json!({"frames": carried, "coordinates": {"frame": "world"}, "fps": 30});
    let mut with = req.clone();
    with["smoothing_ms"] = json!(60);
    let (plain, smooth) = (run(&m, req), run(&m, with));
    let plain: Frames = plain.frames.unwrap().iter().map(|f| f.iter().map(|v| *v as f64).collect()).collect();
    let diff = max_diff(smooth.frames.as_ref().unwrap(), &plain);
    assert!(diff < 1e-3, "a linear motion changed by smoothing: {diff} mm");

    for bad in [json!(-5), json!(501), json!("40")] {
        let (code, message) = err_code(&m, json!({"frames": &window[14..], "smoothing_ms": bad}));
        if bad.is_string() {
            assert_eq!(code, "invalid_request", "{message}");
        } else {
            assert_eq!(code, "bad_smoothing", "{message}");
            assert!(message.contains(&format!("smoothing_ms {bad}")) && message.contains("500"), "{message}");
        }
    }
}

/// `serve --smoothing-ms`: requests that give no `smoothing_ms` are smoothed as if they gave
/// the server's; one that gives its own (0 included) keeps it.
#[tokio::test]
async fn a_servers_smoothing_applies_to_requests_that_give_none() {
    use common::TestServer;
    use posecast::server::ServerOptions;
    let Some(window) = s5_walking(600, 20) else { return };
    let noisy = jittered(&window, 15.0, 0);
    let m = model();
    let server = TestServer::start(Box::new(model()), None, ServerOptions { smoothing_ms: 40.0, ..ServerOptions::default() }, true).await;
    for (body, want) in [
        (json!({"frames": noisy}), run(&m, json!({"frames": noisy, "smoothing_ms": 40}))),
        (json!({"frames": noisy, "smoothing_ms": 0}), run(&m, json!({"frames": noisy}))),
        (json!({"frames": noisy, "smoothing_ms": 80}), run(&m, json!({"frames": noisy, "smoothing_ms": 80}))),
    ] {
        let r = server.conn().await.post_json("/predict", &[], body.to_string()).await.unwrap();
        assert_eq!(r.status, 200, "{}", r.text());
        assert_eq!(r.text(), serde_json::to_string(&want).unwrap(), "{}", body["smoothing_ms"]);
    }
    server.stop().await;
    assert_ne!(run(&m, json!({"frames": noisy})).frames, run(&m, json!({"frames": noisy, "smoothing_ms": 40})).frames);
}

/// A value finite as sent that leaves a 32-bit float's range in posecast's millimetres is a
/// clear 422, never an infinite model input: 3e38 m (3e41 mm), and frames of -3e38 and +3e38
/// mm whose smoothed last frame the local linear fit carries past 3.4e38 (its coefficients at
/// the window's edge sum to 1.28 in magnitude at 100 ms). Without smoothing the same frames
/// are served.
#[test]
fn values_that_leave_the_float_range_after_units_or_smoothing_are_clear_errors() {
    let m = model();
    let mut frames = vec![vec![0.0; 66]; 10];
    frames[9][0] = 3e38;
    let (code, message) = err_code(&m, json!({"frames": frames, "coordinates": {"units": "m"}}));
    assert_eq!(code, "non_finite_value", "{message}");
    assert!(message.contains("sequence 0") && message.contains("32-bit float range"), "{message}");
    for (k, f) in frames.iter_mut().enumerate() {
        f[0] = if k < 6 { -3e38 } else { 3e38 };
    }
    let (code, message) = err_code(&m, json!({"frames": frames, "smoothing_ms": 100}));
    assert_eq!(code, "non_finite_value", "{message}");
    assert!(run(&m, json!({"frames": frames})).frames.is_some());
    assert!(run(&m, json!({"frames": frames, "fps": 25})).frames.is_some());
}

/// The world-frame protocol (`eval --frame world`) scores each model on its own joints: all 32
/// for the 22-joint model, the 17 of H36M-17 for the H36M-17 one. Its check row (the model's
/// root-frame forecast placed with the true future root) is the standard table over the same
/// joints, so the protocol sends and scores the same windows the standard one does; every row
/// is finite and positive, and the table names the joints when they are not all 32.
#[test]
fn world_protocol_scores_each_model_on_its_own_joints_and_its_check_row_is_the_standard_table() {
    use posecast::data::Protocol;
    use posecast::eval::{evaluate, world::evaluate_world};
    use posecast::forecast::Layout;

    let Some(sh) = common::shared() else { return };
    let data = sh.join("data/h36m");
    let weights = |name: &str| {
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("weights/{name}.safetensors"));
        CpuBackend::new(&ModelWeights::load(&path).unwrap())
    };
    for (name, scored) in [("tim-h36m-10-25", Layout::Joints32), ("tim-h36m17-10-25", Layout::H36m17)] {
        let m = weights(name);
        let world = evaluate_world(&m, &data, &["walking"], None).unwrap();
        assert_eq!(world.scored, scored, "{name}");
        assert_eq!(world.windows, 8, "{name}");
        let standard = evaluate(&m, &data, Protocol::Standard, &["walking"]).unwrap();
        assert_eq!(standard.scored, scored.name(), "{name}");
        assert_eq!(world.horizons_ms, standard.horizons_ms, "{name}");
        let row = |label: &str| &world.average[world.methods.iter().position(|m| m == label).unwrap()];
        let check = row("posecast, future root known (check)");
        let table = standard.action("walking").unwrap();
        for ((ms, w), s) in world.horizons_ms.iter().zip(check).zip(&table) {
            assert!((w - s).abs() < 0.05, "{name} at {ms} ms: the check row {w:.3} mm, the standard table {s:.3} mm");
        }
        for (label, values) in world.methods.iter().zip(&world.average) {
            assert!(values.iter().all(|v| v.is_finite() && *v > 0.0), "{name}: {label}: {values:?}");
        }
        let text = world.table(false);
        assert_eq!(text.contains("MPJPE over the 17 joints of h36m-17."), scored == Layout::H36m17, "{name}: {text}");
    }
}
