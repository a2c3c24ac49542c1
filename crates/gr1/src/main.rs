//! `gr1`: the command-line front end of the gr1 workspace. Argument parsing, progress and error
//! reporting only; the work lives in the library crates.

mod cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// mimalloc instead of glibc's allocator: candle allocates a fresh buffer for every tensor op,
/// and glibc serves the large ones with mmap/munmap, so a training step spent a fifth of its
/// time in page faults and TLB shootdowns (perf). With mimalloc keeping freed memory
/// ([`gr1_kernels::alloc::keep_freed_memory`]; `MIMALLOC_PURGE_DELAY` overrides it) the demo's
/// fine-tuning step takes 36.5 s per 50 steps instead of 47.9, at the price of resident memory.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// candle's pool for its element-wise ops (one worker per core but one, beside rayon's pool)
/// spins for 25,000 rounds after each op before it parks. In training those ops are mostly
/// the gradient additions at the autograd nodes' boundaries, and the spinning worker took a
/// core from rayon's workers: 3.3% of a training step's CPU samples, against 1.7% (its share
/// of the additions themselves) when it parks after 64 rounds (perf, the cache step at batch
/// 4). `CANDLE_BARRIER_POOL_SPIN_LIMIT` set by the user wins.
fn park_candle_workers_soon() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        // SAFETY (of the environment): no other thread exists yet; candle reads the variable
        // when its pool starts.
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", "64");
    }
}

/// GR-1 (Wu et al., ICLR 2024) in Rust: convert official weights, run, benchmark, export.
#[derive(Debug, Parser)]
#[command(name = "gr1", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Generate tabletop-world data, pre-train, fine-tune and evaluate GR-1 here, no downloads.
    Demo(cmd::demo::Args),
    /// Turn an official GR-1 state dict and configuration into a gr1 model folder.
    Convert(cmd::convert::Args),
    /// Run a model folder on a batch of inputs and write every prediction.
    Predict(cmd::predict::Args),
    /// Compare the tensors of two safetensors files (e.g. gr1's outputs against PyTorch's).
    Compare(cmd::compare::Args),
    /// Time the model, a policy step or the server on this machine.
    Bench(cmd::bench::Args),
    /// Serve a model over openpi's WebSocket protocol (one policy session per connection).
    Serve(cmd::serve::Args),
    /// Fine-tune GR-1 on robot data (CALVIN folders or MCAP logs).
    Finetune(cmd::train::Args),
    /// Pre-train GR-1 on language-conditioned video prediction (Ego4D-style clips).
    Pretrain(cmd::train::Args),
    /// Store the frozen CLIP/MAE outputs of a robot data folder for `finetune --feature-cache`.
    CacheFeatures(cmd::cache::Args),
    /// Datasets: inspect, convert CALVIN to MCAP, prepare Ego4D clips, time the pipeline.
    #[command(subcommand)]
    Data(cmd::data::DataCommand),
    /// Print a preset or translated official configuration as gr1's `config.json`.
    Config(cmd::config::Args),
    /// Print the 77 CLIP token ids of an instruction as a JSON array.
    Tokenize(cmd::tokenize::Args),
    /// Write a model folder as one self-describing safetensors file.
    Export(cmd::export::ExportArgs),
    /// Unpack a file written by `gr1 export` into a model folder.
    Import(cmd::export::ImportArgs),
}

fn main() -> ExitCode {
    gr1_kernels::alloc::keep_freed_memory();
    park_candle_workers_soon();
    // Intel OpenMP threads spin for 200 ms after each MKL call by default, stealing the cores
    // from gr1's own (rayon) kernels that run in between; make them sleep at once instead.
    #[cfg(feature = "mkl")]
    if std::env::var_os("KMP_BLOCKTIME").is_none() {
        // Before any other thread exists (edition 2021: a safe call).
        std::env::set_var("KMP_BLOCKTIME", "0");
    }
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => cmd::demo::run(args),
        Command::Convert(args) => cmd::convert::run(args),
        Command::Predict(args) => cmd::predict::run(args),
        Command::Compare(args) => cmd::compare::run(args),
        Command::Bench(args) => cmd::bench::run(args),
        Command::Serve(args) => cmd::serve::run(args),
        Command::Data(cmd) => cmd::data::run(cmd),
        Command::Finetune(args) => cmd::train::run(args, gr1_train::Stage::Finetune),
        Command::Pretrain(args) => cmd::train::run(args, gr1_train::Stage::Pretrain),
        Command::CacheFeatures(args) => cmd::cache::run(args),
        Command::Config(args) => cmd::config::run(args),
        Command::Tokenize(args) => cmd::tokenize::run(args),
        Command::Export(args) => cmd::export::export(args),
        Command::Import(args) => cmd::export::import(args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
