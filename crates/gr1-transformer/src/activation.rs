//! The activations GR-1's components use, selectable by name in configs.

use candle_core::{Result, Tensor};
use gr1_kernels::Kernels;
use serde::{Deserialize, Serialize};

/// An element-wise activation function.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `max(x, 0)`: GR-1's GPT-2 MLP (`activation_function: "relu"`).
    Relu,
    /// Exact GELU, `x * Phi(x)` with the error function: `torch.nn.GELU()` in the MAE ViT, the
    /// video decoder and the perceiver feed-forward.
    Gelu,
    /// The tanh approximation of GELU (GPT-2's default `gelu_new`).
    GeluNew,
    /// `x * sigmoid(1.702 x)`: OpenAI CLIP's `QuickGELU`.
    QuickGelu,
}

impl Activation {
    /// Applies the activation, with gr1's kernel where `k` and the tensor allow it.
    pub fn apply(self, xs: &Tensor, k: Kernels) -> Result<Tensor> {
        match self {
            Self::Relu => gr1_kernels::relu(k, xs).unwrap_or_else(|| xs.relu()),
            Self::Gelu => gr1_kernels::gelu(k, xs).unwrap_or_else(|| xs.gelu_erf()),
            Self::GeluNew => xs.gelu(),
            Self::QuickGelu => gr1_kernels::quick_gelu(k, xs)
                .unwrap_or_else(|| xs.mul(&candle_nn::ops::sigmoid(&(xs * 1.702)?)?)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// gr1's kernels and candle's composition agree on every activation, and a tracked
    /// input keeps its gradient on both.
    #[test]
    fn kernels_and_composition_agree() -> Result<()> {
        let x = Var::from_vec(gr1_testkit::ramp(37, 1, 6.0), 37, &Device::Cpu)?;
        for act in [
            Activation::Relu,
            Activation::Gelu,
            Activation::GeluNew,
            Activation::QuickGelu,
        ] {
            for tracked in [false, true] {
                let xs = if tracked {
                    x.as_tensor().clone()
                } else {
                    x.as_tensor().detach()
                };
                let (fast, candle) = (
                    act.apply(&xs, Kernels::FAST)?,
                    act.apply(&xs, Kernels::CANDLE)?,
                );
                let diff = gr1_testkit::max_abs_diff(&fast, &candle);
                assert!(diff < 1e-5, "{act:?} tracked {tracked}: {diff}");
                if tracked {
                    let g = fast.sum_all()?.backward()?;
                    assert!(g.get(x.as_tensor()).is_some(), "{act:?}: no gradient");
                }
            }
        }
        // ReLU: gr1's kernel gives candle's bits, and candle's derivative on a tracked input.
        let v = Tensor::new(&[-1f32, -0.0, 0.0, 2.0], &Device::Cpu)?;
        assert_eq!(
            gr1_testkit::bits(&Activation::Relu.apply(&v, Kernels::FAST)?),
            gr1_testkit::bits(&v.relu()?)
        );
        let t = Var::from_vec(vec![-1f32, 2.0], 2, &Device::Cpu)?;
        let g = Activation::Relu
            .apply(t.as_tensor(), Kernels::FAST)?
            .sum_all()?
            .backward()?;
        assert_eq!(g.get(t.as_tensor()).unwrap().to_vec1::<f32>()?, [0.0, 1.0]);
        Ok(())
    }
}
