//! `posecast random-weights`: a weight file of seeded random numbers for any model shape
//! `train` makes, so that a deployment, a second served model or a client can be tried
//! without Human3.6M (whose licence the trained weights inherit) and without training.
//!
//! Its forecasts mean nothing, and the file says so: `__metadata__["random_seed"]` holds the
//! seed, `serve` warns at start for every such file, and `eval` warns that it names no training
//! recordings. The same flags and seed always give the same weights.

use std::path::PathBuf;

use anyhow::{Context, Result};
use posecast::config::{ModelConfig, TimLayout};
use posecast::weights::RANDOM_SEED_KEY;
use posecast::ModelWeights;

use super::dataset::{model_skeleton, DatasetArg, ModelLayout};

#[derive(clap::Args)]
pub struct RandomWeightsArgs {
    /// Where the file goes (written atomically).
    #[arg(long)]
    out: PathBuf,
    /// The seed of the weights (Mersenne Twister).
    #[arg(long, default_value_t = 1)]
    seed: u32,
    /// The dataset whose skeleton the model forecasts, as `train --dataset`.
    #[arg(long, value_enum, default_value = "h36m")]
    dataset: DatasetArg,
    /// The joints a Human3.6M model forecasts, as `train --layout`: `h36m-22` (default) or
    /// `h36m-17`.
    #[arg(long, value_enum)]
    layout: Option<ModelLayout>,
    #[arg(long, default_value_t = 10)]
    input_n: usize,
    #[arg(long, default_value_t = 25)]
    output_n: usize,
    /// TIM bank layout, as `train --tim`: `5-10` (the paper's) or `5-10-15`.
    #[arg(long, default_value = "5-10")]
    tim: String,
    /// Kernels of constant width in every TIM bank, as `train --constant-kernels`.
    #[arg(long)]
    constant_kernels: bool,
    /// The model's name (what a request's `model` and `/v1/models` call it); default
    /// `random-` and the name `train` would give, e.g. `random-tim-h36m17-10-25`.
    #[arg(long)]
    name: Option<String>,
}

impl RandomWeightsArgs {
    /// The model's config: `train`'s for these flags, renamed.
    fn config(&self) -> Result<ModelConfig> {
        let skeleton = model_skeleton(self.dataset, self.layout)?;
        let mut config =
            ModelConfig::paper_for(skeleton, self.input_n, self.output_n).with_tim(TimLayout::parse(&self.tim, self.constant_kernels)?);
        config.name = match &self.name {
            Some(name) if name.trim().is_empty() => anyhow::bail!("--name is empty"),
            Some(name) => name.clone(),
            None => format!("random-{}", config.name),
        };
        config.validate()?;
        Ok(config)
    }
}

pub fn run(args: RandomWeightsArgs) -> Result<()> {
    let config = args.config()?;
    let mut weights = ModelWeights::random(&config, args.seed);
    weights.metadata.insert(RANDOM_SEED_KEY.into(), args.seed.to_string());
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    weights.save(&args.out, 0).with_context(|| format!("writing {}", args.out.display()))?;
    tracing::warn!(out = %args.out.display(), model = %config.name, seed = args.seed, "RANDOM weights written: their forecasts are meaningless");
    Ok(())
}
