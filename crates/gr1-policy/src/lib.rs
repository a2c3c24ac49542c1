//! # gr1-policy
//!
//! GR-1 as a robot policy. [`Gr1Policy`] keeps the 10-step history exactly as the official CALVIN
//! evaluation does and, by default, caches per-frame encoder outputs so that a control step
//! encodes only the two new images ([`InferenceMode::Cached`]); [`PolicyServer`] serves it over
//! openpi's WebSocket protocol ([`wire`]), one session per connection; [`client`] talks to it.
//!
//! ```
//! use std::sync::Arc;
//! use candle_core::Device;
//! use gr1_encoders::ClipTokenizer;
//! use gr1_model::{build_model, Gr1Config, Kernels, WeightStore};
//! use gr1_policy::{Gr1Policy, Image, InferenceMode, Observation};
//!
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let (model, _) = build_model(&Gr1Config::tiny(), &WeightStore::zeros(), &Device::Cpu, Kernels::FAST)?;
//! let mut policy = Gr1Policy::new(Arc::new(model), Arc::new(ClipTokenizer::embedded()), InferenceMode::Cached);
//! policy.reset("open the drawer")?;
//! let frame = |side: usize| Image { height: side, width: side, pixels: vec![128; side * side * 3] };
//! let obs = Observation { rgb_static: frame(200), rgb_gripper: Some(frame(84)), arm: vec![0.0; 6], gripper: 1.0 };
//! let action = policy.step(&obs)?;
//! assert!(action.gripper == 1.0 || action.gripper == -1.0);
//! # Ok(())
//! # }
//! ```

pub mod bench;
pub mod client;
pub mod known;
pub mod policy;
pub mod server;
pub mod wire;

pub use client::PolicyClient;
pub use known::KnownInstructions;
pub use policy::{Action, Gr1Policy, Image, InferenceMode, Observation, PolicyError, StepTiming};
pub use server::{PolicyServer, ServerConfig};
