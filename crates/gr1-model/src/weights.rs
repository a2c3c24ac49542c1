//! Loading GR-1 weights with a strict key check.
//!
//! The official evaluation loads every part with `strict=False`, so a missing key silently keeps
//! its random initialisation. Here a [`WeightStore`] serves the model's constructors through a
//! `candle_nn::VarBuilder` backend that records every name the model asks for. After the model is
//! built, [`LoadedWeights::check`] fails with *all* missing names, all shape/dtype mismatches and
//! all unexpected names at once, except the keys known to be harmless:
//!
//! * ignored when present: the GPT-2 buffers `transformer.h.N.attn.bias` and
//!   `transformer.h.N.attn.masked_bias`, CLIP's unused vision tower `model_clip.visual.*` and
//!   `model_clip.logit_scale`;
//! * filled when absent: `transformer.wte.weight` (never used by the forward pass; zeros), and
//!   `decoder_pos_embed` (a fixed sin-cos table, recomputed by the decoder).
//!
//! Half-precision floats (a CLIP stored in fp16) are widened to the requested dtype on load.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};

use crate::error::{Error, Result};

/// Whether a stored key is known to be unused by the model and may be skipped.
pub fn is_ignorable(name: &str) -> bool {
    if name.starts_with("model_clip.visual.") || name == "model_clip.logit_scale" {
        return true;
    }
    if let Some(rest) = name.strip_prefix("transformer.h.") {
        return rest.ends_with(".attn.bias")
            && !rest.contains("c_attn")
            && !rest.contains("c_proj")
            || rest.ends_with(".attn.masked_bias");
    }
    false
}

/// Whether a key may be absent: the model then fills it (see the module docs).
pub fn is_optional(name: &str) -> bool {
    name == "transformer.wte.weight" || name == "decoder_pos_embed"
}

/// Whether a parameter is trained in GR-1 (everything but the frozen encoders and the fixed
/// sin-cos table).
pub fn is_trainable(name: &str) -> bool {
    !(name.starts_with("model_clip.")
        || name.starts_with("model_mae.")
        || name == "decoder_pos_embed")
}

enum Source {
    Mmap(candle_core::safetensors::MmapedSafetensors),
    Memory(HashMap<String, Tensor>),
    Zeros,
    Seeded(u64),
}

/// Where the tensors come from: a safetensors file, tensors in memory, or nothing (zeros, to
/// build a model without weights and count its parameters).
pub struct WeightStore {
    label: String,
    source: Source,
    names: BTreeMap<String, (Vec<usize>, DType)>,
}

impl WeightStore {
    /// Opens a safetensors file (memory-mapped; the header is validated here).
    pub fn from_safetensors(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(Error::Io {
                path: path.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
            });
        }
        let mmap = gr1_kernels::mmap::safetensors(path).map_err(|e| Error::Format {
            path: path.to_path_buf(),
            message: format!("not a readable safetensors file: {}", root_cause(&e)),
        })?;
        let names = mmap
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                let dtype = DType::try_from(v.dtype()).unwrap_or(DType::U8);
                (n, (v.shape().to_vec(), dtype))
            })
            .collect();
        Ok(Self {
            label: path.display().to_string(),
            source: Source::Mmap(mmap),
            names,
        })
    }

    /// Serves tensors already in memory; `label` names them in errors.
    pub fn from_tensors(label: impl Into<String>, tensors: HashMap<String, Tensor>) -> Self {
        let names = tensors
            .iter()
            .map(|(n, t)| (n.clone(), (t.dims().to_vec(), t.dtype())))
            .collect();
        Self {
            label: label.into(),
            source: Source::Memory(tensors),
            names,
        }
    }

    /// Serves zeros for every requested tensor.
    pub fn zeros() -> Self {
        Self {
            label: "<zeros>".into(),
            source: Source::Zeros,
            names: BTreeMap::new(),
        }
    }

    /// Serves a fresh, reproducible initialisation: each tensor drawn from its layer's init
    /// hint with a generator seeded by `seed` and the tensor's name (candle's own CPU generator
    /// cannot be seeded). Tensors requested without a hint (the encoders' plain `get`s) get
    /// N(0, 0.02), biases 0.
    pub fn seeded(seed: u64) -> Self {
        Self {
            label: format!("<fresh init, seed {seed}>"),
            source: Source::Seeded(seed),
            names: BTreeMap::new(),
        }
    }

    /// What the store is (a path, or a label).
    pub fn label(&self) -> &str {
        &self.label
    }

    /// Names, shapes and dtypes of the stored tensors.
    pub fn entries(&self) -> &BTreeMap<String, (Vec<usize>, DType)> {
        &self.names
    }

    fn load(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        match &self.source {
            Source::Mmap(m) => m.load(name, dev),
            Source::Memory(t) => t
                .get(name)
                .cloned()
                .ok_or_else(|| candle_core::Error::Msg(format!("no tensor {name}"))),
            Source::Zeros | Source::Seeded(_) => candle_core::bail!("no tensor {name}"),
        }
    }

    /// A `VarBuilder` over this store that records what the model asks for. With `trainable`,
    /// every trainable tensor ([`is_trainable`]) becomes a `Var` registered in that map under its
    /// checkpoint name, so an optimiser can update it; frozen ones stay plain tensors.
    pub fn builder(
        &self,
        dtype: DType,
        dev: &Device,
        trainable: Option<&VarMap>,
    ) -> (VarBuilder<'_>, Recorder) {
        self.builder_with(dtype, dev, trainable, None)
    }

    /// As [`Self::builder`], with `trainable_if` choosing which names become `Var`s instead of
    /// [`is_trainable`] (e.g. to also train the image encoder).
    pub fn builder_with(
        &self,
        dtype: DType,
        dev: &Device,
        trainable: Option<&VarMap>,
        trainable_if: Option<fn(&str) -> bool>,
    ) -> (VarBuilder<'_>, Recorder) {
        let recorder = Recorder::default();
        let backend = Recording {
            store: self,
            log: recorder.clone(),
            trainable: trainable.cloned(),
            trainable_if,
        };
        (
            VarBuilder::from_backend(Box::new(backend), dtype, dev.clone()),
            recorder,
        )
    }
}

fn name_hash(seed: u64, name: &str) -> u64 {
    // FNV-1a over the name, mixed with the seed.
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    for b in name.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn splitmix(x: &mut u64) -> u64 {
    *x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *x;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A tensor drawn from `init` with a generator seeded by `seed` and `name`.
fn seeded_tensor(seed: u64, name: &str, shape: &Shape, init: Init) -> candle_core::Result<Tensor> {
    let mut state = name_hash(seed, name);
    let n = shape.elem_count();
    let mut unit = || (splitmix(&mut state) >> 11) as f64 / (1u64 << 53) as f64;
    let init = match init {
        // Encoder biases start at zero (as OpenAI's CLIP and timm's ViT initialise them): with
        // the default uniform bias init the residual stream of a fresh encoder is dominated by
        // constants, and a fresh text encoder gives every instruction the same feature
        // (cosine 1.000 between any two; 0.96-0.99 with zero biases).
        _ if name.starts_with("model_") && name.ends_with("bias") => Init::Const(0.0),
        Init::Const(c)
            if c == 0.0
                && !name.ends_with("bias")
                && shape.rank() >= 1
                && name.starts_with("model_") =>
        {
            Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            }
        }
        other => other,
    };
    let values: Vec<f32> = match init {
        Init::Const(c) => vec![c as f32; n],
        Init::Uniform { lo, up } => (0..n).map(|_| (lo + (up - lo) * unit()) as f32).collect(),
        Init::Randn { mean, stdev } => (0..n)
            .map(|_| {
                let (u1, u2) = (unit().max(1e-300), unit());
                (mean + stdev * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos())
                    as f32
            })
            .collect(),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    (0..n).map(|_| (-b + 2.0 * b * unit()) as f32).collect()
                }
                candle_nn::init::NormalOrUniform::Normal => (0..n)
                    .map(|_| {
                        let (u1, u2) = (unit().max(1e-300), unit());
                        (std * (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos())
                            as f32
                    })
                    .collect(),
            }
        }
    };
    Tensor::from_vec(values, shape.clone(), &Device::Cpu)
}

fn root_cause(e: &candle_core::Error) -> String {
    let s = e.to_string();
    s.lines().next().unwrap_or(&s).to_string()
}

/// What the model asked a [`WeightStore`] for while it was built.
#[derive(Clone, Default)]
pub struct Recorder {
    inner: std::sync::Arc<Mutex<Log>>,
}

#[derive(Default)]
struct Log {
    requested: BTreeMap<String, Vec<usize>>,
    missing: BTreeSet<String>,
    filled: BTreeSet<String>,
    mismatched: BTreeMap<String, String>,
    widened: BTreeSet<String>,
    tensors: BTreeMap<String, Tensor>,
}

struct Recording<'a> {
    store: &'a WeightStore,
    log: Recorder,
    trainable: Option<VarMap>,
    trainable_if: Option<fn(&str) -> bool>,
}

impl Recording<'_> {
    fn fetch(
        &self,
        shape: &Shape,
        name: &str,
        init: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let mut log = self.log.inner.lock().expect("weight log poisoned");
        log.requested
            .insert(name.to_string(), shape.dims().to_vec());
        let stored = match &self.store.source {
            Source::Zeros | Source::Seeded(_) => None,
            _ => self.store.names.get(name),
        };
        let tensor = match stored {
            None => match &self.store.source {
                Source::Seeded(seed) => seeded_tensor(*seed, name, shape, init)?
                    .to_dtype(dtype)?
                    .to_device(dev)?,
                Source::Zeros => Tensor::zeros(shape, dtype, dev)?,
                _ => {
                    if is_optional(name) {
                        log.filled.insert(name.to_string());
                    } else {
                        log.missing.insert(name.to_string());
                    }
                    Tensor::zeros(shape, dtype, dev)?
                }
            },
            Some((dims, stored_dtype)) => {
                if dims.as_slice() != shape.dims() {
                    log.mismatched.insert(
                        name.to_string(),
                        format!("expected shape {:?}, found {:?}", shape.dims(), dims),
                    );
                    Tensor::zeros(shape, dtype, dev)?
                } else if !stored_dtype.is_float() {
                    log.mismatched.insert(
                        name.to_string(),
                        format!("expected a float tensor, found {stored_dtype:?}"),
                    );
                    Tensor::zeros(shape, dtype, dev)?
                } else {
                    if *stored_dtype != dtype {
                        log.widened.insert(name.to_string());
                    }
                    self.store.load(name, dev)?.to_dtype(dtype)?
                }
            }
        };
        let trainable = self
            .trainable_if
            .as_ref()
            .map_or(is_trainable(name), |f| f(name));
        let tensor = match (&self.trainable, trainable) {
            (Some(map), true) => {
                let var = candle_core::Var::from_tensor(&tensor)?;
                map.data()
                    .lock()
                    .expect("varmap poisoned")
                    .insert(name.to_string(), var.clone());
                var.as_tensor().clone()
            }
            _ => tensor,
        };
        log.tensors.insert(name.to_string(), tensor.clone());
        Ok(tensor)
    }
}

impl SimpleBackend for Recording<'_> {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.fetch(&s, name, h, dtype, dev)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        let shape = match self.store.names.get(name) {
            Some((dims, _)) => Shape::from(dims.clone()),
            None => candle_core::bail!("cannot load {name}: not in {}", self.store.label),
        };
        self.fetch(&shape, name, Init::Const(0.0), dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.store.names.contains_key(name)
    }
}

/// The outcome of building a model from a [`WeightStore`].
#[derive(Debug, Clone, Default)]
pub struct LoadedWeights {
    /// Every tensor the model uses, by checkpoint name (what an export writes back).
    pub tensors: BTreeMap<String, Tensor>,
    /// Stored keys that were skipped as known-unused ([`is_ignorable`]).
    pub ignored: Vec<String>,
    /// Keys absent from the store that the model filled itself ([`is_optional`]).
    pub filled: Vec<String>,
    /// Keys stored in half precision and widened.
    pub widened: Vec<String>,
    /// Shapes of every requested tensor.
    pub shapes: BTreeMap<String, Vec<usize>>,
}

impl LoadedWeights {
    /// Checks what `recorder` saw against `store` and fails with every problem at once.
    pub fn check(store: &WeightStore, recorder: &Recorder) -> Result<Self> {
        let log = recorder.inner.lock().expect("weight log poisoned");
        let zeros = matches!(store.source, Source::Zeros | Source::Seeded(_));
        let mut ignored = Vec::new();
        let mut unexpected = Vec::new();
        for name in store.names.keys() {
            if log.requested.contains_key(name) {
                continue;
            }
            if is_ignorable(name) {
                ignored.push(name.clone());
            } else {
                unexpected.push(name.clone());
            }
        }
        if !zeros
            && (!log.missing.is_empty() || !log.mismatched.is_empty() || !unexpected.is_empty())
        {
            return Err(Error::Weights {
                file: store.label.clone(),
                missing: log.missing.iter().cloned().collect(),
                unexpected,
                mismatched: log
                    .mismatched
                    .iter()
                    .map(|(n, m)| format!("{n}: {m}"))
                    .collect(),
            });
        }
        Ok(Self {
            tensors: log.tensors.clone(),
            ignored,
            filled: log.filled.iter().cloned().collect(),
            widened: log.widened.iter().cloned().collect(),
            shapes: log.requested.clone(),
        })
    }

    /// Parameter count of the tensors whose name satisfies `filter`.
    pub fn count(&self, filter: impl Fn(&str) -> bool) -> usize {
        self.shapes
            .iter()
            .filter(|(n, _)| filter(n))
            .map(|(_, s)| s.iter().product::<usize>())
            .sum()
    }

    /// Writes every used tensor to a safetensors file, atomically (temporary file, then rename).
    pub fn save(&self, path: &Path, metadata: Option<HashMap<String, String>>) -> Result<()> {
        write_safetensors(path, &self.tensors, metadata)
    }
}

/// Writes `tensors` to `path` through a temporary file in the same folder, fsynced and renamed,
/// so a crash never leaves a half-written file under the final name.
pub fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let tmp = tmp_path(path);
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let contiguous: Vec<(String, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.clone(), t.contiguous()?)))
        .collect::<candle_core::Result<_>>()?;
    safetensors::serialize_to_file(
        contiguous.iter().map(|(n, t)| (n.as_str(), t)),
        metadata,
        &tmp,
    )
    .map_err(|e| Error::Format {
        path: path.to_path_buf(),
        message: format!("cannot write safetensors: {e}"),
    })?;
    std::fs::File::open(&tmp)
        .and_then(|f| f.sync_all())
        .map_err(io)?;
    make_readable(&tmp).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)?;
    Ok(())
}

/// Writes `bytes` to `path` atomically (temporary file, fsync, rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let tmp = tmp_path(path);
    let io = |e: std::io::Error| Error::Io {
        path: path.to_path_buf(),
        source: e,
    };
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io)
}

/// safetensors creates its file owner-only; model files are meant to be shared.
fn make_readable(path: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt as _;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o644))?;
    }
    let _ = path;
    Ok(())
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ignorable_and_optional_keys() {
        assert!(is_ignorable("transformer.h.3.attn.bias"));
        assert!(is_ignorable("transformer.h.11.attn.masked_bias"));
        assert!(!is_ignorable("transformer.h.3.attn.c_attn.bias"));
        assert!(!is_ignorable("transformer.h.3.attn.c_proj.bias"));
        assert!(is_ignorable("model_clip.visual.conv1.weight"));
        assert!(is_ignorable("model_clip.logit_scale"));
        assert!(!is_ignorable("model_clip.ln_final.bias"));
        assert!(is_optional("transformer.wte.weight"));
        assert!(is_trainable("perceiver_resampler.latents"));
        assert!(!is_trainable("model_mae.cls_token"));
        assert!(!is_trainable("decoder_pos_embed"));
    }
}
