//! GR-1's video-prediction decoder (spec section 5): from the \[OBS\] query outputs of a timestep
//! to the 196 patches of the future frame.
//!
//! bytedance/GR-1@4a2e956:models/gr1.py: `decoder_embed` on the 10 query outputs; 196 mask tokens
//! (`mask_token` + the fixed `decoder_pos_embed`) appended; `decoder_blocks` (2 timm ViT blocks,
//! 16 heads, `nn.LayerNorm` eps 1e-5, full bidirectional attention over the 206 tokens);
//! `decoder_norm`; `decoder_pred` to `patch^2 * 3` values; the last 196 tokens are the
//! prediction. The same decoder serves the hand camera. The official code hard-codes depth 2,
//! 16 heads, patch 16 and image 224; here they are config fields with those defaults.
//!
//! `decoder_pos_embed` is a fixed buffer (not trained). It is taken from the weights when present
//! (the official checkpoints store it) and otherwise computed with [`crate::sincos::sincos_2d`].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use gr1_transformer::{Kernels, LayerNorm, Linear, VitBlock, VitBlockConfig};
use serde::{Deserialize, Serialize};

use crate::sincos::sincos_2d;

/// Hyper-parameters of the decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VideoDecoderConfig {
    /// Token width H (384).
    pub hidden_size: usize,
    /// Decoder blocks (2).
    #[serde(default = "default_depth")]
    pub depth: usize,
    /// Attention heads per block (16).
    #[serde(default = "default_heads")]
    pub num_heads: usize,
    /// MLP ratio of the blocks (4).
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    /// LayerNorm epsilon of blocks and `decoder_norm` (1e-5).
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    /// Patch side in pixels (16).
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    /// Predicted image side in pixels (224).
    #[serde(default = "default_image")]
    pub image_size: usize,
    /// Channels per predicted pixel (3).
    #[serde(default = "default_channels")]
    pub channels: usize,
}

fn default_depth() -> usize {
    2
}
fn default_heads() -> usize {
    16
}
fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_eps() -> f64 {
    1e-5
}
fn default_patch() -> usize {
    16
}
fn default_image() -> usize {
    224
}
fn default_channels() -> usize {
    3
}

impl VideoDecoderConfig {
    /// The official decoder for hidden size `h`.
    pub fn for_hidden(h: usize) -> Self {
        Self {
            hidden_size: h,
            depth: default_depth(),
            num_heads: default_heads(),
            mlp_ratio: default_mlp_ratio(),
            layer_norm_eps: default_eps(),
            patch_size: default_patch(),
            image_size: default_image(),
            channels: default_channels(),
        }
    }

    /// Patches per side (14).
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Predicted patches per frame (196).
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Values per predicted patch (`patch^2 * channels` = 768).
    pub fn patch_values(&self) -> usize {
        self.patch_size * self.patch_size * self.channels
    }
}

/// The decoder.
#[derive(Debug, Clone)]
pub struct VideoDecoder {
    decoder_embed: Linear,
    mask_token: Tensor,
    decoder_pos_embed: Tensor,
    decoder_blocks: Vec<VitBlock>,
    decoder_norm: LayerNorm,
    decoder_pred: Linear,
    cfg: VideoDecoderConfig,
}

impl VideoDecoder {
    /// Loads the decoder from `vb` positioned at the GR-1 root.
    pub fn new(cfg: &VideoDecoderConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let n = cfg.num_patches();
        let decoder_pos_embed = if vb.contains_tensor("decoder_pos_embed") {
            vb.get((1, n, h), "decoder_pos_embed")?
        } else {
            sincos_2d(h, cfg.grid(), vb.device())?.to_dtype(vb.dtype())?
        };
        let block = VitBlockConfig {
            dim: h,
            num_heads: cfg.num_heads,
            mlp_ratio: cfg.mlp_ratio,
            qkv_bias: true,
            layer_norm_eps: cfg.layer_norm_eps,
        };
        Ok(Self {
            decoder_embed: Linear::new(h, h, k, vb.pp("decoder_embed"))?,
            mask_token: vb.get_with_hints((1, 1, 1, h), "mask_token", Init::Const(0.0))?,
            decoder_pos_embed,
            decoder_blocks: (0..cfg.depth)
                .map(|i| VitBlock::new(&block, k, vb.pp("decoder_blocks").pp(i)))
                .collect::<Result<Vec<_>>>()?,
            decoder_norm: LayerNorm::new(h, cfg.layer_norm_eps, k, vb.pp("decoder_norm"))?,
            decoder_pred: Linear::new(h, cfg.patch_values(), k, vb.pp("decoder_pred"))?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the decoder was built with.
    pub fn config(&self) -> &VideoDecoderConfig {
        &self.cfg
    }

    /// The fixed positional table of the mask tokens, `(1, num_patches, H)`.
    pub fn decoder_pos_embed(&self) -> &Tensor {
        &self.decoder_pos_embed
    }

    /// Query outputs `(b, l, q, H)` -> predicted patches `(b, l, num_patches, patch_values)`.
    pub fn forward(&self, query_outputs: &Tensor) -> Result<Tensor> {
        let (b, l, q, h) = query_outputs.dims4()?;
        let n = self.cfg.num_patches();
        let queries = self
            .decoder_embed
            .forward(query_outputs)?
            .reshape((b * l, q, h))?;
        // The mask tokens are the same in every frame: the first block takes them once.
        let mask_tokens = self
            .mask_token
            .reshape((1, h))?
            .broadcast_add(&self.decoder_pos_embed.reshape((n, h))?)?;
        let mut xs = match self.decoder_blocks.first() {
            Some(first) => first.forward_with_shared_tail(&queries, &mask_tokens)?,
            None => Tensor::cat(
                &[
                    &queries,
                    &mask_tokens.unsqueeze(0)?.broadcast_as((b * l, n, h))?,
                ],
                1,
            )?,
        };
        for block in self.decoder_blocks.iter().skip(1) {
            xs = block.forward(&xs)?;
        }
        let xs = self.decoder_norm.forward(&xs.narrow(1, q, n)?)?;
        self.decoder_pred
            .forward(&xs)?
            .reshape((b, l, n, self.cfg.patch_values()))
    }
}
