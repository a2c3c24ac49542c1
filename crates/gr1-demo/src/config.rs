//! The demo's settings: how much data, which tasks, how many steps, how many chains. `quick()`
//! is sized to finish within 5 minutes on a 2-core machine (77 s measured; 0.022 s per
//! fine-tuning step of 16 samples from the feature cache without video prediction, 0.11 s per
//! pre-training step), `full()` within 30 (335 s measured; 0.065 s per fine-tuning step with
//! video prediction).

use gr1_sim::lang::Phrasing;
use gr1_sim::{Scene, TaskSet};
use serde::{Deserialize, Serialize};

/// The model configuration of the demo (`models/gr1-demo.json`): the static camera at 48
/// pixels, patch 8, no gripper camera, one perceiver latent; a 2-layer image encoder trained
/// from scratch in pre-training and a frozen 2-layer bag-of-words text tower of width 128 (no
/// CLIP or MAE weights are downloaded), a 3-layer trunk of width 64 over windows of 4 steps.
pub const MODEL_JSON: &str = include_str!("../../../models/gr1-demo.json");

/// What the demo does.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoConfig {
    /// Seed of everything (data, initialisation, shuffles, dropout, chains).
    pub seed: u64,
    /// Desks of the training data (CALVIN's D->D by default; `ABC` asks ABC->D).
    pub train_scenes: Vec<Scene>,
    /// Desk of the evaluation.
    pub eval_scene: Scene,
    /// Training episodes (each a few tasks back to back).
    pub episodes: usize,
    /// Validation episodes (written as CALVIN and converted to MCAP logs).
    pub val_episodes: usize,
    /// Tasks per episode.
    pub tasks_per_episode: usize,
    /// Which tasks the training episodes and the evaluation chains are drawn from.
    #[serde(default)]
    pub tasks: TaskSet,
    /// Pre-training videos (each cut into several clips).
    pub videos: usize,
    /// Pre-training optimiser steps.
    pub pretrain_steps: u64,
    /// Fine-tuning optimiser steps.
    pub finetune_steps: u64,
    /// Whether fine-tuning also predicts video (the paper's GR-1 does; `--quick` does not: a
    /// step with it takes about 3 times as long, and 900 such steps completed no task where 3,000
    /// without it completed 70% of the first tasks).
    #[serde(default = "yes")]
    pub finetune_video: bool,
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate of pre-training.
    pub pretrain_lr: f64,
    /// Peak learning rate of fine-tuning.
    pub finetune_lr: f64,
    /// Weight of L_arm (the paper: 1; the demo 5: on its data the held-out arm loss after
    /// 1,200 steps was 0.048 with 5 against 0.065 with 1).
    pub arm_loss_weight: f64,
    /// Evaluation chains.
    pub chains: usize,
    /// Step budget per subtask.
    pub max_steps: usize,
    /// Instructions of the evaluation.
    pub phrasing: Phrasing,
    /// Also train and evaluate Table 4's ablations (no pre-training; no video prediction).
    pub ablation: bool,
    /// Fine-tune on this share of every task's annotated segments (drawn with `seed`): the
    /// paper's 10% data setting at 0.1. `None` takes them all.
    #[serde(default)]
    pub data_fraction: Option<f64>,
    /// Desks the pre-training clips show (all four by default; ABC->D without D keeps the
    /// evaluation desk out of them, as Ego4D holds no CALVIN desk).
    #[serde(default = "all_desks")]
    pub clip_desks: Vec<Scene>,
}

fn all_desks() -> Vec<Scene> {
    Scene::ALL.to_vec()
}

fn yes() -> bool {
    true
}

impl DemoConfig {
    /// About 3 minutes on a 2-core machine (183 s measured): the 8 articulated-part tasks,
    /// 3,000 fine-tuning steps without video prediction.
    pub fn quick() -> Self {
        Self {
            seed: 0,
            train_scenes: vec![Scene::D],
            eval_scene: Scene::D,
            episodes: 60,
            val_episodes: 4,
            tasks_per_episode: 4,
            tasks: TaskSet::Articulated,
            videos: 120,
            pretrain_steps: 60,
            finetune_steps: 3000,
            finetune_video: false,
            batch_size: 16,
            pretrain_lr: 1e-3,
            finetune_lr: 1e-3,
            arm_loss_weight: 5.0,
            chains: 20,
            max_steps: 90,
            phrasing: Phrasing::Eval,
            ablation: false,
            data_fraction: None,
            clip_desks: all_desks(),
        }
    }

    /// The default run: about 15 minutes on a 2-core machine (909 s measured): 4 times the
    /// data, 4,000 fine-tuning steps with video prediction, as GR-1 fine-tunes.
    pub fn full() -> Self {
        Self {
            episodes: 240,
            val_episodes: 10,
            videos: 500,
            pretrain_steps: 400,
            finetune_steps: 4000,
            finetune_video: true,
            chains: 100,
            max_steps: 80,
            ..Self::quick()
        }
    }

    /// The fine-tuning runs: `(name, predicts video, starts from pre-training)` — GR-1, and
    /// with `ablation` Table 4's no pre-training and no video prediction (the latter only when
    /// GR-1's fine-tuning predicts video; otherwise it is the same run as no pre-training).
    pub fn finetunes(&self) -> Vec<(&'static str, bool, bool)> {
        let mut runs = vec![("gr1", self.finetune_video, true)];
        if self.ablation {
            runs.push(("no_pretraining", self.finetune_video, false));
            if self.finetune_video {
                runs.push(("no_video_prediction", false, false));
            }
        }
        runs
    }

    /// About how long the demo takes on a 2-core machine, in seconds, from the per-step times
    /// measured there (pre-training 0.11 s; fine-tuning from the feature cache 0.065 s with video
    /// prediction, 0.022 s without; 0.085 s per evaluated chain and policy; data and caching
    /// about 5 s plus 0.03 s an episode).
    pub fn estimated_seconds(&self) -> f64 {
        let runs = self.finetunes();
        let step = |video: bool| if video { 0.065 } else { 0.022 };
        let finetune: f64 = runs
            .iter()
            .map(|r| step(r.1) * self.finetune_steps as f64)
            .sum();
        5.0 + 0.03 * (self.episodes + self.val_episodes) as f64
            + 0.11 * self.pretrain_steps as f64
            + finetune
            + (runs.len() + 1) as f64 * 0.085 * self.chains as f64
    }

    /// The demo's model configuration.
    pub fn model() -> gr1_model::Gr1Config {
        serde_json::from_str(MODEL_JSON).expect("models/gr1-demo.json is a gr1 config")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_fit_their_budgets_and_ablations_do_not_repeat_a_run() {
        // The budgets on a 2-core machine: --quick 5 minutes, the default 30.
        assert!(DemoConfig::quick().estimated_seconds() < 300.0);
        assert!(DemoConfig::full().estimated_seconds() < 1800.0);
        let names = |c: DemoConfig| -> Vec<&'static str> {
            c.finetunes().into_iter().map(|r| r.0).collect()
        };
        let ablation = |c: DemoConfig| DemoConfig {
            ablation: true,
            ..c
        };
        assert_eq!(names(DemoConfig::full()), ["gr1"]);
        assert_eq!(
            names(ablation(DemoConfig::full())),
            ["gr1", "no_pretraining", "no_video_prediction"]
        );
        // Without video prediction in fine-tuning, "no video prediction" would be "no
        // pre-training" again.
        assert_eq!(
            names(ablation(DemoConfig::quick())),
            ["gr1", "no_pretraining"]
        );
    }
}
