//! `gr1 export` / `gr1 import`: a model folder to one self-describing safetensors file and back.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    /// The model folder (`config.json` + `model.safetensors`).
    #[arg(long)]
    model: PathBuf,
    /// The file to write; the configuration goes into its metadata (`gr1.config`).
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct ImportArgs {
    /// A file written by `gr1 export`.
    file: PathBuf,
    /// The model folder to write.
    #[arg(long)]
    out: PathBuf,
}

pub fn export(args: ExportArgs) -> Result<ExitCode> {
    gr1_model::io::export_model(&args.model, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}

pub fn import(args: ImportArgs) -> Result<ExitCode> {
    gr1_model::io::import_model(&args.file, &args.out)?;
    println!("wrote {}", args.out.display());
    Ok(ExitCode::SUCCESS)
}
