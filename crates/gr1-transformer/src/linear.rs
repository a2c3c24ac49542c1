//! Linear layers in the two weight orientations GR-1's checkpoints use.
//!
//! * [`Linear`] is `torch.nn.Linear`: weight `(out, in)`, `y = x W^T + b`.
//! * [`Conv1D`] is transformers 4.5.1 `modeling_utils.Conv1D`, used by GR-1's GPT-2 trunk
//!   (bytedance/GR-1@4a2e956:models/trajectory_gpt2.py) for `c_attn`, `c_proj` and `c_fc`:
//!   weight `(in, out)`, `y = x W + b`. We keep the stored orientation so checkpoint names and
//!   shapes map 1:1 and nothing is transposed on load or on export.
//!
//! Both fold every leading dimension into one matrix product (`(..., in) -> (N, in)`), which is
//! one large GEMM instead of a batch of small ones.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use gr1_kernels::{Bf16Weight, Kernels, LinearRef};

fn matmul_last_dim(
    xs: &Tensor,
    weight_in_out: &Tensor,
    bias: Option<&Tensor>,
    k: Kernels,
) -> Result<Tensor> {
    let mut out_shape = xs.dims().to_vec();
    let in_dim = xs.dim(D::Minus1)?;
    let out_dim = weight_in_out.dim(1)?;
    *out_shape.last_mut().expect("rank >= 1") = out_dim;
    let x2 = xs.reshape(((), in_dim))?;
    let y = gr1_kernels::matmul(k, &x2, weight_in_out)?;
    let y = match bias {
        Some(b) => y.broadcast_add(b)?,
        None => y,
    };
    y.reshape(out_shape)
}

/// `torch.nn.Linear`: keys `weight` `(out, in)` and, if present, `bias` `(out,)`.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    kernels: Kernels,
    bf16: Bf16Weight,
}

impl Linear {
    /// Linear with bias; init as PyTorch's default (uniform in `±1/sqrt(in)`).
    pub fn new(in_dim: usize, out_dim: usize, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Self::with_bias(in_dim, out_dim, true, k, vb)
    }

    /// Linear without bias (flamingo-pytorch's `to_q`, `to_kv`, `to_out`, feed-forward).
    pub fn no_bias(in_dim: usize, out_dim: usize, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Self::with_bias(in_dim, out_dim, false, k, vb)
    }

    /// Linear with or without bias.
    pub fn with_bias(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        k: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let bound = 1.0 / (in_dim.max(1) as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", init)?)
        } else {
            None
        };
        Ok(Self::from_tensors(weight, bias, k))
    }

    /// Builds a layer from tensors already in hand (`weight` `(out, in)`).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, k: Kernels) -> Self {
        Self {
            weight,
            bias,
            kernels: k,
            bf16: Bf16Weight::default(),
        }
    }

    /// The `(out, in)` weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, if the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The layer as gr1's fused nodes take it.
    pub fn kernel_args(&self) -> LinearRef<'_> {
        LinearRef {
            weight: &self.weight,
            bias: self.bias.as_ref(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (w, b) = (&self.weight, self.bias.as_ref());
        if let Some(out) = gr1_kernels::linear(self.kernels, xs, w, b, true, &self.bf16) {
            return out;
        }
        matmul_last_dim(xs, &w.t()?, b, self.kernels)
    }
}

/// HF GPT-2 `Conv1D`: keys `weight` `(in, out)` and `bias` `(out,)`; `y = x @ weight + bias`.
#[derive(Debug, Clone)]
pub struct Conv1D {
    weight: Tensor,
    bias: Tensor,
    kernels: Kernels,
    bf16: Bf16Weight,
}

impl Conv1D {
    /// Init N(0, 0.02) weight and zero bias, as GPT-2's `_init_weights`.
    pub fn new(in_dim: usize, out_dim: usize, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 0.02,
        };
        let weight = vb.get_with_hints((in_dim, out_dim), "weight", init)?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Ok(Self::from_tensors(weight, bias, k))
    }

    /// Builds a layer from tensors already in hand (`weight` `(in, out)`).
    pub fn from_tensors(weight: Tensor, bias: Tensor, k: Kernels) -> Self {
        Self {
            weight,
            bias,
            kernels: k,
            bf16: Bf16Weight::default(),
        }
    }

    /// The stored `(in, out)` weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias `(out,)`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }

    /// The layer as gr1's fused nodes take it.
    pub fn kernel_args(&self) -> LinearRef<'_> {
        LinearRef {
            weight: &self.weight,
            bias: Some(&self.bias),
        }
    }
}

impl Module for Conv1D {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let (w, b) = (&self.weight, Some(&self.bias));
        if let Some(out) = gr1_kernels::linear(self.kernels, xs, w, b, false, &self.bf16) {
            return out;
        }
        matmul_last_dim(xs, w, b, self.kernels)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Module};

    #[test]
    fn conv1d_is_linear_with_transposed_weight() -> Result<()> {
        let dev = Device::Cpu;
        let w_in_out = Tensor::arange(0f32, 12., &dev)?
            .reshape((3, 4))?
            .affine(0.1, -0.5)?;
        let b = Tensor::new(&[0.5f32, -1.0, 0.25, 2.0], &dev)?;
        let x = Tensor::arange(0f32, 30., &dev)?
            .reshape((2, 5, 3))?
            .affine(0.05, 0.0)?;
        let conv = Conv1D::from_tensors(w_in_out.clone(), b.clone(), Kernels::FAST);
        let lin = Linear::from_tensors(w_in_out.t()?.contiguous()?, Some(b), Kernels::FAST);
        let diff = (conv.forward(&x)? - lin.forward(&x)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert!(diff < 1e-6);
        assert_eq!(conv.forward(&x)?.dims(), &[2, 5, 4]);
        // x[0, 0] = [0, 0.05, 0.1]; column 0 of W = [-0.5, -0.1, 0.3]
        let y00 = conv
            .forward(&x)?
            .get(0)?
            .get(0)?
            .get(0)?
            .to_scalar::<f32>()?;
        assert!((y00 - (0.05 * -0.1 + 0.1 * 0.3 + 0.5)).abs() < 1e-6);
        Ok(())
    }

    fn sample(shape: &[usize], seed: usize) -> Tensor {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| (((i + seed * 7919) * 2654435761 % 1000) as f32 / 500.0 - 1.0) * 0.7)
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// Output and gradients of `sum(layer(x) * r)` for a fixed weighting `r`.
    fn run(
        x: &Tensor,
        w: &Tensor,
        b: Option<&Tensor>,
        transposed: bool,
        k: Kernels,
    ) -> Result<(Tensor, candle_core::backprop::GradStore)> {
        let y = match transposed {
            true => Linear::from_tensors(w.clone(), b.cloned(), k).forward(x)?,
            false => {
                let b = b.expect("Conv1D has a bias").clone();
                Conv1D::from_tensors(w.clone(), b, k).forward(x)?
            }
        };
        let r = sample(y.dims(), 13);
        let grads = y.mul(&r)?.sum_all()?.backward()?;
        Ok((y, grads))
    }

    use gr1_testkit::max_abs_diff;

    #[test]
    fn trainable_linear_matches_the_composition_and_its_gradients() -> Result<()> {
        use candle_core::Var;
        // (leading dims of x, in, out), including one row and sizes that are not multiples of 16.
        for (lead, in_dim, out_dim) in [(vec![1], 1, 1), (vec![2, 7], 5, 3), (vec![3, 33], 40, 17)]
        {
            for (transposed, with_bias) in [(true, true), (true, false), (false, true)] {
                let mut xs = lead.clone();
                xs.push(in_dim);
                let x = Var::from_tensor(&sample(&xs, 1))?;
                let w_shape = if transposed {
                    [out_dim, in_dim]
                } else {
                    [in_dim, out_dim]
                };
                let w = Var::from_tensor(&sample(&w_shape, 2))?;
                let b = Var::from_tensor(&sample(&[out_dim], 3))?;
                let b = with_bias.then_some(b.as_tensor());
                let (y, g) = run(x.as_tensor(), w.as_tensor(), b, transposed, Kernels::FAST)?;
                let (y_ref, g_ref) =
                    run(x.as_tensor(), w.as_tensor(), b, transposed, Kernels::CANDLE)?;
                let what = format!("{lead:?} {in_dim}->{out_dim} transposed {transposed}");
                assert!(max_abs_diff(&y, &y_ref) < 1e-5, "{what}: output");
                let mut params = vec![x.as_tensor(), w.as_tensor()];
                params.extend(b);
                for (i, p) in params.into_iter().enumerate() {
                    let (got, want) =
                        (g.get(p).expect("gradient"), g_ref.get(p).expect("gradient"));
                    assert_eq!(got.dims(), p.dims(), "{what}: gradient {i} shape");
                    let d = max_abs_diff(got, want);
                    assert!(d < 1e-5, "{what}: gradient {i} differs by {d}");
                }
            }
        }
        Ok(())
    }

    #[test]
    fn trainable_linear_gives_no_gradient_to_a_constant_input() -> Result<()> {
        use candle_core::Var;
        let x = sample(&[4, 6], 1);
        let w = Var::from_tensor(&sample(&[3, 6], 2))?;
        let (_, g) = run(&x, w.as_tensor(), None, true, Kernels::FAST)?;
        assert!(g.get(&x).is_none(), "a frozen input got a gradient");
        // dW = sum over rows of r^T x, checked against a hand-made product.
        let y = Linear::from_tensors(w.as_tensor().clone(), None, Kernels::FAST).forward(&x)?;
        let r = sample(y.dims(), 13);
        let want = r.t()?.matmul(&x)?;
        assert!(max_abs_diff(g.get(w.as_tensor()).unwrap(), &want) < 1e-5);
        Ok(())
    }
}
