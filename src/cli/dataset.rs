//! `--dataset`: which dataset (and so which skeleton) `eval` and `train` work on, and
//! `--layout`: which joints a Human3.6M model of `train` or `random-weights` forecasts.

use anyhow::{bail, Result};
use posecast::data::skeleton::{Skeleton, CMU, H36M, H36M17};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DatasetArg {
    /// Human3.6M: 32 joints, 22 predicted.
    H36m,
    /// CMU-Mocap: 38 joints, 25 predicted.
    Cmu,
}

impl DatasetArg {
    pub fn skeleton(self) -> &'static Skeleton {
        match self {
            DatasetArg::H36m => &H36M,
            DatasetArg::Cmu => &CMU,
        }
    }
}

/// `--layout`: which joints a Human3.6M model forecasts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelLayout {
    #[value(name = "h36m-22")]
    H36m22,
    #[value(name = "h36m-17")]
    H36m17,
}

/// The skeleton a model of `--dataset` and `--layout` forecasts: `--layout` is Human3.6M's only.
pub fn model_skeleton(dataset: DatasetArg, layout: Option<ModelLayout>) -> Result<&'static Skeleton> {
    Ok(match (dataset, layout) {
        (DatasetArg::H36m, None | Some(ModelLayout::H36m22)) => &H36M,
        (DatasetArg::H36m, Some(ModelLayout::H36m17)) => &H36M17,
        (DatasetArg::Cmu, None) => &CMU,
        (DatasetArg::Cmu, Some(_)) => {
            bail!("--layout picks the joints of a Human3.6M model; a CMU-Mocap model forecasts its own 25 joints (leave --layout out)")
        }
    })
}
