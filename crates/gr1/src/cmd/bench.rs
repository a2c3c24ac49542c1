//! `gr1 bench`: timings of the full model, batch 1, on this machine.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use candle_core::Device;
use gr1_model::bench::model_workloads;
use gr1_model::{build_model, load_model_dir, WeightStore};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Time this model folder instead of a preset with zero weights.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Preset to time when no model folder is given: `calvin` (the official configuration) or `tiny`.
    #[arg(long, default_value = "calvin")]
    preset: String,
    /// Timed repeats per workload (after one warm-up run); medians are reported.
    #[arg(long, default_value_t = 7)]
    repeats: usize,
}

pub fn run(args: Args) -> Result<ExitCode> {
    let dev = Device::Cpu;
    let model = match &args.model {
        Some(dir) => load_model_dir(dir, &dev)?.0,
        None => {
            let cfg = super::config::preset(&args.preset)?;
            build_model(&cfg, &WeightStore::zeros(), &dev)?.0
        }
    };
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "gr1 bench: {} timesteps, batch 1, f32, CPU ({} threads available), {} repeats, medians",
        model.config().seq_len,
        threads,
        args.repeats
    );
    model_workloads(&model, args.repeats, |t| {
        let (lo, hi) = t
            .samples_ms
            .iter()
            .fold((f64::INFINITY, 0f64), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        println!(
            "{:55} {:9.1} ms   (min {:.1}, max {:.1})",
            t.name,
            t.median_ms(),
            lo,
            hi
        );
    })?;
    Ok(ExitCode::SUCCESS)
}
