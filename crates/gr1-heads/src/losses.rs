//! The training losses of GR-1 (paper section 3.3): Smooth-L1 on arm actions, binary
//! cross-entropy on the gripper logit, MSE on (normalised) future-frame patches, each averaged
//! over the valid timesteps only.
//!
//! The official release has no loss code; the forms below are the paper's, written to be
//! numerically stable and differentiable in candle (`candle_nn::loss::binary_cross_entropy_with_logit`
//! is the naive `log(sigmoid(x))`, which returns inf for |x| around 40).

use candle_core::{Result, Tensor, D};

/// Element-wise Smooth-L1 (PyTorch `SmoothL1Loss(reduction='none', beta)`):
/// `0.5 d^2 / beta` where `|d| < beta`, `|d| - 0.5 beta` elsewhere.
pub fn smooth_l1(pred: &Tensor, target: &Tensor, beta: f64) -> Result<Tensor> {
    let diff = (pred - target)?.abs()?;
    let quadratic = (diff.sqr()? * (0.5 / beta))?;
    let linear = (&diff - 0.5 * beta)?;
    diff.lt(beta)?.where_cond(&quadratic, &linear)
}

/// Element-wise binary cross-entropy on logits, stable for any magnitude:
/// `max(x, 0) - x t + log(1 + exp(-|x|))`.
pub fn bce_with_logits(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    let relu = logits.relu()?;
    let log_term = (logits.abs()?.neg()?.exp()? + 1.0)?.log()?;
    (relu - (logits * targets)?)? + log_term
}

/// Mean of `values` `(b, l, ...)` over the timesteps where `mask` `(b, l)` is nonzero; each
/// valid timestep's values are first averaged over the trailing dimensions. Returns a scalar,
/// 0 when no timestep is valid.
pub fn masked_timestep_mean(values: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    let per_step = values.reshape((b, l, ()))?.mean(D::Minus1)?; // (b, l)
    let mask = mask.to_dtype(per_step.dtype())?;
    let total = (per_step * &mask)?.sum_all()?;
    let count = mask
        .sum_all()?
        .to_dtype(candle_core::DType::F64)?
        .to_scalar::<f64>()?;
    total / count.max(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn smooth_l1_matches_pytorch_definition() -> Result<()> {
        let p = Tensor::new(&[0.0f32, 0.5, 2.0, -3.0], &Device::Cpu)?;
        let t = Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu)?;
        let l = smooth_l1(&p, &t, 1.0)?.to_vec1::<f32>()?;
        assert_eq!(l, vec![0.0, 0.125, 1.5, 2.5]);
        Ok(())
    }

    #[test]
    fn bce_is_finite_for_large_logits_and_correct_for_small() -> Result<()> {
        let x = Tensor::new(&[-100f32, -40., 0., 0.3, 40., 100.], &Device::Cpu)?;
        let t = Tensor::new(&[1f32, 0., 1., 1., 0., 1.], &Device::Cpu)?;
        let l = bce_with_logits(&x, &t)?.to_vec1::<f32>()?;
        let want = [
            100.0f64,
            4.25e-18,
            2f64.ln(),
            (1.0 + (-0.3f64).exp()).ln(),
            40.0,
            3.7e-44,
        ];
        for (g, w) in l.iter().zip(want) {
            assert!(g.is_finite());
            assert!((*g as f64 - w).abs() < 1e-5, "{g} vs {w}");
        }
        let v = Var::from_tensor(&x)?;
        let grads = bce_with_logits(v.as_tensor(), &t)?.sum_all()?.backward()?;
        let g = grads.get(&v).expect("grad").to_vec1::<f32>()?;
        // d/dx = sigmoid(x) - t
        assert!((g[3] - (1.0 / (1.0 + (-0.3f32).exp()) - 1.0)).abs() < 1e-5);
        assert!(g.iter().all(|v| v.is_finite()));
        Ok(())
    }

    #[test]
    fn masked_mean_ignores_padded_timesteps() -> Result<()> {
        let dev = Device::Cpu;
        let v = Tensor::new(&[[[1f32, 3.], [100., 100.]], [[5., 5.], [7., 9.]]], &dev)?;
        let m = Tensor::new(&[[1u8, 0], [1, 1]], &dev)?;
        let got = masked_timestep_mean(&v, &m)?.to_scalar::<f32>()?;
        assert!((got - (2.0 + 5.0 + 8.0) / 3.0).abs() < 1e-6);
        Ok(())
    }
}
