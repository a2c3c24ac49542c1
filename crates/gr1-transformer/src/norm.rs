//! Layer normalisation and softmax that keep gradients when training needs them.
//!
//! candle's fused `candle_nn::ops::layer_norm` and `softmax_last_dim` record no backward pass
//! (huggingface/candle#3011), so a trainable module that used them would silently stop learning.
//! [`softmax_last_dim`] picks a fused kernel (gr1's, or candle's) only when no input takes part
//! in a gradient graph ([`Tensor::track_op`] is false everywhere) and the differentiable
//! composition otherwise. [`LayerNorm`] runs gr1's kernel ([`gr1_kernels::layer_norm`]) for
//! f32 CPU tensors, which records its own backward pass when an input tracks gradients, and the
//! composition elsewhere (other dtypes and devices, or candle's kernels chosen). The paths compute
//! `(x - mean) / sqrt(var + eps) * weight + bias` with the biased variance, as
//! `torch.nn.LayerNorm` does; they agree to float rounding (tested below).

use candle_core::{DType, Result, Tensor, D};
use candle_nn::VarBuilder;
use gr1_kernels::Kernels;

/// `torch.nn.LayerNorm` over the last dimension, with affine weight and bias.
///
/// Keys: `weight` and `bias`, both `(dim,)`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
    kernels: Kernels,
}

impl LayerNorm {
    /// Loads `weight` and `bias` of size `dim` from `vb` (init: ones and zeros).
    pub fn new(dim: usize, eps: f64, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?;
        Ok(Self::from_tensors(weight, bias, eps, k))
    }

    /// Builds a layer norm from tensors already in hand.
    pub fn from_tensors(weight: Tensor, bias: Tensor, eps: f64, k: Kernels) -> Self {
        Self {
            weight,
            bias,
            eps,
            kernels: k,
        }
    }

    /// The epsilon added to the variance.
    pub fn eps(&self) -> f64 {
        self.eps
    }

    /// The affine weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The affine bias.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The kernels the layer runs with.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// The layer as gr1's fused nodes take it.
    pub fn kernel_args(&self) -> gr1_kernels::Norm<'_> {
        gr1_kernels::Norm {
            weight: &self.weight,
            bias: &self.bias,
            eps: self.eps,
        }
    }

    /// The differentiable composition, whatever the inputs: used by `forward` when
    /// gradients are tracked and gr1's kernel does not apply, and by tests as the reference.
    pub fn forward_differentiable(&self, xs: &Tensor) -> Result<Tensor> {
        let in_dtype = xs.dtype();
        let xs = match in_dtype {
            DType::F16 | DType::BF16 => xs.to_dtype(DType::F32)?,
            _ => xs.clone(),
        };
        let mean = xs.mean_keepdim(D::Minus1)?;
        let centred = xs.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        normed
            .to_dtype(in_dtype)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

impl candle_core::Module for LayerNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if let Some(out) =
            gr1_kernels::layer_norm(self.kernels, xs, &self.weight, &self.bias, self.eps)
        {
            out
        } else if xs.track_op() || self.weight.track_op() || self.bias.track_op() {
            self.forward_differentiable(xs)
        } else {
            candle_nn::ops::layer_norm(&xs.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// Softmax over the last dimension: a fused kernel for inference (gr1's where `k` allows it,
/// else candle's), the differentiable max-subtracted composition when `xs` takes part in a
/// gradient graph.
pub fn softmax_last_dim(xs: &Tensor, k: Kernels) -> Result<Tensor> {
    if let Some(out) = gr1_kernels::softmax_last_dim(k, xs) {
        out
    } else if xs.track_op() {
        candle_nn::ops::softmax(xs, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&xs.contiguous()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module, Var};

    fn sample(shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 / 17.0).sin() * 3.0)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    }

    #[test]
    fn fused_and_differentiable_layer_norm_agree() -> Result<()> {
        for &dim in &[1usize, 7, 64, 385] {
            let x = sample(&[3, 5, dim])?;
            let w = sample(&[dim])?;
            let b = sample(&[dim])?.affine(0.5, 0.1)?;
            let ln = LayerNorm::from_tensors(w, b, 1e-5, Kernels::FAST);
            let fused = ln.forward(&x)?;
            let slow = ln.forward_differentiable(&x)?;
            let diff = (fused - slow)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-5, "dim {dim}: {diff}");
        }
        Ok(())
    }

    #[test]
    fn layer_norm_keeps_gradients_for_vars() -> Result<()> {
        let x = Var::from_tensor(&sample(&[4, 16])?)?;
        let w = Var::from_tensor(&sample(&[16])?)?;
        let b = Var::from_tensor(&sample(&[16])?)?;
        let ln = LayerNorm::from_tensors(
            w.as_tensor().clone(),
            b.as_tensor().clone(),
            1e-5,
            Kernels::FAST,
        );
        let y = ln.forward(x.as_tensor())?;
        let loss = (y.sqr()?.sum_all()? + y.sum_all()?)?;
        let grads = loss.backward()?;
        for (name, v) in [("x", &x), ("weight", &w), ("bias", &b)] {
            let g = grads
                .get(v)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "{name}");
        }
        Ok(())
    }

    #[test]
    fn fused_layer_norm_gradients_match_the_composition() -> Result<()> {
        // 15 rows in one block of the backward pass, 150 rows over three.
        for &(rows, dim) in &[(5usize, 1usize), (5, 7), (5, 385), (50, 7), (50, 385)] {
            let x = Var::from_tensor(&sample(&[3, rows, dim])?)?;
            let w = Var::from_tensor(&sample(&[dim])?)?;
            let b = Var::from_tensor(&sample(&[dim])?.affine(0.5, 0.1)?)?;
            let ln = LayerNorm::from_tensors(
                w.as_tensor().clone(),
                b.as_tensor().clone(),
                1e-5,
                Kernels::FAST,
            );
            let weights = sample(&[3, rows, dim])?.affine(0.3, 0.2)?;
            let loss = |y: Tensor| y.mul(&weights)?.sum_all();
            let fused = loss(ln.forward(x.as_tensor())?)?.backward()?;
            let composed = loss(ln.forward_differentiable(x.as_tensor())?)?.backward()?;
            for (name, v) in [("x", &x), ("weight", &w), ("bias", &b)] {
                let (a, c) = (fused.get(v).unwrap(), composed.get(v).unwrap());
                let diff = (a - c)?.abs()?.max_all()?.to_scalar::<f32>()?;
                let size = c.abs()?.max_all()?.to_scalar::<f32>()?;
                assert!(
                    diff < 1e-4 * size.max(1.0),
                    "rows {rows} dim {dim} {name}: {diff} of {size}"
                );
            }
        }
        Ok(())
    }

    #[test]
    fn softmax_paths_agree_and_sum_to_one() -> Result<()> {
        let x = sample(&[2, 3, 33])?;
        let fused = softmax_last_dim(&x, Kernels::FAST)?;
        let candle = softmax_last_dim(&x, Kernels::CANDLE)?;
        assert!(gr1_testkit::max_abs_diff(&fused, &candle) < 1e-6);
        let v = Var::from_tensor(&x)?;
        let tracked = softmax_last_dim(v.as_tensor(), Kernels::FAST)?;
        let diff = (&fused - &tracked)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-6, "{diff}");
        let sums = fused.sum(D::Minus1)?.flatten_all()?.to_vec1::<f32>()?;
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-5));
        let grads = tracked.sqr()?.sum_all()?.backward()?;
        assert!(grads.get(&v).is_some());
        Ok(())
    }
}
