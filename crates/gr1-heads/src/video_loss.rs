//! L_video, the video-prediction loss: the mean over the valid timesteps of each timestep's
//! mean squared error between the predicted patches and their targets,
//! `L = Σ_t m_t e_t / max(Σ_t m_t, 1)` with `e_t = mean_{n, d} (pred - target)²`. On the CPU
//! in f32 it is one node of gr1's kernels ([`gr1_kernels::video_loss`]); elsewhere, and with
//! candle's kernels, the composition below.

use candle_core::{Result, Tensor, D};
use gr1_kernels::Kernels;

use crate::losses::masked_timestep_mean;

/// L_video of `pred` against `target` (both `(b, l, n, d)`) over the timesteps where `mask`
/// `(b, l)` is nonzero: a scalar, 0 when no timestep is valid.
pub fn video_loss(pred: &Tensor, target: &Tensor, mask: &Tensor, k: Kernels) -> Result<Tensor> {
    if pred.dims() != target.dims() || pred.rank() != 4 {
        candle_core::bail!(
            "video loss: prediction {:?} and target {:?} must be the same (b, l, n, d)",
            pred.dims(),
            target.dims()
        )
    }
    let (b, l, _, _) = pred.dims4()?;
    if mask.dims() != [b, l] {
        candle_core::bail!(
            "video loss: mask {:?} for a prediction of {b} x {l} timesteps",
            mask.dims()
        )
    }
    if let Some(loss) = gr1_kernels::video_loss(k, pred, target, mask) {
        return loss;
    }
    let err = (pred - target)?.sqr()?.mean(D::Minus1)?; // (b, l, n)
    masked_timestep_mean(&err, mask)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    fn sample(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
            .collect()
    }

    /// gr1's node's loss and gradient against the composition of candle's ops, on odd sizes
    /// with masked timesteps, and with every timestep masked (a zero loss and gradient).
    #[test]
    fn node_matches_the_composition_and_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let (b, l, n, d) = (2usize, 3usize, 5usize, 7usize);
        let target = Tensor::from_vec(sample(b * l * n * d, 2), (b, l, n, d), &dev)?;
        let pred = Var::from_vec(sample(b * l * n * d, 1), (b, l, n, d), &dev)?;
        for mask in [vec![1u8, 0, 1, 1, 1, 0], vec![0; 6]] {
            let mask = Tensor::from_vec(mask, (b, l), &dev)?;
            let node = video_loss(pred.as_tensor(), &target, &mask, Kernels::FAST)?;
            let reference = video_loss(pred.as_tensor(), &target, &mask, Kernels::CANDLE)?;
            let (a, e) = (node.to_scalar::<f32>()?, reference.to_scalar::<f32>()?);
            assert!((a - e).abs() <= 1e-6 * e.abs().max(1.0), "{a} against {e}");
            let scaled = (node * 3.0)?.backward()?;
            let expected = (reference * 3.0)?.backward()?;
            let (ga, ge) = (
                scaled
                    .get(&pred)
                    .expect("gradient")
                    .flatten_all()?
                    .to_vec1::<f32>()?,
                expected
                    .get(&pred)
                    .expect("gradient")
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
            let diff = ga
                .iter()
                .zip(&ge)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(diff < 1e-7, "gradient: {diff}");
            let any = ga.iter().any(|g| *g != 0.0);
            assert_eq!(
                any,
                mask.sum_all()?.to_dtype(DType::F32)?.to_scalar::<f32>()? > 0.0
            );
        }
        Ok(())
    }

    #[test]
    fn mismatched_shapes_are_named() {
        let dev = Device::Cpu;
        let pred = Tensor::zeros((1, 2, 3, 4), DType::F32, &dev).unwrap();
        let target = Tensor::zeros((1, 2, 3, 5), DType::F32, &dev).unwrap();
        let mask = Tensor::ones((1, 2), DType::U8, &dev).unwrap();
        let err = video_loss(&pred, &target, &mask, Kernels::FAST)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("[1, 2, 3, 4]") && err.contains("[1, 2, 3, 5]"),
            "{err}"
        );
        let short = Tensor::ones((1, 3), DType::U8, &dev).unwrap();
        let err = video_loss(&pred, &pred, &short, Kernels::FAST)
            .unwrap_err()
            .to_string();
        assert!(err.contains("mask [1, 3]"), "{err}");
    }
}
