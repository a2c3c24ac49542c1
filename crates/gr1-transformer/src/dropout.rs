//! Dropout with a reproducible mask stream, so that a training run resumed from a checkpoint
//! draws exactly the masks the uninterrupted run would have (candle's CPU dropout draws from an
//! unseeded generator: `Device::set_seed` is not supported on CPU).
//!
//! The trainer calls [`set_seed`] before every step with a seed derived from the run seed and the
//! step number; every dropout call of that step then takes the next mask of that stream, in
//! call order (the forward pass is deterministic, so the order is too).

use std::cell::Cell;

use candle_core::{DType, Device, Result, Shape, Tensor};

thread_local! {
    static STREAM: Cell<(u64, u64)> = const { Cell::new((0x5eed, 0)) };
}

/// Starts the mask stream of a training step.
pub fn set_seed(seed: u64) {
    STREAM.with(|s| s.set((seed, 0)));
}

fn next_seed() -> u64 {
    STREAM.with(|s| {
        let (seed, n) = s.get();
        s.set((seed, n + 1));
        seed ^ (n + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15)
    })
}

fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Inverted dropout: zeroes each element with probability `p` and scales the rest by
/// `1 / (1 - p)`. Differentiable (a multiplication by a constant mask).
pub fn dropout(xs: &Tensor, p: f32) -> Result<Tensor> {
    match mask(xs.shape(), p, xs.device())? {
        None => Ok(xs.clone()),
        Some(m) => xs.mul(&m.to_dtype(xs.dtype())?),
    }
}

/// The next f32 mask of the stream for an input of `shape`: 0 with probability `p`, else
/// `1 / (1 - p)`; None when `p <= 0` (nothing is dropped and no mask is drawn). [`dropout`]
/// multiplies by it; a fused op that applies dropout itself draws it at the same point, so the
/// stream, and a resumed run, stay the same.
pub fn mask(shape: &Shape, p: f32, device: &Device) -> Result<Option<Tensor>> {
    if p <= 0.0 {
        return Ok(None);
    }
    if p >= 1.0 {
        return Ok(Some(Tensor::zeros(shape, DType::F32, device)?));
    }
    let mut state = next_seed();
    let threshold = (p as f64 * u64::MAX as f64) as u64;
    let keep = 1.0 / (1.0 - p);
    let mask: Vec<f32> = (0..shape.elem_count())
        .map(|_| {
            if splitmix(&mut state) < threshold {
                0.0
            } else {
                keep
            }
        })
        .collect();
    Ok(Some(Tensor::from_vec(mask, shape, device)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masks_repeat_with_the_seed_and_keep_the_mean() {
        let x = Tensor::ones(10_000, candle_core::DType::F32, &Device::Cpu).unwrap();
        set_seed(3);
        let a = dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap();
        let b = dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap();
        assert_ne!(a, b, "consecutive calls draw different masks");
        set_seed(3);
        assert_eq!(dropout(&x, 0.1).unwrap().to_vec1::<f32>().unwrap(), a);
        let zeros = a.iter().filter(|&&v| v == 0.0).count();
        assert!((800..1200).contains(&zeros), "{zeros}");
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!((mean - 1.0).abs() < 0.05);
    }
}
