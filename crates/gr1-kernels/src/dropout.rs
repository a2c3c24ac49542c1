//! Dropout with a reproducible mask stream, so that a training run resumed from a checkpoint
//! draws exactly the masks the uninterrupted run would have (candle's CPU dropout draws from an
//! unseeded generator: `Device::set_seed` is not supported on CPU).
//!
//! The trainer makes one [`DropoutStream`] per training step, seeded from the run seed and the
//! step number, and passes it to the forward pass; every dropout of that step then takes the
//! next mask of that stream, in call order (the forward pass is deterministic, so the order is
//! too).

use std::cell::Cell;
use std::mem::MaybeUninit;

use candle_core::{DType, Device, Result, Shape, Tensor};

/// The masks of one training step: each draw takes the stream's next generator.
#[derive(Debug)]
pub struct DropoutStream {
    seed: u64,
    drawn: Cell<u64>,
}

/// A dropout: drop with probability `p`, the masks drawn from `stream`.
#[derive(Debug, Clone, Copy)]
pub struct Dropout<'a> {
    /// The probability of dropping an element.
    pub p: f32,
    /// Where the masks come from.
    pub stream: &'a DropoutStream,
}

impl<'a> Dropout<'a> {
    /// Dropout with probability `p` from `stream`.
    pub fn new(p: f32, stream: &'a DropoutStream) -> Self {
        Self { p, stream }
    }
}

impl DropoutStream {
    /// The stream of a training step.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            drawn: Cell::new(0),
        }
    }

    fn next_seed(&self) -> u64 {
        let n = self.drawn.get() + 1;
        self.drawn.set(n);
        self.seed ^ n.wrapping_mul(0x9e37_79b9_7f4a_7c15)
    }

    /// Inverted dropout: zeroes each element with probability `p` and scales the rest by
    /// `1 / (1 - p)`. Differentiable (a multiplication by a constant mask).
    pub fn dropout(&self, xs: &Tensor, p: f32) -> Result<Tensor> {
        match self.mask(xs.shape(), p, xs.device())? {
            None => Ok(xs.clone()),
            Some(m) => xs.mul(&m.to_dtype(xs.dtype())?),
        }
    }

    /// The next f32 mask of the stream for an input of `shape`: 0 with probability `p`, else
    /// `1 / (1 - p)`; None when `p <= 0` (nothing is dropped and no mask is drawn).
    /// [`Self::dropout`] multiplies by it; a fused op that applies dropout itself draws it at
    /// the same point, so the stream, and a resumed run, stay the same.
    pub fn mask(&self, shape: &Shape, p: f32, device: &Device) -> Result<Option<Tensor>> {
        if p <= 0.0 {
            return Ok(None);
        }
        if p >= 1.0 {
            return Ok(Some(Tensor::zeros(shape, DType::F32, device)?));
        }
        let keep = 1.0 / (1.0 - p);
        let mask = self.draw(shape.elem_count(), p, 0.0, keep);
        Ok(Some(Tensor::from_vec(mask, shape, device)?))
    }

    /// [`Self::mask`] as bytes, 0 where it is 0 and 1 elsewhere, with the factor of the kept
    /// elements (`1 / (1 - p)`, or 0 when `p >= 1`): the same draw from the stream, a quarter
    /// of the memory.
    pub fn mask_bytes(
        &self,
        shape: &Shape,
        p: f32,
        device: &Device,
    ) -> Result<Option<(Tensor, f64)>> {
        if p <= 0.0 {
            return Ok(None);
        }
        if p >= 1.0 {
            return Ok(Some((Tensor::zeros(shape, DType::U8, device)?, 0.0)));
        }
        let mask = self.draw(shape.elem_count(), p, 0u8, 1u8);
        let factor = 1.0 / (1.0 - p);
        Ok(Some((
            Tensor::from_vec(mask, shape, device)?,
            factor as f64,
        )))
    }

    /// `n` draws of the stream's next generator: `dropped` with probability `p`, else `kept`.
    /// The generator is counter-based (draw i mixes `seed + (i + 1) * golden`), so blocks of it
    /// are drawn in parallel and the values do not depend on the threads.
    fn draw<T: Copy + Send + Sync>(&self, n: usize, p: f32, dropped: T, kept: T) -> Vec<T> {
        use rayon::prelude::*;
        const BLOCK: usize = 1 << 16;
        let seed = self.next_seed();
        let threshold = (p as f64 * u64::MAX as f64) as u64;
        // Written in parallel below, with no fill on this thread first.
        let mut out: Vec<MaybeUninit<T>> = Vec::with_capacity(n);
        // SAFETY: MaybeUninit needs no initialisation.
        unsafe { out.set_len(n) };
        out.par_chunks_mut(BLOCK)
            .enumerate()
            .for_each(|(i, block)| {
                fill_fast(
                    block,
                    (seed, (i * BLOCK) as u64),
                    threshold,
                    (dropped, kept),
                );
            });
        // SAFETY: the blocks cover every element and `fill` writes each one; MaybeUninit<T> has
        // T's layout.
        let mut out = std::mem::ManuallyDrop::new(out);
        unsafe { Vec::from_raw_parts(out.as_mut_ptr() as *mut T, n, out.capacity()) }
    }
}

/// The golden-ratio increment of splitmix64.
const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// The sequential stream: what [`fill`] computes from the index (the tests' reference).
#[cfg(test)]
fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(GOLDEN);
    mix(*x)
}

/// splitmix64's output function.
#[inline(always)]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Draws `start + 1 ..` of the stream into `out`: `dropped` where the draw is below
/// `threshold`, else `kept`. Each draw is a function of its index alone (no carried state), so
/// the loop vectorises.
#[inline(always)]
fn fill<T: Copy>(
    out: &mut [MaybeUninit<T>],
    (seed, start): (u64, u64),
    threshold: u64,
    (dropped, kept): (T, T),
) {
    for (j, o) in (start + 1..).zip(out.iter_mut()) {
        let z = mix(seed.wrapping_add(j.wrapping_mul(GOLDEN)));
        o.write(if z < threshold { dropped } else { kept });
    }
}

/// [`fill`] compiled for AVX-512 (64-bit lane multiplies), eight draws at a time.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512dq,avx512bw,avx512vl")]
unsafe fn fill_avx512<T: Copy>(
    out: &mut [MaybeUninit<T>],
    at: (u64, u64),
    threshold: u64,
    values: (T, T),
) {
    fill(out, at, threshold, values)
}

/// [`fill`] on the widest vectors this CPU has.
fn fill_fast<T: Copy>(out: &mut [MaybeUninit<T>], at: (u64, u64), threshold: u64, values: (T, T)) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512dq")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
    {
        // SAFETY: the features are detected above.
        return unsafe { fill_avx512(out, at, threshold, values) };
    }
    fill(out, at, threshold, values)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_repeat_with_the_seed_and_keep_the_mean() {
        let x = Tensor::ones(10_000, candle_core::DType::F32, &Device::Cpu).unwrap();
        let stream = DropoutStream::new(3);
        let a = stream.dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap();
        let b = stream.dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap();
        assert_ne!(a, b, "consecutive calls draw different masks");
        let again = DropoutStream::new(3);
        assert_eq!(again.dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap(), a);
        let zeros = a.iter().filter(|&&v| v == 0.0).count();
        assert!((800..1200).contains(&zeros), "{zeros}");
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!((mean - 1.0).abs() < 0.05);
    }

    /// The parallel draw is the sequential stream, and the byte mask is the f32 mask.
    #[test]
    fn parallel_blocks_draw_the_sequential_stream() {
        let n = 3 * (1 << 16) + 123;
        let shape = Shape::from(n);
        let m = DropoutStream::new(9).mask(&shape, 0.25, &Device::Cpu);
        let m: Vec<f32> = m.unwrap().unwrap().to_vec1().unwrap();
        let mut state = DropoutStream::new(9).next_seed();
        let threshold = (0.25f64 * u64::MAX as f64) as u64;
        let expected: Vec<f32> = (0..n)
            .map(|_| {
                if splitmix(&mut state) < threshold {
                    0.0
                } else {
                    1.0 / 0.75
                }
            })
            .collect();
        assert_eq!(m, expected);
        let bytes = DropoutStream::new(9).mask_bytes(&shape, 0.25, &Device::Cpu);
        let (b, factor) = bytes.unwrap().unwrap();
        let b: Vec<u8> = b.to_vec1().unwrap();
        assert_eq!(
            factor,
            (1.0f32 / 0.75) as f64,
            "the f32 factor, as the composition uses"
        );
        assert!(b.iter().zip(&m).all(|(&b, &m)| (b == 0) == (m == 0.0)));
        assert!(b.iter().all(|&b| b <= 1));
    }
}
