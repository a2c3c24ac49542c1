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
    /// Loads a batch of `(item, seed)`, one result per item in order. The default loads them
    /// in parallel one by one; a source whose reads are cheaper together (video decoded by
    /// one ffmpeg process for many windows) overrides it.
    fn load_batch(&self, items: &[(usize, u64)]) -> Vec<Result<Sample>> {
        items
            .par_iter()
            .map(|&(i, seed)| self.load(i, seed))
            .collect()
    }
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

/// The batches of an epoch of `items` items, `batch_size` at a time.
pub fn batches_in_epoch(items: usize, batch_size: usize) -> usize {
    items.div_ceil(batch_size.max(1))
}

/// The text of a panic's payload.
fn panic_text(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "a panic without a message".into())
}

/// Starts producing the batches of `epoch`, beginning at batch `first_batch` (to resume);
/// each received item is `(samples, skipped_so_far)`. A panic while loading a batch is sent as
/// a [`DataError::Loader`], never taken for the end of the epoch; the receiver should also
/// count the batches it gets against [`batches_in_epoch`].
pub fn spawn_epoch(
    source: Arc<dyn SampleSource>,
    cfg: LoaderConfig,
    epoch: u64,
    first_batch: usize,
) -> Receiver<Loaded> {
    spawn_epoch_shard(source, cfg, epoch, first_batch, Shard::default())
}

/// One rank's part of each batch in a data-parallel run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This rank, `0..world`.
    pub rank: usize,
    /// The number of ranks.
    pub world: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Self { rank: 0, world: 1 }
    }
}

impl Shard {
    /// This rank's items of a batch of `len`: consecutive, balanced slices in rank order,
    /// empty where the batch has fewer items than ranks.
    pub fn range(&self, len: usize) -> std::ops::Range<usize> {
        let w = self.world.max(1);
        len * self.rank / w..len * (self.rank + 1) / w
    }
}

/// [`spawn_epoch`] for one rank: the epoch's batches are the same seeded ones on every rank
/// (`cfg.batch_size` is the global batch), and this rank loads only its [`Shard::range`] of
/// each, with the same augmentation draw as a single rank. A rank whose part of a batch is
/// empty receives an empty batch, so every rank sees the same number of batches.
pub fn spawn_epoch_shard(
    source: Arc<dyn SampleSource>,
    cfg: LoaderConfig,
    epoch: u64,
    first_batch: usize,
    shard: Shard,
) -> Receiver<Loaded> {
    let (tx, rx) = sync_channel(cfg.prefetch.max(1));
    std::thread::spawn(move || {
        let order = epoch_order(source.len(), &cfg, epoch);
        let mut skipped = 0;
        for (b, global) in order
            .chunks(cfg.batch_size.max(1))
            .enumerate()
            .skip(first_batch)
        {
            let chunk = &global[shard.range(global.len())];
            let loaded = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                let items: Vec<(usize, u64)> = chunk
                    .iter()
                    .map(|&i| (i, cfg.seed ^ (epoch << 32) ^ i as u64))
                    .collect();
                source.load_batch(&items)
            }));
            let results = match loaded {
                Ok(r) => r,
                Err(p) => {
                    let e = DataError::Loader {
                        epoch,
                        batch: b,
                        message: format!("loading a sample panicked: {}", panic_text(p.as_ref())),
                    };
                    tx.send(Err(e)).ok();
                    return;
                }
            };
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
                None if samples.is_empty() && !chunk.is_empty() => Err(DataError::Dataset {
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
