//! The robot-facing GR-1 policy: `reset(instruction)`, then `step(observation) -> action`.
//!
//! The history is kept exactly as the official CALVIN evaluation keeps it
//! (bytedance/GR-1@4a2e956:evaluation/calvin_evaluation.py, spec section 8.3): `reset` clears it
//! (the evaluation calls it at every subtask); each step appends the frame and drops the oldest
//! beyond `seq_len`; the window is left-aligned (real frames first, padding after); the action
//! is the one of the last real timestep; the gripper command is +1 (open) when
//! `sigmoid(logit) > 0.5`, else -1; arm values are passed through raw.
//!
//! Two ways to compute a step, with the same actions:
//!
//! * [`InferenceMode::Uncached`] is the official step: tokenize the instruction, run CLIP, run
//!   the MAE on all `2 * seq_len` images of the zero-padded window, then the trunk.
//! * [`InferenceMode::Cached`] (the default) encodes the language once per `reset` and, per
//!   step, only the two new images (MAE, resampler and embeddings, kept per frame), then re-runs
//!   the trunk, whose timestep embeddings shift with the window, on the real timesteps only.
//!   Causal attention makes the padded tail irrelevant to the last real action, so the two paths
//!   agree to float rounding (tested within 1e-5).

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use gr1_encoders::ClipTokenizer;
use gr1_model::{Camera, FrameTokens, Gr1, Gr1Inputs, RobotState, TokenInputs, TrainingTargets};
use gr1_preprocess::gripper_one_hot;
use gr1_preprocess::image::preprocess_u8_hwc;

use crate::known::{KnownInstructions, Snap};

/// Errors of a policy step; each says which input was wrong.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// An observation field does not fit the model.
    #[error("observation `{field}`: {message}")]
    Observation {
        /// The field.
        field: &'static str,
        /// What was expected and found.
        message: String,
    },
    /// `step` before any `reset`.
    #[error("no instruction: call reset(instruction) before step")]
    NoInstruction,
    /// The instruction cannot be tokenized.
    #[error(transparent)]
    Tokenizer(#[from] gr1_encoders::TokenizerError),
    /// The known instructions cannot be used.
    #[error("known instructions: {0}")]
    KnownInstructions(String),
    /// The model failed.
    #[error("model: {0}")]
    Model(#[from] candle_core::Error),
}

pub use gr1_preprocess::Image;

/// What the robot observes at one control step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// The static camera (CALVIN `rgb_static`, 200 x 200).
    pub rgb_static: Image,
    /// The gripper camera (CALVIN `rgb_gripper`, 84 x 84); required when the model uses it.
    pub rgb_gripper: Option<Image>,
    /// The arm state as the model reads it (`state.arm_dim` values; CALVIN: `robot_obs[0:6]`,
    /// tcp position and Euler angles, raw).
    pub arm: Vec<f32>,
    /// `robot_obs[14]`: the gripper action, -1 closed, +1 open.
    pub gripper: f32,
}

impl Observation {
    /// Arm and gripper from CALVIN's 15-value `robot_obs`, or from 7 values (arm 6 + gripper).
    pub fn state_from_slice(state: &[f32]) -> Result<(Vec<f32>, f32), PolicyError> {
        match state.len() {
            15 | 7 => Ok((state[..6].to_vec(), state[state.len() - 1])),
            n => Err(PolicyError::Observation {
                field: "state",
                message: format!(
                    "{n} values, expected 7 (arm 6 + gripper) or 15 (CALVIN robot_obs)"
                ),
            }),
        }
    }
}

/// The action sent to the robot: CALVIN `rel_actions` convention.
#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    /// The arm action, raw model outputs (`action_head.arm_dim` values; CALVIN: relative
    /// position (3) and Euler (3) deltas).
    pub arm: Vec<f32>,
    /// +1 open, -1 close.
    pub gripper: f32,
    /// The gripper logit before thresholding.
    pub gripper_logit: f32,
}

impl Action {
    /// `[arm..., gripper]`: the 7-vector a CALVIN environment takes.
    pub fn to_vec(&self) -> Vec<f32> {
        let mut v = self.arm.clone();
        v.push(self.gripper);
        v
    }
}

/// How a step is computed (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InferenceMode {
    /// Per-frame encoder outputs and the language embedding are cached.
    Cached,
    /// Everything is recomputed every step, as the official evaluation does.
    Uncached,
}

/// Time spent in the last step.
#[derive(Debug, Clone, Copy, Default)]
pub struct StepTiming {
    /// Pre-processing (resize, normalisation), milliseconds.
    pub preprocess_ms: f64,
    /// Encoders, trunk and heads, milliseconds.
    pub model_ms: f64,
}

/// One frame of the history, in the form each mode needs.
#[derive(Debug, Clone)]
enum Frame {
    Encoded {
        frame: FrameTokens,
        hand: Option<FrameTokens>,
        state: Tensor,
    },
    Raw {
        rgb: Tensor,
        hand: Option<Tensor>,
        arm: Vec<f32>,
        gripper: f32,
    },
}

/// A GR-1 policy session (one robot, one history).
pub struct Gr1Policy {
    model: Arc<Gr1>,
    tokenizer: Arc<ClipTokenizer>,
    mode: InferenceMode,
    instruction: Option<String>,
    /// The phrasing the model reads the instruction as ([`Self::with_known_instructions`]).
    snap: Option<Snap>,
    known: Option<Arc<KnownInstructions>>,
    language: Option<Tensor>,
    history: VecDeque<Frame>,
    timing: StepTiming,
}

impl Gr1Policy {
    /// A policy over a shared model and tokenizer.
    pub fn new(model: Arc<Gr1>, tokenizer: Arc<ClipTokenizer>, mode: InferenceMode) -> Self {
        Self {
            model,
            tokenizer,
            mode,
            instruction: None,
            snap: None,
            known: None,
            language: None,
            history: VecDeque::new(),
            timing: StepTiming::default(),
        }
    }

    /// Reads every instruction as the nearest of `known` ([`crate::known`]): for a model whose
    /// text tower does not carry new phrasings over.
    pub fn with_known_instructions(mut self, known: Arc<KnownInstructions>) -> Self {
        self.known = Some(known);
        self
    }

    /// The known phrasing the current instruction is read as, when known instructions are set.
    pub fn snapped(&self) -> Option<&Snap> {
        self.snap.as_ref()
    }

    /// The model.
    pub fn model(&self) -> &Gr1 {
        &self.model
    }

    /// The current instruction.
    pub fn instruction(&self) -> Option<&str> {
        self.instruction.as_deref()
    }

    /// Frames in the history (at most `seq_len`).
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    /// Timing of the last step.
    pub fn last_timing(&self) -> StepTiming {
        self.timing
    }

    fn device(&self) -> Device {
        self.model.core.transformer.wte().device().clone()
    }

    /// What the model reads `instruction` as: the snapped phrasing, else itself.
    fn read_as<'a>(&'a self, instruction: &'a str) -> &'a str {
        self.snap.as_ref().map_or(instruction, |s| s.text.as_str())
    }

    fn tokens(&self, text: &str) -> Result<Tensor, PolicyError> {
        let ids = self.tokenizer.encode(text, false)?;
        let n = ids.len();
        Ok(Tensor::from_vec(ids, (1, n), &self.device())?)
    }

    /// Starts a subtask: clears the history and sets the instruction (encoded once in cached mode).
    pub fn reset(&mut self, instruction: &str) -> Result<(), PolicyError> {
        self.tokens(instruction)?; // fails early on a bad instruction
        self.snap = match &self.known {
            Some(k) => Some(k.nearest(&self.model, &self.tokenizer, instruction)?),
            None => None,
        };
        let tokens = self.tokens(self.read_as(instruction))?;
        self.history.clear();
        self.language = match self.mode {
            InferenceMode::Cached => {
                let feat = self.model.encoders.encode_language(&tokens)?;
                Some(self.model.core.embed_language(&feat)?)
            }
            InferenceMode::Uncached => None,
        };
        self.instruction = Some(instruction.to_string());
        Ok(())
    }

    fn image(&self, field: &'static str, img: &Image) -> Result<Tensor, PolicyError> {
        let size = self.model.config().mae.img_size;
        if img.height == 0 || img.width == 0 || img.pixels.len() != img.height * img.width * 3 {
            return Err(PolicyError::Observation {
                field,
                message: format!(
                    "{} bytes for {} x {} x 3",
                    img.pixels.len(),
                    img.height,
                    img.width
                ),
            });
        }
        Ok(preprocess_u8_hwc(
            &img.pixels,
            img.height,
            img.width,
            size,
            &self.device(),
        )?)
    }

    /// One control step: appends `obs` to the history and returns the action.
    pub fn step(&mut self, obs: &Observation) -> Result<Action, PolicyError> {
        let instruction = self.instruction.clone().ok_or(PolicyError::NoInstruction)?;
        let use_hand = self.model.config().use_hand_rgb;
        if use_hand && obs.rgb_gripper.is_none() {
            return Err(PolicyError::Observation {
                field: "rgb_gripper",
                message: "missing; the model uses the gripper camera".into(),
            });
        }
        let arm_dim = self.model.config().state.arm_dim;
        if obs.arm.len() != arm_dim {
            return Err(PolicyError::Observation {
                field: "state",
                message: format!(
                    "{} arm values, the model reads {arm_dim} (state.arm_dim)",
                    obs.arm.len()
                ),
            });
        }
        if obs.arm.iter().chain([&obs.gripper]).any(|v| !v.is_finite()) {
            return Err(PolicyError::Observation {
                field: "state",
                message: "not finite".into(),
            });
        }
        let t0 = Instant::now();
        let rgb = self.image("rgb_static", &obs.rgb_static)?;
        let hand = match (&obs.rgb_gripper, use_hand) {
            (Some(img), true) => Some(self.image("rgb_gripper", img)?),
            _ => None,
        };
        let t1 = Instant::now();
        let frame = match self.mode {
            InferenceMode::Cached => self.encode_frame(&rgb, hand.as_ref(), obs)?,
            InferenceMode::Uncached => Frame::Raw {
                rgb,
                hand,
                arm: obs.arm.clone(),
                gripper: obs.gripper,
            },
        };
        self.history.push_back(frame);
        while self.history.len() > self.model.config().seq_len {
            self.history.pop_front();
        }
        let (arm, logit) = match self.mode {
            InferenceMode::Cached => self.act_cached()?,
            InferenceMode::Uncached => self.act_uncached(self.read_as(&instruction))?,
        };
        self.timing = StepTiming {
            preprocess_ms: (t1 - t0).as_secs_f64() * 1e3,
            model_ms: t1.elapsed().as_secs_f64() * 1e3,
        };
        Ok(Action {
            arm,
            gripper: gr1_heads::gripper_command(logit),
            gripper_logit: logit,
        })
    }

    fn state_tensors(&self, arm: &[f32], gripper: f32) -> Result<RobotState, PolicyError> {
        let dev = self.device();
        Ok(RobotState {
            arm: Tensor::from_vec(arm.to_vec(), (1, 1, arm.len()), &dev)?,
            gripper: Tensor::from_vec(gripper_one_hot(gripper).to_vec(), (1, 1, 2), &dev)?,
        })
    }

    fn encode_frame(
        &self,
        rgb: &Tensor,
        hand: Option<&Tensor>,
        obs: &Observation,
    ) -> Result<Frame, PolicyError> {
        let core = &self.model.core;
        let encode = |img: &Tensor, cam: Camera| -> Result<FrameTokens, PolicyError> {
            let feats = self.model.encoders.encode_images(&img.unsqueeze(0)?)?;
            Ok(core.embed_frames(cam, &feats)?)
        };
        let frame = encode(rgb, Camera::Static)?;
        let hand = hand.map(|h| encode(h, Camera::Hand)).transpose()?;
        let state = core
            .embed_state(&self.state_tensors(&obs.arm, obs.gripper)?)?
            .squeeze(0)?; // (1, H)
        Ok(Frame::Encoded { frame, hand, state })
    }

    fn act_cached(&self) -> Result<(Vec<f32>, f32), PolicyError> {
        let core = &self.model.core;
        let l = self.history.len();
        let (mut cls, mut patches, mut hcls, mut hpatches, mut states) =
            (vec![], vec![], vec![], vec![], vec![]);
        for f in &self.history {
            if let Frame::Encoded { frame, hand, state } = f {
                cls.push(frame.cls.clone());
                patches.push(frame.patches.clone());
                if let Some(h) = hand {
                    hcls.push(h.cls.clone());
                    hpatches.push(h.patches.clone());
                }
                states.push(state.clone());
            }
        }
        let window = |c: &[Tensor], p: &[Tensor]| -> candle_core::Result<FrameTokens> {
            Ok(FrameTokens {
                cls: Tensor::cat(c, 0)?.unsqueeze(0)?,     // (1, l, H)
                patches: Tensor::cat(p, 0)?.unsqueeze(0)?, // (1, l, n, H)
            })
        };
        let frames = window(&cls, &patches)?;
        let hand = if hcls.is_empty() {
            None
        } else {
            Some(window(&hcls, &hpatches)?)
        };
        let state = Tensor::cat(&states, 0)?.unsqueeze(0)?;
        let language = self.language.as_ref().ok_or(PolicyError::NoInstruction)?;
        let mask = Tensor::ones((1, l), DType::U8, &self.device())?;
        let layout = self.model.config().layout(TrainingTargets::ACT_ONLY);
        let tokens = TokenInputs {
            language,
            state: Some(&state),
            frames: &frames,
            hand_frames: hand.as_ref(),
            attention_mask: &mask,
        };
        let (out, _) = core.forward_tokens(&tokens, &layout, None, None)?;
        last_action(&out, l - 1)
    }

    fn act_uncached(&self, instruction: &str) -> Result<(Vec<f32>, f32), PolicyError> {
        let cfg = self.model.config();
        let (l, n) = (cfg.seq_len, self.history.len());
        let d = cfg.state.arm_dim;
        let dev = self.device();
        let s = cfg.mae.img_size;
        let zeros = Tensor::zeros((3, s, s), DType::F32, &dev)?;
        let (mut rgb, mut hand, mut arm, mut grip) = (vec![], vec![], vec![0f32; l * d], vec![]);
        for (t, f) in self.history.iter().enumerate() {
            if let Frame::Raw {
                rgb: r,
                hand: h,
                arm: a,
                gripper,
            } = f
            {
                rgb.push(r.clone());
                hand.push(h.clone().unwrap_or_else(|| zeros.clone()));
                arm[t * d..(t + 1) * d].copy_from_slice(a);
                grip.extend(gripper_one_hot(*gripper));
            }
        }
        for _ in n..l {
            rgb.push(zeros.clone());
            hand.push(zeros.clone());
            grip.extend(gripper_one_hot(-1.0)); // the evaluation pads the gripper with -1
        }
        let mut mask = vec![0u8; l];
        mask[..n].fill(1);
        let inputs = Gr1Inputs {
            rgb: Tensor::stack(&rgb, 0)?.unsqueeze(0)?,
            hand_rgb: cfg
                .use_hand_rgb
                .then(|| Tensor::stack(&hand, 0).and_then(|t| t.unsqueeze(0)))
                .transpose()?,
            state: Some(RobotState {
                arm: Tensor::from_vec(arm, (1, l, d), &dev)?,
                gripper: Tensor::from_vec(grip, (1, l, 2), &dev)?,
            }),
            language: self.tokens(instruction)?,
            attention_mask: Tensor::from_vec(mask, (1, l), &dev)?,
        };
        let out =
            self.model
                .forward(&inputs, &cfg.layout(TrainingTargets::ACT_ONLY), None, None)?;
        last_action(&out, n - 1)
    }
}

fn last_action(out: &gr1_model::Gr1Outputs, t: usize) -> Result<(Vec<f32>, f32), PolicyError> {
    let arm = out
        .arm_action_preds
        .as_ref()
        .expect("act layout")
        .get(0)?
        .get(t)?
        .to_vec1::<f32>()?;
    let logit = out
        .gripper_action_preds
        .as_ref()
        .expect("act layout")
        .get(0)?
        .get(t)?
        .to_vec1::<f32>()?[0];
    Ok((arm, logit))
}
