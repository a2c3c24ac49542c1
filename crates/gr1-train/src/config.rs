//! The training configuration (paper Table 3 defaults), written to `train_config.json` of every
//! run and checkpoint.

use gr1_model::Kernels;
use serde::{Deserialize, Serialize};

/// What a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Language-conditioned video prediction on clips (paper 3.2.1): language, static-camera
    /// tokens and \[OBS\]; loss L_video on the static camera only.
    Pretrain,
    /// Robot data: L = L_arm + L_gripper + L_video (both cameras).
    Finetune,
}

/// Weights of the loss terms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    /// Smooth-L1 on the 6 arm values.
    pub arm: f64,
    /// BCE on the gripper logit.
    pub gripper: f64,
    /// MSE on the normalised patches of the future frames (static + hand).
    pub video: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            arm: 1.0,
            gripper: 1.0,
            video: 1.0,
        }
    }
}

/// The initialisation of a text encoder trained from scratch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TextEncoderInit {
    /// CLIP's architecture at random (the seeded initialisation of every fresh tensor).
    #[default]
    Random,
    /// [`gr1_encoders::bag_of_words_init`]: features depend on which tokens an instruction has,
    /// not where, so a new phrasing with known words lands near the known ones.
    BagOfWords,
}

/// Hyper-parameters of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Pre-training or fine-tuning.
    pub stage: Stage,
    /// Peak learning rate (Table 3: 3.6e-4 pre-training, 1e-3 fine-tuning).
    pub lr: f64,
    /// Learning rate at the end of the cosine decay.
    pub min_lr: f64,
    /// AdamW weight decay, applied to matrices only (not norms, biases, embeddings).
    pub weight_decay: f64,
    /// AdamW betas.
    pub betas: (f64, f64),
    /// AdamW epsilon.
    pub eps: f64,
    /// Epochs over the data.
    pub epochs: usize,
    /// Linear warm-up, in epochs (Table 3: 5 pre-training, 1 fine-tuning); fractions allowed.
    pub warmup_epochs: f64,
    /// Samples per micro-batch.
    pub batch_size: usize,
    /// Micro-batches accumulated per optimiser step (effective batch = batch_size * this).
    pub grad_accum: usize,
    /// Clip the global gradient norm to this value.
    pub clip_grad_norm: Option<f64>,
    /// Loss weights.
    pub loss: LossWeights,
    /// Frames between an input step and its video target (3 robot data, 1 clips).
    pub delta_t: usize,
    /// Train the video-prediction head (the \[OBS\] queries); false is the "no video prediction"
    /// ablation of Table 4.
    pub video_prediction: bool,
    /// Also train the image encoder (for small models without pre-trained MAE weights).
    pub train_image_encoder: bool,
    /// Also train the CLIP text encoder (small models without pre-trained CLIP weights).
    #[serde(default)]
    pub train_text_encoder: bool,
    /// Fold the data's input statistics into the fresh input layers before the first step
    /// ([`crate::standardise`]); not in the paper, which trains far longer.
    #[serde(default)]
    pub standardise_inputs: bool,
    /// How a text encoder that starts from scratch ([`Trainer::fresh`](crate::Trainer::fresh))
    /// is initialised; loaded CLIP weights are never touched.
    #[serde(default)]
    pub text_encoder_init: TextEncoderInit,
    /// Random-shift augmentation of the robot frames.
    pub augment: bool,
    /// Re-phrasing of the training instructions ([`crate::language`]); none when absent.
    #[serde(default)]
    pub language_augment: Option<crate::language::LanguageAugment>,
    /// Seed of initialisation, shuffling, augmentation and dropout.
    pub seed: u64,
    /// Stop after this many optimiser steps (all epochs when None).
    pub max_steps: Option<u64>,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Keep at most this many step checkpoints besides `last`.
    pub keep_checkpoints: usize,
    /// Compute the validation loss every this many steps (when validation data is given).
    pub val_every: u64,
    /// Write a predicted-vs-true frame grid every this many steps.
    pub image_every: u64,
    /// The kernels the model trains with: gr1's (the default) or candle's composition, what
    /// other devices run. A runtime choice, not saved with the run.
    #[serde(skip)]
    pub kernels: Kernels,
}

impl TrainConfig {
    /// Table 3 of the paper, fine-tuning: lr 1e-3, wd 1e-2, 20 epochs, 1 warm-up epoch.
    pub fn finetune() -> Self {
        Self {
            stage: Stage::Finetune,
            lr: 1e-3,
            min_lr: 0.0,
            weight_decay: 1e-2,
            betas: (0.9, 0.999),
            eps: 1e-8,
            epochs: 20,
            warmup_epochs: 1.0,
            batch_size: 4,
            grad_accum: 1,
            clip_grad_norm: Some(1.0),
            loss: LossWeights::default(),
            delta_t: 3,
            video_prediction: true,
            train_image_encoder: false,
            train_text_encoder: false,
            standardise_inputs: false,
            text_encoder_init: TextEncoderInit::Random,
            augment: true,
            language_augment: None,
            seed: 0,
            max_steps: None,
            checkpoint_every: 500,
            keep_checkpoints: 3,
            val_every: 500,
            image_every: 1000,
            kernels: Kernels::FAST,
        }
    }

    /// Table 3 of the paper, pre-training: lr 3.6e-4, wd 1e-2, 50 epochs, 5 warm-up epochs;
    /// video targets 1 frame (1/3 s) ahead.
    pub fn pretrain() -> Self {
        Self {
            stage: Stage::Pretrain,
            lr: 3.6e-4,
            epochs: 50,
            warmup_epochs: 5.0,
            delta_t: 1,
            augment: false,
            ..Self::finetune()
        }
    }
}
