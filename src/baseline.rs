//! The zero-velocity baseline: every future frame repeats the last observed pose. It is the
//! floor any forecaster must beat, and scores the evaluation pipeline independently of a model.

use crate::backend::{Backend, BackendError, RunningKind};
use crate::config::ModelConfig;

pub struct ZeroVelocity {
    config: ModelConfig,
}

impl ZeroVelocity {
    pub fn new(input_n: usize, output_n: usize) -> Self {
        Self::for_skeleton(&crate::data::skeleton::H36M, input_n, output_n)
    }

    /// The baseline on another skeleton's nodes (75 for CMU-Mocap).
    pub fn for_skeleton(skeleton: &'static crate::data::skeleton::Skeleton, input_n: usize, output_n: usize) -> Self {
        let mut config = ModelConfig::paper_for(skeleton, input_n, output_n);
        config.name = "zero-velocity".into();
        ZeroVelocity { config }
    }
}

impl Backend for ZeroVelocity {
    fn kind(&self) -> RunningKind {
        RunningKind::Baseline
    }
    fn device_name(&self) -> String {
        "none".into()
    }
    fn config(&self) -> &ModelConfig {
        &self.config
    }
    fn forward_batch(&self, input: &[f32], _batch: usize) -> Result<Vec<f32>, BackendError> {
        let (n_in, t) = (self.config.input_n, self.config.seq_len());
        let mut out = Vec::with_capacity(input.len() / n_in * t);
        for row in input.chunks(n_in) {
            out.extend_from_slice(row);
            out.extend(std::iter::repeat_n(row[n_in - 1], t - n_in));
        }
        Ok(out)
    }
}
