//! The activations GR-1's components use, selectable by name in configs.

use candle_core::{Result, Tensor};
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
    /// Applies the activation.
    pub fn apply(self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Self::Relu => crate::kernels::relu(xs),
            Self::Gelu => crate::kernels::gelu(xs),
            Self::GeluNew => xs.gelu(),
            Self::QuickGelu => crate::kernels::quick_gelu(xs),
        }
    }
}
