//! The pre-norm ViT block of timm, as copied into bytedance/GR-1@4a2e956:models/vision_transformer.py.
//!
//! One block type serves the MAE image encoder (ViT-B/16, LayerNorm eps 1e-6) and GR-1's video
//! decoder (16 heads, plain `nn.LayerNorm`, eps 1e-5). Keys: `norm1`, `attn.qkv`, `attn.proj`,
//! `norm2`, `mlp.fc1`, `mlp.fc2`. Attention is bidirectional with no mask; there is no dropout
//! or drop-path in any configuration GR-1 uses.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::attention::{multi_head_self_attention, ScoreMask};
use crate::fused_block::{self, BlockSpec, LinearRef};
use crate::linear::Linear;
use crate::norm::LayerNorm;

/// Hyper-parameters of one ViT block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitBlockConfig {
    /// Token width.
    pub dim: usize,
    /// Attention heads (head dim = `dim / num_heads`, scale `head_dim^-0.5`).
    pub num_heads: usize,
    /// MLP width as a multiple of `dim` (4).
    pub mlp_ratio: f64,
    /// Whether `attn.qkv` has a bias (true in GR-1's uses).
    pub qkv_bias: bool,
    /// LayerNorm epsilon of `norm1` and `norm2`.
    pub layer_norm_eps: f64,
}

impl VitBlockConfig {
    /// MLP hidden width, `int(dim * mlp_ratio)` as timm computes it.
    pub fn mlp_hidden(&self) -> usize {
        (self.dim as f64 * self.mlp_ratio) as usize
    }
}

/// timm `Attention`: packed `qkv` (q|k|v blocks, each head-major) and `proj`.
#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    fn new(cfg: &VitBlockConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: Linear::with_bias(cfg.dim, 3 * cfg.dim, cfg.qkv_bias, vb.pp("qkv"))?,
            proj: Linear::new(cfg.dim, cfg.dim, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((cfg.dim / cfg.num_heads) as f64).powf(-0.5),
        })
    }
}

impl Module for Attention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(xs)?; // (b, n, 3c)
        let ys = multi_head_self_attention(
            &qkv,
            self.num_heads,
            self.scale,
            ScoreMask::default(),
            None,
        )?;
        self.proj.forward(&ys)
    }
}

/// A timm ViT block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))` with exact GELU.
#[derive(Debug, Clone)]
pub struct VitBlock {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl VitBlock {
    /// Loads one block from `vb` (e.g. `blocks.3` or `decoder_blocks.0`).
    pub fn new(cfg: &VitBlockConfig, vb: VarBuilder) -> Result<Self> {
        let hidden = cfg.mlp_hidden();
        Ok(Self {
            norm1: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp("norm1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            norm2: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp("norm2"))?,
            fc1: Linear::new(cfg.dim, hidden, vb.pp("mlp").pp("fc1"))?,
            fc2: Linear::new(hidden, cfg.dim, vb.pp("mlp").pp("fc2"))?,
        })
    }
}

impl VitBlock {
    /// The block layer by layer, each layer its own autograd node in training.
    pub fn forward_layers(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = (xs + self.attn.forward(&self.norm1.forward(xs)?)?)?;
        let hidden = Activation::Gelu.apply(&self.fc1.forward(&self.norm2.forward(&xs)?)?)?;
        &xs + self.fc2.forward(&hidden)?
    }

    fn spec(&self) -> BlockSpec<'_> {
        BlockSpec {
            ln_1: (self.norm1.weight(), self.norm1.bias()),
            ln_2: (self.norm2.weight(), self.norm2.bias()),
            eps: self.norm1.eps(),
            qkv: LinearRef::from(&self.attn.qkv),
            proj: LinearRef::from(&self.attn.proj),
            fc1: LinearRef::from(&self.fc1),
            fc2: LinearRef::from(&self.fc2),
            transposed: true,
            activation: Activation::Gelu,
            heads: self.attn.num_heads,
            scale: self.attn.scale,
            mask: ScoreMask::default(),
            attn_dropout: None,
            resid_dropout: None,
        }
    }
}

impl VitBlock {
    /// The block on `[head; tail]`: `head` `(b, q, dim)` and one `tail` `(n, dim)` repeated for
    /// every batch element (the video decoders' mask tokens). In training on the CPU the
    /// tail's `norm1` and q|k|v projection run once rather than `b` times
    /// ([`crate::fused_block`]); otherwise it is [`Module::forward`] on the concatenation.
    pub fn forward_with_shared_tail(&self, head: &Tensor, tail: &Tensor) -> Result<Tensor> {
        let spec = self.spec();
        if self.norm1.eps() == self.norm2.eps()
            && fused_block::applies(&spec, head)
            && crate::kernels::fast_f32_cpu(&[tail])
        {
            return fused_block::forward_shared_tail(&spec, head, tail);
        }
        let (b, _, _) = head.dims3()?;
        let (n, c) = tail.dims2()?;
        self.forward(&Tensor::cat(
            &[head, &tail.unsqueeze(0)?.broadcast_as((b, n, c))?],
            1,
        )?)
    }
}

impl Module for VitBlock {
    /// `(b, n, dim)` -> `(b, n, dim)`. In training on the CPU (f32, gr1's kernels) the block
    /// is one autograd node ([`crate::fused_block`]); otherwise [`VitBlock::forward_layers`].
    /// Both give the same numbers.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let spec = self.spec();
        if self.norm1.eps() == self.norm2.eps() && fused_block::applies(&spec, xs) {
            return fused_block::forward(&spec, xs);
        }
        self.forward_layers(xs)
    }
}
