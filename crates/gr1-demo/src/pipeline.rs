//! The whole demo: generate data, pre-train on the clips, fine-tune on the robot data,
//! evaluate in closed loop through the policy server, write the report.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use candle_core::{Device, Tensor};
use gr1_data::loader::SampleSource;
use gr1_encoders::ClipTokenizer;
use gr1_model::weights::WeightStore;
use gr1_model::{Gr1, Kernels};
use gr1_sim::chain::draw_chains;
use gr1_sim::rollout::{summarize, EvalConfig, EvalSummary, ZeroPolicy};
use gr1_sim::Scene;
use gr1_train::sources::{open_source, validation_batches};
use gr1_train::{run, Stage, TrainConfig, Trainer};
use rayon::prelude::*;

use crate::config::{finetune_label, DemoConfig};
use crate::error::{io, DemoError, Result};
use crate::eval::{evaluate, ServedPolicy};
use crate::generate::generate;
use crate::report::{write_markdown, write_rollout_strips, DemoReport, StageSummary};
use crate::Ui;

fn train_config(cfg: &DemoConfig, stage: Stage, steps: u64, items: usize) -> TrainConfig {
    let base = match stage {
        Stage::Pretrain => TrainConfig::pretrain(),
        Stage::Finetune => TrainConfig::finetune(),
    };
    let per_epoch = items.div_ceil(cfg.batch_size).max(1) as f64;
    TrainConfig {
        lr: match stage {
            Stage::Pretrain => cfg.pretrain_lr,
            Stage::Finetune => cfg.finetune_lr,
        },
        min_lr: 1e-5,
        epochs: (steps as f64 / per_epoch).ceil() as usize + 1,
        // 5% of the run, in epochs.
        warmup_epochs: 0.05 * steps as f64 / per_epoch,
        batch_size: cfg.batch_size,
        grad_accum: 1,
        max_steps: Some(steps),
        // No MAE weights: the small image encoder is pre-trained on its own, MAE-style
        // ([`image_encoder`]), and every later stage keeps it frozen, as the paper keeps MAE;
        // fine-tuning reads its outputs from a feature cache.
        train_image_encoder: false,
        // No CLIP weights: a frozen bag-of-words tower stands in (new phrasings of known
        // words land near the known ones, which a random or a from-scratch tower does not do).
        train_text_encoder: false,
        text_encoder_init: gr1_train::TextEncoderInit::BagOfWords,
        // A fresh small model sees raw metres and near-parallel text features as constants.
        standardise_inputs: true,
        // Frames are 48 pixels: a 5% shift would be 2 pixels; the world's data is plentiful.
        augment: false,
        seed: cfg.seed,
        loss: gr1_train::LossWeights {
            arm: cfg.arm_loss_weight,
            ..Default::default()
        },
        checkpoint_every: u64::MAX,
        keep_checkpoints: 1,
        val_every: 100,
        image_every: 0,
        ..base
    }
}

fn train(
    name: &str,
    trainer: &mut Trainer,
    source: Arc<dyn SampleSource>,
    val_batches: &[gr1_data::Batch],
    run_dir: &Path,
    ui: &mut dyn Ui,
) -> Result<StageSummary> {
    let total = trainer.cfg.max_steps.unwrap_or(0);
    ui.stage(name, total);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    let mut val_loss = None;
    let mut samples = 0u64;
    run::train(trainer, source, val_batches, run_dir, |p| {
        losses.push(p.report.loss.total);
        samples += p.report.samples as u64;
        if p.val_loss.is_some() {
            val_loss = p.val_loss;
        }
        let l = p.report.loss;
        ui.progress(
            p.report.step,
            &format!(
                "loss {:.3} (arm {:.3} grip {:.3} video {:.3}+{:.3}) {:.1} samples/s",
                l.total, l.arm, l.gripper, l.video, l.video_hand, p.samples_per_s
            ),
        );
        true
    })?;
    let seconds = t0.elapsed().as_secs_f64();
    let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len().max(1) as f64;
    let k = losses.len().min(10);
    Ok(StageSummary {
        steps: losses.len() as u64,
        first_loss: mean(&losses[..k]),
        last_loss: mean(&losses[losses.len() - k..]),
        val_loss,
        seconds,
        samples_per_s: samples as f64 / seconds.max(1e-9),
    })
}

/// Points `trainer` at a feature cache of `data` built with its frozen encoders under `dir`
/// (one per set of encoder weights: the ablations' fresh encoders share one).
/// Builds (on the CPU) or reuses the feature cache of `data` for `trainer`'s frozen encoders;
/// on another `device` the whole cache is then copied into that device's memory.
fn cache_features(
    trainer: &mut Trainer,
    data: &Path,
    dir: &Path,
    device: &Device,
    ui: &mut dyn Ui,
) -> Result<()> {
    use gr1_train::feature_cache::{build, encoder_fingerprint, frame_config, FeatureCache};
    let fingerprint = encoder_fingerprint(&trainer.frozen_tensors())?;
    let cache_dir = dir.join(&fingerprint[..16]);
    if !cache_dir.exists() {
        let frames = gr1_train::sources::open_frames(data, None)?;
        ui.stage("caching encoder features", frames.num_frames());
        build(
            frames.as_ref(),
            &frame_config(trainer.model.config()),
            &trainer.model,
            &fingerprint,
            None,
            &cache_dir,
            |done, _| ui.progress(done, "frames"),
        )?;
    }
    trainer.use_feature_cache(Arc::new(FeatureCache::open_on(&cache_dir, device)?))?;
    Ok(())
}

/// The image encoder's stage of `cfg`: the recipe (seeded by `cfg.seed`).
pub fn encoder_recipe(cfg: &DemoConfig) -> gr1_train::encoder_pretraining::MaeTraining {
    gr1_train::encoder_pretraining::MaeTraining {
        steps: cfg.encoder_steps,
        seed: cfg.seed,
        ..Default::default()
    }
}

/// Where [`image_encoder`] keeps the encoder of `cfg` under `dir`: one file per seed and
/// recipe (what the stage depends on: the seed, the steps, the worlds, the encoder's shape).
pub fn encoder_path(cfg: &DemoConfig, dir: &Path) -> std::path::PathBuf {
    let key = serde_json::to_string(&(
        encoder_recipe(cfg),
        cfg.encoder_worlds,
        &DemoConfig::model().mae,
        gr1_sim::clips::STILL_STRIDE,
    ))
    .expect("recipe serialises");
    // FNV-1a of the recipe.
    let hash = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    dir.join(format!(
        "image-encoder-seed{}-{hash:016x}.safetensors",
        cfg.seed
    ))
}

/// The demo's frozen image encoder (`model_mae.*`): pre-trained MAE-style on still frames of
/// all four desks from the robot's static camera, its gripper camera and the clips' free
/// viewpoints, or read from `dir` where this seed's and recipe's encoder was trained before.
/// It belongs to no arm of an ablation: every arm, and video pre-training, starts from it.
pub fn image_encoder(
    cfg: &DemoConfig,
    dir: &Path,
    ui: &mut dyn Ui,
) -> Result<(BTreeMap<String, Tensor>, StageSummary)> {
    let path = encoder_path(cfg, dir);
    let summary_path = path.with_extension("json");
    if path.exists() && summary_path.exists() {
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu)
            .map_err(|e| io(&path, std::io::Error::other(e)))?;
        let text = std::fs::read_to_string(&summary_path).map_err(|e| io(&summary_path, e))?;
        let summary =
            serde_json::from_str(&text).map_err(|e| io(&summary_path, std::io::Error::other(e)))?;
        ui.note(&format!(
            "image encoder of seed {} from {}",
            cfg.seed,
            path.display()
        ));
        return Ok((tensors.into_iter().collect(), summary));
    }
    let mae = DemoConfig::model().mae;
    let size = mae.img_size;
    ui.stage("rendering still frames", cfg.encoder_worlds as u64);
    let mut pixels: Vec<u8> = Vec::new();
    for chunk in (0..cfg.encoder_worlds).collect::<Vec<_>>().chunks(32) {
        let worlds: Vec<Vec<gr1_preprocess::Image>> = chunk
            .par_iter()
            .map(|&i| gr1_sim::clips::record_stills(cfg.seed, i as u64, size, &Scene::ALL))
            .collect();
        for frame in worlds.iter().flatten() {
            // HWC -> CHW.
            for c in 0..3 {
                pixels.extend(frame.pixels.iter().skip(c).step_by(3));
            }
        }
        ui.progress((chunk[chunk.len() - 1] + 1) as u64, "");
    }
    let count = pixels.len() / (3 * size * size);
    let frames = Tensor::from_vec(pixels, (count, 3, size, size), &Device::Cpu)?;
    let recipe = encoder_recipe(cfg);
    ui.stage("pre-training the image encoder", recipe.steps);
    let (tensors, report) =
        gr1_train::encoder_pretraining::pretrain_image_encoder(&mae, &frames, &recipe, |s, l| {
            ui.progress(s, &format!("masked-patch loss {l:.3}"))
        })?;
    ui.note(&format!(
        "image encoder: {count} still frames, masked-patch loss {:.3} -> {:.3}",
        report.first_loss, report.last_loss
    ));
    let summary = StageSummary {
        steps: report.steps,
        first_loss: report.first_loss,
        last_loss: report.last_loss,
        val_loss: None,
        seconds: report.seconds,
        samples_per_s: (report.steps as usize * recipe.batch_size) as f64
            / report.seconds.max(1e-9),
    };
    // Each file is written under a temporary name and renamed, the summary first: an
    // interrupted run leaves no encoder that looks finished.
    std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
    let json = serde_json::to_string_pretty(&summary).expect("summary serialises");
    gr1_model::weights::write_atomic(&summary_path, json.as_bytes())?;
    gr1_model::weights::write_safetensors(&path, &tensors, None)?;
    Ok((tensors, summary))
}

/// The evaluation chains of `cfg` (the same for every policy and every run with its seed).
pub fn eval_chains(cfg: &DemoConfig) -> Vec<gr1_sim::chain::Chain> {
    draw_chains(
        cfg.eval_scene,
        cfg.tasks,
        cfg.seed ^ 0x000c_4a17,
        cfg.chains,
    )
}

/// The trained model on the CPU, where the evaluation runs.
fn eval_model(trainer: &Trainer) -> Result<(Gr1, gr1_model::weights::LoadedWeights)> {
    let tensors = trainer
        .tensors()?
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_device(&Device::Cpu)?)))
        .collect::<candle_core::Result<_>>()?;
    let store = WeightStore::from_tensors("trained weights", tensors);
    Ok(gr1_model::build_model(
        trainer.model.config(),
        &store,
        &Device::Cpu,
        trainer.model.kernels(),
    )?)
}

/// One fine-tuning run's outcome, as [`run_demo_with`] hands it over once the run is trained
/// and evaluated.
#[derive(Debug, Clone)]
pub struct ArmResult<'a> {
    /// `gr1`, `no_pretraining` or `no_video_prediction`.
    pub name: &'a str,
    /// Its closed-loop evaluation.
    pub eval: &'a EvalSummary,
    /// Its fine-tuning.
    pub training: &'a StageSummary,
}

/// Runs the demo into `out` and returns (and writes) its report; the image encoder is kept in
/// `out/encoder` for the next run with the same seed.
pub fn run_demo(cfg: &DemoConfig, out: &Path, ui: &mut dyn Ui) -> Result<DemoReport> {
    run_demo_with(cfg, out, &out.join("encoder"), ui, &mut |_| Ok(()))
}

/// [`run_demo`] with the image encoders kept in `encoders`, and `on_arm` called as soon as
/// each fine-tuning run is trained and evaluated (the study writes its rows from it).
pub fn run_demo_with(
    cfg: &DemoConfig,
    out: &Path,
    encoders: &Path,
    ui: &mut dyn Ui,
    on_arm: &mut dyn FnMut(ArmResult) -> Result<()>,
) -> Result<DemoReport> {
    let t_all = Instant::now();
    let mut stage_seconds = BTreeMap::new();
    let mut training = BTreeMap::new();
    let device = cfg
        .device
        .open()
        .map_err(|e| DemoError::Config(format!("--device: {e}")))?;
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    // A fresh run: the demo's own folders from an earlier run go (the data would otherwise keep
    // episodes beyond this run's count, and the metrics logs would append).
    for sub in ["data", "runs", "model", "rollouts", "images"] {
        let p = out.join(sub);
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(|e| io(&p, e))?;
        }
    }
    let model_cfg = cfg.model_config();
    let tokenizer = ClipTokenizer::embedded();

    let t = Instant::now();
    let data = generate(cfg, &out.join("data"), ui)?;
    stage_seconds.insert("data".into(), t.elapsed().as_secs_f64());
    ui.note(&format!(
        "data: {} training frames in {} annotated segments, {} validation frames, {} clips",
        data.train_frames, data.train_segments, data.val_frames, data.clip_count
    ));

    // The image encoder's own pre-training, shared by every arm.
    let t = Instant::now();
    let (encoder, s) = image_encoder(cfg, encoders, ui)?;
    training.insert("encoder".to_string(), s);
    stage_seconds.insert("encoder".into(), t.elapsed().as_secs_f64());

    // Video generative pre-training on the clips, from the frozen encoder.
    let pre_cfg = train_config(cfg, Stage::Pretrain, cfg.pretrain_steps, data.clip_count);
    let (clips, _) = open_source(
        &data.clips,
        Stage::Pretrain,
        &model_cfg,
        &pre_cfg,
        None,
        None,
    )?;
    let mut pre = None;
    if cfg.pretrains() {
        let t = Instant::now();
        let mut trainer =
            Trainer::fresh_with(&model_cfg, pre_cfg, ClipTokenizer::embedded(), &encoder)?
                .to_device(&device)?;
        let s = train(
            "pre-training on clips",
            &mut trainer,
            clips.clone(),
            &[],
            &out.join("runs").join("pretrain"),
            ui,
        )?;
        training.insert("pretrain".to_string(), s);
        stage_seconds.insert("pretrain".into(), t.elapsed().as_secs_f64());
        pre = Some(trainer);
    }

    // Fine-tuning from the pre-trained weights (state, [ACT] and action head fresh).
    // The windows do not depend on the step count or the ablation switches: opened once, shared
    // by every fine-tuning run, like the validation batches.
    let ft_cfg = train_config(cfg, Stage::Finetune, cfg.finetune_steps, 1);
    let subset = cfg
        .data_fraction
        .map(|fraction| gr1_train::sources::Subset::Fraction {
            fraction,
            seed: cfg.seed,
        });
    let (windows, _) = open_source(
        &data.calvin_training,
        Stage::Finetune,
        &model_cfg,
        &ft_cfg,
        subset,
        None,
    )?;
    let (val_source, _) = open_source(
        &data.mcap_validation,
        Stage::Finetune,
        &model_cfg,
        &ft_cfg,
        None,
        None,
    )?;
    let val = validation_batches(val_source.as_ref(), 2, cfg.batch_size)?;
    let ft_cfg = train_config(cfg, Stage::Finetune, cfg.finetune_steps, windows.len());
    let features = out.join("runs").join("features");

    // Closed-loop evaluation on the same chains for every policy.
    let chains = eval_chains(cfg);
    let size = model_cfg.mae.img_size;
    let ecfg = EvalConfig {
        max_steps: cfg.max_steps,
        static_size: size,
        gripper_size: size,
        phrasing: cfg.phrasing,
    };
    let tok = Arc::new(tokenizer);
    let mut policies = BTreeMap::new();
    let model_dir = out.join("model");
    let mut gr1_results = Vec::new();
    for (name, video, pretrained) in cfg.finetunes() {
        let run_cfg = TrainConfig {
            video_prediction: video,
            ..ft_cfg.clone()
        };
        let t = Instant::now();
        let mut trainer = match pre.take().filter(|_| pretrained) {
            Some(pre) => {
                if !video {
                    // The pre-trained model's predictions on clips: what images/ shows when
                    // fine-tuning predicts no video itself.
                    let clip_batch = validation_batches(clips.as_ref(), 1, cfg.batch_size)?;
                    if let Some(b) = clip_batch.first() {
                        run::write_grid(&pre, b, out, pre.state.step)?;
                    }
                }
                Trainer::from_tensors(
                    &model_cfg,
                    pre.tensors()?,
                    gr1_train::trainer::fresh_for_finetuning,
                    run_cfg,
                    ClipTokenizer::embedded(),
                )?
                .0
            }
            None => Trainer::fresh_with(&model_cfg, run_cfg, ClipTokenizer::embedded(), &encoder)?,
        };
        let key = if name == "gr1" { "finetune" } else { name };
        cache_features(&mut trainer, &data.calvin_training, &features, &device, ui)?;
        let mut trainer = trainer.to_device(&device)?;
        let s = train(
            finetune_label(name),
            &mut trainer,
            windows.clone(),
            &val,
            &out.join("runs").join(key),
            ui,
        )?;
        stage_seconds.insert(key.to_string(), t.elapsed().as_secs_f64());
        let (model, weights) = eval_model(&trainer)?;
        if name == "gr1" {
            if let (true, Some(b)) = (video, val.first()) {
                run::write_grid(&trainer, b, out, trainer.state.step)?;
            }
            gr1_model::io::save_model_dir(
                &model_dir,
                &model_cfg,
                &weights,
                Some(&crate::report::model_card(cfg)),
            )?;
        }
        drop(trainer);
        let t = Instant::now();
        let mut served =
            ServedPolicy::start(Arc::new(model), tok.clone()).map_err(|e| io(out, e))?;
        let keep = if name == "gr1" { 3 } else { 0 };
        let (results, frames) = evaluate(name, &mut served, &chains, &ecfg, keep, ui)?;
        if name == "gr1" {
            write_rollout_strips(out, &chains, &results, &frames)?;
            gr1_results = results.clone();
        }
        let summary = summarize(&results);
        ui.note(&format!(
            "`{name}`: Avg. Len. {:.2}, first task {:.0}% of {} chains; fine-tuning {:.0} s",
            summary.avg_len,
            100.0 * summary.success_in_a_row[0],
            chains.len(),
            s.seconds
        ));
        *stage_seconds.entry("evaluation".into()).or_insert(0.0) += t.elapsed().as_secs_f64();
        on_arm(ArmResult {
            name,
            eval: &summary,
            training: &s,
        })?;
        training.insert(key.to_string(), s);
        policies.insert(name.to_string(), summary);
    }
    drop(pre);
    let t = Instant::now();
    let (zero, _) = evaluate("zero", &mut ZeroPolicy, &chains, &ecfg, 0, ui)?;
    policies.insert("zero".into(), summarize(&zero));
    *stage_seconds.entry("evaluation".into()).or_insert(0.0) += t.elapsed().as_secs_f64();

    let report = DemoReport {
        policies,
        wall_s: t_all.elapsed().as_secs_f64(),
        stage_seconds,
        training,
        data,
        config: cfg.clone(),
        model: model_cfg,
        model_dir,
        notes: crate::report::notes(cfg),
    };
    let json = serde_json::to_string_pretty(&report).expect("report serialises");
    gr1_model::weights::write_atomic(&out.join("report.json"), json.as_bytes())?;
    if !gr1_results.is_empty() {
        let chains_json = serde_json::to_string_pretty(&gr1_results).expect("results serialise");
        gr1_model::weights::write_atomic(&out.join("chains_gr1.json"), chains_json.as_bytes())?;
    }
    write_markdown(out, &report)?;
    Ok(report)
}

/// Evaluates a model folder (e.g. a demo's `model/`) in the world with `cfg`'s chains, step
/// budget and phrasings, through the policy server running with `kernels`; the zero policy on
/// the same chains too, and with `frozen_cameras` the model again with each subtask's first
/// frames held ([`crate::eval::FrozenCameras`], as `gr1_frozen_cameras`).
pub fn evaluate_model_dir(
    dir: &Path,
    cfg: &DemoConfig,
    kernels: Kernels,
    frozen_cameras: bool,
    ui: &mut dyn Ui,
) -> Result<BTreeMap<String, EvalSummary>> {
    let (model, _) = gr1_model::io::load_model_dir(dir, &Device::Cpu, kernels)?;
    let size = model.config().mae.img_size;
    let chains = eval_chains(cfg);
    let ecfg = EvalConfig {
        max_steps: cfg.max_steps,
        static_size: size,
        gripper_size: size,
        phrasing: cfg.phrasing,
    };
    let mut served = ServedPolicy::start(Arc::new(model), Arc::new(ClipTokenizer::embedded()))
        .map_err(|e| io(dir, e))?;
    let (results, _) = evaluate("gr1", &mut served, &chains, &ecfg, 0, ui)?;
    let (zero, _) = evaluate("zero", &mut ZeroPolicy, &chains, &ecfg, 0, ui)?;
    let mut out = BTreeMap::from([
        ("gr1".to_string(), summarize(&results)),
        ("zero".to_string(), summarize(&zero)),
    ]);
    if frozen_cameras {
        let mut frozen = crate::eval::FrozenCameras::new(served);
        let name = "gr1_frozen_cameras";
        let (results, _) = evaluate(name, &mut frozen, &chains, &ecfg, 0, ui)?;
        out.insert(name.to_string(), summarize(&results));
    }
    Ok(out)
}
