//! Poses as robots and apps have them: the geometry between a caller's frames and the
//! model's canonical input, used by [`crate::forecast`] for the extended request.
//!
//! posecast's own axes are those of the reference skeleton ([`crate::data::skeleton`] and the
//! forward kinematics of [`crate::data::fk`]): millimetres, **y up, the person facing +z, the
//! person's left at +x** (right-handed). Checked against the skeleton's bone offsets: the right
//! hip (joint 1) sits at x = -132.9 mm and the left hip (joint 6) at +132.9 mm, the knees
//! (2, 7) hang below the hips along -y, the toes (4, 9) point along +z from the ankles, and the
//! spine (12, 13) rises along +y. A root-frame pose is one with the root (joint 0) at the origin
//! and the root's rotation removed, which is how the model was trained.
//!
//! - [`layout`]: the three frame layouts (H36M-17, the model's 22 joints, all 32) and how their
//!   joints map into the 32-joint skeleton.
//! - [`axes`]: a caller's units and up axis to posecast's and back.
//! - [`resample`]: timestamps (from `fps` or `timestamps_ms`), filling `null` joints over time,
//!   linear resampling to the model's 25 fps and of the forecast to the caller's clock.
//! - [`canonical`]: a world-frame pose's root translation and rotation, fitted to the reference
//!   skeleton's hips and spine (Kabsch), and the pose expressed in its root frame.
//! - [`retarget`]: bone lengths to the reference skeleton's and back, bone by bone.
//! - [`root`]: the forecast of the root's own motion (constant linear and angular velocity).
//! - [`smooth`]: jittery frames smoothed over time (a Gaussian-weighted local linear fit).
//!
//! Everything here is plain f64 arithmetic on `[f64; 3]` points; 3x3 algebra (the SVD of the
//! Kabsch fit, rotation logarithms) comes from `nalgebra`.

pub mod axes;
pub mod canonical;
pub mod layout;
pub mod learned_root;
pub mod resample;
pub mod retarget;
pub mod root;
pub mod smooth;

/// One joint's position, millimetres once converted.
pub type Point = [f64; 3];

pub(crate) fn sub(a: Point, b: Point) -> Point {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub(crate) fn add(a: Point, b: Point) -> Point {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub(crate) fn scale(a: Point, s: f64) -> Point {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub(crate) fn norm(a: Point) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}
