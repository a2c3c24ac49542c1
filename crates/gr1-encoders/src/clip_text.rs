//! The frozen CLIP text encoder of GR-1, in OpenAI's key layout.
//!
//! GR-1 calls `clip.load("ViT-B/32")` (openai/CLIP@d05afc4:clip/model.py) and uses only
//! `encode_text`: token embedding + positional embedding, a causal pre-LN transformer with
//! `nn.MultiheadAttention` (`in_proj_weight` = q|k|v rows) and QuickGELU MLPs, `ln_final`, the
//! row at the end-of-text token (the largest id, so `argmax`), times `text_projection`
//! (stored `(width, embed_dim)`, applied as `x @ P`). GR-1 then divides by `norm + 1e-6`
//! ([`normalize_text_features`]). Keys, relative to `model_clip.`: `token_embedding.weight`,
//! `positional_embedding`, `transformer.resblocks.N.{ln_1, attn.in_proj_weight, attn.in_proj_bias,
//! attn.out_proj, ln_2, mlp.c_fc, mlp.c_proj}`, `ln_final`, `text_projection`.
//!
//! Deviation: the official run keeps CLIP in fp16 on CUDA; this port computes in the dtype of the
//! weights it is given (f32 by default), so features differ from a CUDA run by fp16 rounding.

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_transformer::attention::{multi_head_attention, ScoreMask};
use gr1_transformer::{Activation, Kernels, LayerNorm, Linear};
use serde::{Deserialize, Serialize};

/// OpenAI CLIP's text-side constructor arguments (`clip.model.CLIP`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClipTextConfig {
    /// Width of the projected feature (512 for ViT-B/32; `lang_feat_dim` in GR-1).
    pub embed_dim: usize,
    /// Token positions (77).
    pub context_length: usize,
    /// BPE vocabulary size (49408).
    pub vocab_size: usize,
    /// Transformer width (512).
    pub transformer_width: usize,
    /// Attention heads (8).
    pub transformer_heads: usize,
    /// Residual blocks (12).
    pub transformer_layers: usize,
    /// LayerNorm epsilon (1e-5).
    #[serde(default = "default_clip_eps")]
    pub layer_norm_eps: f64,
}

fn default_clip_eps() -> f64 {
    1e-5
}

impl ClipTextConfig {
    /// OpenAI CLIP ViT-B/32, the text tower GR-1 uses.
    pub fn vit_b_32() -> Self {
        Self {
            embed_dim: 512,
            context_length: 77,
            vocab_size: 49408,
            transformer_width: 512,
            transformer_heads: 8,
            transformer_layers: 12,
            layer_norm_eps: 1e-5,
        }
    }
}

#[derive(Debug, Clone)]
struct ResidualAttentionBlock {
    ln_1: LayerNorm,
    in_proj: Linear,
    out_proj: Linear,
    ln_2: LayerNorm,
    c_fc: Linear,
    c_proj: Linear,
    heads: usize,
    kernels: Kernels,
}

impl ResidualAttentionBlock {
    fn new(cfg: &ClipTextConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let w = cfg.transformer_width;
        let attn = vb.pp("attn");
        let in_w = attn.get((3 * w, w), "in_proj_weight")?;
        let in_b = attn.get(3 * w, "in_proj_bias")?;
        Ok(Self {
            ln_1: LayerNorm::new(w, cfg.layer_norm_eps, k, vb.pp("ln_1"))?,
            in_proj: Linear::from_tensors(in_w, Some(in_b), k),
            out_proj: Linear::new(w, w, k, attn.pp("out_proj"))?,
            ln_2: LayerNorm::new(w, cfg.layer_norm_eps, k, vb.pp("ln_2"))?,
            c_fc: Linear::new(w, 4 * w, k, vb.pp("mlp").pp("c_fc"))?,
            c_proj: Linear::new(4 * w, w, k, vb.pp("mlp").pp("c_proj"))?,
            heads: cfg.transformer_heads,
            kernels: k,
        })
    }

    fn forward(&self, xs: &Tensor, causal_bias: &Tensor) -> Result<Tensor> {
        let w = xs.dim(2)?;
        let qkv = self.in_proj.forward(&self.ln_1.forward(xs)?)?;
        let (q, k, v) = (
            qkv.narrow(2, 0, w)?,
            qkv.narrow(2, w, w)?,
            qkv.narrow(2, 2 * w, w)?,
        );
        let scale = ((w / self.heads) as f64).powf(-0.5);
        let mask = ScoreMask {
            keep: None,
            bias: Some(causal_bias),
        };
        let attn = multi_head_attention(&q, &k, &v, self.heads, scale, mask, None, self.kernels)?;
        let xs = (xs + self.out_proj.forward(&attn)?)?;
        let hidden = self.c_fc.forward(&self.ln_2.forward(&xs)?)?;
        let hidden = Activation::QuickGelu.apply(&hidden, self.kernels)?;
        &xs + self.c_proj.forward(&hidden)?
    }
}

/// `model_clip.encode_text` of GR-1 (OpenAI CLIP text tower).
#[derive(Debug, Clone)]
pub struct ClipTextEncoder {
    token_embedding: Tensor,
    positional_embedding: Tensor,
    resblocks: Vec<ResidualAttentionBlock>,
    ln_final: LayerNorm,
    text_projection: Tensor,
    cfg: ClipTextConfig,
}

impl ClipTextEncoder {
    /// Loads the text tower from `vb` positioned at the CLIP root (GR-1: `model_clip`).
    pub fn new(cfg: &ClipTextConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let w = cfg.transformer_width;
        let token_embedding = vb
            .pp("token_embedding")
            .get((cfg.vocab_size, w), "weight")?;
        let positional_embedding = vb.get((cfg.context_length, w), "positional_embedding")?;
        let resblocks = (0..cfg.transformer_layers)
            .map(|i| {
                ResidualAttentionBlock::new(cfg, k, vb.pp("transformer").pp("resblocks").pp(i))
            })
            .collect::<Result<Vec<_>>>()?;
        let ln_final = LayerNorm::new(w, cfg.layer_norm_eps, k, vb.pp("ln_final"))?;
        let text_projection = vb.get((w, cfg.embed_dim), "text_projection")?;
        Ok(Self {
            token_embedding,
            positional_embedding,
            resblocks,
            ln_final,
            text_projection,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the encoder was built with.
    pub fn config(&self) -> &ClipTextConfig {
        &self.cfg
    }

    /// `encode_text`: token ids `(b, n)` with `n <= context_length` (any integer dtype) ->
    /// projected, un-normalised features `(b, embed_dim)`, pooled at the first occurrence of
    /// each row's largest id (the end-of-text token).
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let (b, n) = ids.dims2()?;
        if n > self.cfg.context_length {
            candle_core::bail!(
                "{n} token positions, the text encoder has {}",
                self.cfg.context_length
            )
        }
        let ids = ids.to_dtype(DType::I64)?;
        let rows: Vec<Vec<i64>> = ids.to_vec2()?;
        for row in &rows {
            if let Some(bad) = row
                .iter()
                .find(|&&t| t < 0 || t as usize >= self.cfg.vocab_size)
            {
                candle_core::bail!(
                    "token id {bad} outside the vocabulary of {}",
                    self.cfg.vocab_size
                )
            }
        }
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let w = self.cfg.transformer_width;
        let xs = self
            .token_embedding
            .index_select(&flat, 0)?
            .reshape((b, n, w))?;
        let xs = xs.broadcast_add(&self.positional_embedding.narrow(0, 0, n)?)?;
        let causal_bias = causal_bias(n, xs.dtype(), xs.device())?;
        let mut xs = xs;
        for block in &self.resblocks {
            xs = block.forward(&xs, &causal_bias)?;
        }
        let xs = self.ln_final.forward(&xs)?;
        let eot: Vec<u32> = rows
            .iter()
            .enumerate()
            .map(|(i, row)| (i * n + first_argmax(row)) as u32)
            .collect();
        let eot = Tensor::from_vec(eot, b, xs.device())?;
        let pooled = xs.reshape((b * n, w))?.index_select(&eot, 0)?;
        pooled.matmul(&self.text_projection)
    }
}

/// GR-1's post-processing of the text feature: `e / (||e||_2 + 1e-6)` over the last dimension.
pub fn normalize_text_features(features: &Tensor) -> Result<Tensor> {
    let norm = features
        .sqr()?
        .sum_keepdim(candle_core::D::Minus1)?
        .sqrt()?;
    features.broadcast_div(&(norm + 1e-6)?)
}

fn first_argmax(row: &[i64]) -> usize {
    let mut best = 0;
    for (i, &t) in row.iter().enumerate() {
        if t > row[best] {
            best = i;
        }
    }
    best
}

/// `(n, n)` additive causal mask: 0 on and below the diagonal, -inf above (OpenAI's
/// `build_attention_mask`).
fn causal_bias(n: usize, dtype: DType, dev: &candle_core::Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..n * n)
        .map(|ij| {
            if ij % n > ij / n {
                f32::NEG_INFINITY
            } else {
                0.0
            }
        })
        .collect();
    Tensor::from_vec(v, (n, n), dev)?.to_dtype(dtype)
}

impl Module for ClipTextEncoder {
    fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        ClipTextEncoder::forward(self, ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pooling_picks_the_first_end_of_text() {
        assert_eq!(first_argmax(&[49406, 320, 49407, 49407, 0]), 2);
        assert_eq!(first_argmax(&[49406, 320, 1125, 49407, 0, 0]), 3);
        assert_eq!(first_argmax(&[0, 0]), 0);
    }
}
