//! The one interface both inference backends implement: a batched eval-mode forward.

use crate::config::ModelConfig;

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("input holds {found} values, expected batch {batch} x {nodes} nodes x {input_n} frames = {expected}")]
    InputShape { found: usize, batch: usize, nodes: usize, input_n: usize, expected: usize },
    #[error("no GPU adapter available{0}")]
    NoAdapter(String),
    #[error("GPU device error: {0}")]
    Device(String),
    #[error("GPU device lost: {0}")]
    DeviceLost(String),
    #[error("out of GPU memory: {0}")]
    OutOfMemory(String),
}

/// Which backend a command should use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// A hardware GPU when there is one, else the CPU.
    Auto,
    Cpu,
    Gpu,
}

/// What a running backend is ([`Backend::kind`]); [`BackendKind`] is what a command asks
/// for, and its `auto` opens one of these. Shown as `cpu`, `gpu` or `baseline`: the strings of
/// the logs, the `backend` of `/v1/models` and of `posecast bench --json`, and the `backend`
/// label of the server's metrics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunningKind {
    Cpu,
    Gpu,
    /// Not a model: a baseline such as zero-velocity, scored like one.
    Baseline,
}

impl RunningKind {
    pub fn as_str(self) -> &'static str {
        match self {
            RunningKind::Cpu => "cpu",
            RunningKind::Gpu => "gpu",
            RunningKind::Baseline => "baseline",
        }
    }
}

impl std::fmt::Display for RunningKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

pub trait Backend: Send + Sync {
    fn kind(&self) -> RunningKind;
    /// The device that runs the forward (CPU model, GPU adapter name and driver).
    fn device_name(&self) -> String;
    fn config(&self) -> &ModelConfig;
    /// The forward of a batch that [`Backend::forward`] has already checked: `batch >= 1` and
    /// `input` holds exactly `batch` sequences. Implementors write this; callers use `forward`.
    fn forward_batch(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, BackendError>;
    /// `input` is (batch, nodes, input_n) row-major, oldest frame first; the result is
    /// (batch, nodes, input_n + output_n): the observed frames reconstructed, then the forecast.
    fn forward(&self, input: &[f32], batch: usize) -> Result<Vec<f32>, BackendError> {
        check_input(self.config(), input, batch)?;
        if batch == 0 {
            return Ok(Vec::new());
        }
        self.forward_batch(input, batch)
    }
}

/// Check that `input` holds a whole batch for this config.
fn check_input(config: &ModelConfig, input: &[f32], batch: usize) -> Result<(), BackendError> {
    let expected = batch * config.nodes * config.input_n;
    if input.len() != expected {
        return Err(BackendError::InputShape { found: input.len(), batch, nodes: config.nodes, input_n: config.input_n, expected });
    }
    Ok(())
}

/// Open the backend a command asked for. `adapter` picks a GPU adapter by a substring of its
/// name (case-insensitive). `Gpu` takes the best hardware adapter, else a software one
/// (llvmpipe); `Auto` takes a hardware GPU when there is one and the CPU otherwise.
#[cfg(feature = "cpu")]
pub fn open(weights: &crate::weights::ModelWeights, kind: BackendKind, adapter: Option<&str>) -> Result<Box<dyn Backend>, BackendError> {
    let cpu = || -> Box<dyn Backend> { Box::new(crate::cpu::CpuBackend::new(weights)) };
    match kind {
        BackendKind::Cpu => Ok(cpu()),
        BackendKind::Gpu => open_gpu(weights, adapter, true),
        BackendKind::Auto => match open_gpu(weights, adapter, false) {
            Ok(gpu) => Ok(gpu),
            Err(BackendError::NoAdapter(why)) => {
                tracing::info!("auto: no hardware GPU adapter{why}; using the CPU backend");
                Ok(cpu())
            }
            Err(e) => {
                tracing::warn!("auto: the GPU backend did not start ({e}); using the CPU backend");
                Ok(cpu())
            }
        },
    }
}

/// The GPU backend on the adapter `open` picks (a software one only with `allow_software`).
#[cfg(all(feature = "cpu", feature = "gpu"))]
fn open_gpu(weights: &crate::weights::ModelWeights, adapter: Option<&str>, allow_software: bool) -> Result<Box<dyn Backend>, BackendError> {
    use crate::gpu::{GpuBackend, GpuOptions};
    let options = GpuOptions { adapter: adapter.map(str::to_string), allow_software, ..GpuOptions::default() };
    Ok(Box::new(GpuBackend::new(weights, &options)?))
}

/// A build without the `gpu` feature has no adapter to offer (`auto` then takes the CPU).
#[cfg(all(feature = "cpu", not(feature = "gpu")))]
fn open_gpu(_: &crate::weights::ModelWeights, _: Option<&str>, _: bool) -> Result<Box<dyn Backend>, BackendError> {
    Err(BackendError::NoAdapter(" in this build: it was built without the `gpu` feature".into()))
}

#[cfg(test)]
mod tests {
    use super::RunningKind;

    /// The strings logs, `/v1/models`, bench reports and metric labels have always carried.
    #[test]
    fn running_kinds_show_and_serialise_as_before() {
        for (kind, text) in [(RunningKind::Cpu, "cpu"), (RunningKind::Gpu, "gpu"), (RunningKind::Baseline, "baseline")] {
            assert_eq!(kind.to_string(), text);
            assert_eq!(kind.as_str(), text);
            assert_eq!(serde_json::to_value(kind).unwrap(), serde_json::json!(text));
        }
    }
}
