//! The sample source of a training data folder: a CALVIN split, a folder of MCAP robot logs or
//! a LeRobot dataset for fine-tuning (windows over the annotated segments), an Ego4D-style clip
//! folder for pre-training.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use gr1_data::lerobot::Mapping;

use gr1_data::loader::SampleSource;
use gr1_data::source::FrameSource;
use gr1_data::window::{windows, WindowConfig, WindowSource};
use gr1_data::{DataError, Sample};
use gr1_model::Gr1Config;

use crate::config::{Stage, TrainConfig};
use crate::error::Result;
use crate::language::{AugmentLanguage, Phrasings};

/// One window per clip of a clip folder.
pub struct Clips {
    data: gr1_data::ego4d::ClipDataset,
    seq_len: usize,
    delta_t: usize,
    size: usize,
}

impl SampleSource for Clips {
    fn len(&self) -> usize {
        self.data.clips.len()
    }
    fn load(&self, i: usize, _seed: u64) -> gr1_data::Result<Sample> {
        self.data
            .load_window(i, 0, self.seq_len, self.delta_t, self.size)
    }
}

/// The local folder `--data` names: `lerobot:DIR` is DIR, `hf:OWNER/NAME[@REVISION]` a LeRobot
/// dataset on the Hugging Face hub (fetched into the hub cache unless offline), anything else a
/// folder.
pub fn resolve_data(spec: &Path, hub: &gr1_model::hub::HubOptions) -> Result<PathBuf> {
    let text = spec.to_string_lossy();
    if let Some(dir) = text.strip_prefix("lerobot:") {
        return Ok(PathBuf::from(dir));
    }
    if let Some(repo) = text.strip_prefix("hf:") {
        let (repo, revision) = repo.split_once('@').unwrap_or((repo, "main"));
        if repo.split('/').count() != 2 || repo.split('/').any(str::is_empty) {
            return Err(DataError::Dataset {
                path: spec.to_path_buf(),
                message: "expected hf:OWNER/NAME or hf:OWNER/NAME@REVISION".into(),
            }
            .into());
        }
        return Ok(gr1_model::hub::fetch_dataset(
            repo,
            revision,
            "meta/info.json",
            hub,
        )?);
    }
    Ok(spec.to_path_buf())
}

/// The LeRobot mapping of the dataset at `path` (None when it is no LeRobot dataset): `base`
/// (a recorded or `--map-file` mapping) or the proposed one, with `overrides` (`KEY=ROLE`)
/// applied, and the proposal's reasons.
pub fn lerobot_mapping(
    path: &Path,
    base: Option<Mapping>,
    overrides: &[String],
) -> Result<Option<(Mapping, Vec<String>)>> {
    if !gr1_data::lerobot::is_lerobot(path) {
        if let Some(o) = overrides.first() {
            return Err(DataError::Dataset {
                path: path.to_path_buf(),
                message: format!("--map {o}: the data is not a LeRobot dataset"),
            }
            .into());
        }
        return Ok(None);
    }
    let (info, proposed, mut why) = gr1_data::lerobot::propose(path)?;
    let mut m = match base {
        Some(b) => {
            why = vec!["the mapping given (--map-file or the run's)".into()];
            b
        }
        None => proposed,
    };
    let info_path = path.join("meta").join("info.json");
    m.check(&info)
        .map_err(|e| DataError::field(&info_path, "<mapping>", e))?;
    for o in overrides {
        m.apply(&info, o)
            .map_err(|e| DataError::field(&info_path, "--map", e))?;
        why.push(format!("--map {o}"));
    }
    Ok(Some((m, why)))
}

/// Which annotated segments of a robot split train: the paper's data-efficiency settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Subset {
    /// The paper's 10% split of CALVIN: 66 annotations per task, drawn with `seed`.
    TenPercent {
        /// Seed of the draw.
        seed: u64,
    },
    /// The same fraction of every task's annotations (rounded up), drawn with `seed`.
    Fraction {
        /// Share of each task's annotations, in (0, 1].
        fraction: f64,
        /// Seed of the draw.
        seed: u64,
    },
}

/// Training data opened by [`open_training`].
pub struct Opened {
    /// The samples.
    pub source: Arc<dyn SampleSource>,
    /// Clips without frames, skipped.
    pub skipped: usize,
    /// The phrasings of each task in the robot data used (none for clips).
    pub phrasings: Phrasings,
}

/// Opens `path` as the training data of `stage` for `model` (windows of `model.seq_len`, frames
/// at the image encoder's size, `cfg.delta_t`, `cfg.augment`, instructions re-phrased per
/// `cfg.language_augment`: open validation data without it); `subset` draws part of the
/// annotations ([`Subset`]); `mapping` is a LeRobot dataset's. Clips
/// without frames are skipped and counted in the second value.
pub fn open_source(
    path: &Path,
    stage: Stage,
    model: &Gr1Config,
    cfg: &TrainConfig,
    subset: Option<Subset>,
    mapping: Option<&Mapping>,
) -> Result<(Arc<dyn SampleSource>, usize)> {
    open_training(path, stage, model, cfg, subset, mapping).map(|o| (o.source, o.skipped))
}

/// [`open_source`], with the phrasings of the data used.
pub fn open_training(
    path: &Path,
    stage: Stage,
    model: &Gr1Config,
    cfg: &TrainConfig,
    subset: Option<Subset>,
    mapping: Option<&Mapping>,
) -> Result<Opened> {
    let size = model.mae.img_size;
    match stage {
        Stage::Pretrain => {
            let (data, skipped) = gr1_data::ego4d::ClipDataset::open(path, true)?;
            Ok(Opened {
                source: Arc::new(Clips {
                    data,
                    seq_len: model.seq_len,
                    delta_t: cfg.delta_t,
                    size,
                }),
                skipped,
                phrasings: Phrasings::default(),
            })
        }
        Stage::Finetune => {
            let source = open_frames(path, mapping)?;
            let (arm_s, arm_a) = source.arm_dims();
            if (arm_s, arm_a) != (model.state.arm_dim, model.action_head.arm_dim) {
                return Err(DataError::Dataset {
                    path: path.to_path_buf(),
                    message: format!(
                        "the data has {arm_s} arm state and {arm_a} arm action values, the model \
                         reads {} and predicts {} (state.arm_dim, action_head.arm_dim)",
                        model.state.arm_dim, model.action_head.arm_dim
                    ),
                }
                .into());
            }
            let segments: Vec<usize> = match subset {
                Some(Subset::TenPercent { seed }) => {
                    gr1_data::split::per_task_subset(
                        source.segments(),
                        gr1_data::split::TEN_PERCENT_PER_TASK,
                        seed,
                    )
                    .segments
                }
                Some(Subset::Fraction { fraction, seed }) => {
                    gr1_data::split::per_task_fraction(source.segments(), fraction, seed).segments
                }
                None => (0..source.segments().len()).collect(),
            };
            let wc = WindowConfig {
                seq_len: model.seq_len,
                delta_t: cfg.delta_t,
                stride: 1,
                image_size: size,
                use_gripper: model.use_hand_rgb,
                augment: cfg.augment.then(Default::default),
            };
            let w = windows(source.as_ref(), &segments, &wc);
            if w.is_empty() {
                return Err(DataError::Dataset {
                    path: path.to_path_buf(),
                    message: "no annotated windows (the language annotations list no segment)"
                        .into(),
                }
                .into());
            }
            let phrasings = Phrasings::new(segments.iter().map(|&i| {
                let s = &source.segments()[i];
                (s.task.as_str(), s.instruction.as_str())
            }));
            let windows: Arc<dyn SampleSource> = Arc::new(WindowSource {
                source,
                windows: w,
                cfg: wc,
            });
            let source: Arc<dyn SampleSource> = match cfg.language_augment {
                Some(aug) => {
                    aug.check().map_err(crate::TrainError::Config)?;
                    Arc::new(AugmentLanguage::new(windows, aug, phrasings.clone()))
                }
                None => windows,
            };
            Ok(Opened {
                source,
                skipped: 0,
                phrasings,
            })
        }
    }
}

/// The robot frames of a data folder: a CALVIN split (it has `ep_start_end_ids.npy`), a LeRobot
/// dataset (`meta/info.json`; `mapping`, or the proposed one) or a folder of MCAP robot logs.
pub fn open_frames(path: &Path, mapping: Option<&Mapping>) -> Result<Box<dyn FrameSource>> {
    let lerobot = path
        .to_string_lossy()
        .strip_prefix("lerobot:")
        .map(PathBuf::from);
    let path = lerobot.as_deref().unwrap_or(path);
    Ok(if path.join("ep_start_end_ids.npy").exists() {
        Box::new(gr1_data::calvin::CalvinSplit::open(path)?)
    } else if lerobot.is_some() || gr1_data::lerobot::is_lerobot(path) {
        Box::new(gr1_data::lerobot::LeRobotDataset::open(
            path,
            mapping.cloned(),
        )?)
    } else {
        Box::new(gr1_data::mcap_log::RobotLogs::open(path, 20_000_000)?)
    })
}

/// Up to `batches` batches of `batch_size` from the start of `source` (no augmentation draw:
/// seed 0), for validation losses.
pub fn validation_batches(
    source: &dyn SampleSource,
    batches: usize,
    batch_size: usize,
) -> Result<Vec<gr1_data::Batch>> {
    let n = source.len().min(batches * batch_size.max(1));
    let samples: Vec<Sample> = (0..n)
        .map(|i| source.load(i, 0))
        .collect::<gr1_data::Result<_>>()?;
    Ok(samples
        .chunks(batch_size.max(1))
        .map(|c| gr1_data::Batch::collate(c, &candle_core::Device::Cpu))
        .collect::<candle_core::Result<_>>()?)
}
