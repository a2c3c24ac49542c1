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
use gr1_kernels::MediaAttention;
use gr1_transformer::attention::{multi_head_attention_kv, ScoreMask};
use gr1_transformer::{Activation, Kernels, LayerNorm, Linear};
use serde::{Deserialize, Serialize};

/// Constructor arguments of `PerceiverResampler`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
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
    kernels: Kernels,
}

impl PerceiverAttention {
    fn new(cfg: &PerceiverResamplerConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let (dim, inner, eps) = (cfg.dim, cfg.dim_head * cfg.heads, cfg.layer_norm_eps);
        Ok(Self {
            norm_media: LayerNorm::new(dim, eps, k, vb.pp("norm_media"))?,
            norm_latents: LayerNorm::new(dim, eps, k, vb.pp("norm_latents"))?,
            to_q: Linear::no_bias(dim, inner, k, vb.pp("to_q"))?,
            to_kv: Linear::no_bias(dim, 2 * inner, k, vb.pp("to_kv"))?,
            to_out: Linear::no_bias(inner, dim, k, vb.pp("to_out"))?,
            heads: cfg.heads,
            scale: (cfg.dim_head as f64).powf(-0.5),
            kernels: k,
        })
    }

    /// `media` `(b, n, dim)`, `latents` `(b, l, dim)` -> `(b, l, dim)` (before the residual).
    pub fn forward(&self, media: &Tensor, latents: &Tensor) -> Result<Tensor> {
        self.forward_shifted(media, None, latents)
    }

    /// [`Self::forward`] on `features + pos` (`pos` one `dim` vector for every row), the media
    /// embedding added here. In training gr1's kernels run the normalisation, key/value
    /// projection and attention as one node that projects the queries and the attended rows
    /// instead of every key row ([`gr1_kernels::media_attention`]).
    pub fn forward_shifted(
        &self,
        features: &Tensor,
        pos: Option<&Tensor>,
        latents: &Tensor,
    ) -> Result<Tensor> {
        let latents = self.norm_latents.forward(latents)?;
        let q = self.to_q.forward(&latents)?; // (b, l, inner)
        let fast = pos.and_then(|pos| {
            let args = MediaAttention {
                features,
                pos,
                norm: self.norm_media.kernel_args(),
                latents: &latents,
                q: &q,
                to_kv: self.to_kv.weight(),
                heads: self.heads,
                scale: self.scale,
            };
            gr1_kernels::media_attention(self.kernels, &args)
        });
        let out = match fast {
            Some(out) => out?,
            None => self.attend(features, pos, &latents, &q)?,
        };
        self.to_out.forward(&out)
    }

    /// The attention of the latents' queries `q` over `[norm_media(features + pos); latents]`.
    fn attend(
        &self,
        features: &Tensor,
        pos: Option<&Tensor>,
        latents: &Tensor,
        q: &Tensor,
    ) -> Result<Tensor> {
        let media = match pos {
            Some(p) => features.broadcast_add(p)?,
            None => features.clone(),
        };
        let media = self.norm_media.forward(&media)?; // (b, n, dim)
        let kv = self.to_kv.forward(&Tensor::cat(&[&media, latents], 1)?)?; // (b, n + l, 2 inner)
        let mask = ScoreMask::default();
        multi_head_attention_kv(q, &kv, self.heads, self.scale, mask, None, self.kernels)
    }
}

/// `layers.N.1`: LayerNorm, Linear (no bias), GELU, Linear (no bias).
#[derive(Debug, Clone)]
pub struct FeedForward {
    norm: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    kernels: Kernels,
}

impl FeedForward {
    fn new(cfg: &PerceiverResamplerConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let hidden = cfg.dim * cfg.ff_mult;
        Ok(Self {
            norm: LayerNorm::new(cfg.dim, cfg.layer_norm_eps, k, vb.pp(0))?,
            fc1: Linear::no_bias(cfg.dim, hidden, k, vb.pp(1))?,
            fc2: Linear::no_bias(hidden, cfg.dim, k, vb.pp(3))?,
            kernels: k,
        })
    }
}

impl Module for FeedForward {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let hidden = self.fc1.forward(&self.norm.forward(xs)?)?;
        self.fc2
            .forward(&Activation::Gelu.apply(&hidden, self.kernels)?)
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
    pub fn new(cfg: &PerceiverResamplerConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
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
                    PerceiverAttention::new(cfg, k, layer.pp(0))?,
                    FeedForward::new(cfg, k, layer.pp(1))?,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = LayerNorm::new(cfg.dim, cfg.layer_norm_eps, k, vb.pp("norm"))?;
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

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};
    use gr1_testkit::{assert_grads_agree, max_abs_diff, ramp as data};

    use super::*;

    /// Frozen features, trainable `pos`, LayerNorm, `to_kv` `(o, d)` and latents with values
    /// spread out, for `(b, n, m, d, o)`.
    struct MediaCase {
        features: Tensor,
        pos: Var,
        gamma: Var,
        beta: Var,
        w: Var,
        lat: Var,
    }

    impl MediaCase {
        fn new((b, n, m, d, o): (usize, usize, usize, usize, usize)) -> Result<Self> {
            let dev = Device::Cpu;
            let gamma = data(d, 3, 0.4).iter().map(|v| v + 1.0).collect();
            Ok(Self {
                features: Tensor::from_vec(data(b * n * d, 1, 2.0), (b, n, d), &dev)?,
                pos: Var::from_vec(data(d, 2, 0.5), (1, 1, d), &dev)?,
                gamma: Var::from_vec(gamma, d, &dev)?,
                beta: Var::from_vec(data(d, 4, 0.3), d, &dev)?,
                w: Var::from_vec(data(o * d, 5, 0.3), (o, d), &dev)?,
                lat: Var::from_vec(data(b * m * d, 6, 1.0), (b, m, d), &dev)?,
            })
        }

        /// The layer around these tensors (`to_q` and `to_out` unused here).
        fn attention(&self, heads: usize, scale: f64, k: Kernels) -> PerceiverAttention {
            let (g, b, w) = (
                self.gamma.as_tensor(),
                self.beta.as_tensor(),
                self.w.as_tensor(),
            );
            PerceiverAttention {
                norm_media: LayerNorm::from_tensors(g.clone(), b.clone(), 1e-5, k),
                norm_latents: LayerNorm::from_tensors(g.clone(), b.clone(), 1e-5, k),
                to_q: Linear::from_tensors(w.clone(), None, k),
                to_kv: Linear::from_tensors(w.clone(), None, k),
                to_out: Linear::from_tensors(w.clone(), None, k),
                heads,
                scale,
                kernels: k,
            }
        }

        fn args<'a>(&'a self, layer: &'a PerceiverAttention, q: &'a Tensor) -> MediaAttention<'a> {
            MediaAttention {
                features: &self.features,
                pos: self.pos.as_tensor(),
                norm: layer.norm_media.kernel_args(),
                latents: self.lat.as_tensor(),
                q,
                to_kv: layer.to_kv.weight(),
                heads: layer.heads,
                scale: layer.scale,
            }
        }
    }

    /// gr1's media-attention node: its output and its gradients of `pos`, the LayerNorm, `W`,
    /// the latents and the queries agree with the layers' (LayerNorm, concatenation, key/value
    /// projection, attention) to float rounding: with the `gemm` crate's products (a width that
    /// is not a multiple of 16) and, on AVX-512 CPUs, with the per-frame head products (widths
    /// of whole vectors, heads of 7 and of 16 channels).
    #[test]
    fn media_attention_node_matches_the_layers() -> Result<()> {
        for sizes in [
            (3, 23, 5, 37, 3, 7),
            (3, 23, 5, 48, 3, 7),
            (2, 30, 9, 64, 4, 16),
        ] {
            node_matches_the_layers_at(sizes)?;
        }
        Ok(())
    }

    fn node_matches_the_layers_at(
        (b, n, m, d, heads, dh): (usize, usize, usize, usize, usize, usize),
    ) -> Result<()> {
        let dev = Device::Cpu;
        let (inner, scale) = (heads * dh, (dh as f64).powf(-0.5));
        let case = MediaCase::new((b, n, m, d, 2 * inner))?;
        let layer = case.attention(heads, scale, Kernels::FAST);
        let q = Var::from_vec(data(b * m * inner, 8, 1.5), (b, m, inner), &dev)?;
        // A weighting of the output, so that every element's gradient differs.
        let r = Tensor::from_vec(data(b * m * inner, 7, 1.0), (b, m, inner), &dev)?;

        let fused = gr1_kernels::media_attention(Kernels::FAST, &case.args(&layer, q.as_tensor()))
            .expect("the node fits")?;
        let pos = Some(case.pos.as_tensor());
        let layers = layer.attend(&case.features, pos, case.lat.as_tensor(), q.as_tensor())?;
        assert_eq!(fused.dims(), layers.dims());
        let out_diff = max_abs_diff(&fused, &layers);
        let out_scale = layers.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(
            out_diff <= 1e-6 * out_scale.max(1.0),
            "output at d = {d}: {out_diff} of {out_scale}"
        );

        let gf = fused.mul(&r)?.sum_all()?.backward()?;
        let gl = layers.mul(&r)?.sum_all()?.backward()?;
        assert_grads_agree(
            &gf,
            &gl,
            &[
                ("pos", &case.pos),
                ("gamma", &case.gamma),
                ("beta", &case.beta),
                ("W", &case.w),
                ("latents", &case.lat),
                ("q", &q),
            ],
            2e-5,
        );
        Ok(())
    }

    /// Without a gradient to record, with features that track one, or with candle's kernels,
    /// the node does not apply and the layer runs its composition.
    #[test]
    fn the_layers_run_where_the_node_does_not_fit() -> Result<()> {
        let (b, n, m, d, heads, dh) = (2usize, 4usize, 3usize, 8usize, 2usize, 3usize);
        let inner = heads * dh;
        let case = MediaCase::new((b, n, m, d, 2 * inner))?;
        let q = Tensor::from_vec(data(b * m * inner, 8, 1.5), (b, m, inner), &Device::Cpu)?;
        let layer = case.attention(heads, 0.5, Kernels::FAST);
        let frozen = |t: &Var| t.as_tensor().detach();
        let (pos, lat) = (frozen(&case.pos), frozen(&case.lat));
        let frozen_norm =
            LayerNorm::from_tensors(frozen(&case.gamma), frozen(&case.beta), 1e-5, Kernels::FAST);
        let w = frozen(&case.w);
        let inference = MediaAttention {
            features: &case.features,
            pos: &pos,
            norm: frozen_norm.kernel_args(),
            latents: &lat,
            q: &q,
            to_kv: &w,
            heads,
            scale: 0.5,
        };
        assert!(
            gr1_kernels::media_attention(Kernels::FAST, &inference).is_none(),
            "inference"
        );
        let tracked = Var::from_tensor(&case.features)?;
        let trainable_features = MediaAttention {
            features: tracked.as_tensor(),
            ..case.args(&layer, &q)
        };
        assert!(
            gr1_kernels::media_attention(Kernels::FAST, &trainable_features).is_none(),
            "trainable features"
        );
        assert!(
            gr1_kernels::media_attention(Kernels::CANDLE, &case.args(&layer, &q)).is_none(),
            "candle's kernels"
        );
        // The layer with candle's kernels gives gr1's node's output to float rounding.
        let candle = case.attention(heads, 0.5, Kernels::CANDLE);
        let (lat_t, pos_t) = (case.lat.as_tensor(), case.pos.as_tensor());
        let composed = candle.attend(&case.features, Some(pos_t), lat_t, &q)?;
        let node = gr1_kernels::media_attention(Kernels::FAST, &case.args(&layer, &q))
            .expect("the node fits")?;
        assert_eq!(composed.dims(), &[b, m, inner]);
        assert!(max_abs_diff(&composed, &node) < 1e-5);
        Ok(())
    }
}
