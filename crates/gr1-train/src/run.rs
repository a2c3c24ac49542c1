//! The training loop: epochs over a sample source with a prefetching loader, gradient
//! accumulation, metrics as JSON lines, periodic checkpoints, validation loss and prediction
//! images, stop and resume.

use std::io::Write as _;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use candle_core::Device;
use gr1_data::loader::{batches_in_epoch, spawn_epoch_shard, LoaderConfig, SampleSource, Shard};
use gr1_data::Batch;

use crate::checkpoint;
use crate::dist::{self, Collective, Single};
use crate::error::{Result, TrainError};
use crate::trainer::{StepReport, TrainState, Trainer};

/// What the loop reports after every step.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// The step.
    pub report: StepReport,
    /// The run position after it.
    pub state: TrainState,
    /// Total steps of the run.
    pub total: u64,
    /// Samples per second over the step.
    pub samples_per_s: f64,
    /// The share of the step's wall time spent waiting for its batches (blocked on the
    /// loader's threads, then collating them on this thread) rather than computing: near 0
    /// when the loader keeps ahead of the device.
    pub data_wait_share: f64,
    /// The last validation loss, when computed at this step.
    pub val_loss: Option<f64>,
}

fn metrics_line(run: &Path, p: &Progress) -> Result<()> {
    let path = run.join("metrics.jsonl");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&path)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))?;
    let mut v = serde_json::to_value(p.report).expect("report");
    v["epoch"] = p.state.epoch.into();
    v["samples_per_s"] = p.samples_per_s.into();
    v["data_wait_share"] = p.data_wait_share.into();
    if let Some(val) = p.val_loss {
        v["val_loss"] = val.into();
    }
    writeln!(f, "{v}").map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))
}

/// Trains until the configured epochs (or `max_steps`) are done, starting from the trainer's
/// state (0 for a new run, the checkpoint's for a resumed one). `val` batches give the
/// validation loss. `on_step` sees every step (progress bars); returning false stops the run
/// after a checkpoint, as an interruption would (the run resumes from there).
pub fn train(
    trainer: &mut Trainer,
    source: Arc<dyn SampleSource>,
    val: &[Batch],
    run: &Path,
    on_step: impl FnMut(&Progress) -> bool,
) -> Result<()> {
    train_over(trainer, source, val, run, &Single, on_step)
}

/// [`train`] as one rank of a data-parallel run over `comm`. `cfg.batch_size` is the global
/// batch: every rank walks the same seeded batches and loads its shard of each
/// ([`gr1_data::loader::Shard`]); the gradients are summed before each update, so the ranks
/// stay identical and the run equals a one-rank run at the global batch. A checkpoint of it
/// resumes on any number of ranks. Only rank 0 writes (metrics, images, checkpoints, input
/// statistics) and computes the validation loss. The run stops when any rank's `on_step`
/// says so, and a rank that fails or does not arrive stops the others with an error.
pub fn train_over(
    trainer: &mut Trainer,
    source: Arc<dyn SampleSource>,
    val: &[Batch],
    run: &Path,
    comm: &dyn Collective,
    mut on_step: impl FnMut(&Progress) -> bool,
) -> Result<()> {
    let lead = comm.rank() == 0;
    if lead {
        std::fs::create_dir_all(run)
            .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", run.display())))?;
    }
    let cfg = trainer.cfg.clone();
    let fingerprint = serde_json::json!({
        "train": &cfg,
        "model": trainer.model.config(),
        "state": trainer.state,
        "items": source.len(),
    });
    dist::check_same(
        comm,
        "training configurations, model configurations, run positions or datasets",
        fnv(fingerprint.to_string().as_bytes()),
    )?;
    let per_step = cfg.batch_size.max(1) * cfg.grad_accum.max(1);
    if source.is_empty() {
        return Err(TrainError::Checkpoint(
            "the dataset has no annotated windows to train on".into(),
        ));
    }
    trainer.state.steps_per_epoch = source.len().div_ceil(per_step) as u64;
    if cfg.standardise_inputs && trainer.state.step == 0 {
        standardise(trainer, source.as_ref(), lead.then_some(run))?;
    }
    let total = trainer.total_steps();
    let lc = LoaderConfig {
        batch_size: cfg.batch_size.max(1),
        prefetch: 2,
        seed: cfg.seed,
        shuffle: true,
        skip_bad: false,
    };
    let dev = Device::Cpu;
    let shard = Shard {
        rank: comm.rank(),
        world: comm.world_size(),
    };
    while trainer.state.step < total && (trainer.state.epoch as usize) < cfg.epochs {
        let first_batch = (trainer.state.step_in_epoch as usize) * cfg.grad_accum.max(1);
        let epoch = trainer.state.epoch;
        let rx = spawn_epoch_shard(source.clone(), lc, epoch, first_batch, shard);
        let expected = batches_in_epoch(source.len(), lc.batch_size).saturating_sub(first_batch);
        let mut received = 0;
        let mut micro = Vec::new();
        let mut t0 = Instant::now();
        let mut waited = 0f64;
        let mut batches = rx.into_iter();
        loop {
            let t_wait = Instant::now();
            let Some(loaded) = batches.next() else {
                break;
            };
            let (samples, _) = loaded?;
            received += 1;
            let origins = samples
                .iter()
                .map(|s| s.origin.as_str())
                .collect::<Vec<_>>()
                .join(", ");
            micro.push(if samples.is_empty() {
                None
            } else {
                Some((Batch::collate(&samples, &dev)?, origins))
            });
            waited += t_wait.elapsed().as_secs_f64();
            if micro.len() < cfg.grad_accum.max(1) {
                continue;
            }
            let shards: Vec<Option<&(Batch, String)>> = micro.iter().map(Option::as_ref).collect();
            let (acc, loss, n) = trainer.accumulate_over(&shards, comm)?;
            let last_batch = micro.pop().flatten().map(|m| m.0);
            micro.clear();
            let report = trainer.apply(acc, loss, n)?;
            let step = trainer.state.step;
            let val_loss = if lead
                && !val.is_empty()
                && (step.is_multiple_of(cfg.val_every.max(1)) || step == total)
            {
                let mut sum = 0.0;
                for b in val {
                    sum += trainer.evaluate(b)?.0.total;
                }
                Some(sum / val.len() as f64)
            } else {
                None
            };
            if lead && cfg.image_every > 0 && step.is_multiple_of(cfg.image_every) {
                if let Some(b) = &last_batch {
                    write_grid(trainer, b, run, step)?;
                }
            }
            let wall = t0.elapsed().as_secs_f64().max(1e-9);
            let p = Progress {
                report,
                state: trainer.state,
                total,
                samples_per_s: n as f64 / wall,
                data_wait_share: (waited / wall).min(1.0),
                val_loss,
            };
            waited = 0.0;
            if lead {
                metrics_line(run, &p)?;
            }
            let go_on = all_go_on(comm, on_step(&p))?;
            t0 = Instant::now();
            if lead && (step.is_multiple_of(cfg.checkpoint_every.max(1)) || step >= total || !go_on)
            {
                checkpoint::save(trainer, run, None)?;
            }
            if step >= total || !go_on {
                return Ok(());
            }
        }
        if received < expected {
            return Err(gr1_data::DataError::Loader {
                epoch,
                batch: first_batch + received,
                message: format!(
                    "the loader stopped after {received} of the epoch's {expected} batches"
                ),
            }
            .into());
        }
        trainer.state.epoch += 1;
        trainer.state.step_in_epoch = 0;
    }
    if lead {
        checkpoint::save(trainer, run, None)?;
    }
    Ok(())
}

/// Whether every rank goes on: one rank's stop stops them all.
fn all_go_on(comm: &dyn Collective, go_on: bool) -> Result<bool> {
    if comm.world_size() == 1 {
        return Ok(go_on);
    }
    let t = candle_core::Tensor::new(&[if go_on { 0f32 } else { 1.0 }], &Device::Cpu)?;
    Ok(comm.all_reduce_sum(&[t])?[0].to_vec1::<f32>()?[0] == 0.0)
}

/// FNV-1a, to compare the ranks' configurations.
fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// Samples measured for [`crate::standardise`]: spread evenly over the source.
const STAT_SAMPLES: usize = 512;

/// Folds the input statistics of (up to) 512 evenly spaced windows into the fresh input layers
/// and records them in `run/input_stats.json` (where a `run` is given: rank 0's).
fn standardise(trainer: &mut Trainer, source: &dyn SampleSource, run: Option<&Path>) -> Result<()> {
    let n = source.len();
    let k = n.min(STAT_SAMPLES);
    let samples = (0..k)
        .map(|i| source.load(i * n / k, 0))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let stats = trainer.standardise_inputs(&samples)?;
    let Some(run) = run else {
        return Ok(());
    };
    let path = run.join("input_stats.json");
    std::fs::write(&path, serde_json::to_string_pretty(&stats).expect("stats"))
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", path.display())))
}

/// Writes the predicted-vs-true future frame grids of `batch` (static and, when predicted,
/// gripper camera) as `run/images/step_<step>_<camera>.png`.
pub fn write_grid(trainer: &Trainer, batch: &Batch, run: &Path, step: u64) -> Result<()> {
    let (_, out) = trainer.evaluate(batch)?;
    let Some(preds) = &out.obs_preds else {
        return Ok(());
    };
    let mc = trainer.model.config();
    let dir = run.join("images");
    std::fs::create_dir_all(&dir)
        .map_err(|e| TrainError::Checkpoint(format!("{}: {e}", dir.display())))?;
    let grid = crate::images::prediction_grid(
        preds,
        &batch.future_rgb,
        &batch.target_mask,
        mc.decoder.patch_size,
        mc.norm_pixel_loss,
        &format!("step {step}, static camera"),
    )?;
    grid.save_png(&dir.join(format!("step_{step:08}_static.png")))?;
    if let (Some(p), Some(f)) = (&out.obs_hand_preds, &batch.future_hand_rgb) {
        let grid = crate::images::prediction_grid(
            p,
            f,
            &batch.target_mask,
            mc.decoder.patch_size,
            mc.norm_pixel_loss,
            &format!("step {step}, gripper camera"),
        )?;
        grid.save_png(&dir.join(format!("step_{step:08}_gripper.png")))?;
    }
    Ok(())
}
