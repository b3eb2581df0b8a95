//! Forward kinematics of the reference implementation: exponential maps to joint positions.
//!
//! Rotations use Rodrigues' formula with the reference's `theta + 1e-7` guard. In joint order,
//! a joint whose parent index is above 0 composes `R_i = R_i R_parent` and
//! `pos_i = offset_i R_parent + pos_parent` (row vectors); the root and its children keep
//! their offset and their own rotation. That equals full kinematics when the root's rotation
//! and translation are zero, which the data pipeline guarantees.

use super::skeleton::{expmap_column, EXPMAP_VALUES, JOINTS, OFFSET_MM, PARENT};

type Mat3 = [[f64; 3]; 3];

/// Rotation matrix of one exponential map, as the reference `expmap2rotmat_torch` computes it.
pub fn expmap_to_rotation(r: [f64; 3]) -> Mat3 {
    let theta = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let k = [r[0] / (theta + 1e-7), r[1] / (theta + 1e-7), r[2] / (theta + 1e-7)];
    let skew = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    let skew2 = mat_mul(&skew, &skew);
    let (s, c) = (theta.sin(), 1.0 - theta.cos());
    let mut out = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let identity = if i == j { 1.0 } else { 0.0 };
            out[i][j] = identity + s * skew[i][j] + c * skew2[i][j];
        }
    }
    out
}

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = (0..3).map(|m| a[i][m] * b[m][j]).sum();
        }
    }
    out
}

/// Joint positions (32 x xyz, mm, joint-major) of one 99-value frame. The caller zeroes the
/// global translation and rotation first (see [`super::h36m`]).
pub fn forward_kinematics(frame: &[f64; EXPMAP_VALUES]) -> [f64; JOINTS * 3] {
    let mut rot = [[[0.0; 3]; 3]; JOINTS];
    let mut pos = [[0.0; 3]; JOINTS];
    for j in 0..JOINTS {
        let c = expmap_column(j);
        rot[j] = expmap_to_rotation([frame[c], frame[c + 1], frame[c + 2]]);
        pos[j] = OFFSET_MM[j];
    }
    for j in 1..JOINTS {
        let parent = PARENT[j];
        if parent > 0 {
            let p = parent as usize;
            let parent_rot = rot[p];
            rot[j] = mat_mul(&rot[j], &parent_rot);
            let (off, parent_pos) = (OFFSET_MM[j], pos[p]);
            for (axis, out) in pos[j].iter_mut().enumerate() {
                *out = (0..3).map(|m| off[m] * parent_rot[m][axis]).sum::<f64>() + parent_pos[axis];
            }
        }
    }
    let mut out = [0.0; JOINTS * 3];
    for (j, p) in pos.iter().enumerate() {
        out[3 * j..3 * j + 3].copy_from_slice(p);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_rotation_is_identity() {
        let r = expmap_to_rotation([0.0, 0.0, 0.0]);
        assert_eq!(r, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    }

    #[test]
    fn rotation_is_orthonormal_and_turns_by_theta() {
        let r = expmap_to_rotation([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        // Rodrigues about z by +90 degrees maps x to y in column-vector form.
        assert!((r[1][0] - 1.0).abs() < 1e-6 && (r[0][1] + 1.0).abs() < 1e-6);
        let rt = mat_mul(&r, &[[r[0][0], r[1][0], r[2][0]], [r[0][1], r[1][1], r[2][1]], [r[0][2], r[1][2], r[2][2]]]);
        for (i, row) in rt.iter().enumerate() {
            for (j, value) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((value - want).abs() < 1e-6, "R R^T [{i}][{j}] = {value}");
            }
        }
    }

    #[test]
    fn rest_pose_stacks_offsets_along_the_chain() {
        let frame = [0.0; EXPMAP_VALUES];
        let xyz = forward_kinematics(&frame);
        // Joint 3 (right knee chain) = offsets of 2 and 3 below joint 1 (parent 1 keeps offset).
        let want_y = OFFSET_MM[2][1] + OFFSET_MM[3][1];
        assert!((xyz[3 * 3 + 1] - want_y).abs() < 1e-9);
        assert!((xyz[3 * 3] - OFFSET_MM[1][0]).abs() < 1e-9);
    }
}
