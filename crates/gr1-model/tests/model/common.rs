//! Shared helpers of the gr1-model integration tests: the tiny fixture and tensor comparisons.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use gr1_model::io::read_inputs;
pub use gr1_model::Kernels;
use gr1_model::{build_model, Gr1, Gr1Config, Gr1Inputs, LoadedWeights, WeightStore};
pub use gr1_testkit::{max_abs_diff, tiny as fixture};

pub fn fixture_tensors() -> HashMap<String, Tensor> {
    gr1_testkit::load_tensors(&fixture("model.safetensors"))
}

/// The fixture model built from `tensors` with the strict check.
pub fn model_from(tensors: HashMap<String, Tensor>) -> (Gr1, LoadedWeights) {
    build_model(
        &Gr1Config::tiny(),
        &WeightStore::from_tensors("fixture", tensors),
        &Device::Cpu,
        Kernels::FAST,
    )
    .unwrap()
}

pub fn fixture_model() -> Gr1 {
    model_from(fixture_tensors()).0
}

pub fn fixture_inputs() -> Gr1Inputs {
    read_inputs(
        &fixture("inputs.safetensors"),
        &Gr1Config::tiny(),
        &Device::Cpu,
    )
    .unwrap()
}

/// `t` with `delta` added to index `i` of dimension `dim` (e.g. one timestep).
pub fn bump(t: &Tensor, dim: usize, i: usize, delta: f64) -> Tensor {
    let n = t.dim(dim).unwrap();
    let mut parts = Vec::new();
    if i > 0 {
        parts.push(t.narrow(dim, 0, i).unwrap());
    }
    parts.push((t.narrow(dim, i, 1).unwrap() + delta).unwrap());
    if i + 1 < n {
        parts.push(t.narrow(dim, i + 1, n - i - 1).unwrap());
    }
    Tensor::cat(&parts, dim).unwrap()
}

/// The fixture tensors as a sorted map.
pub fn fixture_map() -> std::collections::BTreeMap<String, Tensor> {
    fixture_tensors().into_iter().collect()
}

/// OpenAI CLIP text-tower names (no prefix) -> HF `CLIPModel` names: the inverse of
/// `gr1_model::hf_layout::clip_from_hf`, written independently to build hub fixtures.
pub fn clip_openai_to_hf(
    src: &std::collections::BTreeMap<String, Tensor>,
) -> std::collections::BTreeMap<String, Tensor> {
    let mut out = std::collections::BTreeMap::new();
    for (k, t) in src {
        let k = k.as_str();
        if let Some(rest) = k.strip_prefix("transformer.resblocks.") {
            let (i, leaf) = rest.split_once('.').unwrap();
            let hf = format!("text_model.encoder.layers.{i}");
            match leaf {
                "attn.in_proj_weight" | "attn.in_proj_bias" => {
                    let kind = if leaf.ends_with("weight") {
                        "weight"
                    } else {
                        "bias"
                    };
                    let w = t.dim(0).unwrap() / 3;
                    for (j, p) in ["q", "k", "v"].iter().enumerate() {
                        out.insert(
                            format!("{hf}.self_attn.{p}_proj.{kind}"),
                            t.narrow(0, j * w, w).unwrap().contiguous().unwrap(),
                        );
                    }
                }
                _ => {
                    let leaf = leaf
                        .replace("attn.out_proj", "self_attn.out_proj")
                        .replace("ln_1", "layer_norm1")
                        .replace("ln_2", "layer_norm2")
                        .replace("mlp.c_fc", "mlp.fc1")
                        .replace("mlp.c_proj", "mlp.fc2");
                    out.insert(format!("{hf}.{leaf}"), t.clone());
                }
            }
        } else {
            let name = match k {
                "token_embedding.weight" => {
                    "text_model.embeddings.token_embedding.weight".to_string()
                }
                "positional_embedding" => {
                    "text_model.embeddings.position_embedding.weight".to_string()
                }
                "text_projection" => {
                    out.insert(
                        "text_projection.weight".into(),
                        t.t().unwrap().contiguous().unwrap(),
                    );
                    continue;
                }
                other => other.replace("ln_final", "text_model.final_layer_norm"),
            };
            out.insert(name, t.clone());
        }
    }
    // What the real hub file also carries and GR-1 ignores.
    out.insert(
        "logit_scale".into(),
        Tensor::new(4.6f32, &Device::Cpu).unwrap(),
    );
    out.insert(
        "visual_projection.weight".into(),
        Tensor::zeros((16, 8), DType::F32, &Device::Cpu).unwrap(),
    );
    out
}

/// timm MAE encoder names (no prefix) -> HF `ViTMAEForPreTraining` names.
pub fn mae_timm_to_hf(
    src: &std::collections::BTreeMap<String, Tensor>,
) -> std::collections::BTreeMap<String, Tensor> {
    let mut out = std::collections::BTreeMap::new();
    for (k, t) in src {
        if let Some(rest) = k.strip_prefix("blocks.") {
            let (i, leaf) = rest.split_once('.').unwrap();
            let hf = format!("vit.encoder.layer.{i}");
            if let Some(kind) = leaf.strip_prefix("attn.qkv.") {
                let w = t.dim(0).unwrap() / 3;
                for (j, p) in ["query", "key", "value"].iter().enumerate() {
                    out.insert(
                        format!("{hf}.attention.attention.{p}.{kind}"),
                        t.narrow(0, j * w, w).unwrap().contiguous().unwrap(),
                    );
                }
                continue;
            }
            let leaf = leaf
                .replace("attn.proj", "attention.output.dense")
                .replace("norm1", "layernorm_before")
                .replace("norm2", "layernorm_after")
                .replace("mlp.fc1", "intermediate.dense")
                .replace("mlp.fc2", "output.dense");
            out.insert(format!("{hf}.{leaf}"), t.clone());
        } else {
            let name = match k.as_str() {
                "cls_token" => "vit.embeddings.cls_token".to_string(),
                "pos_embed" => "vit.embeddings.position_embeddings".to_string(),
                other => other
                    .replace(
                        "patch_embed.proj",
                        "vit.embeddings.patch_embeddings.projection",
                    )
                    .replace("norm.", "vit.layernorm."),
            };
            out.insert(name, t.clone());
        }
    }
    out.insert(
        "decoder.mask_token".into(),
        Tensor::zeros((1, 1, 8), DType::F32, &Device::Cpu).unwrap(),
    );
    out
}

/// The tensors of `src` under `prefix`, with the prefix removed.
pub fn strip(
    src: &std::collections::BTreeMap<String, Tensor>,
    prefix: &str,
) -> std::collections::BTreeMap<String, Tensor> {
    src.iter()
        .filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v.clone())))
        .collect()
}

/// Asserts that every tensor of `want` is in `got`, bit for bit.
pub fn assert_same_tensors(
    got: &std::collections::BTreeMap<String, Tensor>,
    want: &std::collections::BTreeMap<String, Tensor>,
) {
    for (k, w) in want {
        let g = got.get(k).unwrap_or_else(|| panic!("{k} missing"));
        assert_eq!(g.dtype(), w.dtype(), "{k}");
        assert_eq!(max_abs_diff(g, w), 0.0, "{k}");
    }
}
