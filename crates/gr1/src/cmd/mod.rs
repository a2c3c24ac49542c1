//! One module per subcommand, plus what several share.

pub mod bench;
pub mod cache;
pub mod compare;
pub mod config;
pub mod convert;
pub mod data;
pub mod demo;
pub mod export;
pub mod predict;
pub mod serve;
pub mod tokenize;
pub mod train;

use std::path::PathBuf;

use gr1_model::hub::HubOptions;

/// The hub settings of the environment: `HF_HUB_CACHE` / `HUGGINGFACE_HUB_CACHE`, else
/// `$HF_HOME/hub`, else `~/.cache/huggingface/hub`; `HF_ENDPOINT`; `HF_TOKEN`; and
/// `HF_HUB_OFFLINE` (1/true/yes/on), which `hf-hub` itself does not read.
pub fn hub_options() -> HubOptions {
    let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    let cache_dir = var("HF_HUB_CACHE")
        .or_else(|| var("HUGGINGFACE_HUB_CACHE"))
        .map(PathBuf::from)
        .or_else(|| var("HF_HOME").map(|h| PathBuf::from(h).join("hub")))
        .unwrap_or_else(|| {
            let home = var("HOME").unwrap_or_else(|| ".".into());
            PathBuf::from(home).join(".cache/huggingface/hub")
        });
    let offline = var("HF_HUB_OFFLINE")
        .map(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "true" | "yes" | "on"))
        .unwrap_or(false);
    HubOptions {
        cache_dir,
        endpoint: var("HF_ENDPOINT"),
        offline,
        token: var("HF_TOKEN"),
        progress: true,
    }
}

/// Kernel and precision switches shared by the commands that run the model.
#[derive(Debug, Clone, clap::Args)]
pub struct SpeedArgs {
    /// Element-wise, softmax, LayerNorm and attention kernels: gr1's (`fast`) or candle's.
    #[arg(long, value_enum, default_value = "fast")]
    kernels: Kernels,
    /// Run the linear layers in bf16 with f32 accumulation (AMX; needs the `mkl` build).
    #[arg(long)]
    bf16: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Kernels {
    Fast,
    Candle,
}

impl SpeedArgs {
    /// Applies the switches to the process.
    pub fn apply(&self) -> anyhow::Result<()> {
        use gr1_model::kernels::{bf16, set_kernel_set, KernelSet};
        set_kernel_set(match self.kernels {
            Kernels::Fast => KernelSet::Fast,
            Kernels::Candle => KernelSet::Candle,
        });
        let p = if self.bf16 {
            bf16::Precision::Bf16
        } else {
            bf16::Precision::F32
        };
        bf16::set_precision(p).map_err(anyhow::Error::msg)
    }

    /// One line naming the matmul backend, kernels and precision in use.
    pub fn describe() -> String {
        use gr1_model::kernels::{bf16, kernel_set, math::simd_level};
        format!(
            "matmul: {}; kernels: {:?} ({:?}); linear precision: {:?}",
            if bf16::available() {
                "Intel MKL"
            } else {
                "candle gemm (pure Rust)"
            },
            kernel_set(),
            simd_level(),
            bf16::precision()
        )
    }
}
