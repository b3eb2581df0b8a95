//! The skeletons of the reference forward kinematics: Human3.6M (32 joints, the constants
//! below) and CMU-Mocap ([`CMU`], 38 joints), their parents, bone offsets (mm) and the data
//! columns that hold each joint's exponential map, and which joints the model predicts. These are data
//! constants of the dataset (the same numbers as `testvectors/skeleton.json`); the
//! kinematics that uses them is in [`super::fk`].
//!
//! A [`Skeleton`] is also what a model is a model of: [`H36M`] (22 predicted joints, 66 graph
//! nodes), [`CMU`] (25, 75) and [`H36M17`], the 17 joints of 3D pose estimators (VideoPose3D,
//! MotionBERT, MHFormer): the same 32-joint recordings and forward kinematics as [`H36M`], but
//! the model predicts only the 14 of those 17 that move once the root's motion is removed
//! (all but the pelvis 0 and the hips 1 and 6), 42 graph nodes. What the other fields mean
//! for it:
//! - `model_layout` and `full_layout` are both `h36m-17`: the 14 predicted joints are no frame
//!   anyone sends, and a 17-joint model cannot give back 32 joints (it never learnt the toes,
//!   hand ends or spine base), so the 17-joint frame is the one layout it takes and answers in;
//!   its 3 fixed joints are placed where the reference skeleton has them in the root frame
//!   ([`Skeleton::rest_position`]).
//! - `duplicates` is empty: the duplicated joints of the 32-joint skeleton are not among the 17.
//! - `scored` (the joints the test protocol averages over) is the 17, where the other two
//!   skeletons score all their joints; `posecast eval --layout h36m-17` scores a 22-joint model
//!   on the same 17 for comparison.

/// Number of joints in the Human3.6M skeleton.
pub const JOINTS: usize = 32;

/// Values per line of a Human3.6M exponential-map file (root position + 32 rotations).
pub const EXPMAP_VALUES: usize = 99;

/// `PARENT[i]` is joint i's parent, -1 for the root.
pub const PARENT: [i32; JOINTS] =
    [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 12, 16, 17, 18, 19, 20, 19, 22, 12, 24, 25, 26, 27, 28, 27, 30];

/// Bone offset of each joint from its parent, millimetres (row vectors).
pub const OFFSET_MM: [[f64; 3]; JOINTS] = [
    [0.0, 0.0, 0.0],
    [-132.948591, 0.0, 0.0],
    [0.0, -442.894612, 0.0],
    [0.0, -454.206447, 0.0],
    [0.0, 0.0, 162.767078],
    [0.0, 0.0, 74.999437],
    [132.948826, 0.0, 0.0],
    [0.0, -442.894413, 0.0],
    [0.0, -454.20659, 0.0],
    [0.0, 0.0, 162.767426],
    [0.0, 0.0, 74.999948],
    [0.0, 0.1, 0.0],
    [0.0, 233.383263, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 121.134938, 0.0],
    [0.0, 115.002227, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 151.034226, 0.0],
    [0.0, 278.882773, 0.0],
    [0.0, 251.733451, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 99.999627],
    [0.0, 100.000188, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 257.077681, 0.0],
    [0.0, 151.031437, 0.0],
    [0.0, 278.892924, 0.0],
    [0.0, 251.72868, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 99.999888],
    [0.0, 137.499922, 0.0],
    [0.0, 0.0, 0.0],
];

/// First data column of joint i's exponential map: columns `3 + 3i .. 6 + 3i`.
pub const fn expmap_column(joint: usize) -> usize {
    3 + 3 * joint
}

/// Joints left out of the model's 66 coordinates: 0, 1, 6, 11 are fixed once global
/// rotation and translation are removed; the others duplicate a predicted joint.
pub const IGNORED_JOINTS: [usize; 10] = [0, 1, 6, 11, 16, 20, 23, 24, 28, 31];

/// Joints that duplicate another one: `DUPLICATE_JOINTS[i]` takes the position of
/// `DUPLICATED_FROM[i]` (the reference evaluation's `joint_to_ignore` / `joint_equal`).
pub const DUPLICATE_JOINTS: [usize; 6] = [16, 20, 23, 24, 28, 31];
pub const DUPLICATED_FROM: [usize; 6] = [13, 19, 22, 13, 27, 30];

/// Joints that do not move once global motion is removed.
pub const FIXED_JOINTS: [usize; 4] = [0, 1, 6, 11];

/// The joints of a `joints`-joint skeleton that are not in `ignored`, in order: the joints
/// whose coordinates the model predicts. `N` must be their count (checked when the constant
/// is evaluated, at compile time).
const fn predicted_joints<const N: usize>(joints: usize, ignored: &[usize]) -> [usize; N] {
    let mut out = [0usize; N];
    let mut n = 0;
    let mut j = 0;
    while j < joints {
        let mut is_ignored = false;
        let mut i = 0;
        while i < ignored.len() {
            if ignored[i] == j {
                is_ignored = true;
            }
            i += 1;
        }
        if !is_ignored {
            assert!(n < N, "more predicted joints than the table holds");
            out[n] = j;
            n += 1;
        }
        j += 1;
    }
    assert!(n == N, "fewer predicted joints than the table holds");
    out
}

/// `joints` without those in `ignored`, in order; `N` must be their count (checked at compile
/// time, as in [`predicted_joints`]).
const fn without<const N: usize>(joints: &[usize], ignored: &[usize]) -> [usize; N] {
    let mut out = [0usize; N];
    let mut n = 0;
    let mut k = 0;
    while k < joints.len() {
        let mut is_ignored = false;
        let mut i = 0;
        while i < ignored.len() {
            if ignored[i] == joints[k] {
                is_ignored = true;
            }
            i += 1;
        }
        if !is_ignored {
            assert!(n < N, "more joints than the table holds");
            out[n] = joints[k];
            n += 1;
        }
        k += 1;
    }
    assert!(n == N, "fewer joints than the table holds");
    out
}

/// `0, 1, ..., N - 1`: every joint of an `N`-joint skeleton.
pub(crate) const fn all_joints<const N: usize>() -> [usize; N] {
    let mut out = [0usize; N];
    let mut j = 0;
    while j < N {
        out[j] = j;
        j += 1;
    }
    out
}

/// The 22 joints whose coordinates the model predicts, in order.
pub const PREDICTED_JOINTS: [usize; 22] = predicted_joints(JOINTS, &IGNORED_JOINTS);

/// The skeleton joint of each H36M-17 joint, in the frame order of VideoPose3D and MotionBERT
/// (`../shared/fixtures/pose-estimators/README.md`): pelvis, right hip, knee, ankle, left hip,
/// knee, ankle, spine, thorax, neck/nose, head, left shoulder, elbow, wrist, right shoulder,
/// elbow, wrist.
pub const H36M17_JOINTS: [usize; 17] = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27];

/// The H36M-17 joints that stay put once the root's motion is removed: the pelvis and hips.
pub const H36M17_FIXED_JOINTS: [usize; 3] = [0, 1, 6];

/// The 14 H36M-17 joints an H36M-17 model predicts, in order.
pub const H36M17_PREDICTED_JOINTS: [usize; 14] = without(&H36M17_JOINTS, &H36M17_FIXED_JOINTS);

/// Every Human3.6M and every CMU-Mocap joint, in order (the scored joints of both).
const ALL_H36M_JOINTS: [usize; JOINTS] = all_joints();
const ALL_CMU_JOINTS: [usize; CMU_JOINTS] = all_joints();

/// Coordinates per full pose (32 joints x xyz) and per model pose (22 joints x xyz).
pub const FULL_DIM: usize = JOINTS * 3;
pub const MODEL_DIM: usize = PREDICTED_JOINTS.len() * 3;

/// A skeleton of the reference forward kinematics, with what the model and the evaluation do
/// with each joint: Human3.6M ([`H36M`], 32 joints, 22 predicted), its 17-joint subset
/// ([`H36M17`], 14 predicted; see the module docs) or CMU-Mocap ([`CMU`], 38 joints, 25
/// predicted). The data pipeline, the evaluation and the model's config name one; the
/// constants above are Human3.6M's, kept for the code that only ever sees that dataset.
#[derive(Debug, PartialEq)]
pub struct Skeleton {
    /// How weights' metadata and `/v1/models` name it: `h36m`, `h36m-17` or `cmu`.
    pub name: &'static str,
    /// Human-readable dataset name.
    pub dataset: &'static str,
    /// `parent[i]` is joint i's parent, -1 for the root.
    pub parent: &'static [i32],
    /// Bone offset of each joint from its parent (row vectors), in the dataset's units.
    pub offset: &'static [[f64; 3]],
    /// The joints whose coordinates the model predicts, in order.
    pub predicted: &'static [usize],
    /// `(joint, source)`: joints the evaluation and the full-pose output copy from another.
    pub duplicates: &'static [(usize, usize)],
    /// Layout names of a model frame and a full frame (`h36m-22`, `h36m-32`, ...).
    pub model_layout: &'static str,
    pub full_layout: &'static str,
    /// The joints the test protocol averages its error over.
    pub scored: &'static [usize],
}

impl Skeleton {
    pub fn joints(&self) -> usize {
        self.parent.len()
    }
    /// Values per line of an exponential-map file: root position, then one rotation a joint.
    pub fn expmap_values(&self) -> usize {
        3 + 3 * self.joints()
    }
    /// Coordinates of a full pose (every joint x xyz).
    pub fn full_dim(&self) -> usize {
        3 * self.joints()
    }
    /// Coordinates the model predicts: its graph's node count.
    pub fn model_dim(&self) -> usize {
        3 * self.predicted.len()
    }
    /// The skeleton a name from metadata or the command line denotes.
    pub fn by_name(name: &str) -> Option<&'static Skeleton> {
        SKELETONS.into_iter().find(|s| s.name == name)
    }
    /// The skeleton whose model has this many graph nodes (for weight files without metadata).
    pub fn by_model_dim(nodes: usize) -> Option<&'static Skeleton> {
        SKELETONS.into_iter().find(|s| s.model_dim() == nodes)
    }
    /// Whether this is a Human3.6M skeleton (the 22- or the 17-joint model's): the data, the
    /// S5 protocol and the kinematics are Human3.6M's.
    pub fn is_h36m(&self) -> bool {
        self.dataset == H36M.dataset
    }
    /// How model names spell the skeleton: its name without hyphens (`tim-h36m17-10-25`).
    pub fn model_tag(&self) -> String {
        self.name.replace('-', "")
    }
    /// Joint `joint`'s place in the rest pose, root at the origin (the sum of the bone offsets
    /// from the root down to it): where a joint that does not move in the root frame (the root
    /// and its children) always is.
    pub fn rest_position(&self, joint: usize) -> [f64; 3] {
        let mut p = [0.0; 3];
        let mut j = joint as i32;
        while j >= 0 {
            let o = self.offset[j as usize];
            p = [p[0] + o[0], p[1] + o[1], p[2] + o[2]];
            j = self.parent[j as usize];
        }
        p
    }
}

/// Every skeleton a model may have.
pub static SKELETONS: [&Skeleton; 3] = [&H36M, &H36M17, &CMU];

const H36M_DUPLICATES: [(usize, usize); 6] = {
    let mut out = [(0, 0); 6];
    let mut i = 0;
    while i < 6 {
        out[i] = (DUPLICATE_JOINTS[i], DUPLICATED_FROM[i]);
        i += 1;
    }
    out
};

/// Human3.6M: the constants above.
pub static H36M: Skeleton = Skeleton {
    name: "h36m",
    dataset: "Human3.6M",
    parent: &PARENT,
    offset: &OFFSET_MM,
    predicted: &PREDICTED_JOINTS,
    duplicates: &H36M_DUPLICATES,
    model_layout: "h36m-22",
    full_layout: "h36m-32",
    scored: &ALL_H36M_JOINTS,
};

/// Human3.6M's 17 pose-estimator joints: the same recordings and kinematics as [`H36M`], 14
/// predicted joints (42 graph nodes); see the module docs for what its fields mean.
pub static H36M17: Skeleton = Skeleton {
    name: "h36m-17",
    dataset: "Human3.6M",
    parent: &PARENT,
    offset: &OFFSET_MM,
    predicted: &H36M17_PREDICTED_JOINTS,
    duplicates: &[],
    model_layout: "h36m-17",
    full_layout: "h36m-17",
    scored: &H36M17_JOINTS,
};

/// Joints in the CMU-Mocap skeleton of the reference (`_some_variables_cmu`).
pub const CMU_JOINTS: usize = 38;

/// CMU-Mocap parents (the reference's 1-based list minus one).
pub const CMU_PARENT: [i32; CMU_JOINTS] = [
    -1, 0, 1, 2, 3, 4, 5, 0, 7, 8, 9, 10, 11, 0, 13, 14, 15, 16, 17, 18, 15, 20, 21, 22, 23, 24, 25, 23, 27, 15, 29, 30, 31, 32, 33, 34,
    32, 36,
];

/// CMU-Mocap bone offsets: the reference's table times 70, as its forward kinematics scales it.
pub const CMU_OFFSET: [[f64; 3]; CMU_JOINTS] = [
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [115.9718, -126.1974, 43.733900000000006],
    [181.804, -499.50320000000005, 0.0],
    [174.4652, -479.339, 0.0],
    [13.7928, -37.895199999999996, 150.2067],
    [0.0, 0.0, 77.8743],
    [0.0, 0.0, 0.0],
    [-112.749, -126.1974, 43.7332],
    [-181.6514, -499.08389999999997, 0.0],
    [-172.746, -474.6168, 0.0],
    [-16.1168, -44.2806, 149.3576],
    [0.0, 0.0, 78.09830000000001],
    [0.0, 0.0, 0.0],
    [1.3727, 143.815, -9.8784],
    [0.7147, 144.5052, -4.1447],
    [0.0, 0.0, 0.0],
    [0.4991, 109.6977, 10.4776],
    [2.4003, 109.2287, -7.0042],
    [0.9135000000000001, 113.792, -3.6855],
    [0.0, 0.0, 0.0],
    [247.9435, 63.305200000000006, -12.1548],
    [340.5591, 0.0, 0.0],
    [234.8878, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [46.2819, 0.0, 0.0],
    [37.3142, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [37.884, 0.0, 37.884],
    [0.0, 0.0, 0.0],
    [-244.8614, 53.1958, -22.8312],
    [-351.85429999999997, 0.0, 0.0],
    [-235.5017, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [-51.1287, 0.0, 0.0],
    [-41.2209, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [-41.850199999999994, 0.0, 41.850199999999994],
];

/// CMU joints left out of the model's 75 coordinates (the reference `load_data_cmu_3d`'s
/// `joint_to_ignore`): 0, 1, 2, 7, 8, 13 stay put once global motion is removed (the
/// evaluation keeps them from the ground truth), the other 7 duplicate a predicted joint.
pub const CMU_IGNORED_JOINTS: [usize; 13] = [0, 1, 2, 7, 8, 13, 16, 20, 24, 27, 29, 33, 36];

/// `(joint, source)` of the CMU joints that repeat another (the reference test's
/// `joint_to_ignore` / `joint_equal`).
pub const CMU_DUPLICATES: [(usize, usize); 7] = [(16, 15), (20, 15), (29, 15), (24, 23), (27, 23), (33, 32), (36, 32)];

/// The 25 CMU joints the model predicts, in order.
pub const CMU_PREDICTED_JOINTS: [usize; 25] = predicted_joints(CMU_JOINTS, &CMU_IGNORED_JOINTS);

/// CMU-Mocap: 38 joints, 117 values a line, 25 predicted joints (75 graph nodes).
pub static CMU: Skeleton = Skeleton {
    name: "cmu",
    dataset: "CMU-Mocap",
    parent: &CMU_PARENT,
    offset: &CMU_OFFSET,
    predicted: &CMU_PREDICTED_JOINTS,
    duplicates: &CMU_DUPLICATES,
    model_layout: "cmu-25",
    full_layout: "cmu-38",
    scored: &ALL_CMU_JOINTS,
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn skeletons_have_the_reference_sizes() {
        assert_eq!((H36M.joints(), H36M.expmap_values(), H36M.model_dim(), H36M.full_dim()), (32, 99, 66, 96));
        assert_eq!((CMU.joints(), CMU.expmap_values(), CMU.model_dim(), CMU.full_dim()), (38, 117, 75, 114));
        assert_eq!(CMU_PREDICTED_JOINTS[..4], [3, 4, 5, 6]);
        assert_eq!(PREDICTED_JOINTS[..6], [2, 3, 4, 5, 7, 8]);
        assert_eq!(predicted_joints::<3>(5, &[0, 3]), [1, 2, 4]);
        assert_eq!((H36M17.joints(), H36M17.model_dim(), H36M17.full_dim()), (32, 42, 96));
        assert_eq!(H36M17_PREDICTED_JOINTS, [2, 3, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]);
        assert_eq!((H36M.scored.len(), H36M17.scored, CMU.scored.len()), (32, &H36M17_JOINTS[..], 38));
        assert_eq!(H36M17.model_tag(), "h36m17");
        // The hips rest at their bone offsets; the spine joint 12 above the spine base 11.
        assert_eq!(H36M17.rest_position(6), OFFSET_MM[6]);
        assert!((H36M.rest_position(12)[1] - 233.483263).abs() < 1e-9);
        assert!(H36M.is_h36m() && H36M17.is_h36m() && !CMU.is_h36m());
        for s in SKELETONS {
            assert_eq!(s.offset.len(), s.joints());
            assert!(s.predicted.iter().all(|j| s.scored.contains(j)), "{}: every predicted joint is scored", s.name);
            assert!(s.parent.iter().enumerate().all(|(j, &p)| p < j as i32), "{}: parents come first", s.name);
            // A duplicated joint is never predicted; its source always is.
            for &(dst, src) in s.duplicates {
                assert!(!s.predicted.contains(&dst) && s.predicted.contains(&src), "{} {dst} {src}", s.name);
            }
            assert_eq!(Skeleton::by_name(s.name), Some(s));
            assert_eq!(Skeleton::by_model_dim(s.model_dim()), Some(s));
        }
        assert_eq!(Skeleton::by_name("smpl"), None);
    }
}
