//! Reading a Human3.6M directory (`S{n}/{action}_{subaction}.txt[.gz]`, 99 comma-separated
//! values a line at 50 Hz) into joint-position sequences at 25 fps, and the windows cut from
//! them for training and evaluation.

use std::collections::BTreeSet;
use std::io::Read;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::fk::forward_kinematics;
use super::skeleton::{Skeleton, EXPMAP_VALUES, FULL_DIM, H36M};

/// The 15 actions in the reference order.
pub const ACTIONS: [&str; 15] = [
    "walking",
    "eating",
    "smoking",
    "discussion",
    "directions",
    "greeting",
    "phoning",
    "posing",
    "purchases",
    "sitting",
    "sittingdown",
    "takingphoto",
    "waiting",
    "walkingdog",
    "walkingtogether",
];

pub const TRAIN_SUBJECTS: [u8; 5] = [1, 6, 7, 8, 9];
pub const VALIDATION_SUBJECTS: [u8; 1] = [11];
pub const TEST_SUBJECT: u8 = 5;

/// The files hold 50 Hz; the models run at 25 fps.
pub const SAMPLE_RATE: usize = 2;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("cannot read {path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}, line {line}: {why}")]
    Parse { path: String, line: usize, why: String },
    #[error("data directory {0} does not exist")]
    NoDirectory(String),
    #[error("unknown action `{0}`; known: {known}", known = ACTIONS.join(", "))]
    UnknownAction(String),
    #[error("unknown CMU-Mocap action `{0}`; known: {known}", known = super::cmu::ACTIONS.join(", "))]
    UnknownCmuAction(String),
    #[error("recordings of the {found} skeleton cannot give windows of the {wanted} model")]
    Skeleton { found: &'static str, wanted: &'static str },
}

/// One recording as joint positions: `frames` x full pose (96 = 32 joints x xyz for
/// Human3.6M, 114 = 38 x xyz for CMU-Mocap), 25 fps.
#[derive(Clone, Debug)]
pub struct Sequence {
    /// Human3.6M subject; 0 for CMU-Mocap, whose recordings have no subject.
    pub subject: u8,
    pub action: String,
    /// Human3.6M subaction, or the CMU file number (`walking_3` is 3).
    pub subaction: u8,
    pub frames: usize,
    pub xyz: Vec<f32>,
    pub skeleton: &'static Skeleton,
    /// The recording's name, as the data audit gives it: `S1/walking_1`, `train/walking/walking_3`.
    pub recording: String,
}

impl Sequence {
    /// The recording's name, as the data audit gives it: `S1/walking_1`.
    pub fn name(&self) -> String {
        self.recording.clone()
    }

    pub fn frame(&self, i: usize) -> &[f32] {
        let dim = self.skeleton.full_dim();
        &self.xyz[i * dim..(i + 1) * dim]
    }

    /// The predicted coordinates of frame `i` (66 for Human3.6M, 75 for CMU).
    pub fn model_frame(&self, i: usize, out: &mut [f32]) {
        let full = self.frame(i);
        for (n, &j) in self.skeleton.predicted.iter().enumerate() {
            out[3 * n..3 * n + 3].copy_from_slice(&full[3 * j..3 * j + 3]);
        }
    }
}

/// Parse the text of one exponential-map file: every line, 99 values.
pub fn parse_expmap(text: &str, path: &str) -> Result<Vec<[f32; EXPMAP_VALUES]>, DataError> {
    let flat = parse_values(text, path, EXPMAP_VALUES)?;
    Ok(flat
        .chunks_exact(EXPMAP_VALUES)
        .map(|c| {
            let mut frame = [0f32; EXPMAP_VALUES];
            frame.copy_from_slice(c);
            frame
        })
        .collect())
}

/// Parse comma-separated lines of exactly `width` values each (blank lines skipped), flat.
pub fn parse_values(text: &str, path: &str, width: usize) -> Result<Vec<f32>, DataError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let start = out.len();
        let mut count = 0;
        for field in line.split(',') {
            if count == width {
                count += 1;
                break;
            }
            out.push(field.trim().parse::<f32>().map_err(|e| DataError::Parse {
                path: path.into(),
                line: n + 1,
                why: format!("`{field}`: {e}"),
            })?);
            count += 1;
        }
        if count != width {
            return Err(DataError::Parse {
                path: path.into(),
                line: n + 1,
                why: format!("expected {width} values, found {}", line.split(',').count()),
            });
        }
        debug_assert_eq!(out.len() - start, width);
    }
    Ok(out)
}

/// Frames at 25 fps with global translation and rotation removed, to joint positions.
pub fn expmap_to_xyz(frames: &[[f32; EXPMAP_VALUES]]) -> Vec<f32> {
    let mut xyz = Vec::with_capacity(frames_at_25fps(frames.len()) * FULL_DIM);
    for frame in frames.iter().step_by(SAMPLE_RATE) {
        let mut f64frame = [0f64; EXPMAP_VALUES];
        for (d, s) in f64frame.iter_mut().zip(frame).skip(6) {
            *d = *s as f64;
        }
        xyz.extend(forward_kinematics(&f64frame).iter().map(|v| *v as f32));
    }
    xyz
}

/// The file of one recording, `.txt` or `.txt.gz`, if either exists.
pub fn sequence_path(dir: &Path, subject: u8, action: &str, subaction: u8) -> Option<PathBuf> {
    let base = dir.join(format!("S{subject}")).join(format!("{action}_{subaction}.txt"));
    let gz = base.with_extension("txt.gz");
    [base, gz].into_iter().find(|p| p.is_file())
}

/// Read one data file: `.txt`, or `.txt.gz` decompressed.
pub(crate) fn read_text(path: &Path) -> Result<String, DataError> {
    let io = |source| DataError::Io { path: path.display().to_string(), source };
    let bytes = std::fs::read(path).map_err(io)?;
    if path.extension().is_some_and(|e| e == "gz") {
        let mut text = String::new();
        flate2::read::GzDecoder::new(&bytes[..]).read_to_string(&mut text).map_err(io)?;
        Ok(text)
    } else {
        String::from_utf8(bytes).map_err(|e| io(std::io::Error::new(std::io::ErrorKind::InvalidData, e)))
    }
}

/// Load one recording; `Ok(None)` when the file is absent.
pub fn load_sequence(dir: &Path, subject: u8, action: &str, subaction: u8) -> Result<Option<Sequence>, DataError> {
    let Some(path) = sequence_path(dir, subject, action, subaction) else {
        return Ok(None);
    };
    let text = read_text(&path)?;
    let frames = parse_expmap(&text, &path.display().to_string())?;
    let xyz = expmap_to_xyz(&frames);
    let recording = recording_name(subject, action, subaction);
    Ok(Some(Sequence { subject, action: action.to_string(), subaction, frames: xyz.len() / FULL_DIM, xyz, skeleton: &H36M, recording }))
}

/// How the data audit and the weights' metadata name a recording: `S1/walking_1`.
pub fn recording_name(subject: u8, action: &str, subaction: u8) -> String {
    format!("S{subject}/{action}_{subaction}")
}

/// Frames at 25 fps that `lines` lines of a 50 Hz file give.
pub fn frames_at_25fps(lines: usize) -> usize {
    lines.div_ceil(SAMPLE_RATE)
}

/// A set of recordings and the windows of `seq_len` frames cut from them.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    pub sequences: Vec<Sequence>,
    /// (sequence index, first frame) of each window.
    pub windows: Vec<(usize, usize)>,
    pub seq_len: usize,
    /// Recordings that were asked for but are not in the directory, as `S7/discussion_1`.
    pub missing: Vec<String>,
}

impl Dataset {
    /// Every window of `seq_len` consecutive frames of every recording of these subjects and
    /// actions, both subactions: the training (S1, S6-S9) and validation (S11) sets, and
    /// the `all` test protocol on S5.
    pub fn all_windows(dir: &Path, subjects: &[u8], actions: &[&str], seq_len: usize) -> Result<Self, DataError> {
        Self::all_windows_except(dir, subjects, actions, seq_len, &BTreeSet::new())
    }

    /// [`Dataset::all_windows`] without the recordings named in `exclude` (as `S6/posing_1`):
    /// the trainer leaves out what the data audit found repeating a test recording.
    pub fn all_windows_except(
        dir: &Path,
        subjects: &[u8],
        actions: &[&str],
        seq_len: usize,
        exclude: &BTreeSet<String>,
    ) -> Result<Self, DataError> {
        if !dir.is_dir() {
            return Err(DataError::NoDirectory(dir.display().to_string()));
        }
        let wanted: Vec<(u8, &str, u8)> = subjects
            .iter()
            .flat_map(|&s| actions.iter().flat_map(move |&a| [1u8, 2].map(|sub| (s, a, sub))))
            .filter(|&(s, a, sub)| !exclude.contains(&recording_name(s, a, sub)))
            .collect();
        let loaded: Vec<Result<Option<Sequence>, DataError>> =
            wanted.par_iter().map(|&(s, a, sub)| load_sequence(dir, s, a, sub)).collect();
        let mut ds = Dataset { seq_len, ..Default::default() };
        for ((s, a, sub), seq) in wanted.into_iter().zip(loaded) {
            match seq? {
                Some(seq) => {
                    let idx = ds.sequences.len();
                    if seq.frames >= seq_len {
                        ds.windows.extend((0..=seq.frames - seq_len).map(|start| (idx, start)));
                    }
                    ds.sequences.push(seq);
                }
                None => {
                    tracing::warn!("skipping S{s}/{a}_{sub}: not in {}", dir.display());
                    ds.missing.push(recording_name(s, a, sub));
                }
            }
        }
        Ok(ds)
    }

    /// The same windows for a model of another skeleton with the same kinematics (the
    /// 17-joint [`super::skeleton::H36M17`] model on Human3.6M recordings): the joint positions
    /// stay, [`Dataset::model_window`] gives that skeleton's predicted joints.
    pub fn with_skeleton(mut self, skeleton: &'static Skeleton) -> Result<Self, DataError> {
        for seq in &mut self.sequences {
            if seq.skeleton.parent != skeleton.parent || seq.skeleton.offset != skeleton.offset {
                return Err(DataError::Skeleton { found: seq.skeleton.name, wanted: skeleton.name });
            }
            seq.skeleton = skeleton;
        }
        Ok(self)
    }

    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// Window `i` in the model's layout: (nodes, seq_len), each row one coordinate's trajectory.
    pub fn model_window(&self, i: usize, out: &mut [f32]) {
        let (seq, start) = self.windows[i];
        let seq = &self.sequences[seq];
        let nodes = seq.skeleton.model_dim();
        let mut frame = vec![0f32; nodes];
        for t in 0..self.seq_len {
            seq.model_frame(start + t, &mut frame);
            for (n, v) in frame.iter().enumerate() {
                out[n * self.seq_len + t] = *v;
            }
        }
    }

    /// Window `i` as full poses: (seq_len, 96) for Human3.6M, (seq_len, 114) for CMU.
    pub fn full_window(&self, i: usize) -> &[f32] {
        let (seq, start) = self.windows[i];
        let seq = &self.sequences[seq];
        let dim = seq.skeleton.full_dim();
        &seq.xyz[start * dim..(start + self.seq_len) * dim]
    }
}

/// Resolve an action name (or `all`).
pub fn parse_actions(spec: &str) -> Result<Vec<&'static str>, DataError> {
    if spec == "all" {
        return Ok(ACTIONS.to_vec());
    }
    spec.split(',').map(|a| ACTIONS.iter().copied().find(|k| *k == a.trim()).ok_or_else(|| DataError::UnknownAction(a.into()))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(v: f32) -> String {
        (0..EXPMAP_VALUES).map(|i| if i < 6 { "5.0".to_string() } else { format!("{v}") }).collect::<Vec<_>>().join(",")
    }

    #[test]
    fn parses_and_rejects_lines() {
        let text = format!("{}\n{}\n", line(0.1), line(0.2));
        let frames = parse_expmap(&text, "x").unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[1][50], 0.2);
        let err = parse_expmap("1,2,3\n", "f.txt").unwrap_err().to_string();
        assert!(err.contains("f.txt, line 1") && err.contains("expected 99"), "{err}");
        let bad = line(0.1).replacen("0.1", "abc", 1);
        let err = parse_expmap(&bad, "f.txt").unwrap_err().to_string();
        assert!(err.contains("`abc`"), "{err}");
        let long = format!("{},1.0", line(0.1));
        assert!(parse_expmap(&long, "f").is_err());
    }

    #[test]
    fn keeps_every_second_frame_and_zeroes_global_motion() {
        let frames: Vec<[f32; EXPMAP_VALUES]> = (0..5).map(|i| [i as f32 * 0.01; EXPMAP_VALUES]).collect();
        let xyz = expmap_to_xyz(&frames);
        assert_eq!(xyz.len(), 3 * FULL_DIM);
        // The root stays at the origin whatever the file's root position and rotation.
        assert!(xyz[..3].iter().all(|v| *v == 0.0));
        // Frame 1 of the output is input frame 2.
        let mut f2 = [0f64; EXPMAP_VALUES];
        f2.iter_mut().skip(6).for_each(|v| *v = 0.02f32 as f64);
        let want = forward_kinematics(&f2);
        assert!((xyz[FULL_DIM + 40] - want[40] as f32).abs() < 1e-4);
    }

    #[test]
    fn windows_skip_missing_files_and_read_gz() {
        let dir = tempfile::tempdir().unwrap();
        let s1 = dir.path().join("S1");
        std::fs::create_dir(&s1).unwrap();
        let text: String = (0..30).map(|i| line(i as f32 * 0.01) + "\n").collect();
        std::fs::write(s1.join("walking_1.txt"), &text).unwrap();
        let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut gz, text.as_bytes()).unwrap();
        std::fs::write(s1.join("walking_2.txt.gz"), gz.finish().unwrap()).unwrap();
        let ds = Dataset::all_windows(dir.path(), &[1], &["walking", "eating"], 10).unwrap();
        assert_eq!(ds.sequences.len(), 2);
        assert_eq!(ds.missing, vec!["S1/eating_1", "S1/eating_2"]);
        // 30 lines -> 15 frames -> 6 windows of 10 per recording.
        assert_eq!(ds.len(), 12);
        assert_eq!(ds.sequences[0].xyz, ds.sequences[1].xyz);
        let mut w = vec![0f32; 66 * 10];
        ds.model_window(11, &mut w);
        // Node 0 is joint 2's x; frame t of the window is sequence frame 5 + t.
        assert_eq!(w[3], ds.sequences[1].frame(8)[6]);
        assert!(Dataset::all_windows(&dir.path().join("nope"), &[1], &["walking"], 10).is_err());
        // The 17-joint model's windows: its 14 predicted joints of the same positions.
        let ds17 = ds.clone().with_skeleton(&crate::data::skeleton::H36M17).unwrap();
        let mut w17 = vec![0f32; 42 * 10];
        ds17.model_window(11, &mut w17);
        // Joint 12's x is node 12 of the 17-joint model (its 5th predicted joint) and node 24
        // of the 22-joint one (its 9th).
        assert_eq!(&w17[12 * 10..13 * 10], &w[24 * 10..25 * 10]);
        assert_eq!(ds17.full_window(11), ds.full_window(11));
        assert!(ds.with_skeleton(&crate::data::skeleton::CMU).is_err());
    }

    #[test]
    fn action_names() {
        assert_eq!(parse_actions("all").unwrap().len(), 15);
        assert_eq!(parse_actions("walking,eating").unwrap(), vec!["walking", "eating"]);
        assert!(parse_actions("flying").is_err());
    }
}
