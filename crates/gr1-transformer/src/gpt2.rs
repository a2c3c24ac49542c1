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
use gr1_kernels::{BlockActivation, Dropout, DropoutStream, Kernels};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::attention::{multi_head_self_attention, ScoreMask};
use crate::linear::Conv1D;
use crate::norm::LayerNorm;

/// The value GPT-2 writes into masked attention scores (`masked_bias`).
pub const MASKED_SCORE: f64 = -1e4;

/// Hyper-parameters of the trunk, named as in `transformers.GPT2Config`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    kernels: Kernels,
}

impl Attention {
    fn new(cfg: &Gpt2Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            c_attn: Conv1D::new(cfg.n_embd, 3 * cfg.n_embd, k, vb.pp("c_attn"))?,
            c_proj: Conv1D::new(cfg.n_embd, cfg.n_embd, k, vb.pp("c_proj"))?,
            n_head: cfg.n_head,
            attn_pdrop: cfg.attn_pdrop,
            resid_pdrop: cfg.resid_pdrop,
            kernels: k,
        })
    }

    fn forward(
        &self,
        xs: &Tensor,
        mask: &TrunkMask,
        train: Option<&DropoutStream>,
    ) -> Result<Tensor> {
        let h = xs.dim(2)?;
        let qkv = self.c_attn.forward(xs)?; // (b, s, 3h)
        let scale = 1.0 / ((h / self.n_head) as f64).sqrt();
        let attn_drop = train.map(|stream| Dropout::new(self.attn_pdrop, stream));
        let mask = mask.score_mask();
        let ys =
            multi_head_self_attention(&qkv, self.n_head, scale, mask, attn_drop, self.kernels)?;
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
    kernels: Kernels,
}

impl Mlp {
    fn new(cfg: &Gpt2Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            c_fc: Conv1D::new(cfg.n_embd, cfg.n_inner, k, vb.pp("c_fc"))?,
            c_proj: Conv1D::new(cfg.n_inner, cfg.n_embd, k, vb.pp("c_proj"))?,
            act: cfg.activation_function,
            resid_pdrop: cfg.resid_pdrop,
            kernels: k,
        })
    }

    fn forward(&self, xs: &Tensor, train: Option<&DropoutStream>) -> Result<Tensor> {
        let ys = self.act.apply(&self.c_fc.forward(xs)?, self.kernels)?;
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
    kernels: Kernels,
}

impl Block {
    fn new(cfg: &Gpt2Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let eps = cfg.layer_norm_epsilon;
        Ok(Self {
            ln_1: LayerNorm::new(cfg.n_embd, eps, k, vb.pp("ln_1"))?,
            attn: Attention::new(cfg, k, vb.pp("attn"))?,
            ln_2: LayerNorm::new(cfg.n_embd, eps, k, vb.pp("ln_2"))?,
            mlp: Mlp::new(cfg, k, vb.pp("mlp"))?,
            kernels: k,
        })
    }

    /// The block layer by layer.
    fn forward_layers(
        &self,
        xs: &Tensor,
        mask: &TrunkMask,
        train: Option<&DropoutStream>,
    ) -> Result<Tensor> {
        let xs = (xs + self.attn.forward(&self.ln_1.forward(xs)?, mask, train)?)?;
        &xs + self.mlp.forward(&self.ln_2.forward(&xs)?, train)?
    }

    /// [`Self::forward_layers`], or in training on the CPU (f32, gr1's kernels) the same as one
    /// autograd node ([`gr1_kernels::block`], the dropout masks drawn in the same order), bit
    /// for bit.
    fn forward(
        &self,
        xs: &Tensor,
        mask: &TrunkMask,
        train: Option<&DropoutStream>,
    ) -> Result<Tensor> {
        if let Some(ys) = gr1_kernels::block(self.kernels, &self.spec(xs, mask)?, xs, train) {
            return ys;
        }
        self.forward_layers(xs, mask, train)
    }

    /// The block's parameters as gr1's block node takes them.
    fn spec<'a>(&'a self, xs: &Tensor, mask: &'a TrunkMask) -> Result<gr1_kernels::Block<'a>> {
        let activation = match self.mlp.act {
            Activation::Relu => Some(BlockActivation::Relu),
            Activation::Gelu => Some(BlockActivation::Gelu),
            _ => None,
        };
        Ok(gr1_kernels::Block {
            ln_1: self.ln_1.kernel_args(),
            ln_2: self.ln_2.kernel_args(),
            qkv: self.attn.c_attn.kernel_args(),
            proj: self.attn.c_proj.kernel_args(),
            fc1: self.mlp.c_fc.kernel_args(),
            fc2: self.mlp.c_proj.kernel_args(),
            transposed: false,
            activation,
            heads: self.attn.n_head,
            scale: 1.0 / ((xs.dim(2)? / self.attn.n_head) as f64).sqrt(),
            mask: mask.score_mask(),
            attn_dropout: self.attn.attn_pdrop,
            resid_dropout: (self.attn.resid_pdrop, self.mlp.resid_pdrop),
        })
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

    fn score_mask(&self) -> ScoreMask<'_> {
        ScoreMask {
            keep: Some(&self.causal_keep),
            bias: Some(&self.bias),
        }
    }
}

/// Inverted dropout with probability `p` in training (masks from the step's stream).
fn dropout(xs: &Tensor, p: f32, train: Option<&DropoutStream>) -> Result<Tensor> {
    match train {
        Some(stream) if p > 0.0 => stream.dropout(xs, p),
        _ => Ok(xs.clone()),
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
    pub fn new(cfg: &Gpt2Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let wte = vb.pp("wte").get_with_hints(
            (cfg.vocab_size, cfg.n_embd),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        )?;
        let h = (0..cfg.n_layer)
            .map(|i| Block::new(cfg, k, vb.pp("h").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let ln_f = LayerNorm::new(cfg.n_embd, cfg.layer_norm_epsilon, k, vb.pp("ln_f"))?;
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
    /// `train` is the step's dropout stream in training (dropout on), None at inference.
    pub fn forward(
        &self,
        inputs_embeds: &Tensor,
        key_mask: &Tensor,
        train: Option<&DropoutStream>,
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

    /// [`Self::forward`] in training with every block layer by layer (the reference of the
    /// fused blocks' test).
    #[cfg(test)]
    fn forward_layers(
        &self,
        inputs_embeds: &Tensor,
        key_mask: &Tensor,
        train: &DropoutStream,
    ) -> Result<Tensor> {
        let mask = TrunkMask::new(key_mask, inputs_embeds.dtype())?;
        let mut xs = dropout(inputs_embeds, self.cfg.embd_pdrop, Some(train))?;
        for block in &self.h {
            xs = block.forward_layers(&xs, &mask, Some(train))?;
        }
        self.ln_f.forward(&xs)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor, Var};
    use candle_nn::{VarBuilder, VarMap};
    use gr1_testkit::{assert_same, outputs_and_grads, values};

    use super::*;
    use crate::TokenLayout;

    fn calls() -> usize {
        gr1_kernels::blocks_applied()
    }

    /// The GPT-2 trunk in training (dropout on, causal and padding masks): fused and layer by
    /// layer give the same outputs and gradients bit for bit, and draw the same masks.
    #[test]
    fn fused_gpt2_trunk_equals_the_per_layer_nodes_bit_for_bit() {
        let dev = Device::Cpu;
        let cfg = Gpt2Config {
            n_embd: 32,
            n_layer: 2,
            n_head: 4,
            n_inner: 64,
            ..Gpt2Config::gr1_calvin()
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let trunk = CausalTransformer::new(&cfg, Kernels::FAST, vb.pp("transformer")).unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if name.contains("ln_") || name.ends_with("bias") {
                let t = Tensor::randn(0f32, 0.5, var.dims(), &dev).unwrap();
                var.set(&(var.as_tensor() + t).unwrap()).unwrap();
            }
        }
        let layout = TokenLayout::evaluation(9, true);
        let key_mask = layout
            .key_mask(&Tensor::new(&[[1u8, 1], [1, 0]], &dev).unwrap(), DType::F32)
            .unwrap();
        let s = 2 * layout.tokens_per_step();
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, s, 32), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (2, s, 32), &dev).unwrap();
        let run = |layers_only: bool| {
            let stream = DropoutStream::new(17);
            let h = if layers_only {
                trunk.forward_layers(x.as_tensor(), &key_mask, &stream)
            } else {
                trunk.forward(x.as_tensor(), &key_mask, Some(&stream))
            };
            outputs_and_grads(&h.unwrap(), &r, &x, &varmap)
        };
        let before = calls();
        let fused = run(false);
        assert_eq!(calls(), before + 2, "both blocks ran fused");
        let layers = run(true);
        assert_eq!(calls(), before + 2);
        assert_eq!(fused.len(), 2 + 2 * 12 + 2, "blocks and ln_f");
        assert_same(&fused, &layers);
        // Dropout is on: another mask stream gives another result.
        let stream = DropoutStream::new(18);
        let other = trunk
            .forward(x.as_tensor(), &key_mask, Some(&stream))
            .unwrap();
        assert_ne!(values(&other), fused[0].1);
    }
}
