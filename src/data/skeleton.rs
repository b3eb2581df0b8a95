//! The Human3.6M skeleton of the reference forward kinematics: 32 joints, their parents, bone
//! offsets (mm) and the data columns that hold each joint's exponential map. These are data
//! constants of the dataset (the same numbers as `testvectors/skeleton.json`); the
//! kinematics that uses them is in [`super::fk`].

/// Number of joints in the Human3.6M skeleton.
pub const JOINTS: usize = 32;

/// Values per line of a Human3.6M exponential-map file (root position + 32 rotations).
pub const EXPMAP_VALUES: usize = 99;

/// `PARENT[i]` is joint i's parent, -1 for the root.
pub const PARENT: [i32; JOINTS] = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 12, 16, 17, 18, 19, 20, 19, 22, 12, 24, 25, 26, 27, 28, 27, 30];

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

/// The 22 joints whose coordinates the model predicts, in order.
pub const PREDICTED_JOINTS: [usize; 22] = {
    let mut out = [0usize; 22];
    let mut n = 0;
    let mut j = 0;
    while j < JOINTS {
        let mut ignored = false;
        let mut i = 0;
        while i < IGNORED_JOINTS.len() {
            if IGNORED_JOINTS[i] == j {
                ignored = true;
            }
            i += 1;
        }
        if !ignored {
            out[n] = j;
            n += 1;
        }
        j += 1;
    }
    out
};

/// Coordinates per full pose (32 joints x xyz) and per model pose (22 joints x xyz).
pub const FULL_DIM: usize = JOINTS * 3;
pub const MODEL_DIM: usize = PREDICTED_JOINTS.len() * 3;
