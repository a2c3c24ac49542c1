//! Assembling a complete GR-1 state dict from the files users actually have.
//!
//! * The GR-1 snapshot (`snapshot_ABCD.pt` / `snapshot_ABC.pt`): a `torch.save` zip whose
//!   `state_dict` entry holds the GR-1 keys (spec section 7.2), or the same keys in safetensors.
//!   Accepted variants, each reported: a `module.` prefix on every key (a DataParallel save),
//!   `perceiver_resampler.time_pos_emb` (flamingo-pytorch < 0.1.0) for `media_pos_emb`, encoder
//!   copies under `model_clip.*` (fp16, widened on load) and `model_mae.*`.
//! * The MAE encoder: facebookresearch/mae's `mae_pretrain_vit_base.pth` (`model` entry, timm
//!   names, 150 tensors), a timm-named safetensors, or the hub's `facebook/vit-mae-base`.
//! * The CLIP text tower: the hub's `openai/clip-vit-base-patch32` (HF layout), or a local
//!   safetensors / `pytorch_model.bin` in the HF or the OpenAI layout.
//!
//! Explicit encoder sources replace copies found in the snapshot. Anything else that does not fit
//! is left for the strict check of [`crate::weights`] to list.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};
use crate::hf_layout::{clip_from_hf, is_hf_clip, is_hf_mae, mae_from_hf};
use crate::hub::{fetch_any, HubOptions};
use crate::torch::{looks_like_zip, read_torch};

/// The hub repo of the CLIP weights GR-1 uses.
pub const CLIP_HUB_REPO: &str = "openai/clip-vit-base-patch32";
/// The hub repo of HF's ViT-MAE base weights (see docs/WEIGHTS.md before preferring it).
pub const MAE_HUB_REPO: &str = "facebook/vit-mae-base";

/// Where an encoder's weights come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EncoderSource {
    /// A local weights file.
    File(PathBuf),
    /// A hub repo at a revision.
    Hub {
        /// `org/name`.
        repo: String,
        /// Branch, tag or commit.
        revision: String,
    },
}

impl EncoderSource {
    /// `hub`, `hub:org/name`, `hub:org/name@revision`, or a path.
    pub fn parse(s: &str, default_repo: &str) -> Self {
        match s.strip_prefix("hub") {
            Some("") => Self::Hub {
                repo: default_repo.into(),
                revision: "main".into(),
            },
            Some(rest) if rest.starts_with(':') => {
                let rest = &rest[1..];
                let (repo, revision) = rest.split_once('@').unwrap_or((rest, "main"));
                Self::Hub {
                    repo: repo.into(),
                    revision: revision.into(),
                }
            }
            _ => Self::File(PathBuf::from(s)),
        }
    }
}

/// A state dict with the notes of how it was put together.
#[derive(Debug, Default)]
pub struct Assembly {
    /// Tensors under GR-1 names.
    pub tensors: BTreeMap<String, Tensor>,
    /// What was accepted and how (variants, sources, ignored keys).
    pub notes: Vec<String>,
    /// The files read, for the model card.
    pub files: Vec<PathBuf>,
}

/// Reads every tensor of a safetensors file or of one entry of a PyTorch zip checkpoint (the
/// first of `entries` that the file has, else its top-level dict).
pub fn read_tensors(
    path: &Path,
    entries: &[&str],
) -> Result<(BTreeMap<String, Tensor>, Vec<String>)> {
    if !path.exists() {
        return Err(Error::Io {
            path: path.to_path_buf(),
            source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        });
    }
    let torch_named = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e, "pt" | "pth" | "bin" | "ckpt"));
    if looks_like_zip(path) || torch_named || crate::torch::looks_like_pickle(path) {
        let read = read_torch(path, entries)?;
        let mut notes = Vec::new();
        if !read.skipped.is_empty() {
            notes.push(format!(
                "{}: skipped {} non-tensor entries",
                path.display(),
                read.skipped.len()
            ));
        }
        return Ok((read.tensors, notes));
    }
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
        let what = if path.extension().is_some_and(|e| e == "safetensors") {
            "not a readable safetensors file"
        } else {
            "neither a PyTorch zip checkpoint nor a readable safetensors file"
        };
        Error::Format {
            path: path.to_path_buf(),
            message: format!("{what}: {}", e.to_string().lines().next().unwrap_or("")),
        }
    })?;
    Ok((tensors.into_iter().collect(), Vec::new()))
}

/// Reads a GR-1 snapshot (`state_dict` entry of a `.pt`, or a safetensors state dict) and
/// normalises its accepted variants.
pub fn load_snapshot(path: &Path) -> Result<Assembly> {
    let (mut tensors, mut notes) = read_tensors(path, &["state_dict"])?;
    if looks_like_zip(path) {
        notes.push(format!(
            "{}: PyTorch checkpoint, entry `state_dict`",
            path.display()
        ));
    }
    if !tensors.is_empty() && tensors.keys().all(|k| k.starts_with("module.")) {
        tensors = tensors
            .into_iter()
            .map(|(k, v)| (k["module.".len()..].to_string(), v))
            .collect();
        notes.push("every key had a `module.` prefix (DataParallel save): stripped".into());
    }
    if let Some(t) = tensors.remove("perceiver_resampler.time_pos_emb") {
        tensors.insert("perceiver_resampler.media_pos_emb".into(), t);
        notes.push(
            "perceiver_resampler.time_pos_emb (flamingo-pytorch < 0.1.0) read as media_pos_emb"
                .into(),
        );
    }
    for (prefix, what) in [("model_clip.", "CLIP"), ("model_mae.", "MAE")] {
        let n = tensors.keys().filter(|k| k.starts_with(prefix)).count();
        if n > 0 {
            let dtypes: std::collections::BTreeSet<String> = tensors
                .iter()
                .filter(|(k, _)| k.starts_with(prefix))
                .map(|(_, t)| format!("{:?}", t.dtype()))
                .collect();
            notes.push(format!(
                "the snapshot carries the {what} weights ({n} tensors `{prefix}*`, {})",
                dtypes.into_iter().collect::<Vec<_>>().join("/")
            ));
        }
    }
    Ok(Assembly {
        tensors,
        notes,
        files: vec![path.to_path_buf()],
    })
}

fn with_prefix(prefix: &str, tensors: BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    tensors
        .into_iter()
        .map(|(k, v)| (format!("{prefix}{k}"), v))
        .collect()
}

fn mapping_error(path: &Path, what: &str, message: String) -> Error {
    Error::Format {
        path: path.to_path_buf(),
        message: format!("not usable as {what} weights: {message}"),
    }
}

/// The local path of an encoder source and how to name it in notes.
fn resolve(source: &EncoderSource, hub: &HubOptions) -> Result<(PathBuf, String)> {
    Ok(match source {
        EncoderSource::File(p) => (p.clone(), p.display().to_string()),
        EncoderSource::Hub { repo, revision } => {
            let files = ["model.safetensors", "pytorch_model.bin"];
            let (file, p) = fetch_any(repo, revision, &files, hub)?;
            (p, format!("hf://{file}"))
        }
    })
}

/// The CLIP text tower under `model_clip.*` (OpenAI names), from a file or the hub.
pub fn load_clip(source: &EncoderSource, hub: &HubOptions) -> Result<Assembly> {
    let (path, origin) = resolve(source, hub)?;
    let (tensors, mut notes) = read_tensors(&path, &["state_dict", "model"])?;
    let mapped = if is_hf_clip(&tensors) {
        let m = clip_from_hf(&tensors).map_err(|e| mapping_error(&path, "CLIP (HF layout)", e))?;
        notes.push(format!(
            "CLIP text tower from {origin} (HF layout mapped to OpenAI names; {} unused tensors of the vision tower and buffers skipped)",
            m.ignored.len()
        ));
        m.tensors
    } else if tensors.contains_key("token_embedding.weight") {
        notes.push(format!("CLIP text tower from {origin} (OpenAI layout)"));
        tensors
            .into_iter()
            .filter(|(k, _)| !k.starts_with("visual.") && k != "logit_scale")
            .collect()
    } else {
        return Err(mapping_error(
            &path,
            "CLIP",
            "neither HF `text_model.*` nor OpenAI `token_embedding.weight` keys".into(),
        ));
    };
    Ok(Assembly {
        tensors: with_prefix("model_clip.", mapped),
        notes,
        files: vec![path],
    })
}

/// The MAE encoder under `model_mae.*` (timm names), from a file or the hub.
pub fn load_mae(source: &EncoderSource, hub: &HubOptions) -> Result<Assembly> {
    let (path, origin) = resolve(source, hub)?;
    let (tensors, mut notes) = read_tensors(&path, &["model", "state_dict"])?;
    let mapped = if is_hf_mae(&tensors) {
        let m = mae_from_hf(&tensors)
            .map_err(|e| mapping_error(&path, "MAE (HF ViT-MAE layout)", e))?;
        notes.push(format!(
            "MAE encoder from {origin} (HF ViT-MAE layout mapped to timm names; {} decoder tensors skipped)",
            m.ignored.len()
        ));
        m.tensors
    } else if tensors.contains_key("patch_embed.proj.weight") {
        let unused =
            |k: &str| k.starts_with("decoder") || k == "mask_token" || k.starts_with("head.");
        let skipped = tensors.keys().filter(|k| unused(k)).count();
        notes.push(format!(
            "MAE encoder from {origin} (timm layout, {} tensors{})",
            tensors.len() - skipped,
            if skipped > 0 {
                format!("; {skipped} decoder/head tensors skipped")
            } else {
                String::new()
            }
        ));
        tensors.into_iter().filter(|(k, _)| !unused(k)).collect()
    } else {
        return Err(mapping_error(
            &path,
            "MAE",
            "neither timm `patch_embed.proj.weight` nor HF `vit.embeddings.*` keys".into(),
        ));
    };
    Ok(Assembly {
        tensors: with_prefix("model_mae.", mapped),
        notes,
        files: vec![path],
    })
}

/// The full state dict: the snapshot, with the encoders replaced or completed from `clip` and
/// `mae`. Fails clearly when an encoder is neither in the snapshot nor given.
pub fn assemble(
    snapshot: &Path,
    clip: Option<&EncoderSource>,
    mae: Option<&EncoderSource>,
    hub: &HubOptions,
) -> Result<Assembly> {
    let mut all = load_snapshot(snapshot)?;
    for (source, prefix, flag, repo) in [
        (clip, "model_clip.", "--clip", CLIP_HUB_REPO),
        (mae, "model_mae.", "--mae", MAE_HUB_REPO),
    ] {
        match source {
            Some(source) => {
                let part = if prefix == "model_clip." {
                    load_clip(source, hub)?
                } else {
                    load_mae(source, hub)?
                };
                let replaced = all.tensors.keys().filter(|k| k.starts_with(prefix)).count();
                all.tensors.retain(|k, _| !k.starts_with(prefix));
                if replaced > 0 {
                    all.notes.push(format!(
                        "{replaced} `{prefix}*` tensors of the snapshot replaced by {flag}"
                    ));
                }
                all.tensors.extend(part.tensors);
                all.notes.extend(part.notes);
                all.files.extend(part.files);
            }
            None if !all.tensors.keys().any(|k| k.starts_with(prefix)) => {
                return Err(Error::Format {
                    path: snapshot.to_path_buf(),
                    message: format!(
                        "holds no `{prefix}*` weights; give them with {flag} FILE or {flag} hub (hf://{repo})"
                    ),
                });
            }
            None => {}
        }
    }
    Ok(all)
}

/// The CLIP tokenizer: the `tokenizer.json` of a cached `openai/clip-vit-base-patch32` when the
/// hub cache has one (never downloading it), else the vocabulary compiled into gr1.
pub fn load_tokenizer(hub: &HubOptions) -> gr1_encoders::ClipTokenizer {
    let file = crate::hub::HubFile {
        repo: CLIP_HUB_REPO.into(),
        revision: "main".into(),
        file: "tokenizer.json".into(),
    };
    crate::hub::cached(&file, hub)
        .and_then(|p| {
            let bytes = std::fs::read(&p).ok()?;
            gr1_encoders::ClipTokenizer::from_bytes(&bytes, &p.display().to_string()).ok()
        })
        .unwrap_or_else(gr1_encoders::ClipTokenizer::embedded)
}
