//! `--dataset`: which dataset (and so which skeleton) `eval` and `train` work on.

use posecast::data::skeleton::{Skeleton, CMU, H36M};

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
