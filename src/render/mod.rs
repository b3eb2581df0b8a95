//! `posecast render`: pictures of a forecast on a Human3.6M test window, forecast over truth.
//!
//! - [`Clip`]: one window as 32-joint poses (the observed frames and the truth that followed
//!   them) and the model's forecast of it, built by [`forecast_clip`] from the same standard
//!   test windows `posecast eval` scores ([`test_windows`]). Any Human3.6M model: its
//!   skeleton says which of the 32 joints it predicts, and the clip draws only the joints its
//!   frames hold (all 32, or the 17 of H36M-17); a CMU-Mocap model is an error.
//! - [`draw`] (feature `render`): the strip (a row of poses at the paper's horizons, from the
//!   front and from the side) as a PNG and the whole window as an animated GIF, drawn with
//!   plotters into a buffer and encoded with `image`: no system font or image library.
//!
//! The command's flags are the binary's (`src/cli/render.rs`). The server's demo replay
//! (`server::demo`) serves the same windows.

#[cfg(feature = "render")]
pub mod draw;

use std::path::Path;

use crate::backend::Backend;
use crate::data::h36m::{parse_actions, DataError, Dataset};
use crate::data::protocol::{test_set, Protocol, TestSet};
use crate::data::skeleton::FULL_DIM;

/// The strip's columns: ms after the last observed frame (0 is that frame).
pub const STRIP_MS: [u32; 7] = [0, 80, 160, 320, 400, 560, 1000];

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("give one action to render, not `{0}`")]
    OneAction(String),
    #[error("{action} has no standard test windows here: {why}")]
    Skipped { action: String, why: String },
    #[error("window {index} does not exist: {action} has {count} standard test windows (0-{last})", last = count.saturating_sub(1))]
    NoWindow { action: String, index: usize, count: usize },
    #[error("loading {path}: {why}")]
    Weights { path: String, why: String },
    #[error("model `{model}` forecasts the {dataset} skeleton `{skeleton}`: render draws Human3.6M models on Human3.6M windows")]
    Skeleton { model: String, dataset: &'static str, skeleton: &'static str },
    #[error("the model failed: {0}")]
    Backend(#[from] crate::backend::BackendError),
    #[error("drawing {path}: {why}")]
    Draw { path: String, why: String },
}

/// One standard test window of an action, as full poses: `seq_len` frames of 96 values (mm,
/// root at the origin, y up, facing +z), oldest first.
#[derive(Clone, Debug)]
pub struct TestWindow {
    pub action: &'static str,
    pub index: usize,
    pub subaction: u8,
    /// First frame of the window in its recording (25 fps).
    pub start_frame: usize,
    pub poses: Vec<[f32; FULL_DIM]>,
}

/// The standard test windows of `action` on S5 (the ones `posecast eval` scores), each
/// `seq_len` frames, in the protocol's order.
pub fn test_windows(data: &Path, action: &str, input_n: usize, seq_len: usize) -> Result<Vec<TestWindow>, RenderError> {
    let action = one_action(action)?;
    let ds: Dataset = match test_set(data, action, Protocol::Standard, input_n, seq_len)? {
        TestSet::Ready(ds) => ds,
        TestSet::Skipped(why) => return Err(RenderError::Skipped { action: action.into(), why }),
    };
    Ok((0..ds.len())
        .map(|i| {
            let (seq, start) = ds.windows[i];
            TestWindow {
                action,
                index: i,
                subaction: ds.sequences[seq].subaction,
                start_frame: start,
                poses: ds.full_window(i).chunks_exact(FULL_DIM).map(to_pose).collect(),
            }
        })
        .collect())
}

fn to_pose(values: &[f32]) -> [f32; FULL_DIM] {
    let mut pose = [0f32; FULL_DIM];
    pose.copy_from_slice(values);
    pose
}

/// The action `spec` names, if it names exactly one.
fn one_action(spec: &str) -> Result<&'static str, RenderError> {
    match parse_actions(spec)?.as_slice() {
        [one] => Ok(*one),
        _ => Err(RenderError::OneAction(spec.into())),
    }
}

/// A window and its forecast, ready to draw.
#[derive(Clone, Debug)]
pub struct Clip {
    /// What the picture shows, e.g. `S5 walking, window 0 (subaction 1, frames 1127-1161)`.
    pub title: String,
    /// The model's name.
    pub model: String,
    pub input_n: usize,
    pub frame_ms: u32,
    /// The joints drawn, as 32-joint indices: those of the model's frames (all 32 for a
    /// 22-joint model, the 17 of H36M-17 for an H36M-17 one), so that no joint the model does
    /// not give is drawn where the last observed frame left it.
    pub joints: &'static [usize],
    /// The observed frames, then the truth that followed (`input_n + forecast.len()` poses).
    pub truth: Vec<[f32; FULL_DIM]>,
    /// The forecast frames (the first is one frame after the last observed one).
    pub forecast: Vec<[f32; FULL_DIM]>,
}

impl Clip {
    /// The pose of the truth and of the forecast `ms` after the last observed frame (at 0 both
    /// are that frame), when the clip reaches that far.
    pub fn at_ms(&self, ms: u32) -> Option<(&[f32; FULL_DIM], &[f32; FULL_DIM])> {
        if !ms.is_multiple_of(self.frame_ms) {
            return None;
        }
        let step = (ms / self.frame_ms) as usize;
        let truth = self.truth.get(self.input_n - 1 + step)?;
        let forecast = if step == 0 { &self.truth[self.input_n - 1] } else { self.forecast.get(step - 1)? };
        Some((truth, forecast))
    }
}

/// Forecast `window` (its first `input_n` poses) with `model`: full poses, each built from the
/// last observed pose (its fixed joints) with the predicted joints written in and the
/// duplicated joints copied from their sources, as the evaluation assembles them. The model's
/// skeleton says which joints it predicts (22 or, for H36M-17, 14 of the 32); a model of
/// another dataset's skeleton is an error.
pub fn forecast_window(model: &dyn Backend, observed: &[[f32; FULL_DIM]]) -> Result<Vec<[f32; FULL_DIM]>, RenderError> {
    let c = model.config();
    let s = c.skeleton;
    if !s.is_h36m() || s.full_dim() != FULL_DIM || c.nodes != s.model_dim() {
        return Err(RenderError::Skeleton { model: c.name.clone(), dataset: s.dataset, skeleton: s.name });
    }
    let (nodes, n_in, t) = (c.nodes, c.input_n, c.seq_len());
    let observed = &observed[observed.len().saturating_sub(n_in)..];
    let mut input = vec![0f32; nodes * n_in];
    for (f, pose) in observed.iter().enumerate() {
        for (n, &j) in s.predicted.iter().enumerate() {
            for a in 0..3 {
                input[(3 * n + a) * n_in + f] = pose[3 * j + a];
            }
        }
    }
    let out = model.forward(&input, 1)?;
    let last = observed.last().copied().unwrap_or([0f32; FULL_DIM]);
    Ok((n_in..t)
        .map(|frame| {
            let mut pose = last;
            for (n, &j) in s.predicted.iter().enumerate() {
                for a in 0..3 {
                    pose[3 * j + a] = out[(3 * n + a) * t + frame];
                }
            }
            for &(dst, src) in s.duplicates {
                for a in 0..3 {
                    pose[3 * dst + a] = pose[3 * src + a];
                }
            }
            pose
        })
        .collect())
}

/// Load the weights, pick the window, forecast it (on the CPU backend).
#[cfg(feature = "cpu")]
pub fn forecast_clip(weights: &Path, data: &Path, action: &str, index: usize) -> Result<Clip, RenderError> {
    use crate::data::h36m::TEST_SUBJECT;
    use crate::weights::ModelWeights;
    let w = ModelWeights::load(weights).map_err(|e| RenderError::Weights { path: weights.display().to_string(), why: e.to_string() })?;
    crate::forecast::check_model(&w.config).map_err(|why| RenderError::Weights { path: weights.display().to_string(), why })?;
    let model = crate::cpu::CpuBackend::new(&w);
    let c = model.config().clone();
    let windows = test_windows(data, action, c.input_n, c.seq_len())?;
    let count = windows.len();
    let action = one_action(action)?;
    let window = windows.into_iter().nth(index).ok_or(RenderError::NoWindow { action: action.into(), index, count })?;
    let forecast = forecast_window(&model, &window.poses[..c.input_n])?;
    Ok(Clip {
        title: format!(
            "S{TEST_SUBJECT} {action}, test window {index} (subaction {}, frames {}-{} at 25 fps)",
            window.subaction,
            window.start_frame,
            window.start_frame + c.seq_len() - 1
        ),
        model: c.name.clone(),
        input_n: c.input_n,
        frame_ms: c.frame_ms(),
        joints: c.skeleton.scored,
        truth: window.poses,
        forecast,
    })
}
