//! L_video, the video-prediction loss, as one autograd node on the CPU.
//!
//! The loss is the mean over the valid timesteps of each timestep's mean squared error between
//! the predicted patches and their targets: `L = Σ_t m_t e_t / max(Σ_t m_t, 1)` with
//! `e_t = mean_{n, d} (pred - target)²` over the timestep's patches `n` and patch values `d`.
//! Composed from candle's ops, the forward pass makes a difference, a square and two means over
//! the `(b, l, 196, 768)` prediction (48 MB a camera at batch 4), and the backward pass as many
//! again, each with a zero-filled gradient and an addition, mostly on one thread. The node
//! sums each timestep in f64 in one parallel pass and writes the prediction's gradient,
//! `2 (pred - target) m_t / (max(Σ m, 1) n d)` times the loss's gradient, in another.
//! Other devices and dtypes, and candle's kernels, take the composition.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor, D};
use gr1_transformer::kernels::{kernel_set, with_f32_values, KernelSet};
use rayon::prelude::*;

use crate::losses::masked_timestep_mean;

/// L_video of `pred` against `target` (both `(b, l, n, d)`) over the timesteps where `mask`
/// `(b, l)` is nonzero: a scalar, 0 when no timestep is valid.
pub fn video_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    if pred.dims() != target.dims() || pred.rank() != 4 {
        candle_core::bail!(
            "video loss: prediction {:?} and target {:?} must be the same (b, l, n, d)",
            pred.dims(),
            target.dims()
        )
    }
    let (b, l, n, d) = pred.dims4()?;
    if mask.dims() != [b, l] {
        candle_core::bail!(
            "video loss: mask {:?} for a prediction of {b} x {l} timesteps",
            mask.dims()
        )
    }
    let cpu_f32 = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32;
    if kernel_set() == KernelSet::Fast && cpu_f32(pred) && cpu_f32(target) {
        let mask: Vec<f32> = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
        let count = mask.iter().map(|&m| m as f64).sum::<f64>().max(1.0);
        let node = VideoLossNode {
            target: target.detach().contiguous()?,
            weights: mask.iter().map(|&m| m as f64 / count).collect(),
            per_step: n * d,
        };
        return pred.contiguous()?.apply_op1_arc(Arc::new(Box::new(node)));
    }
    let err = (pred - target)?.sqr()?.mean(D::Minus1)?; // (b, l, n)
    masked_timestep_mean(&err, mask)
}

/// The node over the prediction: the target and each timestep's weight `m_t / max(Σ m, 1)`.
struct VideoLossNode {
    target: Tensor,
    weights: Vec<f64>,
    /// `n * d`, the values of one timestep.
    per_step: usize,
}

impl VideoLossNode {
    /// `f(pred, target)` on the two as slices of equal length `weights.len() * per_step`.
    fn with_values<R>(&self, pred: &[f32], f: impl FnOnce(&[f32], &[f32]) -> R) -> Result<R> {
        let expected = self.weights.len() * self.per_step;
        with_f32_values(&self.target, |target| {
            if pred.len() != expected || target.len() != expected {
                candle_core::bail!(
                    "video loss: {} predicted and {} target values, expected {expected}",
                    pred.len(),
                    target.len()
                )
            }
            Ok(f(pred, target))
        })
        .ok_or_else(|| candle_core::Error::Msg("video loss: f32 CPU target expected".into()))?
    }
}

impl CustomOp1 for VideoLossNode {
    fn name(&self) -> &'static str {
        "gr1-video-loss"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let pred = match (s, l.contiguous_offsets()) {
            (CpuStorage::F32(v), Some((a, b))) => &v[a..b],
            _ => candle_core::bail!("video loss: contiguous f32 prediction expected"),
        };
        let per_step = self.per_step.max(1);
        let loss = self.with_values(pred, |pred, target| {
            pred.par_chunks(per_step)
                .zip(target.par_chunks(per_step))
                .zip(self.weights.par_iter())
                .map(|((p, t), &w)| {
                    if w == 0.0 {
                        return 0.0;
                    }
                    let sq: f64 = p
                        .iter()
                        .zip(t)
                        .map(|(&p, &t)| {
                            let e = (p - t) as f64;
                            e * e
                        })
                        .sum();
                    w * sq / per_step as f64
                })
                .collect::<Vec<f64>>()
                .into_iter()
                .sum::<f64>()
        })?;
        Ok((CpuStorage::F32(vec![loss as f32]), Shape::from(())))
    }

    fn bwd(&self, pred: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let g = grad.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let pred = pred.detach().contiguous()?;
        let per_step = self.per_step.max(1);
        let grads = with_f32_values(&pred, |p| {
            self.with_values(p, |p, t| {
                let mut out = vec![0f32; p.len()];
                out.par_chunks_mut(per_step)
                    .zip(p.par_chunks(per_step).zip(t.par_chunks(per_step)))
                    .zip(self.weights.par_iter())
                    .for_each(|((o, (p, t)), &w)| {
                        let c = (2.0 * g * w / per_step as f64) as f32;
                        if c != 0.0 {
                            for ((o, &p), &t) in o.iter_mut().zip(p).zip(t) {
                                *o = c * (p - t);
                            }
                        }
                    });
                out
            })
        })
        .ok_or_else(|| {
            candle_core::Error::Msg("video loss: f32 CPU prediction expected".into())
        })??;
        Ok(Some(Tensor::from_vec(grads, pred.shape(), pred.device())?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn sample(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0)
            .collect()
    }

    fn composed(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let err = (pred - target)?.sqr()?.mean(D::Minus1)?;
        masked_timestep_mean(&err, mask)
    }

    /// The node's loss and gradient against the composition of candle's ops, on odd sizes with
    /// masked timesteps, and with every timestep masked (a zero loss and gradient).
    #[test]
    fn node_matches_the_composition_and_its_gradient() -> Result<()> {
        let dev = Device::Cpu;
        let (b, l, n, d) = (2usize, 3usize, 5usize, 7usize);
        let target = Tensor::from_vec(sample(b * l * n * d, 2), (b, l, n, d), &dev)?;
        let pred = Var::from_vec(sample(b * l * n * d, 1), (b, l, n, d), &dev)?;
        for mask in [vec![1u8, 0, 1, 1, 1, 0], vec![0; 6]] {
            let mask = Tensor::from_vec(mask, (b, l), &dev)?;
            let node = video_loss(pred.as_tensor(), &target, &mask)?;
            let reference = composed(pred.as_tensor(), &target, &mask)?;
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
        let err = video_loss(&pred, &target, &mask).unwrap_err().to_string();
        assert!(
            err.contains("[1, 2, 3, 4]") && err.contains("[1, 2, 3, 5]"),
            "{err}"
        );
        let short = Tensor::ones((1, 3), DType::U8, &dev).unwrap();
        let err = video_loss(&pred, &pred, &short).unwrap_err().to_string();
        assert!(err.contains("mask [1, 3]"), "{err}");
    }
}
