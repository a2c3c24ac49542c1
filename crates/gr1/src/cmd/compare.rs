//! `gr1 compare`: max absolute difference per tensor between two safetensors files.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use candle_core::{DType, Device};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The file under test (e.g. `gr1 predict` output).
    ours: PathBuf,
    /// The reference (e.g. the official PyTorch outputs).
    reference: PathBuf,
    /// Largest accepted absolute difference.
    #[arg(long, default_value_t = 1e-4)]
    atol: f64,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let load = |p: &PathBuf| {
        candle_core::safetensors::load(p, &Device::Cpu)
            .with_context(|| format!("reading {}", p.display()))
    };
    let ours = load(&args.ours)?;
    let reference = load(&args.reference)?;
    let mut names: Vec<&String> = ours.keys().filter(|k| reference.contains_key(*k)).collect();
    names.sort();
    if names.is_empty() {
        anyhow::bail!("the two files share no tensor name");
    }
    let mut failed = 0;
    for name in names {
        let (a, b) = (&ours[name], &reference[name]);
        if a.dims() != b.dims() {
            println!("{name:40} shape {:?} vs {:?}  FAIL", a.dims(), b.dims());
            failed += 1;
            continue;
        }
        let d = (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f64>()?;
        let ok = d <= args.atol;
        failed += usize::from(!ok);
        println!(
            "{name:40} max |diff| {d:.3e}  {}",
            if ok { "ok" } else { "FAIL" }
        );
    }
    let only_ref: Vec<_> = reference
        .keys()
        .filter(|k| !ours.contains_key(*k))
        .collect();
    if !only_ref.is_empty() {
        println!("only in the reference: {only_ref:?}");
    }
    if failed > 0 {
        println!("{failed} tensor(s) differ by more than {:e}", args.atol);
        return Ok(ExitCode::FAILURE);
    }
    println!("all shared tensors within {:e}", args.atol);
    Ok(ExitCode::SUCCESS)
}
