//! `posecast data request`: a `POST /predict` body made from one of the standard S5 test
//! windows, so that a user with the data can try the server on the benchmark's own poses
//! without writing code (Human3.6M frames may not be redistributed, so none ship in
//! `examples/`). The body holds the window's observed frames as full 32-joint poses (96 values,
//! mm, root removed, 25 fps: the request's defaults) and nothing else, so the server accepts it
//! as it is; the truth that follows is the `data request --truth` output, for comparing.

use std::path::Path;

use serde::Serialize;

use super::h36m::{parse_actions, DataError};
use super::protocol::{test_set, Protocol, TestSet};
use super::skeleton::FULL_DIM;

/// Frames of one test window: the observed ones (the request) or the ones after them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Part {
    /// The last `input_n` observed frames: a `POST /predict` body.
    Observed,
    /// The `horizon` frames that follow: what a perfect forecast would answer.
    Truth,
}

#[derive(Debug, Serialize)]
pub struct FramesBody {
    pub frames: Vec<Vec<f32>>,
}

#[derive(Debug, thiserror::Error)]
pub enum RequestError {
    #[error(transparent)]
    Data(#[from] DataError),
    #[error("`{0}` names several actions; give one")]
    OneAction(String),
    #[error("{0}")]
    Skipped(String),
    #[error("window {window} does not exist: {action} has {count} standard test windows (0 to {last})", last = count - 1)]
    NoWindow { action: String, window: usize, count: usize },
}

/// Window `window` (0..8) of `action`'s standard test protocol, for a model with `input_n`
/// observed and `horizon` forecast frames; values rounded to 0.01 mm (far below the data's
/// precision) to keep the file small.
pub fn window_frames(
    dir: &Path,
    action: &str,
    window: usize,
    input_n: usize,
    horizon: usize,
    part: Part,
) -> Result<FramesBody, RequestError> {
    let actions = parse_actions(action)?;
    let [action] = actions.as_slice() else { return Err(RequestError::OneAction(action.into())) };
    let ds = match test_set(dir, action, Protocol::Standard, input_n, input_n + horizon)? {
        TestSet::Ready(ds) => ds,
        TestSet::Skipped(why) => return Err(RequestError::Skipped(why)),
    };
    if window >= ds.len() {
        return Err(RequestError::NoWindow { action: action.to_string(), window, count: ds.len() });
    }
    let frames = ds.full_window(window).chunks_exact(FULL_DIM);
    let picked: Vec<&[f32]> = match part {
        Part::Observed => frames.take(input_n).collect(),
        Part::Truth => frames.skip(input_n).collect(),
    };
    let round = |v: f32| (v * 100.0).round() / 100.0;
    Ok(FramesBody { frames: picked.into_iter().map(|f| f.iter().map(|&v| round(v)).collect()).collect() })
}
