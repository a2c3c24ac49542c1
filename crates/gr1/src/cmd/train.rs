//! `gr1 finetune` and `gr1 pretrain`: the training loops of gr1-train with a progress bar.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::Device;
use gr1_train::sources::{open_source, resolve_data, validation_batches};
use gr1_train::{checkpoint, run, Stage, TrainConfig, Trainer};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training data: a CALVIN split folder, a folder of MCAP robot logs, a LeRobot dataset
    /// (`lerobot:DIR`, or `hf:OWNER/NAME[@REVISION]` from the Hugging Face hub) (finetune), or an
    /// Ego4D-style clip folder (pretrain). A resumed run reads it from the run (`run.json`).
    #[arg(long, required_unless_present = "resume")]
    data: Option<PathBuf>,
    #[command(flatten)]
    mapping: super::MapArgs,
    /// Where the run goes: metrics.jsonl, checkpoints/, images/.
    #[arg(long)]
    out: PathBuf,
    /// Start from this model folder (a converted official model, or a pre-training checkpoint:
    /// the state encoder, \[ACT\] and the action head then start fresh).
    #[arg(long, conflicts_with = "config")]
    init: Option<PathBuf>,
    /// Train from scratch with this model configuration (gr1's config.json).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Continue the run in --out from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Where the model trains: `cpu`, `cuda` or `cuda:N` (the `cuda` build). Launched by
    /// torchrun (`WORLD_SIZE` set), each rank takes `cuda:$LOCAL_RANK` (the `nccl` build).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Precision of the matrix products, as torch.autocast runs them: `bf16` rounds both operands
    /// of every linear layer and attention product to bf16 (f32 accumulation); master weights,
    /// AdamW moments, LayerNorm, softmax and the losses stay f32. bf16 trains on CUDA devices.
    #[arg(long, value_enum, default_value = "f32")]
    precision: super::PrecisionChoice,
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
    /// Ablation: no video prediction (no \[OBS\] tokens, no L_video).
    #[arg(long)]
    no_video: bool,
    /// Also train the MAE image encoder (small models without pre-trained MAE weights).
    #[arg(long)]
    train_image_encoder: bool,
    /// Also train the CLIP text encoder (small models without pre-trained CLIP weights).
    #[arg(long)]
    train_text_encoder: bool,
    /// Fold the data's input statistics into the layers that start fresh (the arm-state and
    /// language projections) before the first step; see gr1_train::standardise.
    #[arg(long)]
    standardise_inputs: bool,
    /// No random-shift augmentation of the robot frames (needed with --feature-cache).
    #[arg(long)]
    no_augment: bool,
    /// Read the frozen encoders' outputs from this cache (`gr1 cache-features` of the same
    /// --data and the same encoders) instead of running them; needs no augmentation.
    #[arg(long)]
    feature_cache: Option<std::path::PathBuf>,
    /// Copy the whole feature cache into the training device's memory (the GPU's) instead of
    /// reading it memory-mapped per batch; needs --feature-cache and the room for it.
    #[arg(long)]
    cache_on_device: bool,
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

/// What a run was started with beyond its checkpoint: `run.json` of the run folder, so that
/// `--resume` needs only `--out`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct RunInputs {
    data: PathBuf,
    val: Option<PathBuf>,
    feature_cache: Option<PathBuf>,
    ten_percent: Option<u64>,
    /// A LeRobot dataset's feature mapping, as the run started with it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    mapping: Option<gr1_data::lerobot::Mapping>,
}

const RUN_FILE: &str = "run.json";

/// The flags a resumed run would ignore (its checkpoint holds them), as given.
fn ignored_on_resume(args: &Args) -> Vec<&'static str> {
    let flags = [
        ("--init", args.init.is_some()),
        ("--config", args.config.is_some()),
        ("--train-config", args.train_config.is_some()),
        ("--batch-size", args.batch_size.is_some()),
        ("--grad-accum", args.grad_accum.is_some()),
        ("--lr", args.lr.is_some()),
        ("--delta-t", args.delta_t.is_some()),
        ("--no-video", args.no_video),
        ("--train-image-encoder", args.train_image_encoder),
        ("--train-text-encoder", args.train_text_encoder),
        ("--standardise-inputs", args.standardise_inputs),
        ("--no-augment", args.no_augment),
        ("--ten-percent", args.ten_percent.is_some()),
        ("--seed", args.seed.is_some()),
        ("--map", !args.mapping.map.is_empty()),
        ("--map-file", args.mapping.map_file.is_some()),
    ];
    flags
        .iter()
        .filter(|(_, on)| *on)
        .map(|(f, _)| *f)
        .collect()
}

/// The run's inputs: from the flags for a new run (recorded in `run.json`), from `run.json`
/// for a resumed one (where flags that name other inputs are refused).
fn run_inputs(args: &Args, hub: &gr1_model::hub::HubOptions) -> Result<RunInputs> {
    let path = args.out.join(RUN_FILE);
    if !args.resume {
        let data = args.data.clone().context("--data is required")?;
        let local = resolve_data(&data, hub)?;
        let mapping = args.mapping.mapping(&local)?;
        let inputs = RunInputs {
            data,
            val: args.val.clone(),
            feature_cache: args.feature_cache.clone(),
            ten_percent: args.ten_percent,
            mapping,
        };
        std::fs::create_dir_all(&args.out).with_context(|| {
            format!("--out {}: cannot create the run folder", args.out.display())
        })?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&inputs)?)
            .and_then(|_| std::fs::rename(&tmp, &path))
            .with_context(|| format!("--out {}: cannot write {RUN_FILE}", args.out.display()))?;
        return Ok(inputs);
    }
    let ignored = ignored_on_resume(args);
    if !ignored.is_empty() {
        anyhow::bail!(
            "--resume continues the run in {} with its checkpoint's settings; {} would be \
             ignored (only --max-steps and --epochs may extend a resumed run)",
            args.out.display(),
            ignored.join(", ")
        );
    }
    let recorded: RunInputs = std::fs::read_to_string(&path)
        .map_err(anyhow::Error::from)
        .and_then(|t| Ok(serde_json::from_str(&t)?))
        .with_context(|| {
            format!(
                "{}: cannot read the run's inputs (a run started before run.json was written \
                 needs --data, --val and --feature-cache again)",
                path.display()
            )
        })
        .or_else(|e| match &args.data {
            Some(data) => Ok(RunInputs {
                data: data.clone(),
                val: args.val.clone(),
                feature_cache: args.feature_cache.clone(),
                ten_percent: None,
                mapping: None,
            }),
            None => Err(e),
        })?;
    for (flag, given, was) in [
        ("--data", args.data.as_ref(), Some(&recorded.data)),
        ("--val", args.val.as_ref(), recorded.val.as_ref()),
        (
            "--feature-cache",
            args.feature_cache.as_ref(),
            recorded.feature_cache.as_ref(),
        ),
    ] {
        if given.is_some() && given != was {
            anyhow::bail!(
                "{flag} {} differs from the run's ({}); a resumed run keeps its data",
                given.map(|p| p.display().to_string()).unwrap_or_default(),
                was.map(|p| p.display().to_string())
                    .unwrap_or_else(|| "none".into())
            );
        }
    }
    Ok(recorded)
}

pub fn run(args: Args, stage: Stage) -> Result<ExitCode> {
    // Refused before anything is read or written: bf16 trains on CUDA devices.
    let on_cpu =
        args.device.parse::<gr1_model::device::DeviceSpec>()? == gr1_model::device::DeviceSpec::Cpu;
    if std::env::var_os("WORLD_SIZE").is_none() {
        gr1_model::Kernels::FAST
            .for_training(args.precision.into(), on_cpu)
            .map_err(|e| anyhow::anyhow!("--precision: {e}"))?;
    }
    if args.cache_on_device && args.feature_cache.is_none() && !args.resume {
        anyhow::bail!("--cache-on-device needs a feature cache (--feature-cache DIR)");
    }
    let hub = super::hub_options();
    let tok = gr1_model::sources::load_tokenizer(&hub);
    let inputs = run_inputs(&args, &hub)?;
    let data = resolve_data(&inputs.data, &hub)?;
    let mapping = inputs.mapping.as_ref();
    // The arm widths of a LeRobot dataset set the model's (state.arm_dim, action_head.arm_dim).
    let arm_dims = mapping.map(|m| (m.state_arm_dim(), m.action_arm_dim()));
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
            Some(p) => {
                let cfg: TrainConfig = serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("reading {}", p.display()))?,
                )
                .with_context(|| format!("{} is not a train config", p.display()))?;
                if let Some(Err(e)) = cfg.language_augment.map(|a| a.check()) {
                    anyhow::bail!("{}: {e}", p.display())
                }
                cfg
            }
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
        cfg.train_text_encoder |= args.train_text_encoder;
        cfg.standardise_inputs |= args.standardise_inputs;
        cfg.augment &= !args.no_augment;
        match (&args.init, &args.config) {
            (Some(dir), _) => {
                let mut model_cfg = gr1_model::io::read_config(&dir.join("config.json"))?;
                let resized = fit_arm_dims(&mut model_cfg, arm_dims);
                let tensors = candle_core::safetensors::load(
                    dir.join("model.safetensors"),
                    &candle_core::Device::Cpu,
                )?
                .into_iter()
                .collect();
                let after_pretraining =
                    stage == Stage::Finetune && dir.join("train_config.json").exists() && {
                        let prev: TrainConfig = serde_json::from_str(&std::fs::read_to_string(
                            dir.join("train_config.json"),
                        )?)?;
                        prev.stage == Stage::Pretrain
                    };
                let reinit: fn(&str) -> bool = match (after_pretraining, resized) {
                    (true, _) => gr1_train::trainer::fresh_for_finetuning,
                    (false, true) => |n: &str| {
                        n.starts_with("embed_arm_state.") || n.starts_with("pred_arm_act.")
                    },
                    (false, false) => |_: &str| false,
                };
                let (t, fresh) = Trainer::from_tensors(&model_cfg, tensors, reinit, cfg, tok)?;
                eprintln!(
                    "initialised from {} ({} tensors start fresh)",
                    dir.display(),
                    fresh.len()
                );
                t
            }
            (None, Some(p)) => {
                let mut model_cfg = gr1_model::io::read_config(p)?;
                fit_arm_dims(&mut model_cfg, arm_dims);
                Trainer::fresh(&model_cfg, cfg, tok)?
            }
            (None, None) => {
                anyhow::bail!("give --init MODEL_DIR, --config CONFIG.json or --resume")
            }
        }
    };
    let model_cfg = trainer.model.config().clone();
    let gr1_train::sources::Opened {
        source: src,
        skipped,
        phrasings,
    } = gr1_train::sources::open_training(
        &data,
        trainer.cfg.stage,
        &model_cfg,
        &trainer.cfg,
        inputs
            .ten_percent
            .map(|seed| gr1_train::sources::Subset::TenPercent { seed }),
        mapping,
    )?;
    if !phrasings.is_empty() {
        // The phrasings the policy learns, for `gr1 serve --known-instructions`.
        trainer.model_files.insert(
            "instructions.json".into(),
            serde_json::to_string_pretty(&phrasings)?,
        );
    }
    if let Some(m) = mapping {
        // What `gr1 serve` needs to answer in the dataset's units, in every checkpoint.
        let ds = gr1_data::lerobot::LeRobotDataset::open(&data, Some(m.clone()))?;
        trainer.model_files.insert(
            "lerobot.json".into(),
            serde_json::to_string_pretty(&ds.units)?,
        );
    }
    if skipped > 0 {
        eprintln!("skipped {skipped} clips without frames");
    }
    let val = match &inputs.val {
        Some(p) => {
            let p = resolve_data(p, &hub)?;
            // Validation asks in the data's own phrasings.
            let val_cfg = TrainConfig {
                language_augment: None,
                ..trainer.cfg.clone()
            };
            let (vs, _) = open_source(&p, trainer.cfg.stage, &model_cfg, &val_cfg, None, mapping)?;
            validation_batches(vs.as_ref(), 4, trainer.cfg.batch_size)?
        }
        None => Vec::new(),
    };
    if args.cache_on_device && inputs.feature_cache.is_none() {
        anyhow::bail!("--cache-on-device: the resumed run has no feature cache");
    }
    let mut pending_cache = None;
    if let Some(dir) = &inputs.feature_cache {
        let cache = gr1_train::feature_cache::FeatureCache::open(dir)?;
        let (a, b) = (
            std::fs::canonicalize(&cache.manifest.data).ok(),
            std::fs::canonicalize(&data).ok(),
        );
        if a.is_none() || a != b {
            anyhow::bail!(
                "{}: the feature cache was built for {}, not for --data {}",
                dir.display(),
                cache.manifest.data.display(),
                inputs.data.display()
            );
        }
        let cameras = |m: Option<&gr1_data::lerobot::Mapping>| {
            m.map(|m| (m.static_camera.clone(), m.wrist_camera.clone()))
        };
        let (cached, run) = (
            cameras(cache.manifest.mapping.as_ref()),
            cameras(inputs.mapping.as_ref()),
        );
        if cached != run {
            anyhow::bail!(
                "{}: the feature cache holds the cameras {cached:?} and this run maps {run:?}; \
                 build it with the same --map flags (gr1 cache-features --map ...)",
                dir.display()
            );
        }
        pending_cache = Some(cache);
    }
    eprintln!(
        "{}: {} windows, {:?} layout of {} tokens per step",
        inputs.data.display(),
        src.len(),
        trainer.cfg.stage,
        trainer.layout().tokens_per_step()
    );
    let (comm, device) = collective(&args.device)?;
    let kernels = trainer
        .cfg
        .kernels
        .for_training(args.precision.into(), device.is_cpu())
        .map_err(|e| anyhow::anyhow!("--precision: {e}"))?;
    let mut trainer = trainer.with_kernels_on(kernels, &device)?;
    if let Some(mut cache) = pending_cache {
        let dir = cache.dir.clone();
        if args.cache_on_device {
            eprintln!(
                "copying the feature cache into {device:?} memory ({:.2} GiB)",
                cache.resident_bytes() as f64 / (1u64 << 30) as f64
            );
            cache
                .load_on(&device)
                .with_context(|| format!("--cache-on-device: {}", dir.display()))?;
        }
        trainer.use_feature_cache(std::sync::Arc::new(cache))?;
        eprintln!("reading encoder features from {}", dir.display());
    }
    let lead = comm.rank() == 0;
    let bar = if lead {
        indicatif::ProgressBar::new(0)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} steps {elapsed_precise} (eta {eta}) {msg}",
        )
        .expect("template"),
    );
    let out = &args.out;
    run::train_over(&mut trainer, src, &val, out, comm.as_ref(), |p| {
        bar.set_length(p.total);
        bar.set_position(p.report.step);
        let l = p.report.loss;
        bar.set_message(format!(
            "loss {:.4} (arm {:.4} grip {:.4} video {:.4}+{:.4}) lr {:.2e} {:.1} samples/s, data wait {:.0}%{}",
            l.total,
            l.arm,
            l.gripper,
            l.video,
            l.video_hand,
            p.report.lr,
            p.samples_per_s,
            100.0 * p.data_wait_share,
            p.val_loss
                .map(|v| format!(" val {v:.4}"))
                .unwrap_or_default()
        ));
        true
    })
    .with_context(|| format!("training into --out {}", out.display()))?;
    bar.finish();
    println!(
        "done: {} steps; checkpoints in {}",
        trainer.state.step,
        checkpoint::checkpoints_dir(&args.out).display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Sets `cfg`'s arm widths to `dims` (a LeRobot dataset's); true when they changed (the arm
/// state embedding and the arm action head then start fresh).
fn fit_arm_dims(cfg: &mut gr1_model::Gr1Config, dims: Option<(usize, usize)>) -> bool {
    let Some((state, action)) = dims else {
        return false;
    };
    let changed = (cfg.state.arm_dim, cfg.action_head.arm_dim) != (state, action);
    if changed {
        eprintln!(
            "the data's arm widths set state.arm_dim {} -> {state} and action_head.arm_dim {} \
             -> {action}",
            cfg.state.arm_dim, cfg.action_head.arm_dim
        );
        cfg.state.arm_dim = state;
        cfg.action_head.arm_dim = action;
    }
    changed
}

/// The collective of this process and the device it trains on: one rank on `--device`, or,
/// under torchrun (`WORLD_SIZE` set), rank `RANK` on `cuda:$LOCAL_RANK` joined through NCCL
/// (a build without `nccl` runs `WORLD_SIZE=1` as one rank, and refuses more).
fn collective(device: &str) -> Result<(Box<dyn gr1_train::dist::Collective>, Device)> {
    let Some(env) = gr1_train::dist::RankEnv::from_env()? else {
        return Ok((
            Box::new(gr1_train::dist::Single),
            gr1_model::device::parse_device(device)?,
        ));
    };
    join(env, device)
}

#[cfg(feature = "nccl")]
fn join(
    env: gr1_train::dist::RankEnv,
    _device: &str,
) -> Result<(Box<dyn gr1_train::dist::Collective>, Device)> {
    let dev = gr1_model::device::parse_device(&format!("cuda:{}", env.local_rank))?;
    let timeout = std::time::Duration::from_secs(
        std::env::var("GR1_DIST_TIMEOUT_S")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(600),
    );
    let comm = gr1_train::dist::nccl::Nccl::join(&env, &dev, timeout)?;
    eprintln!(
        "rank {} of {} on cuda:{}, joined through {}",
        env.rank, env.world, env.local_rank, env.master
    );
    Ok((Box::new(comm), dev))
}

#[cfg(not(feature = "nccl"))]
fn join(
    env: gr1_train::dist::RankEnv,
    device: &str,
) -> Result<(Box<dyn gr1_train::dist::Collective>, Device)> {
    if env.world == 1 {
        return Ok((
            Box::new(gr1_train::dist::Single),
            gr1_model::device::parse_device(device)?,
        ));
    }
    anyhow::bail!(
        "WORLD_SIZE={}: a data-parallel run needs gr1 built with the `nccl` feature \
         (`cargo build --release -p gr1 --features nccl`)",
        env.world
    )
}
