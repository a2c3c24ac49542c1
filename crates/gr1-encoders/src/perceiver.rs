//! The perceiver resampler that turns 196 MAE patch tokens into 9 latents per frame.
//!
//! lucidrains/flamingo-pytorch v0.1.2 `PerceiverResampler` (byte-identical in v0.1.0-0.1.2), as
//! GR-1 builds it: `dim` 768, depth 3, 4 heads of 128, 9 latents, `num_media_embeds` 1. The
//! media embedding adds one vector per media index to every patch (with one medium per call,
//! the same vector to all 196 patches); each layer attends from the normalised latents to the
//! concatenation of normalised media and normalised latents (205 keys), then a feed-forward;
//! a final LayerNorm. Keys: `latents`, `media_pos_emb`, `layers.N.0.{norm_media, norm_latents,
//! to_q, to_kv, to_out}`, `layers.N.1.{0, 1, 3}` (LayerNorm, Linear, Linear; index 2 is the GELU),
//! `norm`. Older flamingo-pytorch (< 0.1.0) names `media_pos_emb` `time_pos_emb`; renaming is the
//! weight loader's job.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use gr1_transformer::media_attention::media_latent_attention;
use gr1_transformer::{Activation, LayerNorm, Linear};
use serde::{Deserialize, Serialize};

/// Constructor arguments of `PerceiverResampler`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerceiverResamplerConfig {
    /// Token width of media and latents (MAE width, 768).
    pub dim: usize,
    /// Layers (3).
    pub depth: usize,
    /// Width per head (128).
    pub dim_head: usize,
    /// Heads (4).
    pub heads: usize,
    /// Latents per medium (9).
    pub num_latents: usize,
    /// Rows of `media_pos_emb` (1).
    pub num_media_embeds: usize,
    /// Feed-forward width multiple (4).
    #[serde(default = "default_ff_mult")]
    pub ff_mult: usize,
    /// LayerNorm epsilon (1e-5).
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

fn default_ff_mult() -> usize {
    4
}

fn default_eps() -> f64 {
    1e-5
}

impl PerceiverResamplerConfig {
    /// GR-1's resampler (`logs/configs.json`).
    pub fn gr1_calvin() -> Self {
        Self {
            dim: 768,
            depth: 3,
            dim_head: 128,
            heads: 4,
            num_latents: 9,
            num_media_embeds: 1,
            ff_mult: 4,
            layer_norm_eps: 1e-5,
        }
    }
}

/// `layers.N.0`: cross-attention from latents to media + latents.
#[derive(Debug, Clone)]
pub struct PerceiverAttention {
    norm_media: LayerNorm,
    norm_latents: LayerNorm,
    to_q: Linear,
    to_kv: Linear,
    to_out: Linear,
    heads: usize,
    scale: f64,
}

impl PerceiverAttention {
    fn new(cfg: &PerceiverResamplerConfig, vb: VarBuilder) -> Result<Self> {
        let inner = cfg.dim_head * cfg.heads;
        Ok(Self {
            norm_media: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp("norm_media"))?,
            norm_latents: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp("norm_latents"))?,
            to_q: Linear::no_bias(cfg.dim, inner, vb.pp("to_q"))?,
            to_kv: Linear::no_bias(cfg.dim, 2 * inner, vb.pp("to_kv"))?,
            to_out: Linear::no_bias(inner, cfg.dim, vb.pp("to_out"))?,
            heads: cfg.heads,
            scale: (cfg.dim_head as f64).powf(-0.5),
        })
    }

    /// `media` `(b, n, dim)`, `latents` `(b, l, dim)` -> `(b, l, dim)` (before the residual).
    pub fn forward(&self, media: &Tensor, latents: &Tensor) -> Result<Tensor> {
        self.forward_shifted(media, None, latents)
    }

    /// [`Self::forward`] on `features + pos` (`pos` one `dim` vector for every row), the media
    /// embedding added here: in training, the normalisation, key/value projection and
    /// attention are then one node that projects the queries and the attended rows instead of
    /// every key row ([`gr1_transformer::media_attention`]).
    pub fn forward_shifted(
        &self,
        features: &Tensor,
        pos: Option<&Tensor>,
        latents: &Tensor,
    ) -> Result<Tensor> {
        let latents = self.norm_latents.forward(latents)?;
        let q = self.to_q.forward(&latents)?;
        let out = media_latent_attention(
            features,
            pos,
            &self.norm_media,
            &latents,
            &q,
            &self.to_kv,
            self.heads,
            self.scale,
        )?;
        self.to_out.forward(&out)
    }
}

/// `layers.N.1`: LayerNorm, Linear (no bias), GELU, Linear (no bias).
#[derive(Debug, Clone)]
pub struct FeedForward {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

impl FeedForward {
    fn new(cfg: &PerceiverResamplerConfig, vb: VarBuilder) -> Result<Self> {
        let hidden = cfg.dim * cfg.ff_mult;
        Ok(Self {
            norm: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp(0))?,
            fc1: Linear::no_bias(cfg.dim, hidden, vb.pp(1))?,
            fc2: Linear::no_bias(hidden, cfg.dim, vb.pp(3))?,
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let hidden = Activation::Gelu.apply(&self.fc1.forward(&self.norm.forward(xs)?)?)?;
        self.fc2.forward(&hidden)
    }
}

/// GR-1's `perceiver_resampler`.
#[derive(Debug, Clone)]
pub struct PerceiverResampler {
    latents: Tensor,
    media_pos_emb: Tensor,
    layers: Vec<(PerceiverAttention, FeedForward)>,
    norm: LayerNorm,
    cfg: PerceiverResamplerConfig,
}

impl PerceiverResampler {
    /// Loads the resampler from `vb` positioned at its root (GR-1: `perceiver_resampler`).
    pub fn new(cfg: &PerceiverResamplerConfig, vb: VarBuilder) -> Result<Self> {
        let normal = Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let latents = vb.get_with_hints((cfg.num_latents, cfg.dim), "latents", normal)?;
        let media_pos_emb =
            vb.get_with_hints((cfg.num_media_embeds, 1, cfg.dim), "media_pos_emb", normal)?;
        let layers = (0..cfg.depth)
            .map(|i| {
                let layer = vb.pp("layers").pp(i);
                Ok((
                    PerceiverAttention::new(cfg, layer.pp(0))?,
                    FeedForward::new(cfg, layer.pp(1))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = LayerNorm::new(cfg.dim, cfg.layer_norm_eps, vb.pp("norm"))?;
        Ok(Self {
            latents,
            media_pos_emb,
            layers,
            norm,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the resampler was built with.
    pub fn config(&self) -> &PerceiverResamplerConfig {
        &self.cfg
    }

    /// Resamples media `(b, m, n, dim)` (`m <= num_media_embeds`) to `(b, m, num_latents, dim)`.
    pub fn forward(&self, media: &Tensor) -> Result<Tensor> {
        let (b, m, n, d) = media.dims4()?;
        if m > self.cfg.num_media_embeds || d != self.cfg.dim {
            candle_core::bail!(
                "resampler input (b, {m}, {n}, {d}), expected at most {} media of width {}",
                self.cfg.num_media_embeds,
                self.cfg.dim
            )
        }
        // In training with one medium, `media_pos_emb` is one vector for every patch, added
        // inside each layer's key/value node; otherwise added here once (per medium).
        let pos = self.media_pos_emb.narrow(0, 0, m)?;
        let (media, pos) = if m == 1 && self.media_pos_emb.track_op() {
            (media.reshape((b, n, d))?, Some(pos.reshape(d)?))
        } else {
            (media.broadcast_add(&pos)?.reshape((b * m, n, d))?, None)
        };
        let l = self.cfg.num_latents;
        let mut latents = self.latents.broadcast_as((b * m, l, d))?.contiguous()?;
        for (attn, ff) in &self.layers {
            latents = (attn.forward_shifted(&media, pos.as_ref(), &latents)? + &latents)?;
            latents = (ff.forward(&latents)? + &latents)?;
        }
        self.norm.forward(&latents)?.reshape((b, m, l, d))
    }

    /// The common case in GR-1, one medium per frame: `(b, n, dim)` -> `(b, num_latents, dim)`.
    pub fn forward_frames(&self, patches: &Tensor) -> Result<Tensor> {
        self.forward(&patches.unsqueeze(1)?)?.squeeze(1)
    }
}
