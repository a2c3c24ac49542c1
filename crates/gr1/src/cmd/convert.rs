//! `gr1 convert`: official GR-1 weights (+ encoders) and configuration -> model folder.

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::Device;
use gr1_model::sources::{assemble, EncoderSource, CLIP_HUB_REPO, MAE_HUB_REPO};
use gr1_model::{build_model, save_model_dir, Gr1Config, Kernels, WeightStore};
use sha2::Digest as _;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The GR-1 weights: the official snapshot (`snapshot_ABCD.pt`, a torch.save zip with a
    /// `state_dict` entry) or a state dict in safetensors, official key names.
    #[arg(long)]
    weights: PathBuf,
    /// bytedance/GR-1 `logs/configs.json`, or a JSON object with `gr1_args`, `clip` and `mae`.
    /// Default: the official configuration (models/gr1-calvin.json).
    #[arg(long)]
    official_config: Option<PathBuf>,
    /// CLIP weights when the snapshot has none (or to replace them): `hub`
    /// (openai/clip-vit-base-patch32), `hub:ORG/NAME[@REVISION]`, or a local file (HF or OpenAI layout).
    #[arg(long)]
    clip: Option<String>,
    /// MAE encoder weights: a local `mae_pretrain_vit_base.pth` (recommended, what GR-1 used),
    /// a timm-named safetensors, `hub` (facebook/vit-mae-base) or `hub:ORG/NAME[@REVISION]`.
    #[arg(long)]
    mae: Option<String>,
    /// The model folder to write (`config.json`, `model.safetensors`, `README.md`).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let cfg = match &args.official_config {
        Some(path) => gr1_model::io::read_official_config(path)?,
        None => Gr1Config::gr1_calvin(),
    };
    let hub = super::hub_options();
    let clip = args
        .clip
        .as_deref()
        .map(|s| EncoderSource::parse(s, CLIP_HUB_REPO));
    let mae = args
        .mae
        .as_deref()
        .map(|s| EncoderSource::parse(s, MAE_HUB_REPO));
    let assembly = assemble(&args.weights, clip.as_ref(), mae.as_ref(), &hub)?;
    for note in &assembly.notes {
        println!("- {note}");
    }
    let store = WeightStore::from_tensors(
        args.weights.display().to_string(),
        assembly.tensors.into_iter().collect(),
    );
    let (_model, weights) = build_model(&cfg, &store, &Device::Cpu, Kernels::FAST)?;
    let mut sources = Vec::new();
    for file in &assembly.files {
        sources.push((file.clone(), sha256_file(file)?));
    }
    let card = model_card(&sources, &assembly.notes, &cfg, &weights);
    save_model_dir(&args.out, &cfg, &weights, Some(&card))?;
    if !weights.ignored.is_empty() {
        println!(
            "- skipped {} known-unused tensors (GPT-2 mask buffers, CLIP vision tower)",
            weights.ignored.len()
        );
    }
    if !weights.widened.is_empty() {
        println!(
            "- widened {} half-precision tensors to f32",
            weights.widened.len()
        );
    }
    for name in &weights.filled {
        println!("- filled {name}: absent from the file and not used by the forward pass");
    }
    println!(
        "wrote {} ({} tensors, {} trainable parameters)",
        args.out.display(),
        weights.tensors.len(),
        weights.count(gr1_model::weights::is_trainable)
    );
    Ok(ExitCode::SUCCESS)
}

pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut hasher = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

fn model_card(
    sources: &[(PathBuf, String)],
    notes: &[String],
    cfg: &Gr1Config,
    weights: &gr1_model::LoadedWeights,
) -> String {
    let mut card = String::from("# GR-1 model folder\n\nConverted by `gr1 convert` from:\n\n");
    for (path, sum) in sources {
        card.push_str(&format!("- `{}` (sha256 `{sum}`)\n", path.display()));
    }
    card.push_str("\nHow the weights were read:\n\n");
    for note in notes {
        card.push_str(&format!("- {note}\n"));
    }
    card.push_str(&format!(
        "\n| | |\n| --- | --- |\n\
         | hidden size / layers / heads | {} / {} / {} |\n\
         | history length | {} |\n\
         | hand camera | {} |\n\
         | trainable parameters | {} |\n\
         | tensors | {} |\n\n\
         Files: `config.json` (gr1's model configuration), `model.safetensors` (official GR-1 key names).\n",
        cfg.hidden_size,
        cfg.transformer.n_layer,
        cfg.transformer.n_head,
        cfg.seq_len,
        cfg.use_hand_rgb,
        weights.count(gr1_model::weights::is_trainable),
        weights.tensors.len(),
    ));
    card
}
