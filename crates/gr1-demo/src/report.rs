//! The report folder: `report.json` (written by the pipeline), `report.md` with the paper's
//! Table 1 row per policy and per-task success, rollout strips, the model card.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use gr1_data::sheet::contact_sheet;
use gr1_model::Gr1Config;
use gr1_preprocess::Image;
use gr1_sim::chain::Chain;
use gr1_sim::rollout::ChainResult;
use gr1_sim::rollout::EvalSummary;
use gr1_sim::TaskSet;
use serde::{Deserialize, Serialize};

use crate::config::DemoConfig;
use crate::error::{io, Result};
use crate::generate::DataSummary;

/// How a training stage went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageSummary {
    /// Optimiser steps.
    pub steps: u64,
    /// Mean loss of the first 10 steps.
    pub first_loss: f64,
    /// Mean loss of the last 10 steps.
    pub last_loss: f64,
    /// Last validation loss, if computed.
    pub val_loss: Option<f64>,
    /// Wall time, seconds.
    pub seconds: f64,
    /// Samples per second.
    pub samples_per_s: f64,
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoReport {
    /// Per policy, evaluated on the same chains.
    pub policies: BTreeMap<String, EvalSummary>,
    /// Wall time of the whole demo, seconds.
    pub wall_s: f64,
    /// Wall time per stage, seconds.
    pub stage_seconds: BTreeMap<String, f64>,
    /// Training stages (pretrain, finetune, and the ablations').
    pub training: BTreeMap<String, StageSummary>,
    /// The generated data.
    pub data: DataSummary,
    /// The demo settings.
    pub config: DemoConfig,
    /// The model configuration.
    pub model: Gr1Config,
    /// Where the trained checkpoint is (a model folder `gr1 serve --model` loads).
    pub model_dir: PathBuf,
    /// What differs from the paper's setting.
    pub notes: Vec<String>,
}

/// What the demo's setting changes against the paper's, recorded in the report.
pub fn notes(cfg: &DemoConfig) -> Vec<String> {
    let scenes: String = cfg.train_scenes.iter().map(|s| s.letter()).collect();
    let mut notes = vec![
        "No CLIP or MAE weights are downloaded. The small image encoder (MAE ViT layout, 48 px, patch 8) is pre-trained on its own first, as MAE is: masked-patch reconstruction (75% masked) on still frames of all four desks from the static camera, the gripper camera and free viewpoints; it is then frozen for video pre-training and for every fine-tuning run, which reads its outputs from a feature cache (the paper freezes a pre-trained MAE). The CLIP text tower (width 128, 2 layers) stays frozen at a bag-of-words initialisation (gr1_encoders::bag_of_words_init: no positions, uniform attention), so evaluation phrasings that reuse training words land near them; the paper freezes pre-trained CLIP.".into(),
        format!(
            "Pre-training is language-conditioned video prediction on gr1-sim clips of {}, on desk(s) {}, with Ego4D-style narrations and no robot state or actions (the paper: Ego4D, which shows no CALVIN desk).",
            match cfg.clip_view {
                gr1_sim::clips::ClipView::Free => "a human hand seen from other viewpoints",
                gr1_sim::clips::ClipView::Robot => "the robot seen from its own static camera (a probe: the fine-tuning data's look)",
            },
            cfg.clip_desks.iter().map(|s| s.letter()).collect::<String>()
        ),
        format!(
            "Training data from desk(s) {scenes}, evaluation on desk {} ({scenes}->{}); windows of 4 steps (the paper: 10); no random-shift augmentation (48-pixel frames).",
            cfg.eval_scene.letter(),
            cfg.eval_scene.letter()
        ),
        format!(
            "Training recipe: the data's input statistics are folded into the fresh arm-state and language projections before the first step, and a fresh timestep embedding starts at a spread of 0.3 (gr1_train::standardise; the paper trains far longer and does not); loss weights arm {} / gripper 1 / video 1 (the paper: 1/1/1).",
            cfg.arm_loss_weight
        ),
        if cfg.finetune_video {
            "Model: the static camera only (the paper also feeds the gripper camera) and one perceiver latent per image (the paper: 9); fine-tuning predicts the static camera's future frames, as GR-1's does.".to_string()
        } else {
            "Model: the static camera only (the paper also feeds the gripper camera) and one perceiver latent per image (the paper: 9); fine-tuning predicts no video (GR-1's does; here a step with it takes about 3 times as long): video prediction is only the pre-training's, and `no_pretraining` is the only ablation.".to_string()
        },
        format!(
            "Evaluation: CALVIN's long-horizon protocol on {} chains of 5 tasks, {} steps per subtask, {:?} instructions, through gr1 serve's WebSocket server (openpi wire format).",
            cfg.chains, cfg.max_steps, cfg.phrasing
        ),
        match cfg.tasks {
            TaskSet::All => format!("Tasks: all {} of the world's CALVIN tasks, block tasks included, in the data and the chains.", TaskSet::All.tasks().len()),
            TaskSet::Articulated => format!("Tasks: the {} tasks of the desk's articulated parts (sliding door, drawer, LED button, lightbulb switch) in the data and the chains, no block tasks (`--tasks all` for all {}): a policy given the true state and trained on this much data completes few block tasks (docs/DEMO.md).", TaskSet::Articulated.tasks().len(), TaskSet::All.tasks().len()),
        },
    ];
    if let Some(t) = cfg.trunk {
        let m = DemoConfig::model();
        notes.push(format!(
            "Trunk: {} wide with {} GPT-2 blocks, the state encoder, action head and video decoder as wide (the demo: {} x {}; the paper: 384 x 12).",
            t.width, t.layers, m.hidden_size, m.transformer.n_layer
        ));
    }
    if let Some(f) = cfg.data_fraction {
        notes.push(format!(
            "Data: fine-tuning uses {:.0}% of each task's annotated segments, drawn with seed {} (the paper's 10% setting takes 66 of CALVIN's annotations per task).",
            100.0 * f,
            cfg.seed
        ));
    }
    notes
}

/// The model card of the trained checkpoint.
pub fn model_card(cfg: &DemoConfig) -> String {
    format!(
        "# gr1-demo checkpoint\n\nGR-1 (`models/gr1-demo.json`) trained by `gr1 demo` in the gr1-sim tabletop world \
         (seed {}, {} pre-training and {} fine-tuning steps, tasks: {}). Image encoder pre-trained MAE-style on the world's frames, text encoder a frozen bag of words: not for real robots.\n\n\
         Serve it with `gr1 serve --model <this folder>`; observations are 48x48 RGB from the static camera \
         (this model does not read the gripper camera) and CALVIN's 15-value `robot_obs`.\n",
        cfg.seed, cfg.pretrain_steps, cfg.finetune_steps, cfg.tasks.name()
    )
}

/// Strips of the first chains: one row per attempted subtask, up to 10 frames each.
pub fn write_rollout_strips(
    out: &Path,
    chains: &[Chain],
    results: &[ChainResult],
    frames: &[Vec<(usize, Image)>],
) -> Result<()> {
    let dir = out.join("rollouts");
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
    for (i, f) in frames.iter().enumerate() {
        let r = &results[i];
        let mut rows = Vec::new();
        for (k, task) in chains[i].tasks.iter().enumerate().take(r.steps.len()) {
            let sub: Vec<&Image> = f
                .iter()
                .filter(|(s, _)| *s == k)
                .map(|(_, im)| im)
                .collect();
            let n = sub.len().min(10);
            let picked: Vec<Image> = (0..n)
                .map(|j| sub[j * (sub.len() - 1) / (n - 1).max(1)].clone())
                .collect();
            let verdict = if k < r.completed { "done" } else { "failed" };
            rows.push((
                format!("{} {task}: {verdict} in {} steps", k + 1, r.steps[k]),
                picked,
            ));
        }
        contact_sheet(&rows, 1).save_png(&dir.join(format!("chain_{i:02}.png")))?;
    }
    Ok(())
}

/// `report.md`.
pub fn write_markdown(out: &Path, r: &DemoReport) -> Result<()> {
    let mut md = String::new();
    let _ = writeln!(md, "# gr1 demo report\n");
    let _ = writeln!(
        md,
        "Wall time {:.0} s. {} chains of 5 tasks on desk {}, seed {}.\n",
        r.wall_s,
        r.config.chains,
        r.config.eval_scene.letter(),
        r.config.seed
    );
    let _ = writeln!(md, "| policy | 1 | 2 | 3 | 4 | 5 | Avg. Len. |");
    let _ = writeln!(md, "| --- | --- | --- | --- | --- | --- | --- |");
    for (name, p) in &r.policies {
        let row: Vec<String> = p
            .success_in_a_row
            .iter()
            .map(|v| format!("{:.1}%", 100.0 * v))
            .collect();
        let _ = writeln!(md, "| {name} | {} | {:.2} |", row.join(" | "), p.avg_len);
    }
    let _ = writeln!(md, "\n## Per-task success (successes / attempts)\n");
    let names: Vec<&String> = r.policies.keys().collect();
    let _ = writeln!(
        md,
        "| task | {} |",
        names
            .iter()
            .map(|s| s.as_str())
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(md, "| --- |{}", " --- |".repeat(names.len()));
    let mut tasks: Vec<&String> = r
        .policies
        .values()
        .flat_map(|p| p.per_task.keys())
        .collect();
    tasks.sort();
    tasks.dedup();
    for t in tasks {
        let cells: Vec<String> = names
            .iter()
            .map(|n| {
                r.policies[*n]
                    .per_task
                    .get(t)
                    .map_or("-".into(), |v| format!("{:.0}%", 100.0 * v))
            })
            .collect();
        let _ = writeln!(md, "| {t} | {} |", cells.join(" | "));
    }
    let _ = writeln!(md, "\n## Training\n");
    let _ = writeln!(
        md,
        "| stage | steps | first loss | last loss | val loss | samples/s | s |"
    );
    let _ = writeln!(md, "| --- | --- | --- | --- | --- | --- | --- |");
    for (k, s) in &r.training {
        let _ = writeln!(
            md,
            "| {k} | {} | {:.4} | {:.4} | {} | {:.1} | {:.0} |",
            s.steps,
            s.first_loss,
            s.last_loss,
            s.val_loss.map_or("-".into(), |v| format!("{v:.4}")),
            s.samples_per_s,
            s.seconds
        );
    }
    let _ = writeln!(md, "\n## Notes\n");
    for n in &r.notes {
        let _ = writeln!(md, "- {n}");
    }
    let images = if r.config.finetune_video {
        "fine-tuned model, robot validation data"
    } else {
        "pre-trained model, pre-training clips: this fine-tuning predicts no video"
    };
    let _ = writeln!(
        md,
        "\nRollout strips: `rollouts/`. Predicted vs. true future frames ({images}; \
         predictions de-normalised with the true patch's mean and std, as MAE shows them): `images/`. \
         Checkpoint: `model/` (`gr1 serve --model {}`).",
        r.model_dir.display()
    );
    let p = out.join("report.md");
    std::fs::write(&p, md).map_err(|e| io(&p, e))
}
