//! Small deterministic generators for the trainer: SplitMix64 for dropout masks and weight
//! initialisation (cheap, and keyed so a resumed run draws the same numbers), and the epoch
//! shuffle.

#[derive(Clone, Copy)]
pub struct SplitMix64(u64);

/// SplitMix64's increment: its state after n draws is the seed plus n times this.
const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    /// The generator as it will be after `draws` more calls of [`next_u64`](Self::next_u64):
    /// the stream is counter based, so parts of it can be drawn in parallel.
    pub fn skipped(self, draws: u64) -> Self {
        SplitMix64(self.0.wrapping_add(draws.wrapping_mul(GAMMA)))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(GAMMA);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn next_f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in 0..n.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

/// The order in which an epoch visits `n` windows: a Fisher-Yates shuffle keyed by
/// (seed, epoch), so any epoch's order can be rebuilt on resume.
pub fn epoch_order(n: usize, seed: u64, epoch: usize) -> Vec<u32> {
    let mut order: Vec<u32> = (0..n as u32).collect();
    let mut rng = SplitMix64::new(seed ^ (epoch as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
    for i in (1..n).rev() {
        order.swap(i, rng.below(i + 1));
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shuffle_is_a_permutation_and_depends_on_epoch() {
        let a = epoch_order(1000, 1, 0);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..1000).collect::<Vec<u32>>());
        assert_eq!(a, epoch_order(1000, 1, 0));
        assert_ne!(a, epoch_order(1000, 1, 1));
        assert_ne!(a, epoch_order(1000, 2, 0));
    }

    #[test]
    fn skipping_draws_equals_drawing_them() {
        let mut a = SplitMix64::new(11);
        let b = a.skipped(1000);
        for _ in 0..1000 {
            a.next_u64();
        }
        let (mut a, mut b) = (a, b);
        assert_eq!((a.next_u64(), a.next_u64()), (b.next_u64(), b.next_u64()));
        assert_ne!(SplitMix64::new(11).skipped(1).next_u64(), SplitMix64::new(11).next_u64());
    }

    #[test]
    fn uniform_is_in_range() {
        let mut r = SplitMix64::new(3);
        let mean: f32 = (0..10_000).map(|_| r.next_f32()).inspect(|v| assert!((0.0..1.0).contains(v))).sum::<f32>() / 1e4;
        assert!((mean - 0.5).abs() < 0.02);
    }
}
