//! GR-1's causal transformer: the GPT-2 trunk of bytedance/GR-1@4a2e956:models/trajectory_gpt2.py,
//! a copy of transformers 4.5.1 `GPT2Model` with the position embedding removed.
//!
//! Differences from plain GPT-2, all kept here because the official checkpoints depend on them:
//! no `wpe` (the only position signal is GR-1's per-timestep embedding plus causal order), ReLU in
//! the MLP, `Conv1D` weights stored `(in, out)`, and masking by value -1e4: the causal rule
//! *replaces* future scores by -1e4, then the key mask `(1 - m) * -1e4` is *added*.
//! `wte` (`vocab_size = 1` rows) is loaded and kept for export but never used, since GR-1 always
//! passes `inputs_embeds`. The `attn.bias` / `attn.masked_bias` buffers are not parameters and are
//! not loaded.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::attention::{multi_head_self_attention, ScoreMask};
use crate::fused_block::{self, BlockSpec, LinearRef};
use crate::linear::Conv1D;
use crate::norm::LayerNorm;

/// The value GPT-2 writes into masked attention scores (`masked_bias`).
pub const MASKED_SCORE: f64 = -1e4;

/// Hyper-parameters of the trunk, named as in `transformers.GPT2Config`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gpt2Config {
    /// Hidden size H (GR-1: `embed_dim` 384).
    pub n_embd: usize,
    /// Number of blocks (12).
    pub n_layer: usize,
    /// Attention heads (12, head dim 32).
    pub n_head: usize,
    /// MLP width (GR-1 passes `4 * embed_dim` = 1536).
    pub n_inner: usize,
    /// MLP activation (GR-1: `relu`).
    pub activation_function: Activation,
    /// Dropout after each residual branch (0.1).
    pub resid_pdrop: f32,
    /// Dropout on attention probabilities (0.1).
    pub attn_pdrop: f32,
    /// Dropout on the input embeddings (GPT2Config default 0.1; GR-1 does not pass it).
    pub embd_pdrop: f32,
    /// LayerNorm epsilon of `ln_1`, `ln_2`, `ln_f` (1e-5).
    pub layer_norm_epsilon: f64,
    /// Size of the causal-mask buffer: the longest sequence the trunk accepts (1024).
    pub n_ctx: usize,
    /// Rows of the unused token embedding `wte` (GR-1: 1).
    pub vocab_size: usize,
}

impl Gpt2Config {
    /// The trunk of bytedance/GR-1 `logs/configs.json`: H 384, 12 layers, 12 heads, ReLU.
    pub fn gr1_calvin() -> Self {
        Self {
            n_embd: 384,
            n_layer: 12,
            n_head: 12,
            n_inner: 1536,
            activation_function: Activation::Relu,
            resid_pdrop: 0.1,
            attn_pdrop: 0.1,
            embd_pdrop: 0.1,
            layer_norm_epsilon: 1e-5,
            n_ctx: 1024,
            vocab_size: 1,
        }
    }

    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.n_embd / self.n_head
    }
}

/// `h.N.attn`: packed q|k|v projection and output projection.
#[derive(Debug, Clone)]
struct Attention {
    c_attn: Conv1D,
    c_proj: Conv1D,
    n_head: usize,
    attn_pdrop: f32,
    resid_pdrop: f32,
}

impl Attention {
    fn new(cfg: &Gpt2Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            c_attn: Conv1D::new(cfg.n_embd, 3 * cfg.n_embd, vb.pp("c_attn"))?,
            c_proj: Conv1D::new(cfg.n_embd, cfg.n_embd, vb.pp("c_proj"))?,
            n_head: cfg.n_head,
            attn_pdrop: cfg.attn_pdrop,
            resid_pdrop: cfg.resid_pdrop,
        })
    }

    fn forward(&self, xs: &Tensor, mask: &TrunkMask, train: bool) -> Result<Tensor> {
        let h = xs.dim(2)?;
        let qkv = self.c_attn.forward(xs)?; // (b, s, 3h)
        let scale = 1.0 / ((h / self.n_head) as f64).sqrt();
        let score_mask = ScoreMask {
            keep: Some(&mask.causal_keep),
            bias: Some(&mask.bias),
        };
        let attn_drop = train.then_some(self.attn_pdrop);
        let ys = multi_head_self_attention(&qkv, self.n_head, scale, score_mask, attn_drop)?;
        dropout(&self.c_proj.forward(&ys)?, self.resid_pdrop, train)
    }
}

/// `h.N.mlp`: `c_fc`, activation, `c_proj`.
#[derive(Debug, Clone)]
struct Mlp {
    c_fc: Conv1D,
    c_proj: Conv1D,
    act: Activation,
    resid_pdrop: f32,
}

impl Mlp {
    fn new(cfg: &Gpt2Config, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            c_fc: Conv1D::new(cfg.n_embd, cfg.n_inner, vb.pp("c_fc"))?,
            c_proj: Conv1D::new(cfg.n_inner, cfg.n_embd, vb.pp("c_proj"))?,
            act: cfg.activation_function,
            resid_pdrop: cfg.resid_pdrop,
        })
    }

    fn forward(&self, xs: &Tensor, train: bool) -> Result<Tensor> {
        let ys = self.act.apply(&self.c_fc.forward(xs)?)?;
        dropout(&self.c_proj.forward(&ys)?, self.resid_pdrop, train)
    }
}

/// One pre-LN block: `x + attn(ln_1(x))`, then `x + mlp(ln_2(x))`.
#[derive(Debug, Clone)]
struct Block {
    ln_1: LayerNorm,
    attn: Attention,
    ln_2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn new(cfg: &Gpt2Config, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.layer_norm_epsilon;
        Ok(Self {
            ln_1: LayerNorm::new(cfg.n_embd, eps, vb.pp("ln_1"))?,
            attn: Attention::new(cfg, vb.pp("attn"))?,
            ln_2: LayerNorm::new(cfg.n_embd, eps, vb.pp("ln_2"))?,
            mlp: Mlp::new(cfg, vb.pp("mlp"))?,
        })
    }

    /// The block layer by layer, each layer its own autograd node in training.
    fn forward_layers(&self, xs: &Tensor, mask: &TrunkMask, train: bool) -> Result<Tensor> {
        let xs = (xs + self.attn.forward(&self.ln_1.forward(xs)?, mask, train)?)?;
        &xs + self.mlp.forward(&self.ln_2.forward(&xs)?, train)?
    }

    /// In training on the CPU (f32, gr1's kernels) the block is one autograd node
    /// ([`crate::fused_block`], the dropout masks drawn in the same order); otherwise
    /// [`Self::forward_layers`]. Both give the same numbers.
    fn forward(&self, xs: &Tensor, mask: &TrunkMask, train: bool) -> Result<Tensor> {
        let spec = BlockSpec {
            ln_1: (self.ln_1.weight(), self.ln_1.bias()),
            ln_2: (self.ln_2.weight(), self.ln_2.bias()),
            eps: self.ln_1.eps(),
            qkv: LinearRef::from(&self.attn.c_attn),
            proj: LinearRef::from(&self.attn.c_proj),
            fc1: LinearRef::from(&self.mlp.c_fc),
            fc2: LinearRef::from(&self.mlp.c_proj),
            transposed: false,
            activation: self.mlp.act,
            heads: self.attn.n_head,
            scale: 1.0 / ((xs.dim(2)? / self.attn.n_head) as f64).sqrt(),
            mask: ScoreMask {
                keep: Some(&mask.causal_keep),
                bias: Some(&mask.bias),
            },
            attn_dropout: train.then_some(self.attn.attn_pdrop),
            resid_dropout: train.then_some(self.attn.resid_pdrop),
        };
        let same_dropout = self.attn.resid_pdrop == self.mlp.resid_pdrop;
        if same_dropout && self.ln_1.eps() == self.ln_2.eps() && fused_block::applies(&spec, xs) {
            return fused_block::forward(&spec, xs);
        }
        self.forward_layers(xs, mask, train)
    }
}

/// The score mask every layer applies, built once per forward pass.
#[derive(Debug, Clone)]
struct TrunkMask {
    /// `(s, s)`: 1 where key j <= query i.
    causal_keep: Tensor,
    /// `(b, 1, s, s)`: -1e4 on future keys (the replaced value) plus `(1 - m_j) * -1e4`.
    bias: Tensor,
}

impl TrunkMask {
    fn new(key_mask: &Tensor, dtype: DType) -> Result<Self> {
        let (b, s) = key_mask.dims2()?;
        let dev = key_mask.device();
        let keep: Vec<f32> = (0..s * s)
            .map(|ij| if ij % s <= ij / s { 1.0 } else { 0.0 })
            .collect();
        let causal_keep = Tensor::from_vec(keep, (s, s), dev)?.to_dtype(dtype)?;
        let causal_bias = causal_keep.affine(-MASKED_SCORE, MASKED_SCORE)?; // (1 - keep) * -1e4
        let key_bias = key_mask
            .to_dtype(dtype)?
            .affine(-MASKED_SCORE, MASKED_SCORE)?
            .reshape((b, 1, 1, s))?;
        let bias = key_bias.broadcast_add(&causal_bias)?;
        Ok(Self { causal_keep, bias })
    }
}

fn dropout(xs: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        crate::dropout::dropout(xs, p)
    } else {
        Ok(xs.clone())
    }
}

/// The GPT-2 trunk (`transformer.*` keys of a GR-1 checkpoint).
#[derive(Debug, Clone)]
pub struct CausalTransformer {
    wte: Tensor,
    h: Vec<Block>,
    ln_f: LayerNorm,
    cfg: Gpt2Config,
}

impl CausalTransformer {
    /// Loads `wte.weight`, `h.{0..n_layer}.*` and `ln_f.*` from `vb`.
    pub fn new(cfg: &Gpt2Config, vb: VarBuilder) -> Result<Self> {
        let wte = vb.pp("wte").get_with_hints(
            (cfg.vocab_size, cfg.n_embd),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let h = (0..cfg.n_layer)
            .map(|i| Block::new(cfg, vb.pp("h").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let ln_f = LayerNorm::new(cfg.n_embd, cfg.layer_norm_epsilon, vb.pp("ln_f"))?;
        Ok(Self {
            wte,
            h,
            ln_f,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the trunk was built with.
    pub fn config(&self) -> &Gpt2Config {
        &self.cfg
    }

    /// The unused token embedding, kept so an export writes back what was loaded.
    pub fn wte(&self) -> &Tensor {
        &self.wte
    }

    /// Runs the trunk on token embeddings and returns `last_hidden_state` (after `ln_f`).
    ///
    /// # Shapes
    /// `inputs_embeds` `(b, s, H)`; `key_mask` `(b, s)`, 1 for a token others may attend to,
    /// 0 for one they may not (padding, query tokens). Returns `(b, s, H)`.
    ///
    /// `train` turns dropout on.
    pub fn forward(
        &self,
        inputs_embeds: &Tensor,
        key_mask: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let (b, s, hidden) = inputs_embeds.dims3()?;
        if hidden != self.cfg.n_embd {
            candle_core::bail!(
                "trunk input width {hidden}, expected n_embd {}",
                self.cfg.n_embd
            )
        }
        if s > self.cfg.n_ctx {
            candle_core::bail!(
                "sequence of {s} tokens exceeds the causal buffer n_ctx = {}",
                self.cfg.n_ctx
            )
        }
        if key_mask.dims() != [b, s] {
            candle_core::bail!("key mask shape {:?}, expected ({b}, {s})", key_mask.dims())
        }
        let mask = TrunkMask::new(key_mask, inputs_embeds.dtype())?;
        let mut xs = dropout(inputs_embeds, self.cfg.embd_pdrop, train)?;
        for block in &self.h {
            xs = block.forward(&xs, &mask, train)?;
        }
        self.ln_f.forward(&xs)
    }
}
