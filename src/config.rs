//! `ModelConfig`: every shape of the TIM-GCN model, read from a weight file and validated once.
//! The CPU and GPU backends, the trainer and the server all take their sizes from here.

use serde::Serialize;

use crate::data::skeleton::{Skeleton, H36M};

/// One bank of the Temporal Inception Module: `filters` 1-D convolutions of width
/// `kernel_size` over the last `observed_frames` frames of each joint coordinate.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TimBank {
    pub observed_frames: usize,
    pub filters: usize,
    pub kernel_size: usize,
}

impl TimBank {
    /// Output positions of one filter (no padding, stride 1).
    pub fn positions(&self) -> usize {
        self.observed_frames + 1 - self.kernel_size
    }
    /// Features this bank contributes per joint coordinate.
    pub fn features(&self) -> usize {
        self.filters * self.positions()
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ModelConfig {
    /// Human-readable model name (`__metadata__["name"]`).
    pub name: String,
    /// Observed frames the model reads.
    pub input_n: usize,
    /// Forecast frames it produces.
    pub output_n: usize,
    /// Graph nodes: joint coordinates (22 joints x xyz = 66 for Human3.6M, 14 x 3 = 42 for
    /// its 17-joint subset).
    pub nodes: usize,
    /// Raw frames copied into the features ahead of the convolution outputs.
    pub raw_frames: usize,
    pub banks: Vec<TimBank>,
    /// Residual graph-convolution blocks.
    pub blocks: usize,
    /// Frame rate of input and output.
    pub fps: u32,
    /// BatchNorm epsilon.
    pub bn_eps: f32,
    /// The skeleton the nodes are coordinates of (`__metadata__["skeleton"]`: `h36m`, `h36m-17`,
    /// `cmu`):
    /// which joints the server accepts and returns and which test protocol scores the model.
    #[serde(serialize_with = "skeleton_name")]
    pub skeleton: &'static Skeleton,
}

fn skeleton_name<S: serde::Serializer>(s: &&'static Skeleton, out: S) -> Result<S::Ok, S::Error> {
    out.serialize_str(s.name)
}

/// A TIM bank layout from the paper's ablation (Table 4): which subsequence lengths the banks
/// read and whether their kernels grow with the length or stay 2 and 3 wide.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct TimLayout {
    /// `&[5, 10]` (the paper's model) or `&[5, 10, 15]`.
    pub lengths: &'static [usize],
    pub constant_kernels: bool,
}

/// One ablation layout: subsequence lengths, constant kernels, and the banks as (observed
/// frames, filters, kernel width).
pub type TimLayoutEntry = (&'static [usize], bool, &'static [(usize, usize, usize)]);

/// The bank layouts `posecast train --tim ... [--constant-kernels]` builds, as
/// (lengths, constant kernels, banks of (observed frames, filters, kernel)). The authors'
/// public code holds only the first; the others follow the paper's description: kernels
/// proportional to the subsequence (the 10-frame bank's 3, 5, 7 times 1.5 for 15 frames:
/// 5, 8, 11) or constant 2 and 3, and filter counts chosen so that the embedding stays within
/// 2 features of the paper's 223 (221, 223, 222).
pub const TIM_LAYOUTS: [TimLayoutEntry; 4] = [
    (&[5, 10], false, &PAPER_BANKS),
    (&[5, 10], true, &[(5, 12, 2), (5, 9, 3), (10, 10, 2), (10, 6, 3)]),
    (&[5, 10, 15], false, &[(5, 8, 2), (5, 6, 3), (10, 6, 3), (10, 5, 5), (10, 4, 7), (15, 3, 5), (15, 3, 8), (15, 2, 11)]),
    (&[5, 10, 15], true, &[(5, 8, 2), (5, 6, 3), (10, 6, 2), (10, 5, 3), (15, 3, 2), (15, 2, 3)]),
];

impl TimLayout {
    /// Parse `5-10` or `5-10-15`.
    pub fn parse(spec: &str, constant_kernels: bool) -> Result<Self, ConfigError> {
        let lengths: Vec<usize> = spec
            .split('-')
            .map(|x| x.trim().parse::<usize>())
            .collect::<Result<_, _>>()
            .map_err(|e| ConfigError(format!("TIM layout `{spec}`: {e}; expected lengths such as 5-10-15")))?;
        TIM_LAYOUTS
            .iter()
            .find(|(l, c, _)| *l == lengths.as_slice() && *c == constant_kernels)
            .map(|(l, c, _)| TimLayout { lengths: l, constant_kernels: *c })
            .ok_or_else(|| {
                ConfigError(format!(
                    "TIM layout `{spec}`{} is not one of the paper's: 5-10 or 5-10-15, with or without --constant-kernels",
                    if constant_kernels { " with constant kernels" } else { "" }
                ))
            })
    }

    pub fn banks(&self) -> Vec<TimBank> {
        let (_, _, banks) =
            TIM_LAYOUTS.iter().find(|(l, c, _)| *l == self.lengths && *c == self.constant_kernels).copied().unwrap_or(TIM_LAYOUTS[0]);
        banks.iter().map(|&(observed_frames, filters, kernel_size)| TimBank { observed_frames, filters, kernel_size }).collect()
    }

    /// `5-10`, `5-10-15`, `5-10-15 constant` (written to the weights' `tim_layout`).
    pub fn name(&self) -> String {
        let l = self.lengths.iter().map(usize::to_string).collect::<Vec<_>>().join("-");
        if self.constant_kernels {
            format!("{l} constant")
        } else {
            l
        }
    }
}

/// The reference TIM layout: banks over the last 5 and the last 10 frames.
pub const PAPER_BANKS: [(usize, usize, usize); 5] = [(5, 12, 2), (5, 9, 3), (10, 9, 3), (10, 7, 5), (10, 6, 7)];

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid model config: {0}")]
pub struct ConfigError(pub String);

impl ModelConfig {
    /// The paper's model (TIM 5-10, 12 GC blocks, 66 nodes) for the given horizons.
    pub fn paper(input_n: usize, output_n: usize) -> Self {
        Self::paper_for(&H36M, input_n, output_n)
    }

    /// The paper's model for a skeleton: one graph node per predicted joint coordinate.
    pub fn paper_for(skeleton: &'static Skeleton, input_n: usize, output_n: usize) -> Self {
        ModelConfig {
            name: format!("tim-{}-{input_n}-{output_n}", skeleton.model_tag()),
            input_n,
            output_n,
            nodes: skeleton.model_dim(),
            raw_frames: 10,
            banks: PAPER_BANKS
                .iter()
                .map(|&(observed_frames, filters, kernel_size)| TimBank { observed_frames, filters, kernel_size })
                .collect(),
            blocks: 12,
            fps: 25,
            bn_eps: 1e-5,
            skeleton,
        }
    }

    /// This model with another TIM bank layout (the ablation's variants); the name gains the
    /// layout (`tim-h36m-5-10-15-15-25`) unless it is the paper's.
    pub fn with_tim(mut self, layout: TimLayout) -> Self {
        self.banks = layout.banks();
        if layout != (TimLayout { lengths: &[5, 10], constant_kernels: false }) {
            let tag = layout.name().replace(' ', "-");
            self.name = format!("tim-{}-{tag}-{}-{}", self.skeleton.model_tag(), self.input_n, self.output_n);
        }
        self
    }

    /// The bank layout as the ablation names it, when it is one of [`TIM_LAYOUTS`].
    pub fn tim_layout(&self) -> Option<TimLayout> {
        TIM_LAYOUTS.iter().find_map(|(l, c, banks)| {
            let same = banks.len() == self.banks.len()
                && banks.iter().zip(&self.banks).all(|(&(o, f, k), b)| (o, f, k) == (b.observed_frames, b.filters, b.kernel_size));
            same.then_some(TimLayout { lengths: l, constant_kernels: *c })
        })
    }

    /// Frames of the model's output: the observed window reconstructed, then the forecast.
    pub fn seq_len(&self) -> usize {
        self.input_n + self.output_n
    }

    /// Features per node after the TIM (223 for the paper's model).
    pub fn features(&self) -> usize {
        self.raw_frames + self.banks.iter().map(TimBank::features).sum::<usize>()
    }

    pub fn frame_ms(&self) -> u32 {
        1000 / self.fps
    }

    /// The full forecast horizon in milliseconds.
    pub fn horizon_ms(&self) -> u32 {
        self.output_n as u32 * self.frame_ms()
    }

    /// Floating-point operations of one forecast (multiply-add = 2), dominated by the GC layers.
    pub fn flops_per_forecast(&self) -> f64 {
        let (k, f, t) = (self.nodes as f64, self.features() as f64, self.seq_len() as f64);
        let gc = 2.0 * k * f * f + 2.0 * k * k * f;
        2.0 * self.blocks as f64 * gc + 2.0 * k * f * t
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let fail = |m: String| Err(ConfigError(m));
        if self.input_n == 0 || self.output_n == 0 {
            return fail(format!("input_n ({}) and output_n ({}) must be positive", self.input_n, self.output_n));
        }
        if self.nodes == 0 || self.blocks == 0 || self.banks.is_empty() {
            return fail("nodes, blocks and TIM banks must be non-empty".into());
        }
        if self.raw_frames > self.input_n {
            return fail(format!("raw_frames {} exceeds input_n {}", self.raw_frames, self.input_n));
        }
        for (i, b) in self.banks.iter().enumerate() {
            if b.observed_frames > self.input_n || b.kernel_size == 0 || b.kernel_size > b.observed_frames || b.filters == 0 {
                return fail(format!(
                    "TIM bank {i} (observed {}, filters {}, kernel {}) does not fit input_n {}",
                    b.observed_frames, b.filters, b.kernel_size, self.input_n
                ));
            }
        }
        if self.fps == 0 || 1000 % self.fps != 0 {
            return fail(format!("fps {} must divide 1000", self.fps));
        }
        // Written so that NaN fails too.
        if self.bn_eps.is_nan() || self.bn_eps <= 0.0 {
            return fail("bn_eps must be positive".into());
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_model_has_223_features_and_0_205_gflop() {
        let c = ModelConfig::paper(10, 25);
        c.validate().unwrap();
        assert_eq!(c.features(), 223);
        assert_eq!(c.seq_len(), 35);
        assert_eq!(c.horizon_ms(), 1000);
        let gflop = c.flops_per_forecast() / 1e9;
        assert!((gflop - 0.205).abs() < 0.002, "{gflop}");
    }

    #[test]
    fn ablation_layouts_keep_the_embedding_size() {
        for (spec, constant, features) in [("5-10", false, 223), ("5-10", true, 223), ("5-10-15", false, 221), ("5-10-15", true, 222)] {
            let layout = TimLayout::parse(spec, constant).unwrap();
            let c = ModelConfig::paper(15, 25).with_tim(layout);
            c.validate().unwrap();
            assert_eq!(c.features(), features, "{spec} {constant}");
            assert_eq!(c.tim_layout(), Some(layout));
            let lengths: std::collections::BTreeSet<usize> = c.banks.iter().map(|b| b.observed_frames).collect();
            assert_eq!(lengths.into_iter().collect::<Vec<_>>(), layout.lengths);
            if constant {
                assert!(c.banks.iter().all(|b| b.kernel_size == 2 || b.kernel_size == 3));
            }
        }
        assert_eq!(ModelConfig::paper(15, 25).with_tim(TimLayout::parse("5-10-15", false).unwrap()).name, "tim-h36m-5-10-15-15-25");
        assert_eq!(ModelConfig::paper(10, 25).with_tim(TimLayout::parse("5-10", false).unwrap()).name, "tim-h36m-10-25");
        // 15-frame banks need 15 observed frames.
        assert!(ModelConfig::paper(10, 25).with_tim(TimLayout::parse("5-10-15", false).unwrap()).validate().is_err());
        assert!(TimLayout::parse("5-20", false).unwrap_err().0.contains("5-10-15"));
        assert!(TimLayout::parse("5-x", false).is_err());
    }

    #[test]
    fn cmu_model_has_75_nodes() {
        let c = ModelConfig::paper_for(&crate::data::skeleton::CMU, 10, 25);
        assert_eq!((c.nodes, c.name.as_str()), (75, "tim-cmu-10-25"));
        assert_eq!(serde_json::to_value(&c).unwrap()["skeleton"], "cmu");
    }

    #[test]
    fn rejects_banks_longer_than_input() {
        let mut c = ModelConfig::paper(10, 25);
        c.banks[4].observed_frames = 11;
        assert!(c.validate().is_err());
        let mut c = ModelConfig::paper(10, 25);
        c.banks[0].kernel_size = 6;
        assert!(c.validate().is_err());
        let mut c = ModelConfig::paper(10, 25);
        c.fps = 7;
        assert!(c.validate().is_err());
    }
}
