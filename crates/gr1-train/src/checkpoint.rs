//! Checkpoints: one folder per checkpoint under `<run>/checkpoints/`, `step_<n>/` with
//! `config.json` + `model.safetensors` (a model folder `gr1 serve` and `gr1 predict` load),
//! `optimizer.safetensors` (AdamW moments), `train_state.json` (step, epoch, position in the
//! epoch, samples) and `train_config.json`, plus `last` pointing at the newest.
//!
//! Writing is atomic: everything goes to `step_<n>.tmp/`, each file is fsynced, the folder is
//! renamed into place, then `last` is replaced by renaming a new symlink over it. A crash at any
//! point leaves the previous checkpoint complete and `last` pointing at a complete folder.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use gr1_model::Gr1Config;

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::trainer::{TrainState, Trainer};

fn err(path: &Path, e: impl std::fmt::Display) -> TrainError {
    TrainError::Checkpoint(format!("{}: {e}", path.display()))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let mut f = std::fs::File::create(path).map_err(|e| err(path, e))?;
    f.write_all(bytes).map_err(|e| err(path, e))?;
    f.sync_all().map_err(|e| err(path, e))
}

/// The extra model files a checkpoint may carry ([`Trainer::model_files`]) that [`load`] reads
/// back.
pub const MODEL_FILES: &[&str] = &["lerobot.json"];

/// The checkpoints folder of a run.
pub fn checkpoints_dir(run: &Path) -> PathBuf {
    run.join("checkpoints")
}

/// Writes a checkpoint of `trainer`; `interrupt_after` (tests) stops after that many files, as a
/// crash would.
pub fn save(trainer: &Trainer, run: &Path, interrupt_after: Option<usize>) -> Result<PathBuf> {
    let dir = checkpoints_dir(run);
    std::fs::create_dir_all(&dir).map_err(|e| err(&dir, e))?;
    let name = format!("step_{:08}", trainer.state.step);
    let tmp = dir.join(format!("{name}.tmp"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    let mut written = 0;
    let mut checkpoint = |file: &str, bytes: Vec<u8>| -> Result<bool> {
        if interrupt_after.is_some_and(|n| written >= n) {
            return Ok(false);
        }
        write_file(&tmp.join(file), &bytes)?;
        written += 1;
        Ok(true)
    };
    let st = |t: &BTreeMap<String, Tensor>| -> Result<Vec<u8>> {
        let c: Vec<(String, Tensor)> = t
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.contiguous()?)))
            .collect::<candle_core::Result<_>>()?;
        safetensors::serialize(c.iter().map(|(k, v)| (k.as_str(), v)), None)
            .map_err(|e| TrainError::Checkpoint(e.to_string()))
    };
    type Contents<'a> = Box<dyn Fn() -> Result<Vec<u8>> + 'a>;
    let files: [(&str, Contents); 5] = [
        (
            "config.json",
            Box::new(|| Ok(serde_json::to_vec_pretty(trainer.model.config()).expect("config"))),
        ),
        ("model.safetensors", Box::new(|| st(&trainer.tensors()?))),
        (
            "optimizer.safetensors",
            Box::new(|| st(&trainer.opt.state()?)),
        ),
        (
            "train_config.json",
            Box::new(|| Ok(serde_json::to_vec_pretty(&trainer.cfg).expect("config"))),
        ),
        (
            "train_state.json",
            Box::new(|| Ok(serde_json::to_vec_pretty(&trainer.state).expect("state"))),
        ),
    ];
    let known: Vec<&str> = files.iter().map(|f| f.0).collect();
    for name in trainer.model_files.keys() {
        if !gr1_io::plain_name(name) || known.contains(&name.as_str()) {
            return Err(err(
                &tmp,
                format!("`{name}` cannot be a model file of a checkpoint"),
            ));
        }
    }
    let extra = trainer
        .model_files
        .iter()
        .map(|(k, v)| -> (&str, Contents) {
            (k.as_str(), Box::new(|| Ok(v.clone().into_bytes())))
        });
    for (file, bytes) in files.into_iter().chain(extra) {
        if !checkpoint(file, bytes()?)? {
            return Err(TrainError::Checkpoint(format!(
                "{}: interrupted",
                tmp.display()
            )));
        }
    }
    let final_dir = dir.join(&name);
    if final_dir.exists() {
        std::fs::remove_dir_all(&final_dir).map_err(|e| err(&final_dir, e))?;
    }
    std::fs::rename(&tmp, &final_dir).map_err(|e| err(&final_dir, e))?;
    std::fs::File::open(&dir).and_then(|d| d.sync_all()).ok();
    let link_tmp = dir.join("last.tmp");
    std::fs::remove_file(&link_tmp).ok();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&name, &link_tmp).map_err(|e| err(&link_tmp, e))?;
    #[cfg(not(unix))]
    std::fs::write(&link_tmp, &name).map_err(|e| err(&link_tmp, e))?;
    std::fs::rename(&link_tmp, dir.join("last")).map_err(|e| err(&dir, e))?;
    prune(&dir, trainer.cfg.keep_checkpoints)?;
    Ok(final_dir)
}

fn prune(dir: &Path, keep: usize) -> Result<()> {
    let mut steps: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| err(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("step_") && !n.ends_with(".tmp"))
        })
        .collect();
    steps.sort();
    let last = std::fs::read_link(dir.join("last")).ok();
    while steps.len() > keep.max(1) {
        let old = steps.remove(0);
        if last.as_deref().is_some_and(|l| old.ends_with(l)) {
            continue;
        }
        std::fs::remove_dir_all(&old).map_err(|e| err(&old, e))?;
    }
    Ok(())
}

/// The newest complete checkpoint of a run.
pub fn last(run: &Path) -> Option<PathBuf> {
    let l = checkpoints_dir(run).join("last");
    let target = std::fs::canonicalize(&l).ok()?;
    target.join("train_state.json").exists().then_some(target)
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| err(path, e))?;
    serde_json::from_str(&text).map_err(|e| err(path, e))
}

/// Rebuilds the trainer of a checkpoint folder (weights, optimiser moments, position).
pub fn load(dir: &Path, tokenizer: gr1_encoders::ClipTokenizer) -> Result<Trainer> {
    let model_cfg: Gr1Config = read_json(&dir.join("config.json"))?;
    let cfg: TrainConfig = read_json(&dir.join("train_config.json"))?;
    let state: TrainState = read_json(&dir.join("train_state.json"))?;
    let tensors: BTreeMap<String, Tensor> =
        candle_core::safetensors::load(dir.join("model.safetensors"), &Device::Cpu)
            .map_err(|e| err(&dir.join("model.safetensors"), e))?
            .into_iter()
            .collect();
    let (mut trainer, fresh) =
        Trainer::from_tensors(&model_cfg, tensors, |_| false, cfg, tokenizer)?;
    if !fresh.is_empty() {
        return Err(err(
            dir,
            format!(
                "model.safetensors lacks {} tensors, e.g. {}",
                fresh.len(),
                fresh[0]
            ),
        ));
    }
    let opt: BTreeMap<String, Tensor> =
        candle_core::safetensors::load(dir.join("optimizer.safetensors"), &Device::Cpu)
            .map_err(|e| err(&dir.join("optimizer.safetensors"), e))?
            .into_iter()
            .collect();
    trainer.restore(&opt, state)?;
    for name in MODEL_FILES {
        let p = dir.join(name);
        if p.is_file() {
            let text = std::fs::read_to_string(&p).map_err(|e| err(&p, e))?;
            trainer.model_files.insert(name.to_string(), text);
        }
    }
    Ok(trainer)
}
