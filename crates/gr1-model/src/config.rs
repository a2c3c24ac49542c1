//! The model configuration: one `Config` per component, composed into [`Gr1Config`].
//!
//! [`Gr1Config`] is what a model folder's `config.json` holds. [`Gr1Config::from_official_json`]
//! is the one place that translates the official configuration: either bytedance/GR-1's flat
//! `logs/configs.json` (CLIP ViT-B/32 and MAE ViT-B/16 implied) or an object with `gr1_args`,
//! `clip` and `mae` holding the constructor arguments of GR1, OpenAI CLIP and the MAE ViT (the
//! layout of the parity fixture's `config.json`).

use gr1_encoders::{ClipTextConfig, MaeConfig, PerceiverResamplerConfig, StateEncoderConfig};
use gr1_heads::{ActionHeadConfig, VideoDecoderConfig};
use gr1_transformer::{Activation, Gpt2Config, TokenLayout};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{Error, Result};

/// Which outputs a forward pass computes (the official `training_target` list).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingTargets {
    /// Arm and gripper actions from the \[ACT\] query.
    pub act_pred: bool,
    /// Static-camera future frame from the \[OBS\] queries.
    pub fwd_pred: bool,
    /// Hand-camera future frame from the \[OBS_HAND\] queries.
    pub fwd_pred_hand: bool,
}

impl TrainingTargets {
    /// All three, as in training and the parity fixture.
    pub const ALL: Self = Self {
        act_pred: true,
        fwd_pred: true,
        fwd_pred_hand: true,
    };
    /// What the official evaluation builds: actions only.
    pub const ACT_ONLY: Self = Self {
        act_pred: true,
        fwd_pred: false,
        fwd_pred_hand: false,
    };

    /// Parses a comma-separated list of `act_pred`, `fwd_pred`, `fwd_pred_hand`.
    pub fn parse(list: &str) -> std::result::Result<Self, String> {
        let mut t = Self {
            act_pred: false,
            fwd_pred: false,
            fwd_pred_hand: false,
        };
        for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            match item {
                "act_pred" => t.act_pred = true,
                "fwd_pred" => t.fwd_pred = true,
                "fwd_pred_hand" => t.fwd_pred_hand = true,
                other => {
                    return Err(format!(
                        "unknown training target `{other}` (expected act_pred, fwd_pred, fwd_pred_hand)"
                    ))
                }
            }
        }
        Ok(t)
    }
}

/// The whole GR-1 configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Gr1Config {
    /// Width H of the trunk and every GR-1 embedding (`embed_dim`, 384).
    pub hidden_size: usize,
    /// History length l (`seq_len`, 10); the timestep embedding has exactly this many rows.
    pub seq_len: usize,
    /// Whether the hand (gripper) camera is used.
    pub use_hand_rgb: bool,
    /// The default targets of a forward pass (`act_pred`, `fwd_pred`, `fwd_pred_hand`).
    pub training_target: TrainingTargets,
    /// How far ahead the video target lies in training (`fwd_pred_next_n`, 3).
    pub fwd_pred_next_n: usize,
    /// Per-patch normalisation of the pixel targets (not `without_norm_pixel_loss`).
    pub norm_pixel_loss: bool,
    /// CLIP text tower (`model_clip`).
    pub clip: ClipTextConfig,
    /// MAE image encoder (`model_mae`).
    pub mae: MaeConfig,
    /// Perceiver resampler (`perceiver_resampler`).
    pub resampler: PerceiverResamplerConfig,
    /// GPT-2 trunk (`transformer`).
    pub transformer: Gpt2Config,
    /// Robot-state encoder (`embed_arm_state`, `embed_gripper_state`, `embed_state`).
    pub state: StateEncoderConfig,
    /// Action head (`pred_act_mlps`, `pred_arm_act`, `pred_gripper_act`).
    pub action_head: ActionHeadConfig,
    /// Video decoder (`decoder_*`, `mask_token`).
    pub decoder: VideoDecoderConfig,
}

impl Gr1Config {
    /// The official configuration (bytedance/GR-1 `logs/configs.json`).
    pub fn gr1_calvin() -> Self {
        let h = 384;
        Self {
            hidden_size: h,
            seq_len: 10,
            use_hand_rgb: true,
            training_target: TrainingTargets::ALL,
            fwd_pred_next_n: 3,
            norm_pixel_loss: true,
            clip: ClipTextConfig::vit_b_32(),
            mae: MaeConfig::vit_base_patch16(),
            resampler: PerceiverResamplerConfig::gr1_calvin(),
            transformer: Gpt2Config::gr1_calvin(),
            state: StateEncoderConfig::gr1_calvin(),
            action_head: ActionHeadConfig::for_hidden(h),
            decoder: VideoDecoderConfig::for_hidden(h),
        }
    }

    /// The tiny configuration of the parity fixture (H 64, 2 layers, 3 timesteps, CLIP width 16,
    /// MAE width 64): for tests and quick experiments.
    pub fn tiny() -> Self {
        let h = 64;
        Self {
            hidden_size: h,
            seq_len: 3,
            use_hand_rgb: true,
            training_target: TrainingTargets::ALL,
            fwd_pred_next_n: 3,
            norm_pixel_loss: true,
            clip: ClipTextConfig {
                embed_dim: 16,
                transformer_width: 16,
                transformer_heads: 2,
                transformer_layers: 2,
                ..ClipTextConfig::vit_b_32()
            },
            mae: MaeConfig {
                embed_dim: 64,
                depth: 2,
                num_heads: 4,
                ..MaeConfig::vit_base_patch16()
            },
            resampler: PerceiverResamplerConfig {
                dim: 64,
                depth: 2,
                dim_head: 16,
                heads: 2,
                ..PerceiverResamplerConfig::gr1_calvin()
            },
            transformer: Gpt2Config {
                n_embd: h,
                n_layer: 2,
                n_head: 4,
                n_inner: 256,
                resid_pdrop: 0.0,
                attn_pdrop: 0.0,
                ..Gpt2Config::gr1_calvin()
            },
            state: StateEncoderConfig {
                hidden_size: h,
                ..StateEncoderConfig::gr1_calvin()
            },
            action_head: ActionHeadConfig::for_hidden(h),
            decoder: VideoDecoderConfig::for_hidden(h),
        }
    }

    /// Checks that the components fit together; `file` names the source in the error.
    pub fn validate(&self, file: &str) -> Result<()> {
        let err = |field: &str, message: String| Error::Config {
            file: file.to_string(),
            field: field.to_string(),
            message,
        };
        // Sizes read from a file: none may be 0 (a division by zero later) or absurd (an
        // allocation without bound); the official configuration is far inside these limits.
        let sizes = [
            ("hidden_size", self.hidden_size, 1, 1 << 14),
            ("seq_len", self.seq_len, 1, 1 << 10),
            ("mae.img_size", self.mae.img_size, 1, 4096),
            ("mae.patch_size", self.mae.patch_size, 1, 4096),
            ("mae.in_chans", self.mae.in_chans, 1, 16),
            ("mae.embed_dim", self.mae.embed_dim, 1, 1 << 14),
            ("mae.depth", self.mae.depth, 0, 256),
            ("clip.embed_dim", self.clip.embed_dim, 1, 1 << 14),
            ("clip.context_length", self.clip.context_length, 1, 1 << 12),
            ("clip.vocab_size", self.clip.vocab_size, 1, 1 << 20),
            (
                "clip.transformer_width",
                self.clip.transformer_width,
                1,
                1 << 14,
            ),
            (
                "clip.transformer_layers",
                self.clip.transformer_layers,
                0,
                256,
            ),
            ("resampler.depth", self.resampler.depth, 0, 256),
            ("resampler.dim_head", self.resampler.dim_head, 1, 1 << 12),
            ("resampler.heads", self.resampler.heads, 1, 256),
            ("resampler.num_latents", self.resampler.num_latents, 1, 1024),
            (
                "resampler.num_media_embeds",
                self.resampler.num_media_embeds,
                1,
                1024,
            ),
            ("resampler.ff_mult", self.resampler.ff_mult, 1, 64),
            ("transformer.n_layer", self.transformer.n_layer, 0, 256),
            ("transformer.n_inner", self.transformer.n_inner, 1, 1 << 16),
            ("transformer.n_ctx", self.transformer.n_ctx, 1, 1 << 16),
            (
                "transformer.vocab_size",
                self.transformer.vocab_size,
                1,
                1 << 20,
            ),
            ("state.arm_dim", self.state.arm_dim, 1, 1024),
            ("state.gripper_dim", self.state.gripper_dim, 1, 1024),
            ("action_head.arm_dim", self.action_head.arm_dim, 1, 1024),
            (
                "action_head.mlp_hidden",
                self.action_head.mlp_hidden,
                1,
                1 << 14,
            ),
            ("decoder.depth", self.decoder.depth, 0, 256),
            ("decoder.patch_size", self.decoder.patch_size, 1, 4096),
            ("decoder.image_size", self.decoder.image_size, 1, 4096),
            ("decoder.channels", self.decoder.channels, 1, 16),
        ];
        for (field, v, lo, hi) in sizes {
            if v < lo || v > hi {
                return Err(err(field, format!("{v}, expected {lo} to {hi}")));
            }
        }
        if !self
            .decoder
            .image_size
            .is_multiple_of(self.decoder.patch_size)
        {
            return Err(err(
                "decoder.patch_size",
                "does not divide decoder.image_size".into(),
            ));
        }
        let h = self.hidden_size;
        let same = [
            ("transformer.n_embd", self.transformer.n_embd),
            ("state.hidden_size", self.state.hidden_size),
            ("action_head.hidden_size", self.action_head.hidden_size),
            ("decoder.hidden_size", self.decoder.hidden_size),
        ];
        for (field, v) in same {
            if v != h {
                return Err(err(field, format!("{v}, expected hidden_size {h}")));
            }
        }
        if self.resampler.dim != self.mae.embed_dim {
            return Err(err(
                "resampler.dim",
                format!(
                    "{}, expected the MAE width {}",
                    self.resampler.dim, self.mae.embed_dim
                ),
            ));
        }
        if self.transformer.n_head == 0 || !h.is_multiple_of(self.transformer.n_head) {
            return Err(err(
                "transformer.n_head",
                format!(
                    "{} does not divide hidden_size {h}",
                    self.transformer.n_head
                ),
            ));
        }
        if self.decoder.num_heads == 0 || !h.is_multiple_of(self.decoder.num_heads) {
            return Err(err(
                "decoder.num_heads",
                format!("{} does not divide hidden_size {h}", self.decoder.num_heads),
            ));
        }
        if self.mae.num_heads == 0 || !self.mae.embed_dim.is_multiple_of(self.mae.num_heads) {
            return Err(err("mae.num_heads", "does not divide mae.embed_dim".into()));
        }
        if self.clip.transformer_heads == 0
            || !self
                .clip
                .transformer_width
                .is_multiple_of(self.clip.transformer_heads)
        {
            return Err(err(
                "clip.transformer_heads",
                "does not divide the width".into(),
            ));
        }
        if !self.mae.img_size.is_multiple_of(self.mae.patch_size) {
            return Err(err("mae.patch_size", "does not divide mae.img_size".into()));
        }
        if self.decoder.image_size != self.mae.img_size {
            return Err(err(
                "decoder.image_size",
                format!(
                    "{}, expected the MAE input size {}",
                    self.decoder.image_size, self.mae.img_size
                ),
            ));
        }
        if !h.is_multiple_of(4) {
            return Err(err(
                "hidden_size",
                format!("{h} is not a multiple of 4 (sin-cos table)"),
            ));
        }
        if self.seq_len == 0 {
            return Err(err("seq_len", "must be at least 1".into()));
        }
        let longest = self.seq_len
            * TokenLayout::finetune(self.resampler.num_latents, true).tokens_per_step();
        if longest > self.transformer.n_ctx {
            return Err(err(
                "transformer.n_ctx",
                format!(
                    "{} is shorter than the longest sequence ({longest} tokens)",
                    self.transformer.n_ctx
                ),
            ));
        }
        if self.training_target.fwd_pred_hand && !self.use_hand_rgb {
            return Err(err(
                "training_target.fwd_pred_hand",
                "needs use_hand_rgb".into(),
            ));
        }
        Ok(())
    }

    /// Resampler latents per frame (9).
    pub fn num_latents(&self) -> usize {
        self.resampler.num_latents
    }

    /// The token layout of a robot-data forward pass with `targets`.
    pub fn layout(&self, targets: TrainingTargets) -> TokenLayout {
        TokenLayout {
            num_latents: self.num_latents(),
            state: true,
            hand: self.use_hand_rgb,
            act_query: targets.act_pred,
            obs_queries: targets.fwd_pred,
            obs_hand_queries: targets.fwd_pred && targets.fwd_pred_hand && self.use_hand_rgb,
        }
    }

    /// The token layout of video pre-training (language, static-camera tokens, \[OBS\]).
    pub fn pretrain_layout(&self) -> TokenLayout {
        TokenLayout::pretrain(self.num_latents())
    }

    /// Translates the official configuration; `file` names the source in errors.
    ///
    /// Accepts bytedance/GR-1's flat `logs/configs.json` (CLIP from `clip_backbone`, MAE
    /// ViT-B/16) or `{"gr1_args": {...}, "clip": {...}, "mae": {...}}` with the constructor
    /// arguments of GR1, `clip.model.CLIP` and the MAE `VisionTransformer`. Unknown keys are
    /// ignored. Note the official typo: evaluation passes `without_norm_pix_loss`, which GR1 never
    /// reads (it expects `without_norm_pixel_loss`), so only the latter is honoured.
    pub fn from_official_json(value: &Value, file: &str) -> Result<Self> {
        let err = |field: &str, message: String| Error::Config {
            file: file.to_string(),
            field: field.to_string(),
            message,
        };
        let root = value
            .as_object()
            .ok_or_else(|| err("<root>", "expected a JSON object".into()))?;
        let (args, clip, mae) = match root.get("gr1_args") {
            Some(args) => {
                let args = args
                    .as_object()
                    .ok_or_else(|| err("gr1_args", "expected an object".into()))?;
                let clip = root.get("clip").ok_or_else(|| {
                    err(
                        "clip",
                        "missing (the OpenAI CLIP constructor arguments)".into(),
                    )
                })?;
                let mae = root.get("mae").ok_or_else(|| {
                    err("mae", "missing (the MAE ViT constructor arguments)".into())
                })?;
                (args, clip_from_json(clip, file)?, mae_from_json(mae, file)?)
            }
            None => {
                let backbone = root
                    .get("clip_backbone")
                    .and_then(Value::as_str)
                    .unwrap_or("ViT-B/32");
                let clip = match backbone {
                    // ViT-B/16 has the same text tower as ViT-B/32.
                    "ViT-B/32" | "ViT-B/16" => ClipTextConfig::vit_b_32(),
                    "ViT-L/14" | "ViT-L/14@336px" => ClipTextConfig {
                        embed_dim: 768,
                        transformer_width: 768,
                        transformer_heads: 12,
                        ..ClipTextConfig::vit_b_32()
                    },
                    other => {
                        return Err(err(
                            "clip_backbone",
                            format!("`{other}` is not supported (ViT-B/32, ViT-B/16, ViT-L/14)"),
                        ))
                    }
                };
                (root, clip, MaeConfig::vit_base_patch16())
            }
        };
        let get = |names: &[&str]| names.iter().find_map(|n| args.get(*n));
        let usize_of = |names: &[&str], default: Option<usize>| -> Result<usize> {
            match get(names) {
                Some(v) => v.as_u64().map(|v| v as usize).ok_or_else(|| {
                    err(
                        names[0],
                        format!("expected a non-negative integer, found {v}"),
                    )
                }),
                None => default.ok_or_else(|| err(names[0], "missing".into())),
            }
        };
        let f64_of = |names: &[&str], default: f64| -> Result<f64> {
            match get(names) {
                Some(v) => v
                    .as_f64()
                    .ok_or_else(|| err(names[0], format!("expected a number, found {v}"))),
                None => Ok(default),
            }
        };
        let bool_of = |names: &[&str], default: bool| -> Result<bool> {
            match get(names) {
                Some(v) => v
                    .as_bool()
                    .ok_or_else(|| err(names[0], format!("expected true or false, found {v}"))),
                None => Ok(default),
            }
        };
        let gpt2_defaults = args.get("gpt2_config_defaults_in_effect");
        let gpt2_default = |name: &str, fallback: f64| {
            gpt2_defaults
                .and_then(|d| d.get(name))
                .and_then(Value::as_f64)
                .unwrap_or(fallback)
        };

        let h = usize_of(&["embed_dim", "hidden_size"], None)?;
        let dropout = f64_of(&["dropout"], 0.1)? as f32;
        let activation: Activation = match get(&["activation_function"]) {
            Some(v) => serde_json::from_value(v.clone()).map_err(|_| {
                err(
                    "activation_function",
                    format!("{v} is not one of relu, gelu, gelu_new, quick_gelu"),
                )
            })?,
            None => Activation::GeluNew,
        };
        let state_dim = usize_of(&["state_dim"], Some(7))?;
        let act_dim = usize_of(&["act_dim"], Some(7))?;
        if state_dim < 2 || act_dim < 2 {
            return Err(err(
                "state_dim",
                "state_dim and act_dim must be at least 2 (arm + gripper)".into(),
            ));
        }
        let num_latents = usize_of(&["resampler_num_latents"], None)?;
        let mae_dim = mae.embed_dim;
        for (field, want) in [
            ("img_feat_dim", mae_dim),
            ("patch_feat_dim", mae_dim),
            ("lang_feat_dim", clip.embed_dim),
        ] {
            let got = usize_of(&[field], Some(want))?;
            if got != want {
                return Err(err(
                    field,
                    format!("{got} does not match the encoder's output width {want}"),
                ));
            }
        }
        let cfg = Self {
            hidden_size: h,
            seq_len: usize_of(&["seq_len", "sequence_length"], None)?,
            use_hand_rgb: bool_of(&["use_hand_rgb"], true)?,
            training_target: TrainingTargets {
                act_pred: bool_of(&["act_pred"], true)?,
                fwd_pred: bool_of(&["fwd_pred"], true)?,
                fwd_pred_hand: bool_of(&["fwd_pred_hand"], true)?,
            },
            fwd_pred_next_n: usize_of(&["fwd_pred_next_n"], Some(3))?,
            norm_pixel_loss: !bool_of(&["without_norm_pixel_loss"], false)?,
            clip,
            mae,
            resampler: PerceiverResamplerConfig {
                dim: mae_dim,
                depth: usize_of(&["resampler_depth"], None)?,
                dim_head: usize_of(&["resampler_dim_head"], None)?,
                heads: usize_of(&["resampler_heads"], None)?,
                num_latents,
                num_media_embeds: usize_of(&["resampler_num_media_embeds"], Some(1))?,
                ff_mult: 4,
                layer_norm_eps: 1e-5,
            },
            transformer: Gpt2Config {
                n_embd: h,
                n_layer: usize_of(&["n_layer"], None)?,
                n_head: usize_of(&["n_head"], None)?,
                n_inner: usize_of(&["n_inner"], Some(4 * h))?,
                activation_function: activation,
                resid_pdrop: dropout,
                attn_pdrop: dropout,
                embd_pdrop: gpt2_default("embd_pdrop", 0.1) as f32,
                layer_norm_epsilon: gpt2_default("layer_norm_epsilon", 1e-5),
                n_ctx: gpt2_default("n_ctx", 1024.0) as usize,
                vocab_size: 1,
            },
            state: StateEncoderConfig {
                arm_dim: state_dim - 1,
                gripper_dim: 2,
                hidden_size: h,
            },
            action_head: ActionHeadConfig {
                hidden_size: h,
                mlp_hidden: h / 2,
                arm_dim: act_dim - 1,
            },
            decoder: VideoDecoderConfig {
                image_size: 224,
                patch_size: 16,
                ..VideoDecoderConfig::for_hidden(h)
            },
        };
        cfg.validate(file)?;
        Ok(cfg)
    }
}

fn clip_from_json(v: &Value, file: &str) -> Result<ClipTextConfig> {
    #[derive(Deserialize)]
    struct OpenAiClip {
        embed_dim: usize,
        context_length: usize,
        vocab_size: usize,
        transformer_width: usize,
        transformer_heads: usize,
        transformer_layers: usize,
    }
    let c: OpenAiClip = serde_json::from_value(v.clone()).map_err(|e| Error::Config {
        file: file.to_string(),
        field: "clip".into(),
        message: e.to_string(),
    })?;
    Ok(ClipTextConfig {
        embed_dim: c.embed_dim,
        context_length: c.context_length,
        vocab_size: c.vocab_size,
        transformer_width: c.transformer_width,
        transformer_heads: c.transformer_heads,
        transformer_layers: c.transformer_layers,
        layer_norm_eps: 1e-5,
    })
}

fn mae_from_json(v: &Value, file: &str) -> Result<MaeConfig> {
    let mut v = v.clone();
    if let Some(obj) = v.as_object_mut() {
        if let Some(n) = obj.get("num_classes").and_then(Value::as_u64) {
            if n != 0 {
                return Err(Error::Config {
                    file: file.to_string(),
                    field: "mae.num_classes".into(),
                    message: format!("{n}: GR-1 uses the encoder without a head (0)"),
                });
            }
        }
        // The timm constructor takes more arguments than GR-1 reads (`num_classes`,
        // `global_pool`, ...): keep MaeConfig's own, since it refuses any other key.
        let known = serde_json::to_value(MaeConfig::vit_base_patch16()).expect("a JSON object");
        obj.retain(|k, _| known.get(k).is_some());
        // timm's `img_size` may be given as a one-element list (`img_size=[224]`).
        if let Some(Value::Array(a)) = obj.get("img_size").cloned() {
            if let Some(first) = a.first() {
                obj.insert("img_size".into(), first.clone());
            }
        }
        obj.entry("layer_norm_eps").or_insert(Value::from(1e-6));
    }
    serde_json::from_value(v).map_err(|e| Error::Config {
        file: file.to_string(),
        field: "mae".into(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_flat_config_translates_to_the_preset() {
        let json: Value = serde_json::from_str(OFFICIAL).unwrap();
        let cfg = Gr1Config::from_official_json(&json, "configs.json").unwrap();
        assert_eq!(cfg, Gr1Config::gr1_calvin());
    }

    /// bytedance/GR-1@4a2e956:logs/configs.json
    const OFFICIAL: &str = r#"{"embed_dim": 384, "n_layer": 12, "n_head": 12, "activation_function": "relu", "dropout": 0.1,
            "n_positions": 1024, "device": "cuda", "resampler_depth": 3, "resampler_dim_head": 128,
            "resampler_heads": 4, "resampler_num_media_embeds": 1, "resampler_num_latents": 9, "seq_len": 10,
            "action_mode": "ee_rel_pose", "act_dim": 7, "state_dim": 7, "use_hand_rgb": true,
            "clip_backbone": "ViT-B/32", "act_pred": true, "fwd_pred": true, "fwd_pred_hand": true,
            "fwd_pred_next_n": 3, "without_norm_pix_loss": false, "img_feat_dim": 768,
            "patch_feat_dim": 768, "lang_feat_dim": 512}"#;

    #[test]
    fn bad_fields_are_named() {
        let mut json: Value = serde_json::from_str(OFFICIAL).unwrap();
        json["n_layer"] = Value::from("twelve");
        let e = Gr1Config::from_official_json(&json, "c.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("c.json: field `n_layer`: expected a non-negative integer"),
            "{e}"
        );
        let mut json: Value = serde_json::from_str(OFFICIAL).unwrap();
        json["lang_feat_dim"] = Value::from(768);
        let e = Gr1Config::from_official_json(&json, "c.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`lang_feat_dim`: 768 does not match"), "{e}");
        let json: Value = serde_json::from_str(r#"{"n_layer": 2}"#).unwrap();
        let e = Gr1Config::from_official_json(&json, "c.json")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`embed_dim`: missing"), "{e}");
        let mut cfg = Gr1Config::tiny();
        cfg.transformer.n_head = 5;
        let e = cfg.validate("x").unwrap_err().to_string();
        assert!(e.contains("transformer.n_head"), "{e}");
    }

    #[test]
    fn targets_parse() {
        assert_eq!(
            TrainingTargets::parse("act_pred").unwrap(),
            TrainingTargets::ACT_ONLY
        );
        assert_eq!(
            TrainingTargets::parse("act_pred, fwd_pred,fwd_pred_hand").unwrap(),
            TrainingTargets::ALL
        );
        assert!(TrainingTargets::parse("act").unwrap_err().contains("`act`"));
    }
}
