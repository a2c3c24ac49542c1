//! `gr1 config`: print a model configuration as gr1 stores it in `config.json`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use gr1_model::Gr1Config;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// A preset: `calvin` (the official configuration) or `tiny` (the parity fixture's).
    #[arg(long, default_value = "calvin", conflicts_with = "official")]
    preset: String,
    /// Translate this official configuration instead (bytedance/GR-1 `logs/configs.json`).
    #[arg(long)]
    official: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let cfg = match &args.official {
        Some(path) => gr1_model::io::read_official_config(path)?,
        None => preset(&args.preset)?,
    };
    println!("{}", serde_json::to_string_pretty(&cfg)?);
    Ok(ExitCode::SUCCESS)
}

/// A named preset configuration.
pub fn preset(name: &str) -> Result<Gr1Config> {
    match name {
        "calvin" => Ok(Gr1Config::gr1_calvin()),
        "tiny" => Ok(Gr1Config::tiny()),
        other => anyhow::bail!("unknown preset `{other}` (calvin, tiny)"),
    }
}
