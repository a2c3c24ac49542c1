//! Training honestly: losses fall on small data, pre-training lowers L_video, resuming gives the
//! same run, an interrupted checkpoint leaves the previous one, frozen encoders stay frozen,
//! autograd agrees with finite differences, and bad runs stop clearly.

use std::collections::BTreeMap;
use std::sync::Arc;

use candle_core::{Device, Tensor};
use gr1_data::calvin::CalvinSplit;
use gr1_data::loader::SampleSource;
use gr1_data::window::{windows, WindowConfig, WindowRef, WindowSource};
use gr1_data::{Batch, Sample};
use gr1_encoders::ClipTokenizer;
use gr1_model::{DropoutStream, Gr1Config, Kernels};
use gr1_train::dist::{Collective as _, InProcess};
use gr1_train::{checkpoint, run, Stage, TrainConfig, Trainer};

fn calvin() -> CalvinSplit {
    CalvinSplit::open(&gr1_testkit::fixture("calvin/training")).unwrap()
}

fn window_cfg() -> WindowConfig {
    WindowConfig {
        seq_len: 3,
        delta_t: 1,
        ..WindowConfig::calvin()
    }
}

fn source(n: usize) -> Arc<WindowSource> {
    let split = calvin();
    let cfg = window_cfg();
    let all: Vec<usize> = (0..split.segments.len()).collect();
    let w: Vec<WindowRef> = windows(&split, &all, &cfg)
        .into_iter()
        .step_by(3)
        .take(n)
        .collect();
    Arc::new(WindowSource {
        source: Box::new(split),
        windows: w,
        cfg,
    })
}

fn batch(src: &WindowSource, items: std::ops::Range<usize>) -> Batch {
    let samples: Vec<Sample> = items.map(|i| src.load(i, 0).unwrap()).collect();
    Batch::collate(&samples, &Device::Cpu).unwrap()
}

fn cfg() -> TrainConfig {
    TrainConfig {
        lr: 3e-3,
        warmup_epochs: 0.0,
        epochs: 1000,
        batch_size: 4,
        augment: false,
        checkpoint_every: 1_000_000,
        image_every: 0,
        ..TrainConfig::finetune()
    }
}

/// Two epochs at batch 4 with augmentation, checkpointing only at the end: the runs that
/// resume.
fn two_epochs_of_batch_4() -> TrainConfig {
    TrainConfig {
        epochs: 2,
        batch_size: 4,
        checkpoint_every: 1000,
        augment: true,
        ..cfg()
    }
}

fn trainer(c: TrainConfig) -> Trainer {
    let mut t = Trainer::fresh(&Gr1Config::tiny(), c, ClipTokenizer::embedded()).unwrap();
    t.state.steps_per_epoch = 1;
    t
}

fn step(t: &mut Trainer, b: &Batch) -> gr1_train::StepReport {
    let (acc, loss) = t.accumulate(&[(b.clone(), "test".into())]).unwrap();
    t.apply(acc, loss, 4).unwrap()
}

#[test]
fn finetuning_learns_the_training_actions() {
    let src = source(2);
    let b = batch(&src, 0..2);
    let mut t = trainer(TrainConfig {
        max_steps: Some(60),
        ..cfg()
    });
    let first = t.evaluate(&b).unwrap().0;
    for _ in 0..60 {
        step(&mut t, &b);
    }
    let (last, out) = t.evaluate(&b).unwrap();
    eprintln!(
        "arm {:.4} -> {:.4}, gripper {:.4} -> {:.4}, video {:.4} -> {:.4}",
        first.arm, last.arm, first.gripper, last.gripper, first.video, last.video
    );
    assert!(
        last.arm < 0.4 * first.arm,
        "arm loss {} -> {}",
        first.arm,
        last.arm
    );
    assert!(
        last.gripper < 0.5 * first.gripper,
        "gripper loss {} -> {}",
        first.gripper,
        last.gripper
    );
    assert!(last.video < first.video);
    // Better than always predicting the mean action of the batch.
    let target = b.arm_action.as_ref().unwrap();
    let mask = b
        .attention_mask
        .to_dtype(candle_core::DType::F32)
        .unwrap()
        .unsqueeze(2)
        .unwrap();
    let n = mask.sum_all().unwrap().to_scalar::<f32>().unwrap() * 6.0;
    let mean = (target
        .broadcast_mul(&mask)
        .unwrap()
        .sum_keepdim(0)
        .unwrap()
        .sum_keepdim(1)
        .unwrap()
        / (n as f64 / 6.0))
        .unwrap();
    let mse = |p: &Tensor| {
        (p.broadcast_sub(target)
            .unwrap()
            .sqr()
            .unwrap()
            .broadcast_mul(&mask)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap())
            / n
    };
    let model_mse = mse(out.arm_action_preds.as_ref().unwrap());
    let mean_mse = mse(&mean
        .broadcast_as(target.shape())
        .unwrap()
        .contiguous()
        .unwrap());
    eprintln!("action MSE: model {model_mse:.4}, mean action {mean_mse:.4}");
    assert!(model_mse < 0.5 * mean_mse);
}

#[test]
fn pretraining_lowers_the_video_loss_and_trains_no_action_head() {
    let (ds, _) =
        gr1_data::ego4d::ClipDataset::open(&gr1_testkit::fixture("ego4d"), false).unwrap();
    let samples: Vec<Sample> = (0..2)
        .map(|c| ds.load_window(c, 0, 3, 1, 224).unwrap())
        .collect();
    let b = Batch::collate(&samples, &Device::Cpu).unwrap();
    let mut t = trainer(TrainConfig {
        stage: Stage::Pretrain,
        delta_t: 1,
        ..cfg()
    });
    assert_eq!(t.layout().tokens_per_step(), 21);
    let head = t.tensors().unwrap()["pred_arm_act.weight"].clone();
    let first = t.evaluate(&b).unwrap().0;
    assert_eq!((first.arm, first.gripper), (0.0, 0.0));
    for _ in 0..25 {
        step(&mut t, &b);
    }
    let last = t.evaluate(&b).unwrap().0;
    eprintln!(
        "pre-training L_video {:.4} -> {:.4}",
        first.video, last.video
    );
    assert!(
        last.video < 0.7 * first.video,
        "{} -> {}",
        first.video,
        last.video
    );
    let diff = max_diff(&t.tensors().unwrap()["pred_arm_act.weight"], &head);
    assert_eq!(
        diff, 0.0,
        "the action head gets no gradient in pre-training"
    );
}

#[test]
fn frozen_encoders_are_untouched_and_every_trainable_tensor_moves() {
    let src = source(4);
    let b = batch(&src, 0..4);
    let mut t = trainer(cfg());
    let before = t.tensors().unwrap();
    for _ in 0..2 {
        step(&mut t, &b);
    }
    let after = t.tensors().unwrap();
    let moved = |k: &str| max_diff(&after[k], &before[k]) > 0.0;
    for k in before.keys() {
        if k.starts_with("model_clip.") || k.starts_with("model_mae.") || k == "decoder_pos_embed" {
            assert!(!moved(k), "{k} changed");
        } else if k != "transformer.wte.weight" {
            assert!(moved(k), "{k} did not train");
        }
    }
    // 46M trainable parameters at full size; here only the tiny model's 369,511 get moments.
    let n: usize = t.opt.vars.values().map(|v| v.elem_count()).sum();
    assert_eq!(n, 369_511);
}

/// The whole model in training (dropout on, both cameras' video prediction): the transformer
/// blocks' gradients handed over (`param_grads::collect`, what `Trainer::accumulate` runs) are
/// the packed path's bit for bit, for every trainable parameter.
#[test]
fn handed_over_block_gradients_equal_the_packed_ones() {
    use gr1_kernels::param_grads::{self, ParamGrads};
    let src = source(2);
    let b = batch(&src, 0..2);
    let t = trainer(cfg());
    let pass = || -> Result<_, gr1_train::TrainError> {
        let stream = DropoutStream::new(7);
        let out = t
            .model
            .forward(&t.inputs(&b)?, &t.layout(), Some(&stream), None)?;
        let (cfg, k) = (t.model.config(), t.model.kernels());
        let (loss, _) = gr1_train::losses::gr1_loss(&out, &b, &t.cfg.loss, cfg, k)?;
        Ok(loss.backward()?)
    };
    let mut packed = gr1_train::optim::Accumulated::default();
    packed
        .add(&t.opt.vars, &pass().unwrap(), &ParamGrads::default())
        .unwrap();
    let (store, sunk) = param_grads::collect(pass).unwrap();
    // Trunk (2 layers) and the decoder both cameras share (2 blocks, applied twice, so their
    // two gradients are summed where they are handed over): 12 parameters a block.
    assert_eq!(sunk.len(), (2 + 2) * 12);
    let mut handed = gr1_train::optim::Accumulated::default();
    handed.add(&t.opt.vars, &store, &sunk).unwrap();
    assert_eq!(packed.grads().len(), t.opt.vars.len() - 1, "all but wte");
    assert_eq!(handed.grads().len(), packed.grads().len());
    for (name, g) in packed.grads() {
        let bits = |t: &Tensor| {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        };
        assert_eq!(bits(&handed.grads()[name]), bits(g), "{name}");
    }
}

#[test]
fn autograd_matches_finite_differences() {
    let src = source(2);
    let b = batch(&src, 0..2);
    let t = trainer(TrainConfig {
        video_prediction: false,
        ..cfg()
    });
    let loss_of = |t: &Trainer| t.evaluate(&b).unwrap().0.total;
    let (acc, _) = {
        let out = t
            .model
            .forward(&t.inputs(&b).unwrap(), &t.layout(), None, None)
            .unwrap();
        let (cfg, k) = (t.model.config(), t.model.kernels());
        let (loss, _) = gr1_train::losses::gr1_loss(&out, &b, &t.cfg.loss, cfg, k).unwrap();
        let grads = loss.backward().unwrap();
        let mut acc = gr1_train::optim::Accumulated::default();
        let none = gr1_kernels::param_grads::ParamGrads::default();
        acc.add(&t.opt.vars, &grads, &none).unwrap();
        (acc, ())
    };
    for (name, index) in [
        ("pred_arm_act.bias", 2usize),
        ("embed_state.weight", 7),
        ("transformer.h.1.mlp.c_fc.weight", 100),
        // Queries and keys: only the attention pattern depends on them.
        ("transformer.h.0.attn.c_attn.weight", 3),
        ("transformer.h.1.attn.c_attn.weight", 64 * 3 * 5 + 70),
        ("transformer.h.0.ln_1.weight", 5),
        ("embed_ln.weight", 9),
    ] {
        let var = &t.opt.vars[name];
        let orig = var.as_tensor().detach().copy().unwrap();
        let flat = orig.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let h = 1e-2f32;
        let mut plus = flat.clone();
        plus[index] += h;
        var.set(&Tensor::from_vec(plus, orig.shape(), &Device::Cpu).unwrap())
            .unwrap();
        let lp = loss_of(&t);
        let mut minus = flat.clone();
        minus[index] -= h;
        var.set(&Tensor::from_vec(minus, orig.shape(), &Device::Cpu).unwrap())
            .unwrap();
        let lm = loss_of(&t);
        var.set(&orig).unwrap();
        let numeric = (lp - lm) / (2.0 * h as f64);
        let analytic = acc.grads()[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[index] as f64;
        eprintln!("{name}[{index}]: autograd {analytic:.6}, finite difference {numeric:.6}");
        assert!(
            (numeric - analytic).abs() <= 0.02 * analytic.abs().max(1e-3) + 2e-4,
            "{name}: {analytic} vs {numeric}"
        );
    }
}

fn losses_of(run: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"]["total"]
                .as_f64()
                .unwrap()
        })
        .collect()
}

#[test]
fn resuming_gives_the_same_losses_and_weights() {
    let src: Arc<dyn SampleSource> = source(12);
    let c = two_epochs_of_batch_4();
    // One run of 6 steps (2 epochs of 3).
    let full = tempfile::tempdir().unwrap();
    let mut t = Trainer::fresh(&Gr1Config::tiny(), c.clone(), ClipTokenizer::embedded()).unwrap();
    run::train(&mut t, src.clone(), &[], full.path(), |_| true).unwrap();
    let want = losses_of(full.path());
    assert_eq!(want.len(), 6);
    let want_w = t.tensors().unwrap();
    // 3 steps, interrupted (the loop stops after its checkpoint), resumed from disk, 3 more.
    let split = tempfile::tempdir().unwrap();
    let mut a = Trainer::fresh(&Gr1Config::tiny(), c.clone(), ClipTokenizer::embedded()).unwrap();
    run::train(&mut a, src.clone(), &[], split.path(), |p| {
        p.report.step < 3
    })
    .unwrap();
    drop(a);
    let last = checkpoint::last(split.path()).unwrap();
    let mut b = checkpoint::load(&last, ClipTokenizer::embedded()).unwrap();
    assert_eq!(b.state.step, 3);
    run::train(&mut b, src, &[], split.path(), |_| true).unwrap();
    let got = losses_of(split.path());
    assert_eq!(got.len(), 6);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((g - w).abs() <= 1e-6, "step {}: {g} vs {w}", i + 1);
    }
    let got_w = b.tensors().unwrap();
    for (k, w) in &want_w {
        let d = max_diff(&got_w[k], w);
        assert!(d <= 1e-6, "{k}: {d}");
    }
}

#[test]
fn an_interrupted_checkpoint_leaves_the_previous_one_loadable() {
    let run = tempfile::tempdir().unwrap();
    let src = source(4);
    let b = batch(&src, 0..4);
    let mut t = trainer(cfg());
    step(&mut t, &b);
    checkpoint::save(&t, run.path(), None).unwrap();
    step(&mut t, &b);
    let e = checkpoint::save(&t, run.path(), Some(2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("interrupted"), "{e}");
    let last = checkpoint::last(run.path()).unwrap();
    assert!(last.ends_with("step_00000001"), "{}", last.display());
    let back = checkpoint::load(&last, ClipTokenizer::embedded()).unwrap();
    assert_eq!(back.state.step, 1);
    // The checkpoint is a model folder gr1 can serve.
    gr1_model::load_model_dir(&last, &Device::Cpu, Kernels::FAST).unwrap();
}

#[test]
fn non_finite_losses_stop_with_the_step_and_the_batch_named() {
    let src = source(4);
    let mut b = batch(&src, 0..4);
    b.arm_action = Some((b.arm_action.unwrap() * f64::NAN).unwrap());
    let t = trainer(cfg());
    let e = t
        .accumulate(&[(b, "episode_0000003.npz#3".into())])
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("non-finite loss")
            && e.contains("step 1")
            && e.contains("episode_0000003.npz#3"),
        "{e}"
    );
}

#[test]
fn a_config_that_does_not_fit_the_checkpoint_is_refused() {
    let tensors: BTreeMap<String, Tensor> =
        gr1_testkit::load_tensors(&gr1_testkit::tiny("model.safetensors"))
            .into_iter()
            .collect();
    let mut wrong = Gr1Config::tiny();
    wrong.transformer.n_inner = 128;
    let e = Trainer::from_tensors(
        &wrong,
        tensors.clone(),
        |_| false,
        cfg(),
        ClipTokenizer::embedded(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(
        e.contains("transformer.h.0.mlp.c_fc") && e.contains("does not fit"),
        "{e}"
    );
    // Fine-tuning from a checkpoint re-initialises the state encoder and the action head only.
    let (_, fresh) = Trainer::from_tensors(
        &Gr1Config::tiny(),
        tensors,
        gr1_train::trainer::fresh_for_finetuning,
        cfg(),
        ClipTokenizer::embedded(),
    )
    .unwrap();
    assert!(
        fresh
            .iter()
            .all(|k| gr1_train::trainer::fresh_for_finetuning(k)),
        "{fresh:?}"
    );
    assert!(fresh.iter().any(|k| k == "pred_arm_act.weight"));
}

/// Largest absolute difference between two tensors of the same shape.
fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The state tokens of `samples`' valid steps, `(k, H)`.
fn state_tokens(t: &Trainer, samples: &[Sample]) -> Tensor {
    let (mut arm, mut grip) = (Vec::new(), Vec::new());
    for s in samples {
        let r = s.robot.as_ref().unwrap();
        for i in 0..s.seq_len {
            if s.attention_mask[i] == 1 {
                arm.extend_from_slice(&r.arm_state[i * 6..i * 6 + 6]);
                grip.extend_from_slice(&r.gripper_state[i * 2..i * 2 + 2]);
            }
        }
    }
    let k = arm.len() / 6;
    let state = gr1_model::RobotState {
        arm: Tensor::from_vec(arm, (k, 1, 6), &Device::Cpu).unwrap(),
        gripper: Tensor::from_vec(grip, (k, 1, 2), &Device::Cpu).unwrap(),
    };
    t.model
        .core
        .embed_state(&state)
        .unwrap()
        .squeeze(1)
        .unwrap()
}

/// Mean over dimensions of the standard deviation across rows.
fn spread(x: &Tensor) -> f32 {
    let c = x.broadcast_sub(&x.mean_keepdim(0).unwrap()).unwrap();
    c.sqr()
        .unwrap()
        .mean(0)
        .unwrap()
        .sqrt()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar()
        .unwrap()
}

#[test]
fn standardising_inputs_folds_data_statistics_into_fresh_layers_only() {
    let src = source(12);
    let samples: Vec<Sample> = (0..src.len()).map(|i| src.load(i, 0).unwrap()).collect();
    let mut t = trainer(cfg());
    let before = spread(&state_tokens(&t, &samples));
    let stats = t.standardise_inputs(&samples).unwrap();
    assert_eq!(stats.folded, ["embed_arm_state", "embed_lang"]);
    // The folded layer sees standardised inputs: embed_arm_state(m) is its old bias.
    let arm = stats.arm_state.as_ref().unwrap();
    assert!(arm.count > 0 && arm.std.iter().all(|s| *s > 0.0));
    let w = t.opt.vars["embed_arm_state.weight"].as_tensor().clone();
    let b = t.opt.vars["embed_arm_state.bias"].as_tensor().clone();
    let m = Tensor::from_vec(arm.mean.clone(), (6, 1), &Device::Cpu).unwrap();
    let at_mean = (w.matmul(&m).unwrap().squeeze(1).unwrap() + &b).unwrap();
    let fresh = Trainer::fresh(&Gr1Config::tiny(), cfg(), ClipTokenizer::embedded()).unwrap();
    let b0 = fresh.opt.vars["embed_arm_state.bias"].as_tensor();
    let diff = max_diff(&at_mean, b0);
    assert!(diff < 1e-4, "embed_arm_state(mean) - old bias = {diff}");
    // The state token now varies across the data by about 1 per dimension.
    let after = spread(&state_tokens(&t, &samples));
    assert!(
        (after - 1.0).abs() < 1e-3 && before < 0.5,
        "state token spread {before} -> {after}"
    );
    // Loaded layers are never touched: fine-tuning from a checkpoint whose embed_lang is kept
    // folds only the fresh state encoder.
    let (mut ft, _) = Trainer::from_tensors(
        &Gr1Config::tiny(),
        fresh.tensors().unwrap(),
        gr1_train::trainer::fresh_for_finetuning,
        cfg(),
        ClipTokenizer::embedded(),
    )
    .unwrap();
    let lang_before = ft.opt.vars["embed_lang.weight"].as_tensor().copy().unwrap();
    let stats = ft.standardise_inputs(&samples).unwrap();
    assert_eq!(stats.folded, ["embed_arm_state"]);
    let lang_after = ft.opt.vars["embed_lang.weight"].as_tensor();
    let same = max_diff(lang_after, &lang_before);
    assert_eq!(same, 0.0);
}

#[test]
fn a_run_standardises_once_and_a_resumed_run_does_not_again() {
    let src = source(8);
    let c = TrainConfig {
        standardise_inputs: true,
        max_steps: Some(2),
        ..cfg()
    };
    let full = tempfile::tempdir().unwrap();
    let mut t = trainer(c.clone());
    run::train(&mut t, src.clone(), &[], full.path(), |_| true).unwrap();
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(full.path().join("input_stats.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(stats["folded"][0], "embed_arm_state");
    assert!(stats["timestep_scale"].as_f64().unwrap() < 1.0);
    // Interrupted after step 1 and resumed: the resumed run does not fold again, and ends
    // with the uninterrupted run's weights.
    let split = tempfile::tempdir().unwrap();
    let mut a = trainer(c);
    run::train(&mut a, src.clone(), &[], split.path(), |p| {
        p.report.step < 1
    })
    .unwrap();
    drop(a);
    std::fs::remove_file(split.path().join("input_stats.json")).unwrap();
    let last = checkpoint::last(split.path()).unwrap();
    let mut b = checkpoint::load(&last, ClipTokenizer::embedded()).unwrap();
    assert_eq!(b.state.step, 1);
    run::train(&mut b, src, &[], split.path(), |_| true).unwrap();
    assert!(!split.path().join("input_stats.json").exists());
    let (want, got) = (t.tensors().unwrap(), b.tensors().unwrap());
    for k in [
        "embed_arm_state.weight",
        "embed_state.weight",
        "embed_lang.bias",
    ] {
        let d = max_diff(&got[k], &want[k]);
        assert!(d <= 1e-6, "{k}: {d}");
    }
}

#[test]
fn training_from_the_feature_cache_gives_the_same_losses_and_weights() {
    use gr1_train::feature_cache::{build, encoder_fingerprint, FeatureCache};
    let split = calvin();
    let frames = gr1_data::source::FrameSource::num_frames(&split);
    let dir = tempfile::tempdir().unwrap();
    let at = dir.path().join("cache");
    let mut plain = trainer(cfg());
    let mut cached = trainer(cfg());
    let fp = encoder_fingerprint(&plain.frozen_tensors()).unwrap();
    let mut shards = 0;
    let m = build(
        &split,
        &window_cfg(),
        &plain.model,
        &fp,
        None,
        &at,
        |_, _| shards += 1,
    )
    .unwrap();
    assert_eq!((m.frames, shards), (frames, m.shards.len()));
    assert!(!m.instructions.is_empty() && m.hand);
    let cache = Arc::new(FeatureCache::open(&at).unwrap());
    cached.use_feature_cache(cache.clone()).unwrap();
    // The cache loaded into (here the CPU's) device memory, gathered per batch there.
    let mut resident_cache = FeatureCache::open(&at).unwrap();
    resident_cache.load_on(&Device::Cpu).unwrap();
    assert!(resident_cache.resident_bytes() > 0);
    let mut resident = trainer(cfg());
    resident
        .use_feature_cache(Arc::new(resident_cache))
        .unwrap();
    let src = source(8);
    for range in [0..4, 4..8, 0..4] {
        let b = batch(&src, range);
        let (p, c, r) = (
            step(&mut plain, &b),
            step(&mut cached, &b),
            step(&mut resident, &b),
        );
        assert!(
            (p.loss.total - c.loss.total).abs() < 1e-5,
            "{:?} vs {:?}",
            p.loss,
            c.loss
        );
        assert_eq!(
            c.loss.total, r.loss.total,
            "the resident cache gives the mapped values"
        );
    }
    let (want, got) = (plain.tensors().unwrap(), cached.tensors().unwrap());
    let got_resident = resident.tensors().unwrap();
    for (k, w) in &want {
        assert!(max_diff(&got[k], w) < 1e-5, "{k}");
        assert_eq!(max_diff(&got_resident[k], &got[k]), 0.0, "{k}");
    }
    // A second build into the same folder is refused; nothing is overwritten.
    let e = build(
        &split,
        &window_cfg(),
        &plain.model,
        &fp,
        None,
        &at,
        |_, _| {},
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("already exists"), "{e}");
    // Trained encoders, augmentation and other encoder weights are refused, with the reason.
    for (c, want) in [
        (
            TrainConfig {
                train_image_encoder: true,
                ..cfg()
            },
            "an encoder is being trained",
        ),
        (
            TrainConfig {
                augment: true,
                ..cfg()
            },
            "augmentation is on",
        ),
        (TrainConfig { seed: 7, ..cfg() }, "other encoder weights"),
    ] {
        let e = trainer(c)
            .use_feature_cache(cache.clone())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains(want) && e.contains("cache"), "{e}");
    }
}

#[test]
fn a_bag_of_words_text_encoder_ignores_word_order_but_not_words() {
    let features = |t: &Trainer, texts: [&str; 2]| {
        let ids = t
            .token_ids(&texts.map(String::from))
            .expect("instructions tokenise");
        let f = t.model.encoders.encode_language(&ids).unwrap();
        max_diff(&f.get(0).unwrap(), &f.get(1).unwrap())
    };
    let reordered = [
        "push the red block to the left",
        "to the left push the red block",
    ];
    let other_word = [
        "push the red block to the left",
        "push the blue block to the left",
    ];
    let bow = trainer(TrainConfig {
        text_encoder_init: gr1_train::TextEncoderInit::BagOfWords,
        ..cfg()
    });
    let random = trainer(cfg());
    let (same, moved, other) = (
        features(&bow, reordered),
        features(&random, reordered),
        features(&bow, other_word),
    );
    assert!(
        same < 1e-5,
        "reordering moved the bag-of-words feature by {same}"
    );
    assert!(
        moved > 1e-3,
        "the random init was order-blind too ({moved})"
    );
    assert!(
        other > 1e-3,
        "another colour gave the same feature ({other})"
    );
    // Only the text tower differs from the random start, and loaded weights are never rewritten.
    let (a, b) = (bow.tensors().unwrap(), random.tensors().unwrap());
    for (k, t) in &a {
        if !k.starts_with("model_clip.") {
            assert_eq!(max_diff(t, &b[k]), 0.0, "{k} changed");
        }
    }
    let (loaded, _) = Trainer::from_tensors(
        &Gr1Config::tiny(),
        b.clone(),
        |_| false,
        TrainConfig {
            text_encoder_init: gr1_train::TextEncoderInit::BagOfWords,
            ..cfg()
        },
        ClipTokenizer::embedded(),
    )
    .unwrap();
    assert!(features(&loaded, reordered) > 1e-3);
}

#[test]
fn language_augmentation_rephrases_training_instructions_from_their_task_only() {
    let data = gr1_testkit::fixture("calvin/training");
    let model = Gr1Config::tiny();
    let open = |language_augment| {
        let c = TrainConfig {
            language_augment,
            ..cfg()
        };
        gr1_train::sources::open_source(&data, Stage::Finetune, &model, &c, None, None)
            .unwrap()
            .0
    };
    let plain = open(None);
    let aug = gr1_train::language::LanguageAugment {
        mix: 1.0,
        word_dropout: 0.3,
    };
    let augmented = open(Some(aug));
    assert_eq!(plain.len(), augmented.len());
    let mut changed = 0;
    let items: Vec<(usize, u64)> = (0..plain.len()).map(|i| (i, 11 + i as u64)).collect();
    let batch = augmented.load_batch(&items);
    for (&(i, seed), b) in items.iter().zip(batch) {
        let (p, a, b) = (
            plain.load(i, seed).unwrap(),
            augmented.load(i, seed).unwrap(),
            b.unwrap(),
        );
        // The same draw one by one and in a batch; the frames are untouched.
        assert_eq!(a.instruction, b.instruction);
        assert_eq!(a.static_frames, p.static_frames);
        assert!(!a.instruction.is_empty());
        for w in a.instruction.split_whitespace() {
            assert!(
                p.instruction.split_whitespace().any(|x| x == w),
                "{w} not in {p:?}",
                p = p.instruction
            );
        }
        changed += usize::from(a.instruction != p.instruction);
    }
    assert!(
        changed * 2 > plain.len(),
        "{changed} of {} re-phrased",
        plain.len()
    );
}

/// A source that panics while loading one item, as a bug in a user's reader would.
struct PanicsAt {
    inner: Arc<WindowSource>,
    at: usize,
}

impl SampleSource for PanicsAt {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn load(&self, i: usize, seed: u64) -> gr1_data::Result<Sample> {
        if i == self.at {
            panic!("reader bug at item {i}");
        }
        self.inner.load(i, seed)
    }
}

#[test]
fn a_panicking_loader_ends_the_run_with_an_error_not_a_short_epoch() {
    let src: Arc<dyn SampleSource> = Arc::new(PanicsAt {
        inner: source(8),
        at: 5,
    });
    let run_dir = tempfile::tempdir().unwrap();
    let mut t = trainer(TrainConfig {
        epochs: 1,
        batch_size: 2,
        ..cfg()
    });
    let e = run::train(&mut t, src, &[], run_dir.path(), |_| true)
        .expect_err("the run fails")
        .to_string();
    assert!(
        e.contains("reader bug at item 5") && e.contains("epoch 0"),
        "{e}"
    );
    // No step past the failure was taken as the end of the epoch.
    assert!(t.state.step < 4, "{}", t.state.step);
}

/// A loader that takes `delay` per sample, one sample at a time whatever the loader's threads.
struct Slow {
    inner: Arc<WindowSource>,
    delay: std::time::Duration,
    one_at_a_time: std::sync::Mutex<()>,
}

impl SampleSource for Slow {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn load(&self, i: usize, seed: u64) -> gr1_data::Result<Sample> {
        let _turn = self.one_at_a_time.lock().unwrap();
        std::thread::sleep(self.delay);
        self.inner.load(i, seed)
    }
}

/// Every step reports the share of its time spent waiting for data (metrics.jsonl's
/// `data_wait_share`): most of it with a loader far slower than the step, little without.
#[test]
fn the_share_of_a_step_spent_waiting_for_data_is_reported() {
    let shares = |delay_ms: u64| {
        let src: Arc<dyn SampleSource> = Arc::new(Slow {
            inner: source(6),
            delay: std::time::Duration::from_millis(delay_ms),
            one_at_a_time: Default::default(),
        });
        let run_dir = tempfile::tempdir().unwrap();
        let mut t = trainer(TrainConfig {
            epochs: 1,
            batch_size: 1,
            ..cfg()
        });
        let mut seen = Vec::new();
        run::train(&mut t, src, &[], run_dir.path(), |p| {
            seen.push(p.data_wait_share);
            true
        })
        .unwrap();
        let logged: Vec<f64> = std::fs::read_to_string(run_dir.path().join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["data_wait_share"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        assert_eq!(logged.len(), seen.len());
        assert!(logged.iter().zip(&seen).all(|(a, b)| (a - b).abs() < 1e-12));
        assert!(seen.iter().all(|s| (0.0..=1.0).contains(s)), "{seen:?}");
        // The first step waits for the loader to start; the steady state is the median.
        let mut rest = seen[1..].to_vec();
        rest.sort_by(f64::total_cmp);
        rest[rest.len() / 2]
    };
    let (fast, slow) = (shares(0), shares(1500));
    eprintln!(
        "median data-wait share: {fast:.3} with an instant loader, {slow:.3} with 1.5 s a sample"
    );
    assert!(slow > 0.5, "{slow}");
    assert!(fast < slow / 2.0, "{fast} {slow}");
}

#[test]
fn an_instruction_over_77_tokens_is_an_error_naming_it() {
    let t = trainer(cfg());
    let long = "open the drawer and then ".repeat(20);
    let e = t.token_ids(&[long]).err().unwrap().to_string();
    assert!(e.contains("77") && e.contains("open the drawer"), "{e}");
    assert_eq!(
        t.token_ids(&["open the drawer".into()]).unwrap().dims(),
        &[1, 77]
    );
}

#[test]
fn a_damaged_feature_cache_is_refused_at_open_naming_the_shard() {
    use gr1_train::feature_cache::{build, encoder_fingerprint, FeatureCache};
    let split = calvin();
    let dir = tempfile::tempdir().unwrap();
    let at = dir.path().join("cache");
    let t = trainer(cfg());
    let fp = encoder_fingerprint(&t.frozen_tensors()).unwrap();
    let m = build(&split, &window_cfg(), &t.model, &fp, None, &at, |_, _| {}).unwrap();
    FeatureCache::open(&at).unwrap();
    // One flipped byte in the middle of the first shard.
    let shard = at.join(&m.shards[0]);
    let mut bytes = std::fs::read(&shard).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&shard, &bytes).unwrap();
    let e = FeatureCache::open(&at).err().unwrap().to_string();
    assert!(e.contains(&m.shards[0]) && e.contains("CRC"), "{e}");
    // A truncated shard too.
    bytes[mid] ^= 0x40;
    std::fs::write(&shard, &bytes[..mid]).unwrap();
    let e = FeatureCache::open(&at).err().unwrap().to_string();
    assert!(e.contains(&m.shards[0]), "{e}");
}

/// Runs `world` ranks of the same run as threads summing through [`InProcess`]; each rank
/// starts from `start` (a fresh trainer, or a checkpoint) and stops where `stop_after` says.
/// Returns every rank's weights.
fn ranks(
    world: usize,
    start: &(dyn Fn() -> Trainer + Sync),
    src: &Arc<dyn SampleSource>,
    dir: &std::path::Path,
    stop_after: Option<u64>,
) -> Vec<BTreeMap<String, Tensor>> {
    let group = InProcess::group(world, std::time::Duration::from_secs(120));
    std::thread::scope(|s| {
        let handles: Vec<_> = group
            .into_iter()
            .map(|comm| {
                s.spawn(move || {
                    let mut t = start();
                    run::train_over(&mut t, src.clone(), &[], dir, &comm, |p| {
                        stop_after.is_none_or(|n| p.report.step < n)
                    })
                    .unwrap();
                    t.tensors().unwrap()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

fn assert_same_weights(
    got: &BTreeMap<String, Tensor>,
    want: &BTreeMap<String, Tensor>,
    what: &str,
) {
    assert_eq!(got.len(), want.len());
    let mut bad = vec![];
    for (k, w) in want {
        let d = max_diff(&got[k], w);
        if d > 5e-4 {
            bad.push(format!("{k} {d}"));
        }
    }
    assert!(bad.is_empty(), "{what}: {bad:?}");
}

/// The tiny model without dropout: with it each rank draws its own masks, as under torch's
/// DistributedDataParallel, and the ranks' step is not the one-rank step.
fn without_dropout() -> Gr1Config {
    let mut mc = Gr1Config::tiny();
    mc.transformer.embd_pdrop = 0.0;
    mc
}

/// One step's summed gradients and losses over N ranks equal one rank's at the global
/// batch: 4 samples as 2 + 2, and as 1 + 1 + 2 with two micro-batches each.
#[test]
fn n_ranks_at_batch_b_give_the_gradients_of_one_rank_at_batch_n_b() {
    let src = source(12);
    let t = Trainer::fresh(&without_dropout(), cfg(), ClipTokenizer::embedded()).unwrap();
    let micro = [
        (batch(&src, 0..4), "a".to_string()),
        (batch(&src, 4..8), "b".to_string()),
    ];
    let (want, want_loss) = t.accumulate(&micro).unwrap();
    for cuts in [vec![0, 2, 4], vec![0, 1, 2, 4]] {
        let world = cuts.len() - 1;
        let group = InProcess::group(world, std::time::Duration::from_secs(60));
        let got: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = group
                .iter()
                .map(|comm| {
                    let (t, src, cuts) = (&t, &src, &cuts);
                    s.spawn(move || {
                        let r = comm.rank();
                        let shards: Vec<(Batch, String)> = [0, 4]
                            .map(|o| (batch(src, o + cuts[r]..o + cuts[r + 1]), "s".to_string()))
                            .into();
                        let shards: Vec<_> = shards.iter().map(Some).collect();
                        t.accumulate_over(&shards, comm).unwrap()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (r, (acc, loss, n)) in got.iter().enumerate() {
            assert_eq!(*n, 8);
            assert!(
                (loss.total - want_loss.total).abs() <= 1e-6,
                "{loss:?} {want_loss:?}"
            );
            assert_eq!(acc.grads().len(), want.grads().len());
            let mut worst = (0f32, String::new());
            for (k, g) in want.grads() {
                let scale = gr1_testkit::max_abs(g);
                let d = max_diff(&acc.grads()[k], g) / scale.max(1.0);
                if d > worst.0 {
                    worst = (d, k.clone());
                }
            }
            eprintln!("{world} ranks, rank {r}: worst relative gradient difference {worst:?}");
            assert!(worst.0 <= 1e-6, "{world} ranks, rank {r}: {worst:?}");
        }
    }
}

/// Whole runs: 2 ranks, and 2 ranks resumed on 3, follow the one-rank run. The losses agree
/// within 1e-5; the weights within 5e-4 after 6 AdamW steps, because AdamW divides by
/// sqrt(v): the attention key biases get a gradient of pure rounding noise (softmax ignores
/// them), and a different rounding there becomes a different step of up to the learning rate.
#[test]
fn n_ranks_at_batch_b_run_as_one_rank_at_batch_n_b_and_resume_on_another_world_size() {
    let src: Arc<dyn SampleSource> = source(12);
    // The global batch is 4: 2 ranks take 2 samples each, 3 ranks take 1, 1 and 2.
    let c = two_epochs_of_batch_4();
    let mc = without_dropout();
    let fresh = || Trainer::fresh(&mc, c.clone(), ClipTokenizer::embedded()).unwrap();
    let one = tempfile::tempdir().unwrap();
    let want = ranks(1, &fresh, &src, one.path(), None).remove(0);
    let want_losses = losses_of(one.path());
    assert_eq!(want_losses.len(), 6);

    let two = tempfile::tempdir().unwrap();
    let got = ranks(2, &fresh, &src, two.path(), None);
    for (r, w) in got.iter().enumerate() {
        assert_same_weights(w, &want, &format!("2 ranks, rank {r}"));
    }
    let got_losses = losses_of(two.path());
    assert_eq!(got_losses.len(), 6, "only rank 0 writes metrics");
    for (g, w) in got_losses.iter().zip(&want_losses) {
        assert!((g - w).abs() <= 1e-5, "{g} vs {w}");
    }

    // 3 steps on 2 ranks, then resumed from the checkpoint on 3 ranks.
    let split = tempfile::tempdir().unwrap();
    ranks(2, &fresh, &src, split.path(), Some(3));
    let last = checkpoint::last(split.path()).unwrap();
    let resume = || checkpoint::load(&last, ClipTokenizer::embedded()).unwrap();
    assert_eq!(resume().state.step, 3);
    let got = ranks(3, &resume, &src, split.path(), None);
    for (r, w) in got.iter().enumerate() {
        assert_same_weights(w, &want, &format!("resumed on 3 ranks, rank {r}"));
    }
}

#[test]
fn ranks_with_different_configs_stop_with_an_error_instead_of_training() {
    let src: Arc<dyn SampleSource> = source(8);
    let group = InProcess::group(2, std::time::Duration::from_secs(60));
    let dir = tempfile::tempdir().unwrap();
    let errors: Vec<String> = std::thread::scope(|s| {
        let handles: Vec<_> = group
            .into_iter()
            .map(|comm| {
                let (src, dir) = (&src, dir.path());
                s.spawn(move || {
                    let c = TrainConfig {
                        lr: if comm.rank() == 0 { 1e-3 } else { 2e-3 },
                        ..cfg()
                    };
                    let mut t = trainer(c);
                    run::train_over(&mut t, src.clone(), &[], dir, &comm, |_| true)
                        .unwrap_err()
                        .to_string()
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (r, e) in errors.iter().enumerate() {
        assert!(
            e.contains(&format!("rank {r} of 2")) && e.contains("differ"),
            "{e}"
        );
    }
}

#[test]
fn a_rank_that_stops_mid_run_stops_the_others_with_its_name() {
    let src: Arc<dyn SampleSource> = source(8);
    let mut group = InProcess::group(2, std::time::Duration::from_secs(60));
    let dir = tempfile::tempdir().unwrap();
    let survivor = group.remove(0);
    let quitter = group.remove(0);
    let err = std::thread::scope(|s| {
        let (src, dir) = (&src, dir.path());
        s.spawn(move || {
            // Rank 1 takes the first step with rank 0, then fails (its process dies).
            let mut t = trainer(TrainConfig { epochs: 5, ..cfg() });
            let mut steps = 0;
            let died = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                run::train_over(&mut t, src.clone(), &[], dir, &quitter, |_| {
                    steps += 1;
                    assert!(steps == 1, "rank 1 dies");
                    true
                })
            }));
            assert!(died.is_err());
            drop(quitter);
        });
        let mut t = trainer(TrainConfig { epochs: 5, ..cfg() });
        run::train_over(&mut t, src.clone(), &[], dir, &survivor, |_| true)
            .unwrap_err()
            .to_string()
    });
    assert!(err.contains("rank 1 left the run"), "{err}");
}

/// Moving a trainer to a device rebuilds it from its tensors and optimizer moments; on the
/// CPU the rebuilt trainer continues the run exactly.
#[test]
fn a_trainer_rebuilt_on_a_device_continues_the_same_run() {
    let src = source(8);
    let b = batch(&src, 0..4);
    let mut straight = trainer(cfg());
    let mut moved = trainer(cfg());
    for _ in 0..2 {
        step(&mut straight, &b);
        step(&mut moved, &b);
    }
    let mut moved = moved.rebuilt_on(&Device::Cpu).unwrap();
    assert_eq!(moved.state, straight.state);
    assert_eq!(moved.opt.t, straight.opt.t);
    for _ in 0..2 {
        let want = step(&mut straight, &b).loss.total;
        let got = step(&mut moved, &b).loss.total;
        assert_eq!(got, want);
    }
    let (want, got) = (straight.tensors().unwrap(), moved.tensors().unwrap());
    for (k, w) in &want {
        assert_eq!(max_diff(&got[k], w), 0.0, "{k}");
    }
    assert!(moved.device().is_cpu());
}

/// `--precision bf16` as torch.autocast runs it, on candle's composition (what CUDA runs; on
/// the CPU it needs `Kernels::CANDLE`): the losses and gradients follow the f32 ones to bf16
/// rounding, but are not the f32 ones (the products did run in bf16); the gradients and the
/// master weights stay f32; and the loss falls over a few steps.
#[test]
fn bf16_autocast_training_follows_f32_to_bf16_rounding() {
    use gr1_kernels::{Kernels, Precision};
    let src = source(8);
    let b = batch(&src, 0..4);
    let make = |precision: Precision| {
        let k = Kernels::CANDLE.for_training(precision, true).unwrap();
        trainer(TrainConfig {
            kernels: k,
            ..cfg()
        })
    };
    let (f32_run, bf16_run) = (make(Precision::F32), make(Precision::Bf16));
    let (want, want_loss) = f32_run.accumulate(&[(b.clone(), "f32".into())]).unwrap();
    let (got, got_loss) = bf16_run.accumulate(&[(b.clone(), "bf16".into())]).unwrap();
    let rel = (got_loss.total - want_loss.total).abs() / want_loss.total.abs();
    eprintln!(
        "loss f32 {} bf16 {} (relative {rel:.2e})",
        want_loss.total, got_loss.total
    );
    assert!(rel < 2e-2 && rel > 0.0, "{rel}");
    // Per tensor, the relative L2 error ||g_bf16 - g_f32|| / ||g_f32||; and over all of
    // them, the cosine of the whole gradient with the f32 one.
    let norm = |t: &Tensor| {
        t.sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let (mut worst, mut moved) = ((0f32, String::new()), 0);
    let (mut dot, mut nn_want, mut nn_got) = (0f64, 0f64, 0f64);
    for (k, g) in want.grads() {
        let h = &got.grads()[k];
        assert_eq!(h.dtype(), candle_core::DType::F32, "{k}");
        let (gg, hh) = (norm(g), norm(h));
        dot += (g * h)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        (nn_want, nn_got) = (nn_want + gg as f64, nn_got + hh as f64);
        if gg < 1e-12 {
            continue;
        }
        let d = (norm(&(h - g).unwrap()) / gg).sqrt();
        moved += usize::from(d > 0.0);
        if d > worst.0 {
            worst = (d, k.clone());
        }
    }
    let cosine = dot / (nn_want.sqrt() * nn_got.sqrt());
    eprintln!(
        "worst relative L2 gradient error {worst:?}, {moved} tensors differ, cosine {cosine}"
    );
    assert!(worst.0 < 5e-2, "{worst:?}");
    assert!(cosine > 0.999, "{cosine}");
    assert!(moved > want.grads().len() / 2, "{moved}");

    let mut t = make(Precision::Bf16);
    let first = step(&mut t, &b).loss.total;
    let mut last = first;
    for _ in 0..7 {
        last = step(&mut t, &b).loss.total;
    }
    eprintln!("bf16 loss {first} -> {last}");
    assert!(last < 0.8 * first, "{first} -> {last}");
    let weights = t.tensors().unwrap();
    assert!(weights
        .values()
        .all(|v| v.dtype() == candle_core::DType::F32));
}

#[test]
fn bf16_training_with_gr1_cpu_kernels_is_refused_naming_the_device() {
    use gr1_kernels::{Kernels, Precision};
    let err = Kernels::FAST
        .for_training(Precision::Bf16, true)
        .unwrap_err();
    assert!(err.contains("--device cuda"), "{err}");
    assert!(Kernels::FAST.for_training(Precision::Bf16, false).is_ok());
    assert!(Kernels::FAST.for_training(Precision::F32, true).is_ok());
}
