//! Frame layouts: which joints a frame holds, in which order, and where each sits in the
//! 32-joint Human3.6M skeleton (0-based, as [`crate::data::fk`] numbers them).
//!
//! - `h36m-17`: the 17 joints of VideoPose3D and MotionBERT, 51 values a frame: pelvis, right
//!   hip, knee, ankle, left hip, knee, ankle, spine, thorax, neck/nose, head, left shoulder,
//!   elbow, wrist, right shoulder, elbow, wrist; skeleton joints 0 1 2 3 6 7 8 12 13 14 15 17 18
//!   19 25 26 27 (`../shared/fixtures/pose-estimators/README.md`).
//! - `h36m-22`: the model's 22 predicted joints, 66 values ([`PREDICTED_JOINTS`]).
//! - `h36m-32`: all 32 joints as the forward kinematics yields them, 96 values.
//! - `cmu-25` / `cmu-38`: a CMU-Mocap model's 25 predicted joints (75 values) and all 38
//!   joints of the CMU forward kinematics (114 values), numbered as [`CMU`] numbers them.
//!   Only a CMU model serves them, and a CMU model serves only them.

use serde::{Deserialize, Serialize};

use crate::data::skeleton::{
    all_joints, Skeleton, CMU, CMU_JOINTS, CMU_PREDICTED_JOINTS, FULL_DIM, H36M, JOINTS, MODEL_DIM, PREDICTED_JOINTS,
};

pub use crate::data::skeleton::H36M17_JOINTS;

static ALL_JOINTS: [usize; CMU_JOINTS] = all_joints();

/// Frame layouts a request may use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Layout {
    /// The 17 joints of 3D pose estimators, 51 values a frame.
    #[serde(rename = "h36m-17")]
    H36m17,
    /// The 22 predicted joints, 66 values a frame.
    #[serde(rename = "h36m-22")]
    Joints22,
    /// All 32 joints as the forward kinematics yields them, 96 values a frame.
    #[serde(rename = "h36m-32")]
    Joints32,
    /// A CMU-Mocap model's 25 predicted joints, 75 values a frame.
    #[serde(rename = "cmu-25")]
    Cmu25,
    /// All 38 CMU-Mocap joints, 114 values a frame.
    #[serde(rename = "cmu-38")]
    Cmu38,
}

/// Every layout, for width inference and documentation.
pub const LAYOUTS: [Layout; 5] = [Layout::H36m17, Layout::Joints22, Layout::Joints32, Layout::Cmu25, Layout::Cmu38];

impl Layout {
    /// Values per frame.
    pub fn width(self) -> usize {
        match self {
            Layout::H36m17 => 3 * H36M17_JOINTS.len(),
            Layout::Joints22 => MODEL_DIM,
            Layout::Joints32 => FULL_DIM,
            Layout::Cmu25 => CMU.model_dim(),
            Layout::Cmu38 => CMU.full_dim(),
        }
    }

    /// The skeleton whose joints the layout holds.
    pub fn skeleton(self) -> &'static Skeleton {
        match self {
            Layout::Cmu25 | Layout::Cmu38 => &CMU,
            _ => &H36M,
        }
    }

    /// Whether the frames hold every joint of the skeleton (the forward kinematics' output),
    /// rather than the model's predicted ones.
    pub fn is_full(self) -> bool {
        matches!(self, Layout::Joints32 | Layout::Cmu38)
    }

    /// The layout a frame of this many values has, when none is named.
    pub fn from_width(width: usize) -> Option<Layout> {
        LAYOUTS.into_iter().find(|l| l.width() == width)
    }

    /// The skeleton joint of each of the layout's joints, in frame order.
    pub fn joints(self) -> &'static [usize] {
        match self {
            Layout::H36m17 => &H36M17_JOINTS,
            Layout::Joints22 => &PREDICTED_JOINTS,
            Layout::Joints32 => &ALL_JOINTS[..JOINTS],
            Layout::Cmu25 => &CMU_PREDICTED_JOINTS,
            Layout::Cmu38 => &ALL_JOINTS,
        }
    }

    /// Where skeleton joint `joint` sits in this layout's frames, if it has it.
    pub fn index_of(self, joint: usize) -> Option<usize> {
        self.joints().iter().position(|&j| j == joint)
    }

    /// The layout of this name (`h36m-17`, ..., a skeleton's `model_layout` or `full_layout`).
    pub fn by_name(name: &str) -> Option<Layout> {
        LAYOUTS.into_iter().find(|l| l.name() == name)
    }

    pub fn name(self) -> &'static str {
        match self {
            Layout::H36m17 => "h36m-17",
            Layout::Joints22 => "h36m-22",
            Layout::Joints32 => "h36m-32",
            Layout::Cmu25 => "cmu-25",
            Layout::Cmu38 => "cmu-38",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn widths_and_joint_maps_agree() {
        for l in LAYOUTS {
            assert_eq!(l.width(), 3 * l.joints().len());
            if l.is_full() {
                assert_eq!(l.width(), l.skeleton().full_dim());
            }
            assert_eq!(Layout::from_width(l.width()), Some(l));
        }
        assert_eq!(Layout::from_width(65), None);
        assert_eq!(Layout::H36m17.index_of(12), Some(7));
        assert_eq!(Layout::Joints22.index_of(0), None);
        assert_eq!(serde_json::to_string(&Layout::H36m17).unwrap(), "\"h36m-17\"");
        assert_eq!(serde_json::from_str::<Layout>("\"cmu-38\"").unwrap(), Layout::Cmu38);
        assert_eq!((Layout::from_width(75), Layout::from_width(114)), (Some(Layout::Cmu25), Some(Layout::Cmu38)));
    }
}
