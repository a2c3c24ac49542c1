//! The demo's settings: how much data, which tasks, how many steps, how many chains. `quick()`
//! is sized to finish within 5 minutes on a 2-core machine, `full()` within 30;
//! [`DemoConfig::stage_estimates`] says how long each stage takes, from the per-step times in
//! [`SECONDS`].

use gr1_sim::lang::Phrasing;
use gr1_sim::{Scene, TaskSet};
use serde::{Deserialize, Serialize};

/// The model configuration of the demo (`models/gr1-demo.json`): the static camera at 48
/// pixels, patch 8, no gripper camera, one perceiver latent; a 2-layer image encoder
/// pre-trained MAE-style on the world's frames and then frozen, and a frozen 2-layer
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
    /// Which tasks the training episodes and the evaluation chains are drawn from.
    #[serde(default)]
    pub tasks: TaskSet,
    /// Pre-training videos (each cut into several clips).
    pub videos: usize,
    /// Steps of the image encoder's own MAE-style pre-training (masked-patch reconstruction
    /// on still frames of all four desks; the encoder is then frozen for every later stage).
    #[serde(default = "default_encoder_steps")]
    pub encoder_steps: u64,
    /// Worlds whose still frames the image encoder pre-trains on (each a task done by the
    /// robot's expert, three views every 10 steps: about 12 frames).
    #[serde(default = "default_encoder_worlds")]
    pub encoder_worlds: usize,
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
    /// Where the pre-training clips are filmed from (a person's hand from free viewpoints by
    /// default; `robot`: the robot from its static camera, a probe).
    #[serde(default, skip_serializing_if = "is_free")]
    pub clip_view: gr1_sim::clips::ClipView,
    /// Fine-tuning runs to do, by name (`gr1`, `no_pretraining`, `no_video_prediction`);
    /// empty: GR-1, and with `ablation` Table 4's ablations.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub arms: Vec<String>,
    /// The trunk's width and depth where they differ from `models/gr1-demo.json`'s 64 x 3 (a
    /// probe of whether video prediction and actions compete for a narrow trunk); the image
    /// encoder and the text tower stay as they are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trunk: Option<Trunk>,
    /// Where the video pre-training and the fine-tuning runs train (`cuda:N` needs the `cuda`
    /// build); the data, the image encoder's stage, the feature cache's build and the
    /// evaluation stay on the CPU. Not part of a result: a study's rows do not record it.
    #[serde(skip)]
    pub device: gr1_model::device::DeviceSpec,
}

/// A trunk size: the width of every token (the trunk, the state encoder, the action head and
/// the video decoder) and the number of GPT-2 blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Trunk {
    /// `hidden_size`: 64 in the demo, 384 in the paper.
    pub width: usize,
    /// `transformer.n_layer`: 3 in the demo, 12 in the paper.
    pub layers: usize,
}

impl std::str::FromStr for Trunk {
    type Err = String;

    /// `WIDTHxLAYERS`, e.g. `128x6`; the width a multiple of 16 (heads of 16 or more).
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s}: expected WIDTHxLAYERS, e.g. 128x6");
        let (w, l) = s.split_once('x').ok_or_else(bad)?;
        let width: usize = w.parse().map_err(|_| bad())?;
        let layers: usize = l.parse().map_err(|_| bad())?;
        if !(16..=1024).contains(&width) || !width.is_multiple_of(16) {
            return Err(format!(
                "{s}: the width {width} must be a multiple of 16 from 16 to 1024"
            ));
        }
        if !(1..=24).contains(&layers) {
            return Err(format!("{s}: {layers} layers, expected 1 to 24"));
        }
        Ok(Self { width, layers })
    }
}

impl std::fmt::Display for Trunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}", self.width, self.layers)
    }
}

/// Seconds per unit of the demo's stages, measured on a 2-core AMD EPYC (Zen 3).
pub struct StageSeconds {
    /// Fixed cost of a run (folders, opening the data).
    pub start: f64,
    /// Writing one episode (and caching its features).
    pub episode: f64,
    /// Rendering one pre-training video.
    pub video: f64,
    /// Rendering one world's still frames.
    pub still_world: f64,
    /// One step of the image encoder's pre-training (64 images).
    pub encoder_step: f64,
    /// One step of video pre-training.
    pub pretrain_step: f64,
    /// One fine-tuning step from the feature cache, without video prediction.
    pub finetune_step: f64,
    /// One fine-tuning step from the feature cache, with video prediction.
    pub finetune_step_video: f64,
    /// One evaluation chain of one policy.
    pub chain: f64,
}

/// What [`DemoConfig::stage_estimates`] assumes.
pub const SECONDS: StageSeconds = StageSeconds {
    start: 5.0,
    episode: 0.03,
    video: 0.004,
    still_world: 0.002,
    encoder_step: 0.04,
    pretrain_step: 0.06,
    finetune_step: 0.016,
    finetune_step_video: 0.055,
    chain: 0.07,
};

/// What the progress bar calls the fine-tuning run `name`.
pub fn finetune_label(name: &str) -> &'static str {
    match name {
        "gr1" => "fine-tuning on robot data",
        "no_pretraining" => "ablation: no pre-training",
        _ => "ablation: no video prediction",
    }
}

fn is_free(v: &gr1_sim::clips::ClipView) -> bool {
    *v == gr1_sim::clips::ClipView::Free
}

fn default_encoder_steps() -> u64 {
    1000
}

fn default_encoder_worlds() -> usize {
    200
}

fn all_desks() -> Vec<Scene> {
    Scene::ALL.to_vec()
}

fn yes() -> bool {
    true
}

impl DemoConfig {
    /// About 2 minutes on a 2-core machine: the 8 articulated-part tasks,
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
            encoder_steps: 600,
            encoder_worlds: 100,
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
            clip_view: Default::default(),
            arms: Vec::new(),
            trunk: None,
            device: Default::default(),
        }
    }

    /// The default run: about 5 minutes on a 2-core machine: 4 times the
    /// data, 4,000 fine-tuning steps with video prediction, as GR-1 fine-tunes.
    pub fn full() -> Self {
        Self {
            episodes: 240,
            val_episodes: 10,
            videos: 500,
            encoder_steps: 1000,
            encoder_worlds: 200,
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
        if self.ablation || !self.arms.is_empty() {
            runs.push(("no_pretraining", self.finetune_video, false));
            if self.finetune_video {
                runs.push(("no_video_prediction", false, false));
            }
        }
        if !self.arms.is_empty() {
            runs.retain(|r| self.arms.iter().any(|a| a == r.0));
        }
        runs
    }

    /// Whether a fine-tuning run starts from video pre-training (so that the stage runs).
    pub fn pretrains(&self) -> bool {
        self.finetunes().iter().any(|r| r.2)
    }

    /// The demo's stages as its progress bars name them, each with about how long it takes on
    /// a 2-core machine, in seconds, from the per-unit times measured there (`SECONDS`). The
    /// image encoder's stage is left out when `encoder_cached`.
    pub fn stage_estimates(&self, encoder_cached: bool) -> Vec<(String, f64)> {
        let s = &SECONDS;
        let mut stages = vec![
            (
                "writing the CALVIN training split".to_string(),
                s.start + s.episode * self.episodes as f64,
            ),
            (
                "writing the CALVIN validation split".into(),
                s.episode * self.val_episodes as f64,
            ),
            (
                "rendering pre-training clips".into(),
                s.video * self.videos as f64,
            ),
        ];
        if !encoder_cached {
            stages.push((
                "rendering still frames".into(),
                s.still_world * self.encoder_worlds as f64,
            ));
            stages.push((
                "pre-training the image encoder".into(),
                s.encoder_step * self.encoder_steps as f64,
            ));
        }
        let trunk = self.trunk_cost();
        if self.pretrains() {
            stages.push((
                "pre-training on clips".into(),
                trunk * s.pretrain_step * self.pretrain_steps as f64,
            ));
        }
        stages.push((
            "caching encoder features".into(),
            s.episode * self.episodes as f64,
        ));
        for (name, video, _) in self.finetunes() {
            let step = if video {
                s.finetune_step_video
            } else {
                s.finetune_step
            };
            stages.push((
                finetune_label(name).to_string(),
                trunk * step * self.finetune_steps as f64,
            ));
            stages.push((format!("evaluating `{name}`"), s.chain * self.chains as f64));
        }
        stages.push(("evaluating `zero`".into(), s.chain * self.chains as f64));
        stages
    }

    /// How much a training step of [`Self::trunk`] costs against the demo's 64 x 3 trunk. Of
    /// the ratio `r` of the trunk's and decoder's matrix work (width squared times blocks) a
    /// step pays `(r + 2) / 3`: the rest of a step (the resampler, the losses, the optimiser's
    /// other parts, the data) does not grow with the trunk. Fitted to 128 x 3 (r = 4) on the
    /// 2-core EPYC: fine-tuning 2.1 times as long, pre-training 2.6.
    pub fn trunk_cost(&self) -> f64 {
        let m = Self::model();
        let work = |w: usize, l: usize| (w * w * (l + m.decoder.depth)) as f64;
        match self.trunk {
            None => 1.0,
            Some(t) => {
                let r = work(t.width, t.layers) / work(m.hidden_size, m.transformer.n_layer);
                (r + 2.0) / 3.0
            }
        }
    }

    /// About how long the demo takes on a 2-core machine, in seconds ([`Self::stage_estimates`]).
    pub fn estimated_seconds(&self) -> f64 {
        self.stage_estimates(false).iter().map(|s| s.1).sum()
    }

    /// The demo's model configuration, `models/gr1-demo.json`.
    pub fn model() -> gr1_model::Gr1Config {
        serde_json::from_str(MODEL_JSON).expect("models/gr1-demo.json is a gr1 config")
    }

    /// The model this run trains: [`Self::model`] with [`Self::trunk`]'s width and depth. Heads
    /// stay 4 (in the trunk and the decoder), the feed-forward width 4 times the width.
    pub fn model_config(&self) -> gr1_model::Gr1Config {
        let mut m = Self::model();
        if let Some(t) = self.trunk {
            m.hidden_size = t.width;
            m.transformer.n_embd = t.width;
            m.transformer.n_inner = 4 * t.width;
            m.transformer.n_layer = t.layers;
            m.state.hidden_size = t.width;
            m.action_head.hidden_size = t.width;
            m.action_head.mlp_hidden = t.width;
            m.decoder.hidden_size = t.width;
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trunk_override_widens_every_token_and_keeps_the_encoders() {
        let t: Trunk = "128x6".parse().unwrap();
        assert_eq!(
            t,
            Trunk {
                width: 128,
                layers: 6
            }
        );
        assert_eq!(t.to_string(), "128x6");
        for (bad, says) in [
            ("128", "expected WIDTHxLAYERS"),
            ("x6", "expected WIDTHxLAYERS"),
            ("100x6", "multiple of 16"),
            ("128x0", "expected 1 to 24"),
        ] {
            let e = bad.parse::<Trunk>().unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
        let plain = DemoConfig::full();
        assert_eq!(plain.model_config(), DemoConfig::model());
        assert_eq!(plain.trunk_cost(), 1.0);
        let wide = DemoConfig {
            trunk: Some(t),
            ..DemoConfig::full()
        };
        let m = wide.model_config();
        m.validate("--trunk 128x6").unwrap();
        assert_eq!((m.hidden_size, m.transformer.n_layer), (128, 6));
        assert_eq!(m.mae, DemoConfig::model().mae);
        assert_eq!(m.clip, DemoConfig::model().clip);
        // 4 times the width squared, 8 blocks against 5 (the decoder's 2 included).
        assert!((wide.trunk_cost() - (4.0 * 8.0 / 5.0 + 2.0) / 3.0).abs() < 1e-12);
        // A run without the override serialises as before (rows of earlier studies still
        // match), and one with it records it.
        assert!(!serde_json::to_string(&plain).unwrap().contains("trunk"));
        let back: DemoConfig =
            serde_json::from_str(&serde_json::to_string(&wide).unwrap()).unwrap();
        assert_eq!(back.trunk, Some(t));
    }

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
