//! Files of the composed model: a model folder (`config.json` + `model.safetensors`) and a batch
//! of inputs stored like the parity fixture's `inputs.safetensors`.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gr1_preprocess::image::normalize_u8_images;

use crate::config::Gr1Config;
use crate::error::{Error, Result};
use crate::gr1::{Gr1, Gr1Inputs, RobotState};
use crate::weights::{write_atomic, LoadedWeights, WeightStore};
use crate::Kernels;

/// The config file of a model folder.
pub const CONFIG_FILE: &str = "config.json";
/// The weights file of a model folder.
pub const WEIGHTS_FILE: &str = "model.safetensors";

/// Reads and validates a model folder's `config.json`.
pub fn read_config(path: &Path) -> Result<Gr1Config> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let cfg: Gr1Config = serde_json::from_str(&text).map_err(|e| Error::Format {
        path: path.to_path_buf(),
        message: format!("not a gr1 model config: {e}"),
    })?;
    cfg.validate(&path.display().to_string())?;
    Ok(cfg)
}

/// Reads an official configuration file (see [`Gr1Config::from_official_json`]).
pub fn read_official_config(path: &Path) -> Result<Gr1Config> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Format {
        path: path.to_path_buf(),
        message: format!("not JSON: {e}"),
    })?;
    Gr1Config::from_official_json(&json, &path.display().to_string())
}

/// Builds GR-1 from a store with the strict key check, running with `k`.
pub fn build_model(
    cfg: &Gr1Config,
    store: &WeightStore,
    dev: &Device,
    k: Kernels,
) -> Result<(Gr1, LoadedWeights)> {
    let (vb, recorder) = store.builder(DType::F32, dev, None);
    let model = Gr1::new(cfg, k, vb)?;
    let weights = LoadedWeights::check(store, &recorder)?;
    Ok((model, weights))
}

/// Loads a model folder (`config.json` + `model.safetensors`), running with `k`.
pub fn load_model_dir(dir: &Path, dev: &Device, k: Kernels) -> Result<(Gr1, LoadedWeights)> {
    let cfg = read_config(&dir.join(CONFIG_FILE))?;
    let store = WeightStore::from_safetensors(&dir.join(WEIGHTS_FILE))?;
    build_model(&cfg, &store, dev, k)
}

/// Writes a model folder: `config.json`, `model.safetensors` (every used tensor, official
/// names) and, if given, a model card `README.md`. Each file is written atomically.
pub fn save_model_dir(
    dir: &Path,
    cfg: &Gr1Config,
    weights: &LoadedWeights,
    card: Option<&str>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let json = serde_json::to_string_pretty(cfg).expect("config serialises");
    write_atomic(&dir.join(CONFIG_FILE), json.as_bytes())?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "gr1".to_string());
    weights.save(&dir.join(WEIGHTS_FILE), Some(meta))?;
    if let Some(card) = card {
        write_atomic(&dir.join("README.md"), card.as_bytes())?;
    }
    Ok(())
}

/// The input tensor names of [`read_inputs`].
pub const INPUT_NAMES: [&str; 6] = [
    "rgb",
    "hand_rgb",
    "state_arm",
    "state_gripper",
    "language",
    "attention_mask",
];

/// Reads a batch stored like the parity fixture's `inputs.safetensors` and checks every tensor
/// against `cfg`. Images may be `F32` (already normalised) or `U8` (raw RGB, normalised here
/// with the ImageNet mean/std). `hand_rgb` is required when `cfg.use_hand_rgb`.
pub fn read_inputs(path: &Path, cfg: &Gr1Config, dev: &Device) -> Result<Gr1Inputs> {
    let tensors = read_input_tensors(path, dev)?;
    inputs_from_tensors(&path.display().to_string(), tensors, cfg)
}

/// Every tensor of an inputs file, unchecked (see [`inputs_from_tensors`]).
pub fn read_input_tensors(path: &Path, dev: &Device) -> Result<BTreeMap<String, Tensor>> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let tensors =
        candle_core::safetensors::load_buffer(&bytes, dev).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            message: format!(
                "not a readable safetensors file: {}",
                e.to_string().lines().next().unwrap_or("")
            ),
        })?;
    Ok(tensors.into_iter().collect())
}

/// How many values of `t` are NaN or infinite, and the first of them (by flat index).
pub fn non_finite(t: &Tensor) -> Result<Option<(usize, usize, f32)>> {
    if !t.dtype().is_float() {
        return Ok(None);
    }
    let v = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    let mut bad = v.iter().enumerate().filter(|(_, x)| !x.is_finite());
    Ok(bad.next().map(|(i, &x)| (1 + bad.count(), i, x)))
}

/// Checks named input tensors against `cfg` (see [`read_inputs`]); `file` names them in errors.
pub fn inputs_from_tensors(
    file: &str,
    mut tensors: BTreeMap<String, Tensor>,
    cfg: &Gr1Config,
) -> Result<Gr1Inputs> {
    let bad = |name: &str, message: String| Error::Tensor {
        file: file.to_string(),
        name: name.to_string(),
        message,
    };
    let mut take = |name: &str| {
        tensors
            .remove(name)
            .ok_or_else(|| bad(name, "missing".into()))
    };
    let rgb = take("rgb")?;
    let dims = rgb.dims().to_vec();
    let s = cfg.mae.img_size;
    if dims.len() != 5 || dims[2] != 3 || dims[3] != s || dims[4] != s || dims[1] != cfg.seq_len {
        return Err(bad(
            "rgb",
            format!(
                "expected shape (b, {}, 3, {s}, {s}), found {dims:?}",
                cfg.seq_len
            ),
        ));
    }
    let (b, l) = (dims[0], dims[1]);
    if b == 0 {
        return Err(bad("rgb", "an empty batch (b = 0)".into()));
    }
    let image = |name: &str, t: Tensor| -> Result<Tensor> {
        if t.dims() != dims.as_slice() {
            return Err(bad(
                name,
                format!("expected shape {dims:?} (as rgb), found {:?}", t.dims()),
            ));
        }
        match t.dtype() {
            DType::U8 => Ok(normalize_u8_images(&t)?),
            DType::F32 => Ok(t),
            DType::F16 | DType::BF16 | DType::F64 => Ok(t.to_dtype(DType::F32)?),
            other => Err(bad(
                name,
                format!("expected U8 (raw RGB) or F32 (normalised), found {other:?}"),
            )),
        }
    };
    let rgb = image("rgb", rgb)?;
    let hand_rgb = match take("hand_rgb") {
        Ok(t) => Some(image("hand_rgb", t)?),
        Err(e) if cfg.use_hand_rgb => return Err(e),
        Err(_) => None,
    };
    let float = |name: &str, t: Tensor, want: &[usize]| -> Result<Tensor> {
        if t.dims() != want {
            return Err(bad(
                name,
                format!("expected shape {want:?}, found {:?}", t.dims()),
            ));
        }
        if !t.dtype().is_float() {
            return Err(bad(
                name,
                format!("expected a float tensor (F32), found {:?}", t.dtype()),
            ));
        }
        Ok(t.to_dtype(DType::F32)?)
    };
    let arm = float("state_arm", take("state_arm")?, &[b, l, cfg.state.arm_dim])?;
    let gripper = float(
        "state_gripper",
        take("state_gripper")?,
        &[b, l, cfg.state.gripper_dim],
    )?;
    let language = take("language")?;
    match language.dims() {
        [lb, n] if *lb == b && *n <= cfg.clip.context_length && *n > 0 => {}
        d => {
            return Err(bad(
                "language",
                format!(
                    "expected shape ({b}, {}), found {d:?}",
                    cfg.clip.context_length
                ),
            ))
        }
    }
    if !matches!(
        language.dtype(),
        DType::I64 | DType::U32 | DType::I32 | DType::I16 | DType::U8
    ) {
        return Err(bad(
            "language",
            format!(
                "expected integer token ids (I64), found {:?}",
                language.dtype()
            ),
        ));
    }
    let max_id = language
        .to_dtype(DType::I64)?
        .flatten_all()?
        .to_vec1::<i64>()?;
    if let Some(id) = max_id
        .iter()
        .find(|&&v| v < 0 || v as usize >= cfg.clip.vocab_size)
    {
        return Err(bad(
            "language",
            format!(
                "token id {id} outside the vocabulary of {}",
                cfg.clip.vocab_size
            ),
        ));
    }
    let attention_mask = take("attention_mask")?;
    if attention_mask.dims() != [b, l] {
        return Err(bad(
            "attention_mask",
            format!(
                "expected shape ({b}, {l}), found {:?}",
                attention_mask.dims()
            ),
        ));
    }
    let mask_vals = attention_mask
        .to_dtype(DType::F64)?
        .flatten_all()?
        .to_vec1::<f64>()?;
    if mask_vals.iter().any(|v| *v != 0.0 && *v != 1.0) {
        return Err(bad("attention_mask", "expected values 0 or 1".into()));
    }
    Ok(Gr1Inputs {
        rgb,
        hand_rgb,
        state: Some(RobotState { arm, gripper }),
        language,
        attention_mask,
    })
}

/// The metadata key under which an exported file carries its `config.json`.
pub const EXPORT_CONFIG_KEY: &str = "gr1.config";

/// Writes a model folder as one self-describing safetensors file: every tensor of
/// `model.safetensors` plus the model configuration (JSON) in the metadata under
/// [`EXPORT_CONFIG_KEY`]. Tensors are copied as stored (bit for bit).
pub fn export_model(dir: &Path, file: &Path) -> Result<()> {
    let cfg_path = dir.join(CONFIG_FILE);
    let cfg = read_config(&cfg_path)?;
    let weights = dir.join(WEIGHTS_FILE);
    let tensors =
        candle_core::safetensors::load(&weights, &Device::Cpu).map_err(|e| Error::Format {
            path: weights.clone(),
            message: format!(
                "not a readable safetensors file: {}",
                e.to_string().lines().next().unwrap_or("")
            ),
        })?;
    let mut meta = HashMap::new();
    meta.insert(
        EXPORT_CONFIG_KEY.to_string(),
        serde_json::to_string(&cfg).expect("config serialises"),
    );
    crate::weights::write_safetensors(file, &tensors.into_iter().collect(), Some(meta))
}

/// Unpacks a file written by [`export_model`] into a model folder.
pub fn import_model(file: &Path, dir: &Path) -> Result<Gr1Config> {
    let bytes = std::fs::read(file).map_err(|e| Error::Io {
        path: file.to_path_buf(),
        source: e,
    })?;
    let bad = |message: String| Error::Format {
        path: file.to_path_buf(),
        message,
    };
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a readable safetensors file: {e}")))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(EXPORT_CONFIG_KEY))
        .ok_or_else(|| {
            bad(format!(
                "no `{EXPORT_CONFIG_KEY}` metadata: not a file written by `gr1 export`"
            ))
        })?;
    let cfg: Gr1Config = serde_json::from_str(json).map_err(|e| {
        bad(format!(
            "metadata `{EXPORT_CONFIG_KEY}` is not a gr1 config: {e}"
        ))
    })?;
    cfg.validate(&file.display().to_string())?;
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
    std::fs::create_dir_all(dir).map_err(|e| Error::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    write_atomic(
        &dir.join(CONFIG_FILE),
        serde_json::to_string_pretty(&cfg)
            .expect("config serialises")
            .as_bytes(),
    )?;
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), "gr1".to_string());
    crate::weights::write_safetensors(
        &dir.join(WEIGHTS_FILE),
        &tensors.into_iter().collect(),
        Some(meta),
    )?;
    Ok(cfg)
}
