//! The world-frame protocol (`posecast eval --frame world`): the standard S5 windows with the
//! recordings' real root motion kept ([`crate::data::root_motion`]), MPJPE in world
//! coordinates (mm) over the joints of the model's layout: all 32 for a 22-joint model, the 17
//! of H36M-17 for an H36M-17 model (the mocap's own joints, as a perfect pose estimator would
//! give them).
//!
//! Each window's 10 observed frames are sent as a world-frame request (`"coordinates":
//! {"frame": "world"}`, 32-joint or H36M-17 layout) through the same code as `POST /predict`,
//! so the score is the served pipeline's: canonicalisation (for H36M-17 the least-squares fit
//! over pelvis, hips and spine), retargeting, the model, the root forecast. Beside
//! it, on the same windows: the model's canonical forecast placed with the true future root (a
//! check: it equals the standard table, since only the body is then forecast), zero-velocity
//! (the last observed world pose held), constant velocity of every joint (each joint continues
//! its last 40 ms step), and the root's own error: the root forecast, and the root held. Given
//! a learned root forecast ([`crate::pose::learned_root`]), the served pipeline is scored with
//! it and with constant velocity, both.

use std::path::Path;

use serde::Serialize;

use super::{eval_frames, EvalError};
use crate::backend::Backend;
use crate::data::h36m::TEST_SUBJECT;
use crate::data::protocol::{test_set, Protocol, TestSet};
use crate::data::root_motion::{load_world_sequence, WorldSequence};
use crate::forecast::{self, Coordinates, ForecastRequest, Frame, Layout};
use crate::pose::learned_root::LearnedRoot;
use crate::pose::root::RootForecast;
use crate::pose::{norm, sub, Point};

/// The rows of the world-frame table, in order; the learned rows only with a learned root
/// forecast.
pub const METHODS: [&str; 8] = [
    "posecast (model + learned root forecast)",
    "posecast (model + constant-velocity root)",
    "posecast, future root known (check)",
    "zero-velocity (last world pose held)",
    "constant velocity of every joint",
    "root alone: learned root forecast",
    "root alone: constant-velocity root forecast",
    "root alone: root held",
];
const LEARNED_ROWS: [usize; 2] = [0, 5];

#[derive(Debug, Serialize)]
pub struct WorldReport {
    pub horizons_ms: Vec<u32>,
    pub methods: Vec<String>,
    /// Per action: per method, MPJPE (mm) at each horizon (root rows: the root joint's error).
    pub actions: serde_json::Map<String, serde_json::Value>,
    /// Mean over the actions: per method, per horizon.
    pub average: Vec<Vec<f64>>,
    pub windows: usize,
    pub skipped: Vec<String>,
    /// The layout whose joints the errors average over (`h36m-32`, `h36m-17`).
    pub scored: Layout,
}

fn mpjpe(a: &[Point], b: &[Point]) -> f64 {
    a.iter().zip(b).map(|(p, q)| norm(sub(*p, *q))).sum::<f64>() / a.len() as f64
}

/// Score a model on the standard S5 windows in world coordinates.
pub fn evaluate_world(model: &dyn Backend, data: &Path, actions: &[&str], root: Option<&LearnedRoot>) -> Result<WorldReport, EvalError> {
    let c = model.config();
    let n_in = c.input_n;
    let frames = eval_frames(c.output_n, c.frame_ms());
    let root = root.filter(|r| r.fits_model(c));
    // The joints sent, forecast and scored: the model's full layout, as 32-joint indices.
    let Some(layout) = Layout::by_name(c.skeleton.full_layout).filter(|_| c.skeleton.is_h36m()) else {
        return Err(EvalError::Skeleton(format!("model `{}`: the world-frame protocol scores Human3.6M models", c.name)));
    };
    let joints = layout.joints();
    let pick = |f: Vec<Point>| -> Vec<Point> { joints.iter().map(|&j| f[j]).collect() };
    let rows: Vec<usize> = (0..METHODS.len()).filter(|i| root.is_some() || !LEARNED_ROWS.contains(i)).collect();
    let mut report = WorldReport {
        horizons_ms: frames.iter().map(|f| f.0).collect(),
        methods: rows.iter().map(|&i| METHODS[i].to_string()).collect(),
        actions: serde_json::Map::new(),
        average: vec![vec![0.0; frames.len()]; rows.len()],
        windows: 0,
        skipped: Vec::new(),
        scored: layout,
    };
    for &action in actions {
        let ds = match test_set(data, action, Protocol::Standard, n_in, c.seq_len())? {
            TestSet::Skipped(why) => {
                tracing::warn!("skipping {action}: {why}");
                report.skipped.push(action.to_string());
                continue;
            }
            TestSet::Ready(ds) => ds,
        };
        let mut world: Vec<WorldSequence> = Vec::new();
        for sub in [1u8, 2] {
            match load_world_sequence(data, TEST_SUBJECT, action, sub)? {
                Some(w) => world.push(w),
                None => return Err(EvalError::Nothing(format!("S{TEST_SUBJECT}/{action}_{sub} vanished"))),
            }
        }
        let obs = |&(s, start): &(usize, usize), k: usize| pick(world[s].world_frame(start + k));
        let to_json = |f: &[Point]| f.iter().flat_map(|p| p.map(Some)).collect::<Vec<_>>();
        let world_req = || ForecastRequest {
            sequences: Some(ds.windows.iter().map(|w| (0..n_in).map(|k| to_json(&obs(w, k))).collect()).collect()),
            coordinates: Some(Coordinates { frame: Frame::World, ..Default::default() }),
            ..Default::default()
        };
        let root_req = ForecastRequest {
            sequences: Some(
                ds.windows
                    .iter()
                    .map(|&(s, start)| {
                        (0..n_in)
                            .map(|k| {
                                let f = world[s].sequence.frame(start + k);
                                joints.iter().flat_map(|&j| f[3 * j..3 * j + 3].iter().map(|v| Some(*v as f64))).collect()
                            })
                            .collect()
                    })
                    .collect(),
            ),
            ..Default::default()
        };
        let bad = |e: forecast::RequestError| EvalError::Nothing(format!("{action}: {e}"));
        let world_out = |root: &RootForecast| -> Result<_, EvalError> {
            let out = forecast::forecast(model, &forecast::prepare_with(world_req(), c, usize::MAX, root).map_err(bad)?)?;
            match (out.sequences, out.roots) {
                (Some(seqs), Some(roots)) => Ok((seqs, roots)),
                _ => Err(EvalError::Nothing(format!("{action}: the world-frame forecast has no sequences or roots"))),
            }
        };
        let (constant_seqs, constant_roots) = world_out(&RootForecast::ConstantVelocity)?;
        let learned = root.map(|r| world_out(&RootForecast::Learned(r.clone()))).transpose()?;
        let root_out = forecast::forecast(model, &forecast::prepare(root_req, c, usize::MAX).map_err(bad)?)?;
        let Some(canon_seqs) = root_out.sequences else {
            return Err(EvalError::Nothing(format!("{action}: the forecast has no sequences")));
        };
        let points = |f: &[f32]| -> Vec<Point> { f.chunks(3).map(|q| [q[0] as f64, q[1] as f64, q[2] as f64]).collect() };
        let mut sums = vec![vec![0.0; frames.len()]; METHODS.len()];
        let root_at = |roots: &Vec<Vec<[f32; 3]>>, wi: usize, fut: usize| {
            let r = roots[wi][fut];
            [r[0] as f64, r[1] as f64, r[2] as f64]
        };
        for (wi, w) in ds.windows.iter().enumerate() {
            let (s, start) = *w;
            let last = obs(w, n_in - 1);
            let prev = obs(w, n_in - 2);
            for (h, &(_, fut)) in frames.iter().enumerate() {
                let truth_index = start + n_in + fut;
                let truth = pick(world[s].world_frame(truth_index));
                let ours = points(&constant_seqs[wi][fut]);
                let placed: Vec<Point> =
                    points(&canon_seqs[wi][fut]).iter().map(|p| world[s].placements[truth_index].to_world(*p)).collect();
                let steps = (fut + 1) as f64;
                let velocity: Vec<Point> = last.iter().zip(&prev).map(|(l, p)| [0, 1, 2].map(|a| l[a] + (l[a] - p[a]) * steps)).collect();
                let t = world[s].placements[truth_index].translation;
                let root_true = [t.x, t.y, t.z];
                if let Some((seqs, roots)) = &learned {
                    sums[0][h] += mpjpe(&points(&seqs[wi][fut]), &truth);
                    sums[5][h] += norm(sub(root_at(roots, wi, fut), root_true));
                }
                sums[1][h] += mpjpe(&ours, &truth);
                sums[2][h] += mpjpe(&placed, &truth);
                sums[3][h] += mpjpe(&last, &truth);
                sums[4][h] += mpjpe(&velocity, &truth);
                sums[6][h] += norm(sub(root_at(&constant_roots, wi, fut), root_true));
                sums[7][h] += norm(sub(last[0], root_true));
                debug_assert_eq!(truth.len(), joints.len());
            }
        }
        let n = ds.windows.len() as f64;
        report.windows += ds.windows.len();
        let mean: Vec<Vec<f64>> = rows.iter().map(|&i| sums[i].iter().map(|v| v / n).collect()).collect();
        report.actions.insert(action.to_string(), serde_json::json!(mean));
    }
    let n = report.actions.len();
    if n == 0 {
        return Err(EvalError::Nothing("no action has both S5 recordings".into()));
    }
    for v in report.actions.values() {
        let rows: Vec<Vec<f64>> = serde_json::from_value(v.clone()).unwrap_or_default();
        for (avg, row) in report.average.iter_mut().zip(rows) {
            for (a, x) in avg.iter_mut().zip(row) {
                *a += x / n as f64;
            }
        }
    }
    Ok(report)
}

impl WorldReport {
    /// The average table (methods by horizon), plain text or Markdown.
    pub fn table(&self, markdown: bool) -> String {
        let mut header = vec![format!("world frame, mean of {} actions ({} windows)", self.actions.len(), self.windows)];
        header.extend(self.horizons_ms.iter().map(u32::to_string));
        let rows: Vec<Vec<String>> = self
            .methods
            .iter()
            .zip(&self.average)
            .map(|(m, v)| std::iter::once(m.clone()).chain(v.iter().map(|x| super::compare::mm_cell(Some(*x)))).collect())
            .collect();
        let mut s = super::compare::render_table(&header, &rows, 1, markdown);
        if !self.skipped.is_empty() {
            super::compare::note_under_table(&mut s, markdown, &format!("Skipped (incomplete data): {}.", self.skipped.join(", ")));
        }
        if self.scored != Layout::Joints32 {
            let note = format!("MPJPE over the {} joints of {}.", self.scored.joints().len(), self.scored.name());
            super::compare::note_under_table(&mut s, markdown, &note);
        }
        s
    }
}
