//! The composed GR-1 network (bytedance/GR-1@4a2e956:models/gr1.py, `GR1.forward`).
//!
//! [`Gr1`] = [`FrozenEncoders`] (CLIP text, MAE image; never trained) + [`Gr1Core`] (everything
//! GR-1 trains: resampler, embeddings, trunk, heads). The forward pass is split at the two places
//! a caller may want to cache: the frozen encoder outputs (a training feature cache) and the
//! per-frame tokens after the resampler and the embeddings (incremental inference).
//!
//! ```text
//! instruction ids --CLIP--> (b, 512) --/(norm+1e-6)--> embed_lang ------------------+
//! rgb (b,l,3,224,224) --MAE--> CLS (768) + 196 patches --resampler--> 9 latents      |
//!        --embed_img / embed_patch--> 1 + 9 tokens of H per frame (same for hand)    |
//! state arm (6) + gripper one-hot (2) --StateEncoder--> 1 token per frame           |
//!   + embed_timestep[t] on every observation token (not on queries) <----------------+
//!   -> per timestep [lang, state, 9 patches, CLS, 9 hand patches, hand CLS, ACT, 10 OBS, 10 OBS_HAND]
//!   -> embed_ln -> GPT-2 (causal, key mask: padding and queries invisible) -> ln_f
//!   -> \[ACT\] -> ActionHead -> arm (6) + gripper logit;  \[OBS\] -> VideoDecoder -> 196 x 768
//! ```

use std::collections::BTreeMap;

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_encoders::{
    normalize_text_features, ClipTextEncoder, MaeFeatures, MaeImageEncoder, PerceiverResampler,
    StateEncoder,
};
use gr1_heads::targets::pixel_targets;
use gr1_heads::{ActionHead, VideoDecoder};
use gr1_transformer::{
    CausalTransformer, DropoutStream, Kernels, LayerNorm, Linear, TokenKind, TokenLayout,
};

use crate::config::Gr1Config;

/// Intermediate tensors recorded by a traced forward pass, under the names of the parity
/// fixture (`inter.*`).
pub type Trace = BTreeMap<String, Tensor>;

fn record(trace: &mut Option<&mut Trace>, name: &str, t: &Tensor) {
    if let Some(trace) = trace.as_deref_mut() {
        trace.insert(name.to_string(), t.clone());
    }
}

/// The frozen CLIP text and MAE image encoders (`model_clip`, `model_mae`).
#[derive(Debug, Clone)]
pub struct FrozenEncoders {
    /// CLIP text tower.
    pub clip: ClipTextEncoder,
    /// MAE image encoder.
    pub mae: MaeImageEncoder,
}

impl FrozenEncoders {
    /// Loads both encoders from `vb` at the GR-1 root (`model_clip.*`, `model_mae.*`).
    pub fn new(cfg: &Gr1Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            clip: ClipTextEncoder::new(&cfg.clip, k, vb.pp("model_clip"))?,
            mae: MaeImageEncoder::new(&cfg.mae, k, vb.pp("model_mae"))?,
        })
    }

    /// Token ids `(b, n)` -> GR-1's normalised language feature `(b, clip.embed_dim)`.
    pub fn encode_language(&self, ids: &Tensor) -> Result<Tensor> {
        normalize_text_features(&self.clip.forward(ids)?)
    }

    /// Normalised images `(n, 3, S, S)` -> MAE CLS and patch tokens.
    pub fn encode_images(&self, images: &Tensor) -> Result<MaeFeatures> {
        self.mae.forward(images)
    }
}

/// Which camera a frame comes from (each has its own embeddings; the resampler is shared).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    /// The static camera (`rgb`).
    Static,
    /// The hand / gripper camera (`hand_rgb`).
    Hand,
}

/// Tokens of a batch of frames after the resampler and the camera's embeddings, before the
/// timestep embedding: what incremental inference caches per frame.
#[derive(Debug, Clone)]
pub struct FrameTokens {
    /// `(..., H)`: the embedded CLS token.
    pub cls: Tensor,
    /// `(..., num_latents, H)`: the embedded resampler latents.
    pub patches: Tensor,
}

impl FrameTokens {
    /// Reshapes the leading frame axis `(b * l, ...)` to `(b, l, ...)`.
    pub fn unflatten(&self, b: usize, l: usize) -> Result<Self> {
        let (_, h) = self.cls.dims2()?;
        let (_, n, _) = self.patches.dims3()?;
        Ok(Self {
            cls: self.cls.reshape((b, l, h))?,
            patches: self.patches.reshape((b, l, n, h))?,
        })
    }
}

/// The robot state of every timestep.
#[derive(Debug, Clone)]
pub struct RobotState {
    /// `(b, l, 6)`: `robot_obs[0:6]`, raw.
    pub arm: Tensor,
    /// `(b, l, 2)`: one-hot gripper state (closed `[1, 0]`, open `[0, 1]`).
    pub gripper: Tensor,
}

/// What the trunk consumes, all already embedded (`(b, l, ...)` of width H).
#[derive(Debug, Clone)]
pub struct TokenInputs<'a> {
    /// `(b, H)`: `embed_lang` of the normalised CLIP feature.
    pub language: &'a Tensor,
    /// `(b, l, H)`: the state token, when the layout has one.
    pub state: Option<&'a Tensor>,
    /// Static-camera tokens, `(b, l, H)` and `(b, l, n, H)`.
    pub frames: &'a FrameTokens,
    /// Hand-camera tokens, when the layout has them.
    pub hand_frames: Option<&'a FrameTokens>,
    /// `(b, l)`: 1 for a real timestep, 0 for padding.
    pub attention_mask: &'a Tensor,
}

/// The predictions of a forward pass, under the official names (None when not computed).
#[derive(Debug, Clone, Default)]
pub struct Gr1Outputs {
    /// `(b, l, 6)` raw arm actions.
    pub arm_action_preds: Option<Tensor>,
    /// `(b, l, 1)` gripper logits.
    pub gripper_action_preds: Option<Tensor>,
    /// `(b, l, 196, 768)` static-camera patch predictions.
    pub obs_preds: Option<Tensor>,
    /// `(b, l, 196, 768)` static-camera pixel targets of the input frames.
    pub obs_targets: Option<Tensor>,
    /// `(b, l, 196, 768)` hand-camera patch predictions.
    pub obs_hand_preds: Option<Tensor>,
    /// `(b, l, 196, 768)` hand-camera pixel targets.
    pub obs_hand_targets: Option<Tensor>,
}

impl Gr1Outputs {
    /// The computed outputs with their official names.
    pub fn named(&self) -> Vec<(&'static str, &Tensor)> {
        [
            ("arm_action_preds", &self.arm_action_preds),
            ("gripper_action_preds", &self.gripper_action_preds),
            ("obs_preds", &self.obs_preds),
            ("obs_targets", &self.obs_targets),
            ("obs_hand_preds", &self.obs_hand_preds),
            ("obs_hand_targets", &self.obs_hand_targets),
        ]
        .into_iter()
        .filter_map(|(n, t)| t.as_ref().map(|t| (n, t)))
        .collect()
    }
}

/// The frozen encoders' outputs for one batch: what a feature cache stores.
#[derive(Debug, Clone)]
pub struct EncodedInputs {
    /// `(b, clip.embed_dim)`: the normalised CLIP sentence feature.
    pub language: Tensor,
    /// MAE features of the static-camera frames, `b * l` of them (sample-major).
    pub rgb: MaeFeatures,
    /// The same for the gripper camera, when the layout uses it.
    pub hand: Option<MaeFeatures>,
}

/// Everything GR-1 trains: resampler, embeddings, query tokens, trunk and heads.
#[derive(Debug, Clone)]
pub struct Gr1Core {
    cfg: Gr1Config,
    /// Shared by both cameras.
    pub perceiver_resampler: PerceiverResampler,
    state_encoder: StateEncoder,
    embed_timestep: Tensor,
    embed_lang: Linear,
    embed_img: Linear,
    embed_patch: Linear,
    embed_hand_img: Linear,
    embed_hand_patch: Linear,
    embed_ln: LayerNorm,
    action_queries: Tensor,
    obs_queries: Tensor,
    obs_hand_queries: Tensor,
    /// The GPT-2 trunk.
    pub transformer: CausalTransformer,
    /// The action head.
    pub action_head: ActionHead,
    /// The video decoder (shared by both cameras).
    pub decoder: VideoDecoder,
    kernels: Kernels,
}

impl Gr1Core {
    /// Loads the trainable part from `vb` at the GR-1 root.
    pub fn new(cfg: &Gr1Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let (img, patch, lang) = (cfg.mae.embed_dim, cfg.resampler.dim, cfg.clip.embed_dim);
        let normal = candle_nn::Init::Randn {
            mean: 0.0,
            stdev: 1.0,
        };
        let nq = cfg.num_latents() + 1;
        Ok(Self {
            perceiver_resampler: PerceiverResampler::new(
                &cfg.resampler,
                k,
                vb.pp("perceiver_resampler"),
            )?,
            state_encoder: StateEncoder::new(&cfg.state, k, vb.clone())?,
            embed_timestep: vb.pp("embed_timestep").get_with_hints(
                (cfg.seq_len, h),
                "weight",
                normal,
            )?,
            embed_lang: Linear::new(lang, h, k, vb.pp("embed_lang"))?,
            embed_img: Linear::new(img, h, k, vb.pp("embed_img"))?,
            embed_patch: Linear::new(patch, h, k, vb.pp("embed_patch"))?,
            embed_hand_img: Linear::new(img, h, k, vb.pp("embed_hand_img"))?,
            embed_hand_patch: Linear::new(patch, h, k, vb.pp("embed_hand_patch"))?,
            embed_ln: LayerNorm::new(h, 1e-5, k, vb.pp("embed_ln"))?,
            action_queries: vb
                .pp("action_queries")
                .get_with_hints((1, h), "weight", normal)?,
            obs_queries: vb
                .pp("obs_queries")
                .get_with_hints((nq, h), "weight", normal)?,
            obs_hand_queries: vb.pp("obs_hand_queries").get_with_hints(
                (nq, h),
                "weight",
                normal,
            )?,
            transformer: CausalTransformer::new(&cfg.transformer, k, vb.pp("transformer"))?,
            action_head: ActionHead::new(&cfg.action_head, k, vb.clone())?,
            decoder: VideoDecoder::new(&cfg.decoder, k, vb)?,
            cfg: cfg.clone(),
            kernels: k,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &Gr1Config {
        &self.cfg
    }

    /// The kernels the model runs with.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Normalised CLIP feature `(b, lang_dim)` -> language token `(b, H)`.
    pub fn embed_language(&self, features: &Tensor) -> Result<Tensor> {
        self.embed_lang.forward(features)
    }

    /// Arm + gripper state -> state token `(b, l, H)`.
    pub fn embed_state(&self, state: &RobotState) -> Result<Tensor> {
        self.state_encoder.forward(&state.arm, &state.gripper)
    }

    /// MAE features of `n` frames -> resampled latents `(n, num_latents, mae_dim)` (the
    /// fixture's `inter.resampler_*` without the media axis).
    pub fn resample(&self, features: &MaeFeatures) -> Result<Tensor> {
        self.perceiver_resampler.forward_frames(&features.patches)
    }

    /// MAE features of `n` frames of `camera` -> embedded frame tokens (leading axis `n`).
    pub fn embed_frames(&self, camera: Camera, features: &MaeFeatures) -> Result<FrameTokens> {
        self.embed_resampled(camera, &features.cls, &self.resample(features)?)
    }

    /// As [`Self::embed_frames`], from the CLS tokens and already resampled latents.
    pub fn embed_resampled(
        &self,
        camera: Camera,
        cls: &Tensor,
        latents: &Tensor,
    ) -> Result<FrameTokens> {
        let (img, patch) = match camera {
            Camera::Static => (&self.embed_img, &self.embed_patch),
            Camera::Hand => (&self.embed_hand_img, &self.embed_hand_patch),
        };
        Ok(FrameTokens {
            cls: img.forward(cls)?,
            patches: patch.forward(latents)?,
        })
    }

    /// Builds the token sequence `(b, l * n, H)` after `embed_ln`, and its key mask `(b, l * n)`.
    pub fn stack_tokens(
        &self,
        inputs: &TokenInputs<'_>,
        layout: &TokenLayout,
    ) -> Result<(Tensor, Tensor)> {
        let (b, l, h) = inputs.frames.cls.dims3()?;
        // The official model takes exactly seq_len timesteps. A shorter window (the first l
        // rows of the timestep embedding) gives, by causality, exactly what the official
        // right-padded window gives at those timesteps: incremental inference uses that.
        if l == 0 || l > self.cfg.seq_len {
            candle_core::bail!(
                "{l} timesteps, the model's timestep embedding has seq_len = {} rows",
                self.cfg.seq_len
            )
        }
        let time = &self.embed_timestep.narrow(0, 0, l)?; // (l, H), row t for timestep t
        let time_tok = time.unsqueeze(1)?; // (l, 1, H)
        let per_step = |x: &Tensor| -> Result<Tensor> { x.broadcast_add(time)?.unsqueeze(2) };
        let per_latent = |x: &Tensor| -> Result<Tensor> { x.broadcast_add(&time_tok) };
        let lang = inputs
            .language
            .reshape((b, 1, h))?
            .broadcast_add(time)?
            .unsqueeze(2)?;
        let mut parts = vec![lang];
        if layout.state {
            let state = inputs.state.ok_or_else(|| {
                candle_core::Error::Msg("the layout has a state token, no state given".into())
            })?;
            parts.push(per_step(state)?);
        }
        parts.push(per_latent(&inputs.frames.patches)?);
        parts.push(per_step(&inputs.frames.cls)?);
        if layout.hand {
            let hand = inputs.hand_frames.ok_or_else(|| {
                candle_core::Error::Msg(
                    "the layout has hand-camera tokens, no hand frames given".into(),
                )
            })?;
            parts.push(per_latent(&hand.patches)?);
            parts.push(per_step(&hand.cls)?);
        }
        let nq = layout.num_obs_queries();
        if layout.act_query {
            parts.push(
                self.action_queries
                    .reshape((1, 1, 1, h))?
                    .broadcast_as((b, l, 1, h))?
                    .contiguous()?,
            );
        }
        if layout.obs_queries {
            parts.push(
                self.obs_queries
                    .reshape((1, 1, nq, h))?
                    .broadcast_as((b, l, nq, h))?
                    .contiguous()?,
            );
        }
        if layout.obs_hand_queries {
            parts.push(
                self.obs_hand_queries
                    .reshape((1, 1, nq, h))?
                    .broadcast_as((b, l, nq, h))?
                    .contiguous()?,
            );
        }
        let n = layout.tokens_per_step();
        let stacked = Tensor::cat(&parts, 2)?.reshape((b, l * n, h))?;
        let stacked = self.embed_ln.forward(&stacked)?;
        let key_mask = layout.key_mask(inputs.attention_mask, stacked.dtype())?;
        Ok((stacked, key_mask))
    }

    /// Runs the trunk and the heads the layout asks for. Returns the outputs and the trunk's
    /// `last_hidden_state` `(b, l * n, H)`. `train` is the step's dropout stream in training.
    pub fn forward_tokens(
        &self,
        inputs: &TokenInputs<'_>,
        layout: &TokenLayout,
        train: Option<&DropoutStream>,
        mut trace: Option<&mut Trace>,
    ) -> Result<(Gr1Outputs, Tensor)> {
        layout.validate().map_err(candle_core::Error::Msg)?;
        let (b, l, h) = inputs.frames.cls.dims3()?;
        let (stacked, key_mask) = self.stack_tokens(inputs, layout)?;
        record(&mut trace, "inter.stacked_inputs_after_embed_ln", &stacked);
        record(
            &mut trace,
            "inter.stacked_attention_mask",
            &key_mask.to_dtype(DType::I64)?,
        );
        let hidden = self.transformer.forward(&stacked, &key_mask, train)?;
        record(&mut trace, "inter.last_hidden_state", &hidden);
        let n = layout.tokens_per_step();
        let x = hidden.reshape((b, l, n, h))?;
        let mut out = Gr1Outputs::default();
        if let Some(i) = layout.act_index() {
            let act = self.action_head.forward(&x.narrow(2, i, 1)?.squeeze(2)?)?;
            out.arm_action_preds = Some(act.arm);
            out.gripper_action_preds = Some(act.gripper_logit);
        }
        let nq = layout.num_obs_queries();
        if let Some(i) = layout.offset(TokenKind::ObsQuery) {
            out.obs_preds = Some(self.decoder.forward(&x.narrow(2, i, nq)?)?);
        }
        if let Some(i) = layout.offset(TokenKind::ObsHandQuery) {
            out.obs_hand_preds = Some(self.decoder.forward(&x.narrow(2, i, nq)?)?);
        }
        Ok((out, hidden))
    }
}

/// The inputs of one forward pass, as the official `GR1.forward` takes them.
#[derive(Debug, Clone)]
pub struct Gr1Inputs {
    /// `(b, l, 3, S, S)` ImageNet-normalised static-camera frames (f32).
    pub rgb: Tensor,
    /// `(b, l, 3, S, S)` hand-camera frames, required when the layout uses the hand camera.
    pub hand_rgb: Option<Tensor>,
    /// Robot state, required unless the layout is video pre-training.
    pub state: Option<RobotState>,
    /// `(b, n <= 77)` CLIP token ids.
    pub language: Tensor,
    /// `(b, l)` 1 for real timesteps, 0 for padding.
    pub attention_mask: Tensor,
}

/// GR-1: frozen encoders plus the trainable core.
#[derive(Debug, Clone)]
pub struct Gr1 {
    /// CLIP and MAE.
    pub encoders: FrozenEncoders,
    /// The trained part.
    pub core: Gr1Core,
}

impl Gr1 {
    /// Builds GR-1 from `vb` at the root of an official state dict, running with `k`.
    pub fn new(cfg: &Gr1Config, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            encoders: FrozenEncoders::new(cfg, k, vb.clone())?,
            core: Gr1Core::new(cfg, k, vb)?,
        })
    }

    /// The kernels the model runs with.
    pub fn kernels(&self) -> Kernels {
        self.core.kernels()
    }

    /// The device its weights live on.
    pub fn device(&self) -> &candle_core::Device {
        self.core.embed_timestep.device()
    }

    /// The configuration.
    pub fn config(&self) -> &Gr1Config {
        self.core.config()
    }

    /// The official forward pass with `layout` (see [`Gr1Config::layout`]); `train`, the
    /// step's dropout stream, enables dropout. With `trace`, the fixture's intermediates
    /// (`inter.*`) are recorded.
    pub fn forward(
        &self,
        inputs: &Gr1Inputs,
        layout: &TokenLayout,
        train: Option<&DropoutStream>,
        mut trace: Option<&mut Trace>,
    ) -> Result<Gr1Outputs> {
        let encoded = self.encode_inputs(inputs, layout, trace.as_deref_mut())?;
        self.forward_encoded(inputs, &encoded, layout, train, trace)
    }

    /// What the frozen encoders make of `inputs`: the normalised CLIP feature and the MAE
    /// features of every frame of the cameras `layout` uses.
    pub fn encode_inputs(
        &self,
        inputs: &Gr1Inputs,
        layout: &TokenLayout,
        mut trace: Option<&mut Trace>,
    ) -> Result<EncodedInputs> {
        let (b, l, c, hh, ww) = inputs.rgb.dims5()?;
        let raw = self.encoders.clip.forward(&inputs.language)?;
        record(&mut trace, "inter.lang_clip_raw", &raw);
        let language = normalize_text_features(&raw)?;
        record(&mut trace, "inter.lang_clip_normalized", &language);
        let mut camera = |images: &Tensor, tag: &str| -> Result<MaeFeatures> {
            let feats = self
                .encoders
                .encode_images(&images.reshape((b * l, c, hh, ww))?)?;
            record(&mut trace, &format!("inter.mae_{tag}_cls"), &feats.cls);
            record(
                &mut trace,
                &format!("inter.mae_{tag}_patches"),
                &feats.patches,
            );
            Ok(feats)
        };
        let rgb = camera(&inputs.rgb, "rgb")?;
        let hand = if layout.hand {
            let hand = inputs.hand_rgb.as_ref().ok_or_else(|| {
                candle_core::Error::Msg("the layout uses the hand camera, no hand_rgb given".into())
            })?;
            Some(camera(hand, "hand")?)
        } else {
            None
        };
        Ok(EncodedInputs {
            language,
            rgb,
            hand,
        })
    }

    /// The forward pass from the encoders' outputs (computed by [`Self::encode_inputs`] or read
    /// from a feature cache); `inputs` gives the state, the mask and the video targets.
    pub fn forward_encoded(
        &self,
        inputs: &Gr1Inputs,
        encoded: &EncodedInputs,
        layout: &TokenLayout,
        train: Option<&DropoutStream>,
        mut trace: Option<&mut Trace>,
    ) -> Result<Gr1Outputs> {
        let (b, l, _, _, _) = inputs.rgb.dims5()?;
        let cfg = self.config();
        let language = self.core.embed_language(&encoded.language)?;
        let state = match (&inputs.state, layout.state) {
            (Some(s), true) => Some(self.core.embed_state(s)?),
            (None, true) => {
                candle_core::bail!("the layout has a state token, the inputs have no state")
            }
            (_, false) => None,
        };
        let camera = |feats: &MaeFeatures,
                      cam: Camera,
                      trace: &mut Option<&mut Trace>|
         -> Result<FrameTokens> {
            let tag = match cam {
                Camera::Static => "rgb",
                Camera::Hand => "hand",
            };
            let latents = self.core.resample(feats)?;
            record(
                trace,
                &format!("inter.resampler_{tag}"),
                &latents.unsqueeze(1)?,
            );
            self.core
                .embed_resampled(cam, &feats.cls, &latents)?
                .unflatten(b, l)
        };
        let frames = camera(&encoded.rgb, Camera::Static, &mut trace)?;
        let hand_frames = match (layout.hand, &encoded.hand) {
            (true, Some(h)) => Some(camera(h, Camera::Hand, &mut trace)?),
            (true, None) => candle_core::bail!(
                "the layout uses the hand camera, the encoded inputs have no hand features"
            ),
            (false, _) => None,
        };
        let tokens = TokenInputs {
            language: &language,
            state: state.as_ref(),
            frames: &frames,
            hand_frames: hand_frames.as_ref(),
            attention_mask: &inputs.attention_mask,
        };
        let (mut out, _) = self.core.forward_tokens(&tokens, layout, train, trace)?;
        let (patch, norm, k) = (cfg.decoder.patch_size, cfg.norm_pixel_loss, self.kernels());
        if layout.obs_queries {
            out.obs_targets = Some(pixel_targets(&inputs.rgb, patch, norm, k)?);
        }
        if layout.obs_hand_queries {
            if let Some(hand) = &inputs.hand_rgb {
                out.obs_hand_targets = Some(pixel_targets(hand, patch, norm, k)?);
            }
        }
        Ok(out)
    }
}
