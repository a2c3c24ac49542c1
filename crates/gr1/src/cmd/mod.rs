//! One module per subcommand, plus what several share.

pub mod bench;
pub mod compare;
pub mod config;
pub mod convert;
pub mod export;
pub mod predict;
pub mod serve;
pub mod tokenize;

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
