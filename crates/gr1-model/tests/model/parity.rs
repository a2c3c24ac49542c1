//! Golden parity with the official PyTorch GR-1 on the tiny random-weight fixture
//! (`tests/fixtures/gr1-tiny`, produced by bytedance/GR-1@4a2e956 with torch 2.15 on CPU).
//! Every output and every recorded intermediate must agree within 1e-4 absolute.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use gr1_model::io::read_inputs;
use gr1_model::{build_model, Gr1Config, Kernels, TrainingTargets, WeightStore};
use gr1_testkit::{max_abs_diff, tiny as fixture};

const ATOL: f32 = 1e-4;

fn golden() -> HashMap<String, Tensor> {
    gr1_testkit::load_tensors(&fixture("outputs.safetensors"))
}

fn tiny_config() -> Gr1Config {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("config.json")).unwrap()).unwrap();
    Gr1Config::from_official_json(&json, "config.json").unwrap()
}

#[test]
fn fixture_config_translates_to_the_tiny_preset() {
    assert_eq!(tiny_config(), Gr1Config::tiny());
}

/// gr1's kernels and candle's composition (`--kernels candle`, what other devices run) both.
#[test]
fn every_output_and_intermediate_matches_pytorch() {
    for k in [Kernels::FAST, Kernels::CANDLE] {
        every_output_and_intermediate_matches_pytorch_with(k);
    }
}

fn every_output_and_intermediate_matches_pytorch_with(k: Kernels) {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let store = WeightStore::from_safetensors(&fixture("model.safetensors")).unwrap();
    let (model, weights) = build_model(&cfg, &store, &dev, k).unwrap();
    // The known-unused keys are reported, not loaded.
    assert!(weights
        .ignored
        .iter()
        .any(|k| k == "transformer.h.0.attn.bias"));
    assert!(weights
        .ignored
        .iter()
        .any(|k| k == "model_clip.logit_scale"));
    assert!(weights
        .ignored
        .iter()
        .any(|k| k.starts_with("model_clip.visual.")));
    assert!(weights.filled.is_empty(), "{:?}", weights.filled);

    let inputs = read_inputs(&fixture("inputs.safetensors"), &cfg, &dev).unwrap();
    let mut trace = Default::default();
    let out = model
        .forward(
            &inputs,
            &cfg.layout(TrainingTargets::ALL),
            None,
            Some(&mut trace),
        )
        .unwrap();
    let golden = golden();
    let mut checked = 0;
    for (name, got) in out.named() {
        let d = max_abs_diff(got, &golden[name]);
        eprintln!("{k:?} {name}: max abs diff {d:.2e}");
        assert!(d <= ATOL, "{k:?} {name}: max abs diff {d}");
        checked += 1;
    }
    assert_eq!(checked, 6, "all six official outputs");
    for (name, want) in golden.iter().filter(|(n, _)| n.starts_with("inter.")) {
        let got = trace
            .get(name)
            .unwrap_or_else(|| panic!("{name} not traced"));
        let d = max_abs_diff(got, want);
        eprintln!("{k:?} {name}: max abs diff {d:.2e}");
        assert!(d <= ATOL, "{k:?} {name}: max abs diff {d}");
        checked += 1;
    }
    assert_eq!(checked, 6 + 11, "all eleven recorded intermediates");
}

/// How far bf16 autocast products (`--precision bf16`, what CUDA runs; candle's composition on
/// the CPU here) move the official outputs: each prediction within 2% of its range of the f32
/// PyTorch outputs, and none equal to them (the products did run in bf16); the pixel targets,
/// which take no product, stay within 1e-4. docs/PERFORMANCE.md quotes
/// the printed differences.
#[test]
fn bf16_autocast_outputs_stay_near_pytorch_f32() {
    let dev = Device::Cpu;
    let cfg = tiny_config();
    let store = WeightStore::from_safetensors(&fixture("model.safetensors")).unwrap();
    let k = Kernels::CANDLE
        .for_training(gr1_model::Precision::Bf16, true)
        .unwrap();
    let (model, _) = build_model(&cfg, &store, &dev, k).unwrap();
    let inputs = read_inputs(&fixture("inputs.safetensors"), &cfg, &dev).unwrap();
    let out = model
        .forward(&inputs, &cfg.layout(TrainingTargets::ALL), None, None)
        .unwrap();
    let golden = golden();
    for (name, got) in out.named() {
        let want = &golden[name];
        let d = max_abs_diff(got, want);
        let range = want
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        eprintln!(
            "bf16 {name}: max abs diff {d:.2e}, {:.2}% of the output's largest magnitude {range:.3}",
            100.0 * d / range
        );
        if name.ends_with("_targets") {
            // Pixel targets: patchified, normalised frames, no matrix product.
            assert!(d <= ATOL, "{name}: max abs diff {d}");
            continue;
        }
        assert!(d > ATOL / 100.0, "{name}: bf16 gave the f32 outputs");
        assert!(d <= 0.02 * range, "{name}: max abs diff {d} of {range}");
    }
}

#[test]
fn sincos_table_matches_the_official_generator() {
    let want = &golden()["ref.decoder_pos_embed_sincos"];
    let got = gr1_heads::sincos::sincos_2d(64, 14, &Device::Cpu).unwrap();
    assert!(max_abs_diff(&got, want) < 1e-6);
}
