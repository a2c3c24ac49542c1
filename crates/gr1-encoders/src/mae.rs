//! The frozen MAE ViT-B/16 image encoder of GR-1, in the timm key layout.
//!
//! bytedance/GR-1@4a2e956:models/vision_transformer.py `vit_base(16, num_classes=0)`, loaded from
//! facebookresearch/mae's `mae_pretrain_vit_base.pth` (`model` entry). A Conv2d patch embedding
//! (implemented as one matrix product over `(c, py, px)`-ordered patch pixels, which is the same
//! map), `[CLS]` + 196 patches + `pos_embed`, 12 pre-norm blocks with LayerNorm eps 1e-6 and exact
//! GELU, a final `norm` over all tokens. GR-1 takes both the CLS token and the patch tokens
//! *after* the final norm. Keys: `cls_token`, `pos_embed`, `patch_embed.proj.{weight,bias}`,
//! `blocks.N.*` ([`gr1_transformer::VitBlock`]), `norm.{weight,bias}`.
//!
//! Only inputs of exactly `img_size` are accepted: the official `interpolate_pos_encoding` is an
//! identity there, and GR-1 always resizes to 224.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_transformer::{Kernels, LayerNorm, Linear, VitBlock, VitBlockConfig};
use serde::{Deserialize, Serialize};

/// Constructor arguments of the MAE ViT encoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaeConfig {
    /// Input side in pixels (224).
    pub img_size: usize,
    /// Patch side in pixels (16).
    pub patch_size: usize,
    /// Input channels (3).
    #[serde(default = "default_in_chans")]
    pub in_chans: usize,
    /// Token width (768; GR-1's `img_feat_dim` and `patch_feat_dim`).
    pub embed_dim: usize,
    /// Blocks (12).
    pub depth: usize,
    /// Attention heads (12).
    pub num_heads: usize,
    /// MLP width as a multiple of `embed_dim` (4).
    pub mlp_ratio: f64,
    /// Bias on `qkv` (true).
    pub qkv_bias: bool,
    /// LayerNorm epsilon (1e-6 in `vit_base`).
    pub layer_norm_eps: f64,
}

fn default_in_chans() -> usize {
    3
}

impl MaeConfig {
    /// ViT-B/16 as MAE pre-trains it and GR-1 loads it.
    pub fn vit_base_patch16() -> Self {
        Self {
            img_size: 224,
            patch_size: 16,
            in_chans: 3,
            embed_dim: 768,
            depth: 12,
            num_heads: 12,
            mlp_ratio: 4.0,
            qkv_bias: true,
            layer_norm_eps: 1e-6,
        }
    }

    /// Patches per side (14).
    pub fn grid(&self) -> usize {
        self.img_size / self.patch_size
    }

    /// Patch tokens per image (196).
    pub fn num_patches(&self) -> usize {
        self.grid() * self.grid()
    }

    fn block(&self) -> VitBlockConfig {
        VitBlockConfig {
            dim: self.embed_dim,
            num_heads: self.num_heads,
            mlp_ratio: self.mlp_ratio,
            qkv_bias: self.qkv_bias,
            layer_norm_eps: self.layer_norm_eps,
        }
    }
}

/// What the MAE encoder returns for a batch of images.
#[derive(Debug, Clone)]
pub struct MaeFeatures {
    /// `(n, embed_dim)`: token 0 after the final norm.
    pub cls: Tensor,
    /// `(n, num_patches, embed_dim)`: tokens 1.. after the final norm, row-major patch order.
    pub patches: Tensor,
}

/// GR-1's `model_mae`.
#[derive(Debug, Clone)]
pub struct MaeImageEncoder {
    patch_proj: Linear,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<VitBlock>,
    norm: LayerNorm,
    cfg: MaeConfig,
}

impl MaeImageEncoder {
    /// Loads the encoder from `vb` positioned at its root (GR-1: `model_mae`).
    pub fn new(cfg: &MaeConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let (d, c, p) = (cfg.embed_dim, cfg.in_chans, cfg.patch_size);
        let proj = vb.pp("patch_embed").pp("proj");
        let conv_w = proj.get((d, c, p, p), "weight")?;
        let conv_b = proj.get(d, "bias")?;
        let patch_proj = Linear::from_tensors(conv_w.reshape((d, c * p * p))?, Some(conv_b), k);
        let cls_token = vb.get((1, 1, d), "cls_token")?;
        let pos_embed = vb.get((1, cfg.num_patches() + 1, d), "pos_embed")?;
        let block_cfg = cfg.block();
        let blocks = (0..cfg.depth)
            .map(|i| VitBlock::new(&block_cfg, k, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let norm = LayerNorm::new(d, cfg.layer_norm_eps, k, vb.pp("norm"))?;
        Ok(Self {
            patch_proj,
            cls_token,
            pos_embed,
            blocks,
            norm,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the encoder was built with.
    pub fn config(&self) -> &MaeConfig {
        &self.cfg
    }

    fn check_input(&self, images: &Tensor) -> Result<usize> {
        let (n, c, h, w) = images.dims4()?;
        let cfg = &self.cfg;
        if c != cfg.in_chans || h != cfg.img_size || w != cfg.img_size {
            candle_core::bail!(
                "MAE input ({n}, {c}, {h}, {w}), expected (n, {}, {s}, {s})",
                cfg.in_chans,
                s = cfg.img_size
            )
        }
        Ok(n)
    }

    /// The patch tokens `(n, num_patches, embed_dim)` of images, with their position embeddings
    /// added (before any block).
    fn patch_tokens(&self, images: &Tensor) -> Result<Tensor> {
        let n = self.check_input(images)?;
        let cfg = &self.cfg;
        let (c, p, g) = (cfg.in_chans, cfg.patch_size, cfg.grid());
        // (n, c, g, p, g, p) -> (n, g, g, c, p, p): one row per patch in Conv2d order.
        let patches = images
            .reshape((n, c, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n, g * g, c * p * p))?;
        self.patch_proj
            .forward(&patches)?
            .broadcast_add(&self.pos_embed.narrow(1, 1, g * g)?)
    }

    /// `[CLS]` with its position embedding, `(n, 1, embed_dim)`.
    fn cls_tokens(&self, n: usize) -> Result<Tensor> {
        let d = self.cfg.embed_dim;
        self.cls_token
            .broadcast_add(&self.pos_embed.narrow(1, 0, 1)?)?
            .broadcast_as((n, 1, d))
    }

    fn blocks_and_norm(&self, mut xs: Tensor) -> Result<Tensor> {
        for block in &self.blocks {
            xs = block.forward(&xs)?;
        }
        self.norm.forward(&xs)
    }

    /// Encodes ImageNet-normalised images `(n, in_chans, img_size, img_size)`.
    pub fn forward(&self, images: &Tensor) -> Result<MaeFeatures> {
        let tokens = self.patch_tokens(images)?;
        let (n, l, _) = tokens.dims3()?;
        let xs = self.blocks_and_norm(Tensor::cat(&[&self.cls_tokens(n)?, &tokens], 1)?)?;
        Ok(MaeFeatures {
            cls: xs.narrow(1, 0, 1)?.squeeze(1)?,
            patches: xs.narrow(1, 1, l)?,
        })
    }

    /// MAE's masked encoding (He et al. 2022, `forward_encoder`): only the patches `keep`
    /// `(n, k)` (u32 patch indices, row-major) of each image go through the blocks, after
    /// `[CLS]`; returns the normed tokens `(n, 1 + k, embed_dim)`. With every patch kept in
    /// order it is [`Self::forward`]'s `[CLS]` and patches.
    pub fn forward_visible(&self, images: &Tensor, keep: &Tensor) -> Result<Tensor> {
        let tokens = self.patch_tokens(images)?;
        let (n, l, d) = tokens.dims3()?;
        let (kn, k) = keep.dims2()?;
        if kn != n || k > l {
            candle_core::bail!(
                "MAE keep indices {:?} for {n} images of {l} patches",
                keep.dims()
            )
        }
        let index = keep.unsqueeze(2)?.broadcast_as((n, k, d))?.contiguous()?;
        let visible = tokens.contiguous()?.gather(&index, 1)?;
        self.blocks_and_norm(Tensor::cat(&[&self.cls_tokens(n)?, &visible], 1)?)
    }
}
