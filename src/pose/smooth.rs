//! Smoothing of jittery observed frames over time, before they are resampled to the model's
//! clock: a request's `smoothing_ms` (or the server's `--smoothing-ms`).
//!
//! Pose estimators give every frame on its own, so their joints and bone lengths jitter by
//! centimetres from frame to frame. The model reads velocities from its input, and the root
//! forecast extrapolates the last frames' motion, so both amplify that noise.
//!
//! Policy: each joint coordinate at each observed time is replaced by a **local linear fit**
//! over the caller's frames around it, weighted by a Gaussian of the time difference with
//! standard deviation `sigma_ms` (frames more than [`CUTOFF_SIGMAS`] sigma away are left out).
//! A local linear fit, rather than a weighted mean, keeps a steady motion where it is at the
//! window's edges: at the last observed frame, where the forecast starts, a mean would lag
//! behind a moving joint by about sigma times its speed, while the fit is exact for any motion
//! linear in time. It works on the caller's own timestamps, so any frame rate and irregular
//! frames are handled alike; frames sent beyond the 360 ms the model reads give the fit more
//! context at the window's start.

use super::Point;

/// Frames further than this many standard deviations away get no weight.
pub const CUTOFF_SIGMAS: f64 = 3.0;

/// The longest smoothing a request may ask for, ms: wider would average over whole motions.
pub const MAX_SIGMA_MS: f64 = 500.0;

/// Whether `sigma_ms` is a smoothing a request or the server may ask for: 0 (none) to
/// [`MAX_SIGMA_MS`].
pub fn is_valid_sigma(sigma_ms: f64) -> bool {
    (0.0..=MAX_SIGMA_MS).contains(&sigma_ms)
}

/// How far (ms) the fit at a frame reaches to either side: frames further away get no weight.
pub fn reach_ms(sigma_ms: f64) -> f64 {
    CUTOFF_SIGMAS * sigma_ms
}

/// Every frame (joints, in any units) replaced by the Gaussian-weighted local linear fit over
/// time at its own time (see the module docs). `times` are the frames' timestamps (ms,
/// increasing); `sigma_ms` > 0.
pub fn local_linear(frames: &[Vec<Point>], times: &[f64], sigma_ms: f64) -> Vec<Vec<Point>> {
    (0..frames.len()).map(|i| fit_at(frames, times, sigma_ms, i)).collect()
}

/// `frames` with only the frames `at` lists replaced by their fits, as [`local_linear`] has
/// them: a request smooths only the frames its resampling reads
/// ([`super::resample::frames_read`]), so its cost is a few fits, however many frames it
/// sends within the fit's reach.
pub fn local_linear_at(frames: &[Vec<Point>], times: &[f64], sigma_ms: f64, at: &[usize]) -> Vec<Vec<Point>> {
    let mut out = frames.to_vec();
    for &i in at {
        out[i] = fit_at(frames, times, sigma_ms, i);
    }
    out
}

/// The fit at frame `i`'s time over the frames within [`CUTOFF_SIGMAS`] sigma of it.
fn fit_at(frames: &[Vec<Point>], times: &[f64], sigma_ms: f64, i: usize) -> Vec<Point> {
    let (t0, reach) = (times[i], reach_ms(sigma_ms));
    let near = times.partition_point(|&t| t < t0 - reach)..times.partition_point(|&t| t <= t0 + reach);
    // The design's moments: S0 = sum w, S1 = sum w d, S2 = sum w d^2.
    let kernel: Vec<(usize, f64, f64)> = near
        .map(|j| {
            let d = times[j] - t0;
            (j, (-0.5 * (d / sigma_ms).powi(2)).exp(), d)
        })
        .collect();
    let (s0, s1, s2) = kernel.iter().fold((0.0, 0.0, 0.0), |(a, b, c), &(_, w, d)| (a + w, b + w * d, c + w * d * d));
    let det = s0 * s2 - s1 * s1;
    // One frame in reach: the fit is that frame.
    if det <= 1e-9 * s0 * s2.max(1.0) {
        return frames[i].clone();
    }
    // The fit's value at d = 0 is the sum over frames of c_j y_j, c_j = w (S2 - S1 d) / det.
    let coefficients: Vec<(usize, f64)> = kernel.iter().map(|&(j, w, d)| (j, w * (s2 - s1 * d) / det)).collect();
    (0..frames[i].len())
        .map(|joint| {
            let mut p = [0.0; 3];
            for &(j, c) in &coefficients {
                for (a, v) in p.iter_mut().zip(frames[j][joint]) {
                    *a += c * v;
                }
            }
            p
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(times: &[f64], f: impl Fn(f64) -> Point) -> Vec<Vec<Point>> {
        times.iter().map(|&t| vec![f(t), [1.0, 2.0, 3.0]]).collect()
    }

    /// A joint moving at constant velocity, at irregular times, comes back where it was, at
    /// the edges too: what a weighted mean would not do (it lags at the last frame).
    #[test]
    fn a_linear_motion_is_kept_exactly_even_at_the_edges() {
        let times = [0.0, 31.0, 70.0, 99.0, 133.0, 170.0, 200.0];
        let frames = track(&times, |t| [2.0 * t, -0.5 * t + 7.0, 100.0]);
        let out = local_linear(&frames, &times, 40.0);
        for (o, f) in out.iter().zip(&frames) {
            for (p, q) in o.iter().zip(f) {
                for a in 0..3 {
                    assert!((p[a] - q[a]).abs() < 1e-9, "{o:?} against {f:?}");
                }
            }
        }
    }

    /// Alternating jitter of 10 mm around a still joint (the worst case: the highest
    /// frequency 30 fps carries) is all but gone inside the window, and damped at the last
    /// frame, where a one-sided fit has less to average: more so with a wider kernel.
    #[test]
    fn jitter_is_damped_and_more_so_by_a_wider_kernel() {
        let times: Vec<f64> = (0..30).map(|i| i as f64 * 1000.0 / 30.0).collect();
        let frames: Vec<Vec<Point>> = (0..30).map(|i| vec![[if i % 2 == 0 { 10.0 } else { -10.0 }, 0.0, 0.0]]).collect();
        let left = |sigma: f64, frame: usize| local_linear(&frames, &times, sigma)[frame][0][0].abs();
        assert!(left(40.0, 15) < 0.1, "{} mm left inside the window", left(40.0, 15));
        let (narrow, wide) = (left(40.0, 29), left(80.0, 29));
        assert!(narrow < 7.0 && wide < 4.0 && wide < narrow, "last frame: {narrow} mm (sigma 40 ms), {wide} mm (80 ms)");
    }

    /// With frames further apart than the kernel reaches, each frame is its own fit.
    #[test]
    fn frames_beyond_the_kernel_are_left_as_they_are() {
        let times = [0.0, 100.0, 200.0];
        let frames = track(&times, |t| [t * t, 0.0, 0.0]);
        assert_eq!(local_linear(&frames, &times, 10.0), frames);
    }

    /// Only the frames asked for change, each to what the fit of every frame gives it.
    #[test]
    fn fitting_some_frames_gives_them_what_fitting_all_does() {
        let times: Vec<f64> = (0..12).map(|i| i as f64 * 33.0 + (i % 3) as f64).collect();
        let frames = track(&times, |t| [t.sin() * 50.0, (t / 40.0).cos() * 30.0, t * t / 1e3]);
        let all = local_linear(&frames, &times, 45.0);
        let some = local_linear_at(&frames, &times, 45.0, &[3, 11]);
        for i in 0..12 {
            assert_eq!(some[i], if i == 3 || i == 11 { all[i].clone() } else { frames[i].clone() }, "frame {i}");
        }
        assert_ne!(all[3], frames[3]);
    }
}
