//! `--root-forecast`, which `serve`, `predict`, `bench` and the world-frame evaluations share:
//! `held`, `constant-velocity`, or the learned root forecast's file (`posecast fit-root`
//! writes it).

use std::path::Path;

use anyhow::{Context, Result};
use posecast::pose::learned_root::LearnedRoot;
use posecast::pose::root::RootForecast;

/// Where the learned root forecast is looked for unless told otherwise.
pub const DEFAULT_ROOT_FORECAST: &str = "weights/root/h36m-25fps.safetensors";
const CONSTANT_VELOCITY: &str = "constant-velocity";
const HELD: &str = "held";

#[derive(clap::Args, Clone, Debug)]
pub struct RootForecastArg {
    /// How world-frame requests forecast the root's own motion: a learned root forecast's
    /// file (`posecast fit-root` writes it), `constant-velocity`, or `held` (the root stays
    /// at the last observed frame: for input whose root jitters while the person stays put).
    /// The default file is used when it is there (constant velocity, with a warning, when it
    /// is not); a file named here must load.
    #[arg(long, env = "POSECAST_ROOT_FORECAST", default_value = DEFAULT_ROOT_FORECAST, value_name = "FILE|constant-velocity|held")]
    pub root_forecast: String,
}

impl RootForecastArg {
    pub fn load(&self) -> Result<RootForecast> {
        let arg = self.root_forecast.as_str();
        match arg {
            CONSTANT_VELOCITY => return Ok(RootForecast::ConstantVelocity),
            HELD => return Ok(RootForecast::Held),
            _ => {}
        }
        let path = Path::new(arg);
        if arg == DEFAULT_ROOT_FORECAST && !path.exists() {
            tracing::warn!("no learned root forecast at {arg}: world-frame requests move the root at constant velocity");
            return Ok(RootForecast::ConstantVelocity);
        }
        let root = LearnedRoot::load(path).with_context(|| format!("--root-forecast {arg}"))?;
        tracing::info!(file = arg, steps = root.steps, fps = root.fps, "learned root forecast loaded");
        Ok(RootForecast::Learned(root))
    }
}
