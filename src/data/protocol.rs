//! The test protocols on S5: the standard one (4 windows from each subaction, placed as the
//! reference `find_indices_srnn` places them) and `all` (every window).

use std::path::Path;

use rand_mt::Mt;

use super::h36m::{load_sequence, DataError, Dataset, TEST_SUBJECT};

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// 8 windows per action (4 per subaction), as in the literature.
    Standard,
    /// Every window of both subactions.
    All,
}

/// Seed of the reference's `np.random.RandomState`, fixed since SRNN.
pub const SRNN_SEED: u32 = 1_234_567_890;

/// `numpy.random.RandomState.randint(low, high)` for a range that fits in 32 bits: masked
/// rejection sampling on the generator's 32-bit outputs.
pub(crate) fn randint(mt: &mut Mt, low: i64, high: i64) -> i64 {
    let range = (high - 1 - low) as u64;
    if range == 0 {
        return low;
    }
    let mask = u64::MAX >> range.leading_zeros();
    loop {
        let v = (mt.next_u32() as u64) & mask;
        if v <= range {
            return low + v as i64;
        }
    }
}

/// First frames of the standard test windows of one action, from the frame counts (25 fps)
/// of its two subactions. One generator, seeded anew per action, draws alternately for
/// subaction 1 and 2; a window starts `draw + 50 - input_n`.
pub fn srnn_window_starts(frames1: usize, frames2: usize, input_n: usize) -> Result<([usize; 4], [usize; 4]), String> {
    let (t1, t2) = (frames1 as i64 - 150, frames2 as i64 - 150);
    if t1 <= 16 || t2 <= 16 {
        return Err(format!("recordings of {frames1} and {frames2} frames are too short for the standard protocol"));
    }
    let mut mt = Mt::new(SRNN_SEED);
    let (mut a, mut b) = ([0usize; 4], [0usize; 4]);
    for i in 0..4 {
        a[i] = (randint(&mut mt, 16, t1) + 50 - input_n as i64) as usize;
        b[i] = (randint(&mut mt, 16, t2) + 50 - input_n as i64) as usize;
    }
    Ok((a, b))
}

/// The test windows of one action, or why the action is skipped.
pub enum TestSet {
    Ready(Dataset),
    Skipped(String),
}

/// The test windows of one action under a protocol; an action with a missing subaction is
/// skipped with its reason.
pub fn test_set(dir: &Path, action: &str, protocol: Protocol, input_n: usize, seq_len: usize) -> Result<TestSet, DataError> {
    if !dir.is_dir() {
        return Err(DataError::NoDirectory(dir.display().to_string()));
    }
    let mut sequences = Vec::new();
    for sub in [1u8, 2] {
        match load_sequence(dir, TEST_SUBJECT, action, sub)? {
            Some(s) => sequences.push(s),
            None => return Ok(TestSet::Skipped(format!("S{TEST_SUBJECT}/{action}_{sub} is not in {}", dir.display()))),
        }
    }
    let mut ds = Dataset { seq_len, ..Default::default() };
    match protocol {
        Protocol::Standard => {
            let (a, b) = match srnn_window_starts(sequences[0].frames, sequences[1].frames, input_n) {
                Ok(v) => v,
                Err(e) => return Ok(TestSet::Skipped(e)),
            };
            ds.windows.extend(a.iter().map(|&s| (0, s)));
            ds.windows.extend(b.iter().map(|&s| (1, s)));
            if let Some(&(i, s)) = ds.windows.iter().find(|(i, s)| s + seq_len > sequences[*i].frames) {
                return Ok(TestSet::Skipped(format!("window at frame {s} overruns recording {} of {action}", i + 1)));
            }
        }
        Protocol::All => {
            for (i, s) in sequences.iter().enumerate() {
                if s.frames >= seq_len {
                    ds.windows.extend((0..=s.frames - seq_len).map(|start| (i, start)));
                }
            }
        }
    }
    ds.sequences = sequences;
    Ok(TestSet::Ready(ds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mt19937_matches_the_reference_generator() {
        // First outputs of MT19937 seeded 5489 (the reference implementation's default).
        let mut mt = Mt::new(5489);
        assert_eq!(mt.next_u32(), 3_499_211_612);
        assert_eq!(mt.next_u32(), 581_869_302);
    }

    #[test]
    fn walking_windows_match_the_reference() {
        // The reference's S5 walking frame counts and window starts (s5_test_windows.json).
        let (a, b) = srnn_window_starts(1500, 1261, 10).unwrap();
        assert_eq!(a, [1127, 1185, 700, 241]);
        assert_eq!(b, [995, 372, 344, 94]);
    }

    #[test]
    fn randint_stays_in_range() {
        let mut mt = Mt::new(1);
        for high in [17i64, 18, 100, 1025] {
            for _ in 0..200 {
                let v = randint(&mut mt, 16, high);
                assert!((16..high).contains(&v));
            }
        }
        assert!(srnn_window_starts(160, 1000, 10).is_err());
    }
}
