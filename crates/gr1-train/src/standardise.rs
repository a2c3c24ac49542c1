//! Input standardisation folded into fresh input projections.
//!
//! GR-1 feeds the raw robot state (`robot_obs[0:6]`: metres and radians, spread over a few
//! centimetres) through `embed_arm_state`, and CLIP's sentence feature through `embed_lang`,
//! then adds an N(0, 1) timestep embedding. With a freshly initialised `embed_arm_state` the
//! sample-to-sample variation of the state token is about 1% of its norm, and a fresh small
//! text encoder gives nearly parallel features for every instruction, so a fresh model sees its
//! two most informative inputs as constants and takes thousands of steps to find them (the demo
//! measured the arm loss flat at the mean action's level for 2,000 steps without this, falling
//! by a quarter with it).
//!
//! [`InputStats::measure`] takes the dataset's per-dimension mean `m` and standard deviation
//! `s` of each input; [`Trainer::standardise_inputs`] folds them into the layer's weights,
//! `W' = W diag(1/s)`, `b' = b - W' m`, so the layer starts out seeing standardised inputs,
//! scales `embed_state` and `embed_lang` so that their tokens vary over the data by 1 per
//! dimension, and a fresh timestep embedding to a spread of 0.3. The
//! architecture, the parameter names and inference are unchanged: the result is an ordinary
//! GR-1 checkpoint. Only layers that start fresh are touched (never weights loaded from a
//! checkpoint), and only at the start of a run (a resumed run has the folded weights already).

use std::collections::BTreeSet;

use candle_core::Tensor;
use gr1_data::Sample;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};
use crate::trainer::Trainer;

/// The spread a fresh timestep embedding is given (PyTorch's `nn.Embedding` starts it at
/// N(0, 1)): it tags the step without drowning the state and language tokens, whose spread
/// over the data is made 1. On the demo's data, with the tokens made 1, the arm loss after
/// 1,200 steps was 0.075 with N(0, 1) and 0.064-0.066 with 0.1-0.3.
const TIMESTEP_STD: f32 = 0.3;

/// Dimensions whose spread is below this are only centred (e.g. a constant roll and pitch).
const MIN_STD: f32 = 1e-4;

/// Mean and standard deviation of one input, per dimension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Moments {
    /// Per-dimension mean.
    pub mean: Vec<f32>,
    /// Per-dimension standard deviation (1 where the input does not vary).
    pub std: Vec<f32>,
    /// How many vectors they were measured on.
    pub count: usize,
}

impl Moments {
    /// The moments of `rows` (each of length `dim`); None when there are none.
    pub fn of(rows: &[Vec<f32>], dim: usize) -> Option<Self> {
        if rows.is_empty() {
            return None;
        }
        let n = rows.len() as f64;
        let mean: Vec<f64> = (0..dim)
            .map(|d| rows.iter().map(|r| r[d] as f64).sum::<f64>() / n)
            .collect();
        let std = (0..dim)
            .map(|d| {
                let v = rows
                    .iter()
                    .map(|r| (r[d] as f64 - mean[d]).powi(2))
                    .sum::<f64>()
                    / n;
                let s = v.sqrt() as f32;
                if s < MIN_STD {
                    1.0
                } else {
                    s
                }
            })
            .collect();
        Some(Self {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            std,
            count: rows.len(),
        })
    }
}

/// What [`Trainer::standardise_inputs`] measured and folded.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct InputStats {
    /// Arm state (`embed_arm_state`), over the valid steps of the samples.
    pub arm_state: Option<Moments>,
    /// CLIP sentence features (`embed_lang`), over the distinct instructions of the samples.
    pub language: Option<Moments>,
    /// The layers the statistics were folded into.
    pub folded: Vec<String>,
    /// The factor `embed_state.weight` was scaled by, when it was.
    pub state_token_scale: Option<f32>,
    /// The factor `embed_lang.weight` was scaled by, when it was.
    pub language_token_scale: Option<f32>,
    /// The factor a fresh `embed_timestep.weight` was scaled by (to a spread of 0.3).
    pub timestep_scale: Option<f32>,
}

/// The inputs of a set of samples: arm `(k*arm_dim)` and gripper `(k*2)` states of the valid
/// steps, and the CLIP features `(m, d)` of the distinct instructions (None for fewer than two).
struct Inputs {
    arm: Vec<f32>,
    arm_dim: usize,
    gripper: Vec<f32>,
    language: Option<Tensor>,
}

impl Inputs {
    fn of(trainer: &Trainer, samples: &[Sample]) -> Result<Self> {
        let (arm, arm_dim, gripper) = valid_states(samples);
        let texts = distinct_instructions(samples);
        let language = if texts.len() < 2 {
            None
        } else {
            let ids = trainer.token_ids(&texts)?.to_device(&trainer.device())?;
            Some(trainer.model.encoders.encode_language(&ids)?)
        };
        Ok(Self {
            arm,
            arm_dim,
            gripper,
            language,
        })
    }

    fn stats(&self) -> Result<InputStats> {
        let d = self.arm_dim.max(1);
        let arm: Vec<Vec<f32>> = self.arm.chunks(d).map(<[f32]>::to_vec).collect();
        let language = match &self.language {
            Some(f) => Moments::of(&f.to_vec2()?, f.dim(1)?),
            None => None,
        };
        Ok(InputStats {
            arm_state: Moments::of(&arm, d),
            language,
            ..Default::default()
        })
    }
}

impl InputStats {
    /// Measures the inputs of `samples` with the trainer's own text encoder.
    pub fn measure(trainer: &Trainer, samples: &[Sample]) -> Result<Self> {
        Inputs::of(trainer, samples)?.stats()
    }
}

/// `W' = W diag(1/s)`, `b' = b - W' m` on the `Var`s `layer.weight` `(out, in)` and `layer.bias`.
fn fold(trainer: &Trainer, layer: &str, m: &Moments) -> Result<()> {
    let var = |k: &str| {
        trainer.opt.vars.get(k).ok_or_else(|| {
            TrainError::Checkpoint(format!("`{k}` is not a trainable tensor of this model"))
        })
    };
    let (w, b) = (
        var(&format!("{layer}.weight"))?,
        var(&format!("{layer}.bias"))?,
    );
    let (_, cols) = w.as_tensor().dims2()?;
    if cols != m.mean.len() {
        return Err(TrainError::Checkpoint(format!(
            "`{layer}` takes {cols} inputs, the data has {}",
            m.mean.len()
        )));
    }
    let inv: Vec<f32> = m.std.iter().map(|s| 1.0 / s).collect();
    let dev = w.as_tensor().device();
    let inv = Tensor::from_vec(inv, (1, cols), dev)?;
    let mean = Tensor::from_vec(m.mean.clone(), (cols, 1), dev)?;
    let w2 = w.as_tensor().broadcast_mul(&inv)?;
    let b2 = (b.as_tensor() - w2.matmul(&mean)?.squeeze(1)?)?;
    w.set(&w2)?;
    b.set(&b2)?;
    Ok(())
}

/// Divides `layer.weight` by the mean over dimensions of the standard deviation of `out`
/// `(k, H)` across its rows (the layer's outputs on the data), so that the data-dependent part
/// of the token starts at the timestep embedding's scale (1 per dimension); returns the
/// factor.
fn unit_output(trainer: &Trainer, layer: &str, out: &Tensor) -> Result<f32> {
    let centred = out.broadcast_sub(&out.mean_keepdim(0)?)?;
    let std = centred
        .sqr()?
        .mean(0)?
        .sqrt()?
        .mean_all()?
        .to_scalar::<f32>()?;
    if !std.is_finite() || std < MIN_STD {
        return Ok(1.0);
    }
    let w = &trainer.opt.vars[&format!("{layer}.weight")];
    w.set(&(w.as_tensor() / std as f64)?)?;
    Ok(1.0 / std)
}

/// [`Trainer::standardise_inputs`].
pub(crate) fn standardise(trainer: &mut Trainer, samples: &[Sample]) -> Result<InputStats> {
    let inputs = Inputs::of(trainer, samples)?;
    let mut stats = inputs.stats()?;
    let fresh = |t: &Trainer, layer: &str| t.starts_fresh(&format!("{layer}.weight"));
    if let Some(m) = stats.arm_state.clone() {
        if fresh(trainer, "embed_arm_state") {
            fold(trainer, "embed_arm_state", &m)?;
            stats.folded.push("embed_arm_state".into());
        }
        if fresh(trainer, "embed_state") {
            let d = inputs.arm_dim.max(1);
            let k = inputs.arm.len() / d;
            let state = gr1_model::RobotState {
                arm: Tensor::from_vec(inputs.arm.clone(), (k, 1, d), &trainer.device())?,
                gripper: Tensor::from_vec(inputs.gripper.clone(), (k, 1, 2), &trainer.device())?,
            };
            let out = trainer.model.core.embed_state(&state)?.squeeze(1)?;
            stats.state_token_scale = Some(unit_output(trainer, "embed_state", &out)?);
        }
    }
    if let (Some(m), Some(f)) = (stats.language.clone(), &inputs.language) {
        if fresh(trainer, "embed_lang") {
            fold(trainer, "embed_lang", &m)?;
            stats.folded.push("embed_lang".into());
            let out = trainer.model.core.embed_language(f)?;
            stats.language_token_scale = Some(unit_output(trainer, "embed_lang", &out)?);
        }
    }
    if fresh(trainer, "embed_timestep") {
        let t = &trainer.opt.vars["embed_timestep.weight"];
        let std = t
            .as_tensor()
            .sqr()?
            .mean_all()?
            .sqrt()?
            .to_scalar::<f32>()?;
        if std > MIN_STD {
            t.set(&(t.as_tensor() * (TIMESTEP_STD / std) as f64)?)?;
            stats.timestep_scale = Some(TIMESTEP_STD / std);
        }
    }
    Ok(stats)
}

/// The arm `(k*arm_dim)` states, `arm_dim` and the gripper `(k*2)` states of the valid steps of
/// `samples`.
fn valid_states(samples: &[Sample]) -> (Vec<f32>, usize, Vec<f32>) {
    let (mut arm, mut gripper) = (Vec::new(), Vec::new());
    let mut arm_dim = 0;
    for s in samples {
        if let Some(r) = &s.robot {
            let d = r.arm_state.len() / s.seq_len.max(1);
            arm_dim = d;
            for t in 0..s.seq_len {
                if s.attention_mask.get(t) == Some(&1) {
                    arm.extend_from_slice(&r.arm_state[t * d..(t + 1) * d]);
                    gripper.extend_from_slice(&r.gripper_state[t * 2..t * 2 + 2]);
                }
            }
        }
    }
    (arm, arm_dim, gripper)
}

fn distinct_instructions(samples: &[Sample]) -> Vec<String> {
    let texts: BTreeSet<&str> = samples.iter().map(|s| s.instruction.as_str()).collect();
    texts.into_iter().map(str::to_owned).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_centre_constant_dimensions_without_scaling() {
        let rows = vec![vec![1.0, 5.0], vec![3.0, 5.0]];
        let m = Moments::of(&rows, 2).unwrap();
        assert_eq!(m.mean, vec![2.0, 5.0]);
        assert_eq!(m.std, vec![1.0, 1.0]);
        let rows = vec![vec![0.0, 5.0], vec![4.0, 5.0]];
        assert_eq!(Moments::of(&rows, 2).unwrap().std, vec![2.0, 1.0]);
        assert!(Moments::of(&[], 2).is_none());
    }
}
