//! Which device a command runs the model on: `cpu` (the default) or `cuda[:N]`.
//!
//! CUDA needs gr1 built with the `cuda` feature (candle's CUDA backend: cuBLAS and its own
//! kernels). A binary built without it, or a machine without that GPU, gets an error that
//! names the feature or the device, never a silent fall-back to the CPU.
//!
//! ```
//! use gr1_model::device::{parse_device, DeviceSpec};
//!
//! assert_eq!("cpu".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cpu);
//! assert_eq!("cuda:1".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(1));
//! assert!(parse_device("cpu").unwrap().is_cpu());
//! let e = "tpu".parse::<DeviceSpec>().unwrap_err().to_string();
//! assert!(e.contains("`cpu`, `cuda` or `cuda:N`"), "{e}");
//! ```

use candle_core::Device;

/// A device as the user names it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum DeviceSpec {
    /// The CPU.
    #[default]
    Cpu,
    /// CUDA GPU number N (`cuda` is `cuda:0`).
    Cuda(usize),
}

/// A device that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not a device name.
    #[error("device `{0}`: expected `cpu`, `cuda` or `cuda:N`")]
    Unknown(String),
    /// This binary has no CUDA backend.
    #[error(
        "device `{0}`: this gr1 was built without the `cuda` feature; rebuild with \
         `cargo build --release -p gr1 --features cuda` (README, GPUs)"
    )]
    NotBuilt(String),
    /// The GPU is not there or does not start.
    #[error("device `{spec}`: {message}")]
    Unavailable {
        /// The device as named.
        spec: String,
        /// What CUDA said.
        message: String,
    },
}

impl std::str::FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, DeviceError> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" | "gpu" => Ok(DeviceSpec::Cuda(0)),
            _ => t
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceSpec::Cuda)
                .ok_or_else(|| DeviceError::Unknown(s.to_string())),
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device.
    pub fn open(self) -> Result<Device, DeviceError> {
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => open_cuda(self, n),
        }
    }
}

#[cfg(feature = "cuda")]
fn open_cuda(spec: DeviceSpec, n: usize) -> Result<Device, DeviceError> {
    use candle_core::cuda_backend::cudarc::driver::CudaContext;
    let unavailable = |message: String| DeviceError::Unavailable {
        spec: spec.to_string(),
        message,
    };
    let count = CudaContext::device_count()
        .map_err(|e| unavailable(format!("no CUDA driver or GPU answers ({e})")))?;
    if n >= count.max(0) as usize {
        return Err(unavailable(format!(
            "this machine has {count} CUDA device(s), numbered from 0"
        )));
    }
    Device::new_cuda(n).map_err(|e| unavailable(e.to_string()))
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(spec: DeviceSpec, _: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuilt(spec.to_string()))
}

/// Parses and opens a device named as on the command line (`cpu`, `cuda`, `cuda:N`).
pub fn parse_device(s: &str) -> Result<Device, DeviceError> {
    s.parse::<DeviceSpec>()?.open()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_bad_ones_say_what_is_expected() {
        for (s, want) in [
            ("cpu", DeviceSpec::Cpu),
            ("CUDA", DeviceSpec::Cuda(0)),
            ("cuda:0", DeviceSpec::Cuda(0)),
            ("cuda:7", DeviceSpec::Cuda(7)),
        ] {
            assert_eq!(s.parse::<DeviceSpec>().unwrap(), want, "{s}");
        }
        for bad in ["", "tpu", "cuda:", "cuda:-1", "cuda:x", "cpu:0"] {
            let e = bad.parse::<DeviceSpec>().unwrap_err().to_string();
            assert!(e.contains(&format!("device `{bad}`")), "{e}");
        }
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_names_the_feature() {
        let e = parse_device("cuda:7").unwrap_err().to_string();
        assert!(e.contains("cuda:7") && e.contains("`cuda` feature"), "{e}");
    }
}
