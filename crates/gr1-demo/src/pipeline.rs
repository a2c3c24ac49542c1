//! The whole demo: generate data, pre-train on the clips, fine-tune on the robot data,
//! evaluate in closed loop through the policy server, write the report.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use gr1_data::loader::SampleSource;
use gr1_encoders::ClipTokenizer;
use gr1_model::weights::WeightStore;
use gr1_model::{Gr1, Kernels};
use gr1_sim::chain::draw_chains;
use gr1_sim::rollout::{summarize, EvalConfig, EvalSummary, ZeroPolicy};
use gr1_train::sources::{open_source, validation_batches};
use gr1_train::{run, Stage, TrainConfig, Trainer};

use crate::config::DemoConfig;
use crate::error::{io, Result};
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
        // No MAE weights: pre-training trains the small image encoder on the clips;
        // fine-tuning keeps it frozen, as the paper keeps MAE, and reads cached features.
        train_image_encoder: stage == Stage::Pretrain,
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
fn cache_features(trainer: &mut Trainer, data: &Path, dir: &Path, ui: &mut dyn Ui) -> Result<()> {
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
    trainer.use_feature_cache(Arc::new(FeatureCache::open(&cache_dir)?))?;
    Ok(())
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

fn eval_model(trainer: &Trainer) -> Result<(Gr1, gr1_model::weights::LoadedWeights)> {
    let store =
        WeightStore::from_tensors("trained weights", trainer.tensors()?.into_iter().collect());
    Ok(gr1_model::build_model(
        trainer.model.config(),
        &store,
        &Device::Cpu,
        trainer.model.kernels(),
    )?)
}

/// Runs the demo into `out` and returns (and writes) its report.
pub fn run_demo(cfg: &DemoConfig, out: &Path, ui: &mut dyn Ui) -> Result<DemoReport> {
    let t_all = Instant::now();
    let mut stage_seconds = BTreeMap::new();
    let mut training = BTreeMap::new();
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    // A fresh run: the demo's own folders from an earlier run go (the data would otherwise keep
    // episodes beyond this run's count, and the metrics logs would append).
    for sub in ["data", "runs", "model", "rollouts", "images"] {
        let p = out.join(sub);
        if p.exists() {
            std::fs::remove_dir_all(&p).map_err(|e| io(&p, e))?;
        }
    }
    let model_cfg = DemoConfig::model();
    let tokenizer = ClipTokenizer::embedded();

    let t = Instant::now();
    let data = generate(cfg, &out.join("data"), ui)?;
    stage_seconds.insert("data".into(), t.elapsed().as_secs_f64());
    ui.note(&format!(
        "data: {} training frames in {} annotated segments, {} validation frames, {} clips",
        data.train_frames, data.train_segments, data.val_frames, data.clip_count
    ));

    // Video generative pre-training on the clips.
    let t = Instant::now();
    let pre_cfg = train_config(cfg, Stage::Pretrain, cfg.pretrain_steps, data.clip_count);
    let (clips, _) = open_source(
        &data.clips,
        Stage::Pretrain,
        &model_cfg,
        &pre_cfg,
        None,
        None,
    )?;
    let mut pre = Trainer::fresh(&model_cfg, pre_cfg, ClipTokenizer::embedded())?;
    let s = train(
        "pre-training on clips",
        &mut pre,
        clips.clone(),
        &[],
        &out.join("runs").join("pretrain"),
        ui,
    )?;
    training.insert("pretrain".to_string(), s);
    stage_seconds.insert("pretrain".into(), t.elapsed().as_secs_f64());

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
    let finetune = |name: &str,
                    key: &str,
                    mut trainer: Trainer,
                    ui: &mut dyn Ui,
                    training: &mut BTreeMap<String, StageSummary>,
                    stage_seconds: &mut BTreeMap<String, f64>|
     -> Result<Trainer> {
        let t = Instant::now();
        cache_features(&mut trainer, &data.calvin_training, &features, ui)?;
        let s = train(
            name,
            &mut trainer,
            windows.clone(),
            &val,
            &out.join("runs").join(key),
            ui,
        )?;
        training.insert(key.to_string(), s);
        stage_seconds.insert(key.to_string(), t.elapsed().as_secs_f64());
        Ok(trainer)
    };
    let mut pre = Some(pre);
    let mut models = Vec::new();
    let model_dir = out.join("model");
    for (name, video, pretrained) in cfg.finetunes() {
        let run_cfg = TrainConfig {
            video_prediction: video,
            ..ft_cfg.clone()
        };
        let trainer = match pre.take().filter(|_| pretrained) {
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
            None => Trainer::fresh(&model_cfg, run_cfg, ClipTokenizer::embedded())?,
        };
        let (label, key) = match name {
            "gr1" => ("fine-tuning on robot data", "finetune"),
            "no_pretraining" => ("ablation: no pre-training", "no_pretraining"),
            _ => ("ablation: no video prediction", "no_video_prediction"),
        };
        let trainer = finetune(label, key, trainer, ui, &mut training, &mut stage_seconds)?;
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
        models.push((name.to_string(), Arc::new(model)));
    }
    drop(pre);

    // Closed-loop evaluation on the same chains for every policy.
    let t = Instant::now();
    let chains = eval_chains(cfg);
    let size = model_cfg.mae.img_size;
    let ecfg = EvalConfig {
        max_steps: cfg.max_steps,
        static_size: size,
        gripper_size: size,
        phrasing: cfg.phrasing,
    };
    let mut policies = BTreeMap::new();
    let tok = Arc::new(tokenizer);
    let mut gr1_results = Vec::new();
    for (name, model) in &models {
        let mut served = ServedPolicy::start(model.clone(), tok.clone()).map_err(|e| io(out, e))?;
        let keep = if name == "gr1" { 3 } else { 0 };
        let (results, frames) = evaluate(name, &mut served, &chains, &ecfg, keep, ui)?;
        if name == "gr1" {
            write_rollout_strips(out, &chains, &results, &frames)?;
            gr1_results = results.clone();
        }
        policies.insert(name.clone(), summarize(&results));
    }
    let (zero, _) = evaluate("zero", &mut ZeroPolicy, &chains, &ecfg, 0, ui)?;
    policies.insert("zero".into(), summarize(&zero));
    stage_seconds.insert("evaluation".into(), t.elapsed().as_secs_f64());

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
    let p = out.join("report.json");
    std::fs::write(&p, json).map_err(|e| io(&p, e))?;
    let chains_json = serde_json::to_string_pretty(&gr1_results).expect("results serialise");
    let p = out.join("chains_gr1.json");
    std::fs::write(&p, chains_json).map_err(|e| io(&p, e))?;
    write_markdown(out, &report)?;
    Ok(report)
}

/// Evaluates a model folder (e.g. a demo's `model/`) in the world with `cfg`'s chains, step
/// budget and phrasings, through the policy server running with `kernels`; the zero policy on
/// the same chains too.
pub fn evaluate_model_dir(
    dir: &Path,
    cfg: &DemoConfig,
    kernels: Kernels,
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
    Ok(BTreeMap::from([
        ("gr1".to_string(), summarize(&results)),
        ("zero".to_string(), summarize(&zero)),
    ]))
}
