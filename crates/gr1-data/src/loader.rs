//! Batches in the background: samples of a batch are decoded in parallel (rayon), and a
//! producer thread keeps at most `prefetch` batches ready in a bounded channel, so training
//! does not wait for data and memory stays bounded (`prefetch * batch_size` samples).

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use rayon::prelude::*;

use crate::error::{DataError, Result};
use crate::rng::Rng;
use crate::sample::Sample;

/// Loads item `i` of a dataset; `seed` drives its augmentation draw.
pub trait SampleSource: Send + Sync + 'static {
    /// Number of items.
    fn len(&self) -> usize;
    /// Loads item `i`.
    fn load(&self, i: usize, seed: u64) -> Result<Sample>;
    /// Whether there is no item.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Loader settings.
#[derive(Debug, Clone, Copy)]
pub struct LoaderConfig {
    /// Samples per batch.
    pub batch_size: usize,
    /// Batches kept ready.
    pub prefetch: usize,
    /// Shuffle seed (the epoch number is mixed in).
    pub seed: u64,
    /// Shuffle the items each epoch.
    pub shuffle: bool,
    /// Skip items that fail to load (counted) instead of stopping.
    pub skip_bad: bool,
}

/// One produced batch of samples, or the error that stopped the loader.
pub type Loaded = Result<(Vec<Sample>, usize)>;

/// The order of the items of `epoch`.
pub fn epoch_order(n: usize, cfg: &LoaderConfig, epoch: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    if cfg.shuffle {
        Rng::new(cfg.seed ^ epoch.wrapping_mul(0x9e37_79b9)).shuffle(&mut order);
    }
    order
}

/// Starts producing the batches of `epoch`, beginning at batch `first_batch` (to resume);
/// each received item is `(samples, skipped_so_far)`.
pub fn spawn_epoch(
    source: Arc<dyn SampleSource>,
    cfg: LoaderConfig,
    epoch: u64,
    first_batch: usize,
) -> Receiver<Loaded> {
    let (tx, rx) = sync_channel(cfg.prefetch.max(1));
    std::thread::spawn(move || {
        let order = epoch_order(source.len(), &cfg, epoch);
        let mut skipped = 0;
        for (b, chunk) in order
            .chunks(cfg.batch_size.max(1))
            .enumerate()
            .skip(first_batch)
        {
            let results: Vec<Result<Sample>> = chunk
                .par_iter()
                .map(|&i| source.load(i, cfg.seed ^ (epoch << 32) ^ i as u64))
                .collect();
            let mut samples = Vec::with_capacity(chunk.len());
            let mut failure = None;
            for r in results {
                match r {
                    Ok(s) => samples.push(s),
                    Err(_) if cfg.skip_bad => skipped += 1,
                    Err(e) => {
                        failure = Some(e);
                        break;
                    }
                }
            }
            let msg = match failure {
                Some(e) => Err(e),
                None if samples.is_empty() => Err(DataError::Dataset {
                    path: std::path::PathBuf::from(format!("batch {b}")),
                    message: "every sample of the batch failed to load".into(),
                }),
                None => Ok((samples, skipped)),
            };
            let stop = msg.is_err();
            if tx.send(msg).is_err() || stop {
                return;
            }
        }
    });
    rx
}
