//! The harness's random numbers: gr1-data's SplitMix64, seeded so that an iteration's input
//! follows from the target, the run's seed and the iteration number alone, with the draws
//! the mutators use.

/// SplitMix64 ([`gr1_data::rng::Rng`]) with the mutators' draws.
#[derive(Debug, Clone)]
pub struct Rng(gr1_data::rng::Rng);

impl Rng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Self(gr1_data::rng::Rng::new(seed))
    }

    /// The generator of iteration `iter` of target `name` in a run seeded with `seed`.
    pub fn for_iteration(name: &str, seed: u64, iter: u64) -> Self {
        let h = crate::engine::fnv(name.as_bytes());
        let mut r = Self::new(h ^ seed.rotate_left(17) ^ iter.wrapping_mul(0x9e37_79b9_7f4a_7c15));
        r.next_u64();
        r
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f64) -> bool {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64 <= p
    }

    /// One element of a non-empty slice.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }

    /// A length that is mostly small: 1, 2, 4, ... up to `max`, then a uniform offset.
    pub fn small_len(&mut self, max: usize) -> usize {
        let max = max.max(1);
        let bits = self.below(usize::BITS as usize - max.leading_zeros() as usize + 1);
        (1usize << bits.min(62)).min(max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iterations_are_reproducible_and_distinct() {
        let a = Rng::for_iteration("npy", 1, 7).next_u64();
        assert_eq!(a, Rng::for_iteration("npy", 1, 7).next_u64());
        assert_ne!(a, Rng::for_iteration("npy", 1, 8).next_u64());
        assert_ne!(a, Rng::for_iteration("npz", 1, 7).next_u64());
        let mut r = Rng::new(3);
        assert!((0..1000).all(|_| r.below(5) < 5 && r.small_len(100) <= 100));
    }
}
