//! The demo's settings: how much data, how many steps, how many chains. `quick()` is sized to
//! finish within 5 minutes on a 2-core machine (about 0.6 s per fine-tuning step of 16
//! samples from the feature cache, 0.4 s per pre-training step), `full()` within 20.

use gr1_sim::lang::Phrasing;
use gr1_sim::Scene;
use serde::{Deserialize, Serialize};

/// The model configuration of the demo (`models/gr1-demo.json`): 48-pixel cameras, patch 8,
/// a 2-layer image encoder trained from scratch in pre-training and a frozen 2-layer
/// bag-of-words text tower of width 128 (no CLIP or MAE weights are downloaded), a 3-layer
/// trunk of width 64 over windows of 4 steps.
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
    /// Pre-training videos (each cut into several clips).
    pub videos: usize,
    /// Pre-training optimiser steps.
    pub pretrain_steps: u64,
    /// Fine-tuning optimiser steps.
    pub finetune_steps: u64,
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
}

impl DemoConfig {
    /// About 3 minutes on a 2-core machine (181 s measured).
    pub fn quick() -> Self {
        Self {
            seed: 0,
            train_scenes: vec![Scene::D],
            eval_scene: Scene::D,
            episodes: 60,
            val_episodes: 4,
            tasks_per_episode: 4,
            videos: 120,
            pretrain_steps: 60,
            finetune_steps: 250,
            batch_size: 16,
            pretrain_lr: 1e-3,
            finetune_lr: 1e-3,
            arm_loss_weight: 5.0,
            chains: 20,
            max_steps: 90,
            phrasing: Phrasing::Eval,
            ablation: false,
        }
    }

    /// The default run: about 15 minutes on a 2-core machine (from the per-step times).
    pub fn full() -> Self {
        Self {
            episodes: 240,
            val_episodes: 10,
            videos: 500,
            pretrain_steps: 400,
            finetune_steps: 1200,
            chains: 100,
            max_steps: 80,
            ..Self::quick()
        }
    }

    /// About how long the demo takes on a 2-core machine, in seconds, from the per-step times
    /// measured there by `--quick` (pre-training 0.41 s, fine-tuning 0.59 s from the feature
    /// cache, 0.17 s per evaluated chain and policy, about 5 s of data and caching).
    pub fn estimated_seconds(&self) -> f64 {
        let finetunes = if self.ablation { 3.0 } else { 1.0 };
        let policies = finetunes + 1.0;
        5.0 + 0.41 * self.pretrain_steps as f64
            + finetunes * 0.59 * self.finetune_steps as f64
            + policies * 0.17 * self.chains as f64
    }

    /// The demo's model configuration.
    pub fn model() -> gr1_model::Gr1Config {
        serde_json::from_str(MODEL_JSON).expect("models/gr1-demo.json is a gr1 config")
    }
}
