//! `posecast render` end to end: the shipped weights on S5 (strip and GIF), and its error exits.
//! The drawing itself (sizes, colours per panel, a perfect forecast against a wrong one) is
//! tested on synthetic clips in `src/render/draw.rs`.

mod common;

use std::ffi::OsStr;
use std::path::Path;
use std::process::Command;

use posecast::render::draw::{strip_panel, strip_size, FORECAST, TRUTH};
use posecast::render::forecast_clip;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_posecast"))
}

const SHIPPED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/tim-h36m-10-25.safetensors");

/// `posecast render --action ACTION --window N --weights W --data DATA --out PNG`, plus `more`.
fn render(action: &str, window: &str, weights: &Path, data: &Path, png: &Path, more: &[&OsStr]) -> std::process::Output {
    bin()
        .args(["render", "--action", action, "--window", window, "--weights"])
        .arg(weights)
        .arg("--data")
        .arg(data)
        .arg("--out")
        .arg(png)
        .args(more)
        .output()
        .unwrap()
}

/// Every panel of a 7-horizon strip (two views) shows the truth and the forecast.
fn assert_both_colours_in_every_panel(img: &image::RgbImage) {
    for row in 0..2 {
        for col in 0..7 {
            let (x0, y0, w, h) = strip_panel(row, col);
            let count = |c: plotters::style::RGBColor| {
                (y0..y0 + h)
                    .flat_map(|y| (x0..x0 + w).map(move |x| (x, y)))
                    .filter(|&(x, y)| img.get_pixel(x, y).0 == [c.0, c.1, c.2])
                    .count()
            };
            assert!(
                count(TRUTH) > 100 && count(FORECAST) > 30,
                "panel {row},{col}: {} truth, {} forecast pixels",
                count(TRUTH),
                count(FORECAST)
            );
        }
    }
}

#[test]
fn renders_the_shipped_model_on_s5_walking() {
    let Some(sh) = common::shared() else { return };
    let data = sh.join("data/h36m");
    let dir = tempfile::tempdir().unwrap();
    let (png, gif) = (dir.path().join("walking.png"), dir.path().join("walking.gif"));
    let out = render("walking", "1", SHIPPED.as_ref(), &data, &png, &["--gif".as_ref(), gif.as_os_str()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    let clip = forecast_clip(SHIPPED.as_ref(), &data, "walking", 1).unwrap();
    assert_eq!(img.dimensions(), strip_size(&clip));
    assert_eq!(img.width() / strip_panel(0, 1).0, 7, "seven horizons, 0 to 1000 ms");
    assert_both_colours_in_every_panel(&img);
    // The forecast is the model's: near the truth early, further from it by 1000 ms.
    let err = |k: usize| -> f32 {
        let (t, f) = (&clip.truth[clip.input_n + k], &clip.forecast[k]);
        (0..32).map(|j| (0..3).map(|a| (t[3 * j + a] - f[3 * j + a]).powi(2)).sum::<f32>().sqrt()).sum::<f32>() / 32.0
    };
    assert!(err(1) < 40.0 && err(1) < err(24), "80 ms {:.1} mm, 1000 ms {:.1} mm", err(1), err(24));
    let frames = image::AnimationDecoder::into_frames(image::codecs::gif::GifDecoder::new(std::fs::File::open(&gif).unwrap()).unwrap());
    assert_eq!(frames.count(), 35, "one GIF frame per frame of the window");
}

#[test]
fn bad_actions_windows_and_data_fail_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let out_png = dir.path().join("x.png");
    let run = |args: &[&str], data: &std::path::Path| {
        let out = bin()
            .arg("render")
            .args(args)
            .arg("--data")
            .arg(data)
            .arg("--out")
            .arg(&out_png)
            .arg("--weights")
            .arg(SHIPPED)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} succeeded");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let missing = dir.path().join("no-such-h36m");
    let err = run(&["--action", "walking"], &missing);
    assert!(err.contains("does not exist") && err.contains("no-such-h36m"), "{err}");
    let err = run(&["--action", "flying"], &missing);
    assert!(err.contains("unknown action `flying`") && err.contains("walking, eating"), "{err}");
    let err = run(&["--action", "all"], &missing);
    assert!(err.contains("one action"), "{err}");
    // A directory without S5 walking: the action is named, with what is missing.
    std::fs::create_dir_all(dir.path().join("h36m/S5")).unwrap();
    let err = run(&["--action", "walking"], &dir.path().join("h36m"));
    assert!(err.contains("walking") && err.contains("S5/walking_1"), "{err}");
    if let Some(sh) = common::shared() {
        let err = run(&["--action", "walking", "--window", "8"], &sh.join("data/h36m"));
        assert!(err.contains("window 8 does not exist") && err.contains("(0-7)"), "{err}");
    }
    assert!(!out_png.exists(), "nothing written on failure");
}

const SHIPPED_H36M17: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/tim-h36m17-10-25.safetensors");

/// An H36M-17 model is drawn on its own 17 joints: its forecast is the model's (what a
/// root-frame `POST /predict` of the window's 17 joints answers), every panel shows both
/// colours, and a model of another dataset's skeleton is a clear error, with nothing written.
#[test]
fn renders_the_h36m17_model_on_its_joints_and_refuses_a_cmu_model() {
    use posecast::backend::Backend;
    use posecast::data::skeleton::H36M17_JOINTS;
    use posecast::forecast::{forecast, parse_request};
    use posecast::{CpuBackend, ModelWeights};

    let Some(sh) = common::shared() else { return };
    let data = sh.join("data/h36m");
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("walking-17.png");
    let out = render("walking", "2", SHIPPED_H36M17.as_ref(), &data, &png, &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let clip = forecast_clip(SHIPPED_H36M17.as_ref(), &data, "walking", 2).unwrap();
    assert_eq!(clip.joints, H36M17_JOINTS);
    let img = image::open(&png).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), strip_size(&clip));
    assert_both_colours_in_every_panel(&img);
    // The same window's 17 joints through the request path: the same forecast.
    let model = CpuBackend::new(&ModelWeights::load(SHIPPED_H36M17.as_ref()).unwrap());
    let frames: Vec<Vec<f64>> = clip.truth[..clip.input_n]
        .iter()
        .map(|p| H36M17_JOINTS.iter().flat_map(|&j| (0..3).map(move |a| p[3 * j + a] as f64)).collect())
        .collect();
    let body = serde_json::json!({ "frames": frames }).to_string();
    let answer = forecast(&model, &parse_request(body.as_bytes(), model.config(), 1).unwrap()).unwrap();
    let answered = answer.frames.unwrap();
    assert_eq!(answered.len(), clip.forecast.len());
    let mut worst = 0f32;
    for (a, f) in answered.iter().zip(&clip.forecast) {
        for (i, &j) in H36M17_JOINTS.iter().enumerate() {
            for k in 0..3 {
                worst = worst.max((a[3 * i + k] - f[3 * j + k]).abs());
            }
        }
    }
    assert!(worst < 0.05, "the strip's forecast is {worst} mm from POST /predict's");

    // A CMU model: named, refused, nothing drawn.
    let cmu = dir.path().join("cmu.safetensors");
    let made = bin().args(["random-weights", "--dataset", "cmu", "--out"]).arg(&cmu).output().unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let cmu_png = dir.path().join("cmu.png");
    let out = render("walking", "0", &cmu, &data, &cmu_png, &[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("render draws Human3.6M models") && !err.contains("panicked"), "{err}");
    assert!(!cmu_png.exists());
}
