//! Parameter counts of the official configuration, gradient flow through every trainable
//! tensor, and the errors bad files produce.

use std::collections::HashMap;

use crate::common::*;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use gr1_model::io::{inputs_from_tensors, read_inputs};
use gr1_model::weights::is_trainable;
use gr1_model::DropoutStream;
use gr1_model::{build_model, Error, Gr1, Gr1Config, TrainingTargets, WeightStore};

#[test]
fn official_configuration_has_the_published_parameter_counts() {
    let cfg = Gr1Config::gr1_calvin();
    let (_model, weights) =
        build_model(&cfg, &WeightStore::zeros(), &Device::Cpu, Kernels::FAST).unwrap();
    assert_eq!(weights.count(is_trainable), 45_988_039);
    assert_eq!(weights.count(|n| n.starts_with("model_mae.")), 85_798_656);
    assert_eq!(weights.count(|n| n.starts_with("model_clip.")), 63_428_096);
    assert_eq!(
        weights.count(|n| n.starts_with("perceiver_resampler.")),
        18_897_408
    );
}

#[test]
fn gradients_reach_every_trainable_tensor() {
    let dev = Device::Cpu;
    let cfg = Gr1Config::tiny();
    let store = WeightStore::from_tensors("fixture", fixture_tensors());
    let varmap = VarMap::new();
    let (vb, recorder) = store.builder(DType::F32, &dev, Some(&varmap));
    let model = Gr1::new(&cfg, Kernels::FAST, vb).unwrap();
    gr1_model::LoadedWeights::check(&store, &recorder).unwrap();
    let inputs = fixture_inputs();
    let out = model
        .forward(
            &inputs,
            &cfg.layout(TrainingTargets::ALL),
            Some(&DropoutStream::new(0)),
            None,
        )
        .unwrap();
    let loss = [
        out.arm_action_preds
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap(),
        out.gripper_action_preds.unwrap().mean_all().unwrap(),
        (out.obs_preds.unwrap() - out.obs_targets.unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap(),
        (out.obs_hand_preds.unwrap() - out.obs_hand_targets.unwrap())
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap(),
    ]
    .iter()
    .fold(Tensor::new(0f32, &dev).unwrap(), |a, b| (a + b).unwrap());
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap();
    assert_eq!(vars.len(), 114, "trainable tensors of the tiny model");
    let mut without = Vec::new();
    for (name, var) in vars.iter() {
        let g = grads.get(var).map(|g| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        });
        match (name.as_str(), g) {
            // Never used by the official forward pass (inputs_embeds only).
            ("transformer.wte.weight", g) => assert!(g.is_none(), "wte should get no gradient"),
            (_, Some(g)) if g > 0.0 && g.is_finite() => {}
            _ => without.push(name.clone()),
        }
    }
    assert!(without.is_empty(), "no gradient for {without:?}");
    // The frozen encoders are plain tensors, never Vars.
    assert!(vars
        .keys()
        .all(|n| !n.starts_with("model_mae.") && !n.starts_with("model_clip.")));
}

fn weights_error(tensors: HashMap<String, Tensor>) -> String {
    let store = WeightStore::from_tensors("weights.safetensors", tensors);
    match build_model(&Gr1Config::tiny(), &store, &Device::Cpu, Kernels::FAST) {
        Err(e @ Error::Weights { .. }) => e.to_string(),
        Err(e) => panic!("wrong error kind: {e}"),
        Ok(_) => panic!("bad weights were accepted"),
    }
}

#[test]
fn missing_unexpected_and_misshapen_weights_are_all_listed() {
    let mut t = fixture_tensors();
    t.remove("embed_lang.weight");
    t.remove("model_mae.norm.bias");
    let e = weights_error(t);
    assert!(
        e.contains("weights.safetensors") && e.contains("2 missing"),
        "{e}"
    );
    assert!(
        e.contains("embed_lang.weight") && e.contains("model_mae.norm.bias"),
        "{e}"
    );

    let mut t = fixture_tensors();
    t.insert(
        "module.embed_lang.weight".into(),
        t["embed_lang.weight"].clone(),
    );
    let e = weights_error(t);
    assert!(
        e.contains("1 unexpected tensor(s): module.embed_lang.weight"),
        "{e}"
    );

    let mut t = fixture_tensors();
    t.insert(
        "embed_img.weight".into(),
        Tensor::zeros((64, 32), DType::F32, &Device::Cpu).unwrap(),
    );
    let e = weights_error(t);
    assert!(
        e.contains("embed_img.weight: expected shape [64, 64], found [64, 32]"),
        "{e}"
    );

    // Known-unused keys may be absent or present; wte may be absent.
    let mut t = fixture_tensors();
    t.retain(|k, _| !k.ends_with(".attn.bias") && !k.starts_with("model_clip.visual."));
    t.remove("transformer.wte.weight");
    let (_, loaded) = model_from(t);
    assert_eq!(loaded.filled, vec!["transformer.wte.weight".to_string()]);
}

#[test]
fn truncated_or_absent_weights_files_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixture("model.safetensors")).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = WeightStore::from_safetensors(&cut)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("cut.safetensors") && e.contains("not a readable safetensors file"),
        "{e}"
    );
    let e = WeightStore::from_safetensors(&dir.path().join("nope.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
}

fn inputs_error(edit: impl FnOnce(&mut std::collections::BTreeMap<String, Tensor>)) -> String {
    let mut t: std::collections::BTreeMap<String, Tensor> =
        candle_core::safetensors::load(fixture("inputs.safetensors"), &Device::Cpu)
            .unwrap()
            .into_iter()
            .collect();
    edit(&mut t);
    inputs_from_tensors("inputs.safetensors", t, &Gr1Config::tiny())
        .expect_err("bad inputs were accepted")
        .to_string()
}

#[test]
fn bad_inputs_name_the_tensor_and_what_was_expected() {
    let e = inputs_error(|t| {
        t.remove("state_arm");
    });
    assert_eq!(e, "inputs.safetensors: tensor `state_arm`: missing");
    let e = inputs_error(|t| {
        let x = t["rgb"].narrow(3, 0, 200).unwrap();
        t.insert("rgb".into(), x);
    });
    assert!(
        e.contains("tensor `rgb`: expected shape (b, 3, 3, 224, 224), found [2, 3, 3, 200, 224]"),
        "{e}"
    );
    let e = inputs_error(|t| {
        let x = t["hand_rgb"].to_dtype(DType::I64).unwrap();
        t.insert("hand_rgb".into(), x);
    });
    assert!(
        e.contains("tensor `hand_rgb`: expected U8 (raw RGB) or F32 (normalised), found I64"),
        "{e}"
    );
    let e = inputs_error(|t| {
        let x = t["state_gripper"].to_dtype(DType::U8).unwrap();
        t.insert("state_gripper".into(), x);
    });
    assert!(
        e.contains("`state_gripper`: expected a float tensor"),
        "{e}"
    );
    let e = inputs_error(|t| {
        let x = t["language"].to_dtype(DType::F32).unwrap();
        t.insert("language".into(), x);
    });
    assert!(e.contains("`language`: expected integer token ids"), "{e}");
    let e = inputs_error(|t| {
        let x = (t["attention_mask"].clone() * 2.0).unwrap();
        t.insert("attention_mask".into(), x);
    });
    assert!(
        e.contains("`attention_mask`: expected values 0 or 1"),
        "{e}"
    );

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("inputs.safetensors");
    std::fs::write(&p, b"not safetensors").unwrap();
    let e = read_inputs(&p, &Gr1Config::tiny(), &Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("inputs.safetensors: not a readable safetensors file"),
        "{e}"
    );
}

#[test]
fn model_configs_in_the_repository_match_the_presets() {
    let dir = gr1_testkit::repo_root().join("models");
    for (file, preset) in [
        ("gr1-calvin.json", Gr1Config::gr1_calvin()),
        ("gr1-tiny.json", Gr1Config::tiny()),
    ] {
        let cfg = gr1_model::io::read_config(&dir.join(file)).unwrap();
        assert_eq!(cfg, preset, "{file}");
    }
    // The small configurations, the demo's and real CALVIN's on a 2-core CPU, build a model at
    // the image size and patch their documents state.
    for (file, img_size, patch_size, hand) in [
        ("gr1-demo.json", 48, 8, false),
        ("gr1-calvin-sim.json", 64, 8, true),
        ("gr1-calvin-sim-128.json", 128, 16, true),
    ] {
        let cfg = gr1_model::io::read_config(&dir.join(file)).unwrap();
        let (model, _) = gr1_model::build_model(
            &cfg,
            &gr1_model::WeightStore::seeded(0),
            &Device::Cpu,
            Kernels::FAST,
        )
        .unwrap();
        let mae = &model.config().mae;
        assert_eq!(
            (mae.img_size, mae.patch_size),
            (img_size, patch_size),
            "{file}"
        );
        assert_eq!(model.config().use_hand_rgb, hand, "{file}");
    }
}
