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

use gr1_kernels::{Kernels, Precision};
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

/// The LeRobot feature mapping flags shared by `finetune` and `cache-features`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct MapArgs {
    /// LeRobot data: set one part of the feature mapping, `KEY=ROLE` (repeatable), e.g.
    /// `observation.images.wrist=none`, `observation.state[0:5]=arm`, `action[5]=gripper`,
    /// `gripper=arm`, `gripper.open=below`, `actions=minus_state`; see `gr1 data inspect`.
    #[arg(long = "map", value_name = "KEY=ROLE")]
    pub map: Vec<String>,
    /// LeRobot data: the whole feature mapping as JSON (`gr1 data inspect --json` prints one);
    /// `--map` applies on top.
    #[arg(long)]
    pub map_file: Option<PathBuf>,
}

impl MapArgs {
    /// The mapping of the local dataset `data` (`None` for data that is not LeRobot), printed
    /// with the reason for each part.
    pub fn mapping(
        &self,
        data: &std::path::Path,
    ) -> anyhow::Result<Option<gr1_data::lerobot::Mapping>> {
        use anyhow::Context;
        let base = match &self.map_file {
            Some(p) => Some(
                serde_json::from_str(
                    &std::fs::read_to_string(p)
                        .with_context(|| format!("--map-file {}", p.display()))?,
                )
                .with_context(|| format!("--map-file {}: not a LeRobot mapping", p.display()))?,
            ),
            None => None,
        };
        Ok(
            match gr1_train::sources::lerobot_mapping(data, base, &self.map)? {
                Some((m, why)) => {
                    eprintln!("LeRobot mapping of {}:", data.display());
                    for w in why {
                        eprintln!("  {w}");
                    }
                    Some(m)
                }
                None => None,
            },
        )
    }
}

/// Kernel, precision and device switches shared by the commands that run the model.
#[derive(Debug, Clone, clap::Args)]
pub struct SpeedArgs {
    /// Where the model runs: `cpu`, `cuda` or `cuda:N` (CUDA needs the `cuda` build).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Element-wise, softmax, LayerNorm and attention kernels: gr1's (`fast`) or candle's.
    #[arg(long, value_enum, default_value = "fast")]
    kernels: KernelChoice,
    /// Run the linear layers in bf16 with f32 accumulation: on the CPU MKL's bf16 GEMM (AMX;
    /// the `mkl` build), on CUDA every matrix product as torch.autocast runs it (`bench train`:
    /// CUDA, or the CPU with `--kernels candle`).
    #[arg(long)]
    bf16: bool,
}

/// `--precision` of training: f32, or bf16 products as torch.autocast runs them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionChoice {
    /// f32 everywhere.
    F32,
    /// bf16 operands of the matrix products, f32 accumulation, f32 everything else.
    Bf16,
}

impl From<PrecisionChoice> for Precision {
    fn from(p: PrecisionChoice) -> Self {
        match p {
            PrecisionChoice::F32 => Precision::F32,
            PrecisionChoice::Bf16 => Precision::Bf16,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum KernelChoice {
    Fast,
    Candle,
}

impl SpeedArgs {
    /// The device `--device` names, opened.
    pub fn device(&self) -> anyhow::Result<candle_core::Device> {
        Ok(gr1_model::device::parse_device(&self.device)?)
    }

    /// Whether `--device` names the CPU.
    pub fn on_cpu(&self) -> anyhow::Result<bool> {
        Ok(self.device.parse::<gr1_model::device::DeviceSpec>()?
            == gr1_model::device::DeviceSpec::Cpu)
    }

    fn precision(&self) -> Precision {
        if self.bf16 {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }

    fn kernel_set(&self) -> Kernels {
        match self.kernels {
            KernelChoice::Fast => Kernels::FAST,
            KernelChoice::Candle => Kernels::CANDLE,
        }
    }

    /// The kernels and precision the switches ask for at inference: on the CPU, bf16 is MKL's
    /// bf16 GEMM (the `mkl` build); on a CUDA device, autocast products ([`gr1_kernels::matmul`]).
    pub fn kernels(&self) -> anyhow::Result<Kernels> {
        let k = self.kernel_set();
        if self.on_cpu()? {
            k.with_precision(self.precision())
                .map_err(anyhow::Error::msg)
        } else {
            self.training_kernels()
        }
    }

    /// The kernels and precision the switches ask for in training ([`Kernels::for_training`]).
    pub fn training_kernels(&self) -> anyhow::Result<Kernels> {
        self.kernel_set()
            .for_training(self.precision(), self.on_cpu()?)
            .map_err(|e| anyhow::anyhow!("--bf16: {e}"))
    }

    /// One line naming the matmul backend, the kernels `k` and their precision.
    pub fn describe(k: Kernels) -> String {
        format!(
            "matmul: {}; kernels: {:?} ({:?}); linear precision: {:?}",
            if gr1_kernels::bf16::available() {
                "Intel MKL"
            } else {
                "candle gemm (pure Rust)"
            },
            k.set,
            gr1_kernels::math::simd_level(),
            k.precision
        )
    }
}
