//! `gr1 finetune` and `gr1 pretrain`: the training loops of gr1-train with a progress bar.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result};
use gr1_data::loader::SampleSource;
use gr1_data::source::FrameSource;
use gr1_data::window::{load_window, windows, WindowConfig, WindowRef};
use gr1_data::Sample;
use gr1_model::Gr1Config;
use gr1_train::{checkpoint, run, Stage, TrainConfig, Trainer};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training data: a CALVIN split folder or a folder of MCAP robot logs (finetune), or an
    /// Ego4D-style clip folder (pretrain).
    #[arg(long)]
    data: PathBuf,
    /// Where the run goes: metrics.jsonl, checkpoints/, images/.
    #[arg(long)]
    out: PathBuf,
    /// Start from this model folder (a converted official model, or a pre-training checkpoint:
    /// the state encoder, [ACT] and the action head then start fresh).
    #[arg(long, conflicts_with = "config")]
    init: Option<PathBuf>,
    /// Train from scratch with this model configuration (gr1's config.json).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Train configuration JSON (defaults: paper Table 3).
    #[arg(long)]
    train_config: Option<PathBuf>,
    /// Epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Samples per micro-batch.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Micro-batches per optimiser step.
    #[arg(long)]
    grad_accum: Option<usize>,
    /// Peak learning rate.
    #[arg(long)]
    lr: Option<f64>,
    /// Stop after this many steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Frames between an input step and its video target.
    #[arg(long)]
    delta_t: Option<usize>,
    /// Ablation: no video prediction (no [OBS] tokens, no L_video).
    #[arg(long)]
    no_video: bool,
    /// Also train the MAE image encoder (small models without pre-trained MAE weights).
    #[arg(long)]
    train_image_encoder: bool,
    /// The 10% data setting: at most 66 annotations per task, drawn with this seed.
    #[arg(long)]
    ten_percent: Option<u64>,
    /// Random seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Validation data (same kind as --data): the loss on up to 4 batches of it is logged.
    #[arg(long)]
    val: Option<PathBuf>,
}

struct RobotWindows(Box<dyn FrameSource>, Vec<WindowRef>, WindowConfig);

impl SampleSource for RobotWindows {
    fn len(&self) -> usize {
        self.1.len()
    }
    fn load(&self, i: usize, seed: u64) -> gr1_data::Result<Sample> {
        load_window(self.0.as_ref(), self.1[i], &self.2, seed)
    }
}

struct Clips(
    gr1_data::ego4d::ClipDataset,
    Vec<(usize, usize)>,
    usize,
    usize,
    usize,
);

impl SampleSource for Clips {
    fn len(&self) -> usize {
        self.1.len()
    }
    fn load(&self, i: usize, _seed: u64) -> gr1_data::Result<Sample> {
        let (c, s) = self.1[i];
        self.0.load_window(c, s, self.2, self.3, self.4)
    }
}

/// The sample source of `path` for `stage`.
pub fn source(
    path: &std::path::Path,
    stage: Stage,
    model: &Gr1Config,
    cfg: &TrainConfig,
    ten_percent: Option<u64>,
) -> Result<Arc<dyn SampleSource>> {
    let size = model.mae.img_size;
    match stage {
        Stage::Pretrain => {
            let (ds, skipped) = gr1_data::ego4d::ClipDataset::open(path, true)?;
            if skipped > 0 {
                eprintln!("skipped {skipped} clips without frames");
            }
            let items: Vec<(usize, usize)> = (0..ds.clips.len()).map(|c| (c, 0)).collect();
            Ok(Arc::new(Clips(ds, items, model.seq_len, cfg.delta_t, size)))
        }
        Stage::Finetune => {
            let src: Box<dyn FrameSource> = if path.join("ep_start_end_ids.npy").exists() {
                Box::new(gr1_data::calvin::CalvinSplit::open(path)?)
            } else {
                Box::new(gr1_data::mcap_log::RobotLogs::open(path, 20_000_000)?)
            };
            let segs: Vec<usize> = match ten_percent {
                Some(seed) => {
                    gr1_data::split::per_task_subset(
                        src.segments(),
                        gr1_data::split::TEN_PERCENT_PER_TASK,
                        seed,
                    )
                    .segments
                }
                None => (0..src.segments().len()).collect(),
            };
            let wc = WindowConfig {
                seq_len: model.seq_len,
                delta_t: cfg.delta_t,
                stride: 1,
                image_size: size,
                use_gripper: model.use_hand_rgb,
                augment: cfg.augment.then(Default::default),
            };
            let w = windows(src.as_ref(), &segs, &wc);
            if w.is_empty() {
                anyhow::bail!(
                    "{}: no annotated windows (lang_annotations lists no segment)",
                    path.display()
                );
            }
            Ok(Arc::new(RobotWindows(src, w, wc)))
        }
    }
}

pub fn run(args: Args, stage: Stage) -> Result<ExitCode> {
    let tok = gr1_model::sources::load_tokenizer(&super::hub_options());
    let mut trainer = if args.resume {
        let last = checkpoint::last(&args.out)
            .with_context(|| format!("{}: no checkpoint to resume", args.out.display()))?;
        eprintln!("resuming from {}", last.display());
        let mut t = checkpoint::load(&last, tok)?;
        // A resumed run may be extended; everything else stays as it was.
        if let Some(v) = args.max_steps {
            t.cfg.max_steps = Some(v)
        }
        if let Some(v) = args.epochs {
            t.cfg.epochs = v
        }
        t
    } else {
        let mut cfg = match &args.train_config {
            Some(p) => serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{} is not a train config", p.display()))?,
            None if stage == Stage::Pretrain => TrainConfig::pretrain(),
            None => TrainConfig::finetune(),
        };
        cfg.stage = stage;
        if let Some(v) = args.epochs {
            cfg.epochs = v
        }
        if let Some(v) = args.batch_size {
            cfg.batch_size = v
        }
        if let Some(v) = args.grad_accum {
            cfg.grad_accum = v
        }
        if let Some(v) = args.lr {
            cfg.lr = v
        }
        if let Some(v) = args.max_steps {
            cfg.max_steps = Some(v)
        }
        if let Some(v) = args.delta_t {
            cfg.delta_t = v
        }
        if let Some(v) = args.seed {
            cfg.seed = v
        }
        cfg.video_prediction &= !args.no_video;
        cfg.train_image_encoder |= args.train_image_encoder;
        match (&args.init, &args.config) {
            (Some(dir), _) => {
                let model_cfg = gr1_model::io::read_config(&dir.join("config.json"))?;
                let tensors = candle_core::safetensors::load(
                    dir.join("model.safetensors"),
                    &candle_core::Device::Cpu,
                )?
                .into_iter()
                .collect();
                let reinit = if stage == Stage::Finetune && dir.join("train_config.json").exists() {
                    let prev: TrainConfig = serde_json::from_str(&std::fs::read_to_string(
                        dir.join("train_config.json"),
                    )?)?;
                    if prev.stage == Stage::Pretrain {
                        gr1_train::trainer::fresh_for_finetuning
                    } else {
                        |_: &str| false
                    }
                } else {
                    |_: &str| false
                };
                let (t, fresh) = Trainer::from_tensors(&model_cfg, tensors, reinit, cfg, tok)?;
                eprintln!(
                    "initialised from {} ({} tensors start fresh)",
                    dir.display(),
                    fresh.len()
                );
                t
            }
            (None, Some(p)) => Trainer::fresh(&gr1_model::io::read_config(p)?, cfg, tok)?,
            (None, None) => {
                anyhow::bail!("give --init MODEL_DIR, --config CONFIG.json or --resume")
            }
        }
    };
    let model_cfg = trainer.model.config().clone();
    let src = source(
        &args.data,
        trainer.cfg.stage,
        &model_cfg,
        &trainer.cfg,
        args.ten_percent,
    )?;
    let val: Vec<gr1_data::Batch> = match &args.val {
        Some(p) => {
            let vs = source(p, trainer.cfg.stage, &model_cfg, &trainer.cfg, None)?;
            let n = vs.len().min(4 * trainer.cfg.batch_size);
            let samples: Vec<Sample> = (0..n)
                .map(|i| vs.load(i, 0))
                .collect::<gr1_data::Result<_>>()?;
            samples
                .chunks(trainer.cfg.batch_size.max(1))
                .map(|c| gr1_data::Batch::collate(c, &candle_core::Device::Cpu))
                .collect::<candle_core::Result<_>>()?
        }
        None => Vec::new(),
    };
    std::fs::create_dir_all(&args.out)?;
    eprintln!(
        "{}: {} windows, {:?} layout of {} tokens per step",
        args.data.display(),
        src.len(),
        trainer.cfg.stage,
        trainer.layout().tokens_per_step()
    );
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps {elapsed_precise} (eta {eta}) {msg}",
        )
        .expect("template"),
    );
    run::train(&mut trainer, src, &val, &args.out, |p| {
        bar.set_length(p.total);
        bar.set_position(p.report.step);
        let l = p.report.loss;
        bar.set_message(format!(
            "loss {:.4} (arm {:.4} grip {:.4} video {:.4}+{:.4}) lr {:.2e} {:.1} samples/s{}",
            l.total,
            l.arm,
            l.gripper,
            l.video,
            l.video_hand,
            p.report.lr,
            p.samples_per_s,
            p.val_loss
                .map(|v| format!(" val {v:.4}"))
                .unwrap_or_default()
        ));
        true
    })?;
    bar.finish();
    println!(
        "done: {} steps; checkpoints in {}",
        trainer.state.step,
        checkpoint::checkpoints_dir(&args.out).display()
    );
    Ok(ExitCode::SUCCESS)
}
