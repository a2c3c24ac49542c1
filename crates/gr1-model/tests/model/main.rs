//! gr1-model's integration tests, one binary: golden parity with the official PyTorch GR-1, the
//! token layout's mask properties, model checks and the official weight files.

mod common;
mod hostile;
mod mask_properties;
mod model_checks;
mod parity;
mod weights_sources;
