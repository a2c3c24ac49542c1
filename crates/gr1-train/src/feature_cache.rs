//! The frozen-feature cache (`gr1 cache-features`): CLIP and MAE never change during GR-1's
//! training, so their outputs can be computed once per frame and per instruction and read back
//! instead of running the encoders every step.
//!
//! A cache is a folder:
//! * `cache.json`: the format, the data folder, its frame count, the image size, whether the
//!   gripper camera is stored, a SHA-256 fingerprint of the encoder weights, the shards and the
//!   instructions;
//! * `frames-NNNNN.safetensors`: up to 256 frames each: `frame_index` `(k,)` (the data source's
//!   global frame indices), `static.cls` `(k, D)`, `static.patches` `(k, P, D)` and, with the
//!   gripper camera, `hand.cls` / `hand.patches`; f32, exactly the encoder's output on the
//!   frame as a window pre-processes it (no augmentation);
//! * `extra.safetensors`: `pad.cls` / `pad.patches`, the features of an all-zero (padding) frame,
//!   and `language` `(m, d)`, the normalised CLIP feature of every annotated instruction.
//!
//! Training with a cache ([`crate::Trainer::use_feature_cache`]) gives the same losses as without it
//! (a test checks it); it needs frozen encoders and no augmentation (a shifted frame has other
//! features), and refuses a cache built for other encoder weights or another data folder.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};
use gr1_data::source::FrameSource;
use gr1_data::window::{preprocess_frame, WindowConfig};
use gr1_data::Batch;
use gr1_encoders::MaeFeatures;
use gr1_model::{EncodedInputs, Gr1};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// The manifest's format tag (`/2`: shards carry their CRC-32).
pub const FORMAT: &str = "gr1-feature-cache/2";
/// Frames per shard.
pub const SHARD_FRAMES: usize = 256;

fn err(path: &Path, message: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint(format!("{}: {message}", path.display()))
}

/// `cache.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// [`FORMAT`].
    pub format: String,
    /// The data folder the frames come from.
    pub data: PathBuf,
    /// Frames cached (every frame of every episode).
    pub frames: u64,
    /// Side of the pre-processed frames.
    pub image_size: usize,
    /// Whether the gripper camera is cached.
    pub hand: bool,
    /// SHA-256 of the encoder weights ([`encoder_fingerprint`]).
    pub encoders: String,
    /// The shard files, in frame order.
    pub shards: Vec<String>,
    /// The CRC-32 of each shard file, checked when the cache is opened.
    pub shard_crc32: Vec<u32>,
    /// The CRC-32 of `extra.safetensors`.
    pub extra_crc32: u32,
    /// The instructions whose features `extra.safetensors` holds, in row order.
    pub instructions: Vec<String>,
    /// For a LeRobot dataset, the feature mapping the frames were read with (its cameras are
    /// the ones cached; `gr1 finetune` checks them against its own).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mapping: Option<gr1_data::lerobot::Mapping>,
}

/// The CRC-32 of a file of the cache being written.
pub(crate) fn file_crc(path: &Path) -> Result<u32> {
    gr1_io::crc32_file(path).map_err(|e| err(path, e))
}

impl CacheManifest {
    /// Writes `dir/cache.json`.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self).expect("manifest");
        std::fs::write(dir.join("cache.json"), json).map_err(|e| err(dir, e))
    }
}

/// SHA-256 over the names, shapes and f32 values of the `model_clip.*` and `model_mae.*`
/// tensors of `tensors`, in name order.
pub fn encoder_fingerprint(tensors: &BTreeMap<String, Tensor>) -> Result<String> {
    let mut h = Sha256::new();
    for (name, t) in tensors {
        if !(name.starts_with("model_clip.") || name.starts_with("model_mae.")) {
            continue;
        }
        h.update(name.as_bytes());
        h.update(format!("{:?}", t.dims()).as_bytes());
        for v in t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()? {
            h.update(v.to_le_bytes());
        }
    }
    Ok(format!("{:x}", h.finalize()))
}

/// The frame pre-processing a cache for `model` uses: the model's image size and cameras,
/// CALVIN's defaults otherwise (the window length and augmentation do not apply to frames).
pub fn frame_config(model: &gr1_model::Gr1Config) -> WindowConfig {
    WindowConfig {
        image_size: model.mae.img_size,
        use_gripper: model.use_hand_rgb,
        ..WindowConfig::calvin()
    }
}

/// Builds a cache of every frame of `source` (pre-processed per `wc`, augmentation ignored)
/// and of its annotated instructions into `out`, with the encoders of `model` whose weights
/// have `fingerprint`. `progress(done, total)` is called after each shard. Written to a
/// temporary folder and renamed, so a failed build leaves nothing half-written at `out`.
pub fn build(
    source: &dyn FrameSource,
    wc: &WindowConfig,
    model: &Gr1,
    fingerprint: &str,
    mapping: Option<&gr1_data::lerobot::Mapping>,
    out: &Path,
    mut progress: impl FnMut(u64, u64),
) -> Result<CacheManifest> {
    if out.exists() {
        return Err(err(
            out,
            "already exists; remove it or choose another --out",
        ));
    }
    let tmp = out.with_extension("partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    let s = wc.image_size;
    let frames: Vec<u64> = source.episodes().iter().flat_map(|&(a, b)| a..=b).collect();
    let total = frames.len() as u64;
    let (mut shards, mut shard_crc32) = (Vec::new(), Vec::new());
    for (k, chunk) in frames.chunks(SHARD_FRAMES).enumerate() {
        let (mut st, mut gr) = (Vec::new(), Vec::new());
        for &f in chunk {
            let (a, b) = preprocess_frame(source, f, wc)?;
            st.extend(a);
            if let Some(b) = b {
                gr.extend(b);
            }
        }
        let name = format!("frames-{k:05}.safetensors");
        write_shard(
            &tmp.join(&name),
            chunk,
            st,
            wc.use_gripper.then_some(gr),
            model,
            s,
        )?;
        shard_crc32.push(file_crc(&tmp.join(&name))?);
        shards.push(name);
        progress(((k + 1) * SHARD_FRAMES).min(frames.len()) as u64, total);
    }
    let mut instructions: Vec<String> = source
        .segments()
        .iter()
        .map(|seg| seg.instruction.clone())
        .collect();
    instructions.sort();
    instructions.dedup();
    write_extra(&tmp, model, s, &instructions)?;
    let manifest = CacheManifest {
        format: FORMAT.into(),
        data: source.location().to_path_buf(),
        frames: total,
        image_size: s,
        hand: wc.use_gripper,
        encoders: fingerprint.into(),
        shards,
        shard_crc32,
        extra_crc32: file_crc(&tmp.join("extra.safetensors"))?,
        instructions,
        mapping: mapping.cloned(),
    };
    manifest.write(&tmp)?;
    std::fs::rename(&tmp, out).map_err(|e| err(out, e))?;
    Ok(manifest)
}

/// Writes one shard: frames `ids` with their pre-processed static (and gripper) pixels
/// `(n, 3, s, s)`, encoded by `model`.
pub(crate) fn write_shard(
    path: &Path,
    ids: &[u64],
    static_px: Vec<f32>,
    hand_px: Option<Vec<f32>>,
    model: &Gr1,
    s: usize,
) -> Result<()> {
    // Encoded on the model's device, stored from the CPU.
    let (n, dev) = (ids.len(), model.device().clone());
    let mut tensors = HashMap::from([(
        "frame_index".to_string(),
        Tensor::from_vec(
            ids.iter().map(|&f| f as i64).collect::<Vec<_>>(),
            n,
            &Device::Cpu,
        )?,
    )]);
    let mut put = |cam: &str, px: Vec<f32>| -> Result<()> {
        let f = model
            .encoders
            .encode_images(&Tensor::from_vec(px, (n, 3, s, s), &dev)?)?;
        tensors.insert(format!("{cam}.cls"), f.cls.to_device(&Device::Cpu)?);
        tensors.insert(format!("{cam}.patches"), f.patches.to_device(&Device::Cpu)?);
        Ok(())
    };
    put("static", static_px)?;
    if let Some(px) = hand_px {
        put("hand", px)?;
    }
    candle_core::safetensors::save(&tensors, path)?;
    Ok(())
}

/// Writes `extra.safetensors` into `dir`: the padding frame's features and the normalised
/// CLIP features of `instructions`.
pub(crate) fn write_extra(
    dir: &Path,
    model: &Gr1,
    s: usize,
    instructions: &[String],
) -> Result<()> {
    let dev = model.device().clone();
    let cpu = |t: Tensor| t.to_device(&Device::Cpu);
    let pad = model
        .encoders
        .encode_images(&Tensor::zeros((1, 3, s, s), DType::F32, &dev)?)?;
    let mut extra = HashMap::from([
        ("pad.cls".to_string(), cpu(pad.cls)?),
        ("pad.patches".to_string(), cpu(pad.patches)?),
    ]);
    if !instructions.is_empty() {
        let tok = gr1_encoders::ClipTokenizer::embedded();
        let mut ids = Vec::new();
        for t in instructions {
            ids.extend(tok.encode(t, true)?);
        }
        let ids = Tensor::from_vec(ids, (instructions.len(), 77), &dev)?;
        extra.insert(
            "language".into(),
            cpu(model.encoders.encode_language(&ids)?)?,
        );
    }
    candle_core::safetensors::save(&extra, dir.join("extra.safetensors"))?;
    Ok(())
}

/// Every row of the cache in device memory ([`FeatureCache::load_on`]): per camera, CLS
/// `(N + 1, D)` and patches `(N + 1, P, D)`, row N the padding frame.
struct Resident {
    cls: HashMap<&'static str, Tensor>,
    patches: HashMap<&'static str, Tensor>,
    position: HashMap<u64, u32>,
    pad: u32,
}

/// An opened cache: shards memory-mapped, rows copied out per batch, or with
/// [`FeatureCache::load_on`] every row in one device's memory, gathered there per batch.
pub struct FeatureCache {
    /// Its folder.
    pub dir: PathBuf,
    /// Its manifest.
    pub manifest: CacheManifest,
    shards: Vec<MmapedSafetensors>,
    rows: HashMap<u64, (usize, usize)>,
    /// The padding frame's CLS `(D)` and patch tokens `(P * D)`.
    pad_cls: Vec<f32>,
    pad_patches: Vec<f32>,
    /// `(D, P)`.
    dims: (usize, usize),
    language: HashMap<String, Tensor>,
    resident: Option<Resident>,
}

fn row(view: &safetensors::tensor::TensorView<'_>, r: usize, out: &mut Vec<f32>) {
    let width: usize = view.shape()[1..].iter().product();
    let bytes = &view.data()[r * width * 4..(r + 1) * width * 4];
    out.extend(
        bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
    );
}

impl FeatureCache {
    /// Opens the cache in `dir`.
    pub fn open(dir: &Path) -> Result<Self> {
        let mpath = dir.join("cache.json");
        let text = std::fs::read_to_string(&mpath).map_err(|e| err(&mpath, e))?;
        let manifest: CacheManifest = serde_json::from_str(&text)
            .map_err(|e| err(&mpath, format!("not a feature-cache manifest: {e}")))?;
        if manifest.format != FORMAT {
            return Err(err(
                &mpath,
                format!(
                    "format `{}`, expected `{FORMAT}`; rebuild the cache with `gr1 cache-features`",
                    manifest.format
                ),
            ));
        }
        if manifest.shard_crc32.len() != manifest.shards.len() {
            return Err(err(
                &mpath,
                format!(
                    "{} shards and {} shard checksums",
                    manifest.shards.len(),
                    manifest.shard_crc32.len()
                ),
            ));
        }
        let check = |p: &Path, expected: u32| -> Result<()> {
            let found = gr1_io::crc32_file(p).map_err(|e| err(p, e))?;
            if found != expected {
                return Err(err(
                    p,
                    format!(
                        "fails its CRC-32 check (cache.json records {expected:08x}, the file \
                         has {found:08x}): the cache is damaged; rebuild it"
                    ),
                ));
            }
            Ok(())
        };
        let mut shards = Vec::new();
        let mut rows = HashMap::new();
        for (k, name) in manifest.shards.iter().enumerate() {
            let p = dir.join(gr1_io::relative_path(name).ok_or_else(|| {
                err(
                    &mpath,
                    format!("shard `{name}` lies outside the cache folder"),
                )
            })?);
            check(&p, manifest.shard_crc32[k])?;
            let m = gr1_kernels::mmap::safetensors(&p).map_err(|e| err(&p, e))?;
            let idx = m
                .load("frame_index", &Device::Cpu)
                .map_err(|e| err(&p, e))?;
            for (r, f) in idx.to_vec1::<i64>()?.into_iter().enumerate() {
                rows.insert(f as u64, (k, r));
            }
            shards.push(m);
        }
        let epath = dir.join("extra.safetensors");
        check(&epath, manifest.extra_crc32)?;
        let extra =
            candle_core::safetensors::load(&epath, &Device::Cpu).map_err(|e| err(&epath, e))?;
        let get = |n: &str| {
            extra
                .get(n)
                .cloned()
                .ok_or_else(|| err(&epath, format!("no tensor `{n}`")))
        };
        let (pad_cls, pad_patches) = (get("pad.cls")?, get("pad.patches")?);
        let dims = (pad_cls.dim(1)?, pad_patches.dim(1)?);
        let mut language = HashMap::new();
        if !manifest.instructions.is_empty() {
            let l = get("language")?;
            for (i, t) in manifest.instructions.iter().enumerate() {
                language.insert(t.clone(), l.get(i)?);
            }
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            shards,
            rows,
            pad_cls: pad_cls.flatten_all()?.to_vec1()?,
            pad_patches: pad_patches.flatten_all()?.to_vec1()?,
            dims,
            language,
            resident: None,
        })
    }

    /// [`Self::open`], and off the CPU [`Self::load_on`] `device`: where the model trains,
    /// there its cache lies.
    pub fn open_on(dir: &Path, device: &Device) -> Result<Self> {
        let mut cache = Self::open(dir)?;
        if !device.is_cpu() {
            cache.load_on(device)?;
        }
        Ok(cache)
    }

    /// The bytes every row of the cache takes in memory (both cameras where it has them).
    pub fn resident_bytes(&self) -> u64 {
        let (d, p) = self.dims;
        let cams = if self.manifest.hand { 2 } else { 1 };
        (self.rows.len() as u64 + 1) * ((p + 1) * d) as u64 * 4 * cams
    }

    /// Copies every row into `device`'s memory ([`Self::resident_bytes`]), so a batch's
    /// features are gathered there (`index_select`) instead of read from the memory-mapped
    /// shards and copied over: the cache on the GPU. Same values as the mapped path.
    pub fn load_on(&mut self, device: &Device) -> Result<()> {
        let (d, p) = self.dims;
        let mut ids: Vec<u64> = self.rows.keys().copied().collect();
        ids.sort_unstable();
        let order: Vec<Vec<Option<u64>>> = vec![ids.iter().copied().map(Some).collect()];
        let cams: &[&'static str] = if self.manifest.hand {
            &["static", "hand"]
        } else {
            &["static"]
        };
        let (mut cls, mut patches) = (HashMap::new(), HashMap::new());
        let pad = |t: Tensor, row: &[f32], shape: &[usize]| -> Result<Tensor> {
            let pad = Tensor::from_slice(row, shape, &Device::Cpu)?;
            Ok(Tensor::cat(&[t, pad], 0)?.to_device(device)?)
        };
        for &cam in cams {
            let f = self.camera_mapped(cam, &order)?;
            cls.insert(cam, pad(f.cls, &self.pad_cls, &[1, d])?);
            patches.insert(cam, pad(f.patches, &self.pad_patches, &[1, p, d])?);
        }
        let position = ids
            .iter()
            .enumerate()
            .map(|(i, &f)| (f, i as u32))
            .collect();
        self.resident = Some(Resident {
            cls,
            patches,
            position,
            pad: ids.len() as u32,
        });
        Ok(())
    }

    fn camera(&self, cam: &str, ids: &[Vec<Option<u64>>]) -> Result<MaeFeatures> {
        let Some(r) = &self.resident else {
            return self.camera_mapped(cam, ids);
        };
        let rows: Vec<u32> = ids
            .iter()
            .flatten()
            .map(|id| match id {
                None => Ok(r.pad),
                Some(f) => r
                    .position
                    .get(f)
                    .copied()
                    .ok_or_else(|| err(&self.dir, format!("frame {f} is not in the cache"))),
            })
            .collect::<Result<_>>()?;
        let (cls, patches) = (&r.cls[cam], &r.patches[cam]);
        let rows = Tensor::from_vec(rows, ids.iter().map(Vec::len).sum::<usize>(), cls.device())?;
        Ok(MaeFeatures {
            cls: cls.index_select(&rows, 0)?,
            patches: patches.index_select(&rows, 0)?,
        })
    }

    fn camera_mapped(&self, cam: &str, ids: &[Vec<Option<u64>>]) -> Result<MaeFeatures> {
        let (d, p) = self.dims;
        let n: usize = ids.iter().map(Vec::len).sum();
        let (mut cls, mut patches) = (Vec::with_capacity(n * d), Vec::with_capacity(n * p * d));
        let (cls_name, patches_name) = (format!("{cam}.cls"), format!("{cam}.patches"));
        for id in ids.iter().flatten() {
            match id {
                None => {
                    cls.extend_from_slice(&self.pad_cls);
                    patches.extend_from_slice(&self.pad_patches);
                }
                Some(f) => {
                    let &(k, r) = self
                        .rows
                        .get(f)
                        .ok_or_else(|| err(&self.dir, format!("frame {f} is not in the cache")))?;
                    let m = &self.shards[k];
                    let view = |n: &str| {
                        m.get(n)
                            .map_err(|e| err(&self.dir.join(&self.manifest.shards[k]), e))
                    };
                    row(&view(&cls_name)?, r, &mut cls);
                    row(&view(&patches_name)?, r, &mut patches);
                }
            }
        }
        Ok(MaeFeatures {
            cls: Tensor::from_vec(cls, (n, d), &Device::Cpu)?,
            patches: Tensor::from_vec(patches, (n, p, d), &Device::Cpu)?,
        })
    }

    /// The cached encoder outputs of `batch` (static camera, and the gripper camera when
    /// `hand`); None for the language feature of an instruction the cache lacks (the caller
    /// encodes those).
    pub fn lookup(
        &self,
        batch: &Batch,
        hand: bool,
    ) -> Result<(MaeFeatures, Option<MaeFeatures>, Option<Tensor>)> {
        let rgb = self.camera("static", &batch.frame_ids)?;
        let hand = if hand {
            if !self.manifest.hand {
                return Err(err(&self.dir, "the cache has no gripper-camera features"));
            }
            Some(self.camera("hand", &batch.frame_ids)?)
        } else {
            None
        };
        let lang: Option<Vec<Tensor>> = batch
            .instructions
            .iter()
            .map(|t| self.language.get(t).cloned())
            .collect();
        let lang = lang.map(|v| Tensor::stack(&v, 0)).transpose()?;
        Ok((rgb, hand, lang))
    }
}

impl FeatureCache {
    /// Why a run with `cfg`, a model taking `image_size` px frames and frozen encoders of
    /// `fingerprint` cannot train from this cache; None when it can.
    pub(crate) fn unusable(
        &self,
        cfg: &TrainConfig,
        image_size: usize,
        fingerprint: &str,
    ) -> Option<String> {
        let m = &self.manifest;
        if cfg.train_image_encoder || cfg.train_text_encoder {
            Some("an encoder is being trained, so its features change every step".to_string())
        } else if cfg.augment {
            Some("augmentation is on, and a shifted frame has other features (turn it off)".into())
        } else if m.image_size != image_size {
            Some(format!(
                "the cache has {} px frames, the model takes {image_size} px",
                m.image_size
            ))
        } else if m.encoders != fingerprint {
            Some("it was built with other encoder weights than this model's".into())
        } else {
            None
        }
    }

    /// The encoder outputs of `batch` from the cache (the language from `model` when the
    /// cache lacks an instruction); with `hand`, the gripper camera's too.
    pub(crate) fn encoded(
        &self,
        batch: &Batch,
        inputs: &gr1_model::Gr1Inputs,
        model: &Gr1,
        hand: bool,
    ) -> Result<EncodedInputs> {
        let (rgb, hand, lang) = self.lookup(batch, hand)?;
        let language = match lang {
            Some(l) => l,
            None => model.encoders.encode_language(&inputs.language)?,
        };
        Ok(EncodedInputs {
            language,
            rgb,
            hand,
        })
    }

    /// The error of a cache that cannot be used, naming its folder.
    pub(crate) fn refused(&self, why: &str) -> TrainError {
        err(
            &self.dir,
            format!("cannot train from this feature cache: {why}"),
        )
    }
}
