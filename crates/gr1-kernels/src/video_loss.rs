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

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::util::with_f32_values;

/// [`crate::video_loss`] for f32 CPU tensors whose shapes the caller has checked: `pred` and
/// `target` `(b, l, n, d)`, `mask` `(b, l)`.
pub(crate) fn video_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (_, _, n, d) = pred.dims4()?;
    let mask: Vec<f32> = mask.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    let count = mask.iter().map(|&m| m as f64).sum::<f64>().max(1.0);
    let node = VideoLossNode {
        target: target.detach().contiguous()?,
        weights: mask.iter().map(|&m| m as f64 / count).collect(),
        per_step: n * d,
    };
    pred.contiguous()?.apply_op1_arc(Arc::new(Box::new(node)))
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
