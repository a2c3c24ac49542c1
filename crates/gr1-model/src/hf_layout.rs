//! The Hugging Face layouts of GR-1's two frozen encoders, mapped to the layouts GR-1 uses.
//!
//! * `openai/clip-vit-base-patch32` (transformers `CLIPModel`) -> OpenAI CLIP names
//!   (transformers' `convert_clip_original_pytorch_to_hf.py`, read backwards): q/k/v projections
//!   are stacked into `in_proj_weight`/`in_proj_bias` in that order, `text_projection.weight`
//!   (stored `(out, in)`) is transposed into OpenAI's `(width, embed_dim)` `text_projection`.
//! * `facebook/vit-mae-base` (transformers `ViTMAEForPreTraining`) -> timm names
//!   (`convert_vit_mae_to_pytorch.py`, read backwards): query/key/value stacked into `qkv`.
//!
//! The vision tower of CLIP, the MAE decoder and buffers such as `position_ids` are not used by
//! GR-1 and are returned as ignored. Keys come out without the `model_clip.`/`model_mae.` prefix.

use std::collections::BTreeMap;

use candle_core::Tensor;

/// Tensors in the target layout plus the source keys that were not needed.
#[derive(Debug, Default)]
pub struct Mapped {
    /// Target-layout tensors.
    pub tensors: BTreeMap<String, Tensor>,
    /// Source keys GR-1 does not use.
    pub ignored: Vec<String>,
}

fn take(src: &BTreeMap<String, Tensor>, key: &str) -> Result<Tensor, String> {
    src.get(key)
        .cloned()
        .ok_or_else(|| format!("missing `{key}`"))
}

fn stack3(src: &BTreeMap<String, Tensor>, keys: [String; 3]) -> Result<Tensor, String> {
    let parts = keys
        .iter()
        .map(|k| take(src, k))
        .collect::<Result<Vec<_>, _>>()?;
    Tensor::cat(&parts, 0).map_err(|e| e.to_string())
}

/// Whether a state dict is in the HF CLIP layout.
pub fn is_hf_clip(tensors: &BTreeMap<String, Tensor>) -> bool {
    tensors.keys().any(|k| k.starts_with("text_model."))
}

/// Whether a state dict is in the HF ViT-MAE layout.
pub fn is_hf_mae(tensors: &BTreeMap<String, Tensor>) -> bool {
    tensors
        .keys()
        .any(|k| k.starts_with("vit.embeddings.") || k.starts_with("embeddings.patch_embeddings."))
}

/// HF `CLIPModel` state dict -> OpenAI CLIP text-tower names.
pub fn clip_from_hf(src: &BTreeMap<String, Tensor>) -> Result<Mapped, String> {
    let mut out = Mapped::default();
    let mut used = std::collections::BTreeSet::new();
    let put = |out: &mut Mapped, to: &str, t: Tensor| {
        out.tensors.insert(to.to_string(), t);
    };
    let simple = [
        (
            "text_model.embeddings.token_embedding.weight",
            "token_embedding.weight",
        ),
        (
            "text_model.embeddings.position_embedding.weight",
            "positional_embedding",
        ),
        ("text_model.final_layer_norm.weight", "ln_final.weight"),
        ("text_model.final_layer_norm.bias", "ln_final.bias"),
    ];
    for (from, to) in simple {
        put(&mut out, to, take(src, from)?);
        used.insert(from.to_string());
    }
    let proj = take(src, "text_projection.weight")?;
    put(
        &mut out,
        "text_projection",
        proj.t()
            .and_then(|t| t.contiguous())
            .map_err(|e| e.to_string())?,
    );
    used.insert("text_projection.weight".into());
    let layers = (0..)
        .take_while(|i| {
            src.contains_key(&format!("text_model.encoder.layers.{i}.layer_norm1.weight"))
        })
        .count();
    if layers == 0 {
        return Err("no text_model.encoder.layers.N.* tensors".into());
    }
    for i in 0..layers {
        let hf = format!("text_model.encoder.layers.{i}");
        let oa = format!("transformer.resblocks.{i}");
        for (kind, suffix) in [("weight", "in_proj_weight"), ("bias", "in_proj_bias")] {
            let keys = ["q", "k", "v"].map(|p| format!("{hf}.self_attn.{p}_proj.{kind}"));
            put(
                &mut out,
                &format!("{oa}.attn.{suffix}"),
                stack3(src, keys.clone())?,
            );
            used.extend(keys);
        }
        let pairs = [
            ("self_attn.out_proj", "attn.out_proj"),
            ("layer_norm1", "ln_1"),
            ("layer_norm2", "ln_2"),
            ("mlp.fc1", "mlp.c_fc"),
            ("mlp.fc2", "mlp.c_proj"),
        ];
        for (from, to) in pairs {
            for kind in ["weight", "bias"] {
                let key = format!("{hf}.{from}.{kind}");
                put(&mut out, &format!("{oa}.{to}.{kind}"), take(src, &key)?);
                used.insert(key);
            }
        }
    }
    out.ignored = src.keys().filter(|k| !used.contains(*k)).cloned().collect();
    Ok(out)
}

/// HF `ViTMAEForPreTraining` (or `ViTMAEModel`) state dict -> timm MAE encoder names.
pub fn mae_from_hf(src: &BTreeMap<String, Tensor>) -> Result<Mapped, String> {
    let prefix = if src.keys().any(|k| k.starts_with("vit.")) {
        "vit."
    } else {
        ""
    };
    let mut out = Mapped::default();
    let mut used = std::collections::BTreeSet::new();
    let simple = [
        ("embeddings.cls_token", "cls_token"),
        ("embeddings.position_embeddings", "pos_embed"),
        (
            "embeddings.patch_embeddings.projection.weight",
            "patch_embed.proj.weight",
        ),
        (
            "embeddings.patch_embeddings.projection.bias",
            "patch_embed.proj.bias",
        ),
        ("layernorm.weight", "norm.weight"),
        ("layernorm.bias", "norm.bias"),
    ];
    for (from, to) in simple {
        let key = format!("{prefix}{from}");
        out.tensors.insert(to.to_string(), take(src, &key)?);
        used.insert(key);
    }
    let layers = (0..)
        .take_while(|i| {
            src.contains_key(&format!(
                "{prefix}encoder.layer.{i}.layernorm_before.weight"
            ))
        })
        .count();
    if layers == 0 {
        return Err(format!("no {prefix}encoder.layer.N.* tensors"));
    }
    for i in 0..layers {
        let hf = format!("{prefix}encoder.layer.{i}");
        let tm = format!("blocks.{i}");
        for kind in ["weight", "bias"] {
            let keys =
                ["query", "key", "value"].map(|p| format!("{hf}.attention.attention.{p}.{kind}"));
            out.tensors
                .insert(format!("{tm}.attn.qkv.{kind}"), stack3(src, keys.clone())?);
            used.extend(keys);
            let pairs = [
                ("attention.output.dense", "attn.proj"),
                ("layernorm_before", "norm1"),
                ("layernorm_after", "norm2"),
                ("intermediate.dense", "mlp.fc1"),
                ("output.dense", "mlp.fc2"),
            ];
            for (from, to) in pairs {
                let key = format!("{hf}.{from}.{kind}");
                out.tensors
                    .insert(format!("{tm}.{to}.{kind}"), take(src, &key)?);
                used.insert(key);
            }
        }
    }
    out.ignored = src.keys().filter(|k| !used.contains(*k)).cloned().collect();
    Ok(out)
}
