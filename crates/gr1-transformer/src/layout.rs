//! GR-1's token layout per timestep and the key mask the trunk receives.
//!
//! bytedance/GR-1@4a2e956:models/gr1.py stacks, for every timestep t, in this order:
//!
//! | tokens | count | present when |
//! | --- | --- | --- |
//! | language | 1 | always |
//! | state | 1 | robot data (not in video pre-training) |
//! | static-camera patch latents | `num_latents` (9) | always |
//! | static-camera CLS | 1 | always |
//! | hand-camera patch latents, hand CLS | `num_latents` + 1 | `use_hand_rgb` |
//! | \[ACT\] query | 1 | `act_pred` |
//! | \[OBS\] queries | `num_latents` + 1 | `fwd_pred` |
//! | \[OBS_HAND\] queries | `num_latents` + 1 | `fwd_pred` and `fwd_pred_hand` |
//!
//! and flattens timestep-major: token `k` of timestep `t` sits at `t * tokens_per_step + k`.
//!
//! # Mask semantics
//! The trunk receives a *key* mask `(b, l * tokens_per_step)` of 0/1 values: 1 means "other tokens
//! may attend to this token", 0 means nobody may, not even the token itself. Every observation
//! token of timestep t carries the timestep's `attention_mask[b, t]`; every query token carries 0.
//! Combined with causal order, an \[ACT\] query of timestep t therefore sees exactly the real
//! observation tokens of timesteps 0..=t, and no token ever sees a query token. Video
//! pre-training (paper section 3.2.1) uses language, image tokens and \[OBS\] only.

use candle_core::{DType, Result, Tensor};

/// What one token of a timestep is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TokenKind {
    /// The instruction embedding (same for every timestep, plus the timestep embedding).
    Language,
    /// Arm + gripper state.
    State,
    /// One of the resampled static-camera patch latents.
    Patch,
    /// The static-camera MAE CLS token.
    Cls,
    /// One of the resampled hand-camera patch latents.
    HandPatch,
    /// The hand-camera MAE CLS token.
    HandCls,
    /// The \[ACT\] query.
    ActQuery,
    /// One of the \[OBS\] queries (static camera).
    ObsQuery,
    /// One of the \[OBS_HAND\] queries.
    ObsHandQuery,
}

impl TokenKind {
    /// Whether the token is a learned query (masked as a key for everyone).
    pub fn is_query(self) -> bool {
        matches!(self, Self::ActQuery | Self::ObsQuery | Self::ObsHandQuery)
    }
}

/// Which tokens each timestep holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TokenLayout {
    /// Resampler latents per camera (9).
    pub num_latents: usize,
    /// Whether a state token is present.
    pub state: bool,
    /// Whether the hand camera contributes tokens.
    pub hand: bool,
    /// Whether the \[ACT\] query is present.
    pub act_query: bool,
    /// Whether the \[OBS\] queries are present.
    pub obs_queries: bool,
    /// Whether the \[OBS_HAND\] queries are present.
    pub obs_hand_queries: bool,
}

impl TokenLayout {
    /// Fine-tuning on robot data with every target: 43 tokens per timestep with both cameras.
    pub fn finetune(num_latents: usize, hand: bool) -> Self {
        Self {
            num_latents,
            state: true,
            hand,
            act_query: true,
            obs_queries: true,
            obs_hand_queries: hand,
        }
    }

    /// What the official evaluation builds (`training_target = ['act_pred']`): 23 tokens.
    pub fn evaluation(num_latents: usize, hand: bool) -> Self {
        Self {
            num_latents,
            state: true,
            hand,
            act_query: true,
            obs_queries: false,
            obs_hand_queries: false,
        }
    }

    /// Video pre-training: language, static-camera image tokens and \[OBS\] (21 tokens).
    pub fn pretrain(num_latents: usize) -> Self {
        Self {
            num_latents,
            state: false,
            hand: false,
            act_query: false,
            obs_queries: true,
            obs_hand_queries: false,
        }
    }

    /// Checks the combinations the official forward pass cannot express.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.obs_hand_queries && !self.hand {
            return Err("[OBS_HAND] queries need the hand camera (use_hand_rgb)".into());
        }
        if self.obs_hand_queries && !self.obs_queries {
            return Err(
                "[OBS_HAND] queries (fwd_pred_hand) need the [OBS] queries (fwd_pred)".into(),
            );
        }
        if self.act_query && !self.state {
            return Err("the [ACT] query needs the state token (robot data)".into());
        }
        Ok(())
    }

    /// The tokens of one timestep, in order.
    pub fn kinds(&self) -> Vec<TokenKind> {
        let n = self.num_latents;
        let mut kinds = vec![TokenKind::Language];
        if self.state {
            kinds.push(TokenKind::State);
        }
        kinds.extend(std::iter::repeat_n(TokenKind::Patch, n));
        kinds.push(TokenKind::Cls);
        if self.hand {
            kinds.extend(std::iter::repeat_n(TokenKind::HandPatch, n));
            kinds.push(TokenKind::HandCls);
        }
        if self.act_query {
            kinds.push(TokenKind::ActQuery);
        }
        if self.obs_queries {
            kinds.extend(std::iter::repeat_n(TokenKind::ObsQuery, n + 1));
        }
        if self.obs_hand_queries {
            kinds.extend(std::iter::repeat_n(TokenKind::ObsHandQuery, n + 1));
        }
        kinds
    }

    /// Tokens per timestep.
    pub fn tokens_per_step(&self) -> usize {
        let n = self.num_latents;
        1 + self.state as usize
            + (n + 1) * (1 + self.hand as usize)
            + self.act_query as usize
            + (n + 1) * (self.obs_queries as usize + self.obs_hand_queries as usize)
    }

    /// Tokens per timestep that carry the timestep's mask (all but the queries).
    pub fn observation_tokens(&self) -> usize {
        1 + self.state as usize + (self.num_latents + 1) * (1 + self.hand as usize)
    }

    /// Index within a timestep of the first token of `kind`, if the layout has it.
    pub fn offset(&self, kind: TokenKind) -> Option<usize> {
        self.kinds().iter().position(|k| *k == kind)
    }

    /// Index of the \[ACT\] query within a timestep.
    pub fn act_index(&self) -> Option<usize> {
        self.offset(TokenKind::ActQuery)
    }

    /// Number of \[OBS\] (or \[OBS_HAND\]) queries: `num_latents + 1`.
    pub fn num_obs_queries(&self) -> usize {
        self.num_latents + 1
    }

    /// Builds the key mask `(b, l * tokens_per_step)` from the per-timestep `attention_mask`
    /// `(b, l)` (any numeric dtype; nonzero = real timestep), as values 0.0 / 1.0 in `dtype`.
    pub fn key_mask(&self, attention_mask: &Tensor, dtype: DType) -> Result<Tensor> {
        let (b, l) = attention_mask.dims2()?;
        let m = attention_mask
            .to_dtype(DType::F32)?
            .ne(0f64)?
            .to_dtype(dtype)?
            .reshape((b, l, 1))?;
        let n_obs = self.observation_tokens();
        let n_query = self.tokens_per_step() - n_obs;
        let obs = m.broadcast_as((b, l, n_obs))?;
        let per_step = if n_query > 0 {
            let queries = Tensor::zeros((b, l, n_query), dtype, attention_mask.device())?;
            Tensor::cat(&[&obs, &queries], 2)?
        } else {
            obs.contiguous()?
        };
        per_step.reshape((b, l * self.tokens_per_step()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn token_counts_match_the_spec_table() {
        let cases = [
            (TokenLayout::evaluation(9, false).tokens_per_step(), 13),
            (TokenLayout::evaluation(9, true).tokens_per_step(), 23),
            (TokenLayout::finetune(9, true).tokens_per_step(), 43),
            (
                TokenLayout {
                    obs_hand_queries: false,
                    ..TokenLayout::finetune(9, true)
                }
                .tokens_per_step(),
                33,
            ),
            (TokenLayout::pretrain(9).tokens_per_step(), 21),
        ];
        for (got, want) in cases {
            assert_eq!(got, want);
        }
        let l = TokenLayout::finetune(9, true);
        assert_eq!(l.kinds().len(), 43);
        assert_eq!(l.act_index(), Some(22));
        assert_eq!(l.offset(TokenKind::ObsQuery), Some(23));
        assert_eq!(l.offset(TokenKind::ObsHandQuery), Some(33));
        assert_eq!(l.offset(TokenKind::HandCls), Some(21));
        assert_eq!(l.offset(TokenKind::Cls), Some(11));
        let p = TokenLayout::pretrain(9);
        assert_eq!(p.offset(TokenKind::Patch), Some(1));
        assert_eq!(p.offset(TokenKind::ObsQuery), Some(11));
    }

    #[test]
    fn invalid_layouts_are_rejected() {
        let mut l = TokenLayout::finetune(9, true);
        l.hand = false;
        assert!(l.validate().unwrap_err().contains("hand camera"));
        let mut l = TokenLayout::finetune(9, true);
        l.obs_queries = false;
        assert!(l.validate().unwrap_err().contains("fwd_pred"));
        assert!(TokenLayout::pretrain(9).validate().is_ok());
    }

    #[test]
    fn key_mask_repeats_timestep_mask_and_zeroes_queries() -> Result<()> {
        let l = TokenLayout::finetune(2, true); // 1+1+3+3+1+3+3 = 15
        assert_eq!(l.tokens_per_step(), 15);
        let am = Tensor::new(&[[1i64, 1, 0]], &Device::Cpu)?;
        let m = l.key_mask(&am, DType::F32)?.to_vec2::<f32>()?;
        assert_eq!(m[0].len(), 45);
        let kinds = l.kinds();
        for (i, v) in m[0].iter().enumerate() {
            let (t, k) = (i / 15, i % 15);
            let want = if kinds[k].is_query() || t == 2 {
                0.0
            } else {
                1.0
            };
            assert_eq!(*v, want, "token {i}");
        }
        Ok(())
    }
}
