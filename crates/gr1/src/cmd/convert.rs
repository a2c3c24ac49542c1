//! `gr1 convert`: official state dict + configuration -> model folder.

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::Device;
use gr1_model::{build_model, save_model_dir, Gr1Config, WeightStore};
use sha2::Digest as _;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The official GR-1 state dict as safetensors (official key names, no prefix).
    #[arg(long)]
    weights: PathBuf,
    /// bytedance/GR-1 `logs/configs.json`, or a JSON object with `gr1_args`, `clip` and `mae`.
    #[arg(long)]
    official_config: PathBuf,
    /// The model folder to write (`config.json`, `model.safetensors`, `README.md`).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let cfg_text = std::fs::read_to_string(&args.official_config)
        .with_context(|| format!("reading {}", args.official_config.display()))?;
    let json: serde_json::Value = serde_json::from_str(&cfg_text)
        .with_context(|| format!("{} is not JSON", args.official_config.display()))?;
    let cfg = Gr1Config::from_official_json(&json, &args.official_config.display().to_string())?;
    let store = WeightStore::from_safetensors(&args.weights)?;
    let (_model, weights) = build_model(&cfg, &store, &Device::Cpu)?;
    let checksum = sha256_file(&args.weights)?;
    let card = model_card(&args.weights, &checksum, &cfg, &weights);
    save_model_dir(&args.out, &cfg, &weights, Some(&card))?;
    println!(
        "wrote {} ({} tensors, {} trainable parameters)",
        args.out.display(),
        weights.tensors.len(),
        weights.count(gr1_model::weights::is_trainable)
    );
    if !weights.ignored.is_empty() {
        println!(
            "skipped {} known-unused tensors (GPT-2 mask buffers, CLIP vision tower)",
            weights.ignored.len()
        );
    }
    for name in &weights.filled {
        println!("filled {name}: absent from the file and not used by the forward pass");
    }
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
    source: &Path,
    checksum: &str,
    cfg: &Gr1Config,
    weights: &gr1_model::LoadedWeights,
) -> String {
    format!(
        "# GR-1 model folder\n\n\
         Converted by `gr1 convert` from `{}` (sha256 `{checksum}`).\n\n\
         | | |\n| --- | --- |\n\
         | hidden size / layers / heads | {} / {} / {} |\n\
         | history length | {} |\n\
         | hand camera | {} |\n\
         | trainable parameters | {} |\n\
         | tensors | {} |\n\n\
         Files: `config.json` (gr1's model configuration), `model.safetensors` (official GR-1 key names).\n",
        source.display(),
        cfg.hidden_size,
        cfg.transformer.n_layer,
        cfg.transformer.n_head,
        cfg.seq_len,
        cfg.use_hand_rgb,
        weights.count(gr1_model::weights::is_trainable),
        weights.tensors.len(),
    )
}
