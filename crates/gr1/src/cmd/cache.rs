//! `gr1 cache-features`: the frozen encoders' outputs for every frame and instruction of a
//! robot data folder, so that `gr1 finetune --feature-cache` runs the trunk only.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use gr1_model::WeightStore;
use gr1_train::feature_cache::{build, encoder_fingerprint, frame_config};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Robot data: a CALVIN split folder, a folder of MCAP robot logs, or a LeRobot dataset
    /// (`lerobot:DIR`, `hf:OWNER/NAME[@REVISION]`).
    #[arg(long)]
    data: PathBuf,
    /// The LeRobot mapping: give the same as `gr1 finetune`, whose cameras must match.
    #[command(flatten)]
    mapping: super::MapArgs,
    /// The model folder whose encoders training will use (a converted official model, a
    /// pre-training checkpoint).
    #[arg(long, conflicts_with = "config")]
    model: Option<PathBuf>,
    /// Or a configuration: the encoders of a fresh model with `--seed` (as `gr1 finetune
    /// --config` initialises them).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seed of the fresh model (with --config).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The cache folder to create.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    speed: super::SpeedArgs,
}

pub fn run(args: Args) -> Result<ExitCode> {
    // The encoders run on --device; the cache is written from the CPU.
    let dev = args.speed.device()?;
    let kernels = args.speed.kernels()?;
    let (model, loaded) = match (&args.model, &args.config) {
        (Some(dir), _) => gr1_model::io::load_model_dir(dir, &dev, kernels)
            .with_context(|| format!("loading {}", dir.display()))?,
        (None, Some(p)) => gr1_model::build_model(
            &gr1_model::io::read_config(p)?,
            &WeightStore::seeded(args.seed),
            &dev,
            kernels,
        )?,
        (None, None) => anyhow::bail!("give --model MODEL_DIR or --config CONFIG.json"),
    };
    let cfg = model.config().clone();
    let fingerprint = encoder_fingerprint(&loaded.tensors.into_iter().collect())?;
    let local = gr1_train::sources::resolve_data(&args.data, &super::hub_options())?;
    let mapping = args.mapping.mapping(&local)?;
    let source = gr1_train::sources::open_frames(&local, mapping.as_ref())
        .with_context(|| format!("opening {}", args.data.display()))?;
    let wc = frame_config(&cfg);
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {pos}/{len} frames {elapsed_precise} (eta {eta})",
        )
        .expect("template"),
    );
    let m = build(
        source.as_ref(),
        &wc,
        &model,
        &fingerprint,
        mapping.as_ref(),
        &args.out,
        |done, total| {
            bar.set_length(total);
            bar.set_position(done);
        },
    )?;
    bar.finish();
    eprintln!(
        "cached {} frames ({} px, {}) and {} instructions in {}",
        m.frames,
        m.image_size,
        if m.hand {
            "static and gripper cameras"
        } else {
            "static camera"
        },
        m.instructions.len(),
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}
