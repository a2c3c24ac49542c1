//! Data parallelism: the collective a run's ranks share.
//!
//! Each rank (one process per GPU, as torchrun starts them) runs the same [`crate::Trainer`]
//! on its shard of every global batch; after the backward passes the gradients are summed
//! over the ranks by a [`Collective`], so that every rank applies the same update and N ranks
//! at batch b take the step one rank takes at batch N*b (see
//! [`crate::Trainer::accumulate_over`]). Two implementations: [`Single`], the one-rank run,
//! and [`InProcess`], N ranks as threads of one process summing through shared memory, which
//! tests the data-parallel logic without a GPU. NCCL is the third one, for real runs.

use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use candle_core::{DType, Tensor};

use crate::error::{Result, TrainError};

/// A group of ranks that sum tensors together.
pub trait Collective: Send + Sync {
    /// This rank, `0..world_size()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn world_size(&self) -> usize;
    /// Sums each tensor over all ranks; every rank passes tensors of the same shapes in the
    /// same order and gets the same sums back (summed in rank order, so bit-identical).
    fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<Vec<Tensor>>;
}

/// The run of one rank: sums are the tensors themselves.
#[derive(Debug, Clone, Copy, Default)]
pub struct Single;

impl Collective for Single {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<Vec<Tensor>> {
        Ok(tensors.to_vec())
    }
}

/// Refuses to go on unless every rank passed the same `fingerprint` (a hash of its
/// configuration): ranks that train different models would sum meaningless gradients. Each
/// 8-bit piece x of the hash is summed with its square: all ranks agree exactly when
/// `world * sum(x^2) == sum(x)^2` (Cauchy-Schwarz), with integers exact in f32 up to 258 ranks.
pub fn check_same(comm: &dyn Collective, what: &str, fingerprint: u64) -> Result<()> {
    let n = comm.world_size();
    if n == 1 {
        return Ok(());
    }
    let pieces: Vec<f32> = (0..8)
        .flat_map(|i| {
            let x = ((fingerprint >> (8 * i)) & 0xff) as f32;
            [x, x * x]
        })
        .collect();
    let t = Tensor::from_vec(pieces, 16, &candle_core::Device::Cpu)?;
    let sums = comm.all_reduce_sum(&[t])?[0].to_vec1::<f32>()?;
    let agree = sums
        .chunks(2)
        .all(|s| (n as f64) * s[1] as f64 == (s[0] as f64) * (s[0] as f64));
    if agree {
        Ok(())
    } else {
        Err(TrainError::Distributed(format!(
            "rank {} of {n}: the ranks' {what} differ (every rank must start the same run)",
            comm.rank()
        )))
    }
}

/// What the ranks of an [`InProcess`] group share.
struct Board {
    /// All-reduce calls completed so far.
    round: u64,
    /// The contributions of the round in progress, by rank.
    parts: Vec<Option<Vec<Vec<f32>>>>,
    /// The sums of the last completed round.
    sums: Arc<Vec<Vec<f32>>>,
    /// Ranks that left the group (dropped), which fails every later round.
    gone: Vec<usize>,
    /// Why the last round failed, for the ranks waiting on it.
    failed: Option<String>,
}

/// N ranks as threads of one process: [`InProcess::group`] gives one handle per rank. A rank
/// that does not arrive at a round within the timeout (it died, or took another path) makes
/// the others stop with an error naming it, instead of waiting forever.
pub struct InProcess {
    rank: usize,
    world: usize,
    timeout: Duration,
    shared: Arc<(Mutex<Board>, Condvar)>,
}

impl InProcess {
    /// The handles of a group of `world` ranks, rank order.
    pub fn group(world: usize, timeout: Duration) -> Vec<InProcess> {
        let shared = Arc::new((
            Mutex::new(Board {
                round: 0,
                parts: vec![None; world],
                sums: Arc::new(Vec::new()),
                gone: Vec::new(),
                failed: None,
            }),
            Condvar::new(),
        ));
        (0..world)
            .map(|rank| InProcess {
                rank,
                world,
                timeout,
                shared: shared.clone(),
            })
            .collect()
    }
}

impl Drop for InProcess {
    fn drop(&mut self) {
        let (lock, cv) = &*self.shared;
        if let Ok(mut b) = lock.lock() {
            b.gone.push(self.rank);
        }
        cv.notify_all();
    }
}

fn dist_err(m: String) -> TrainError {
    TrainError::Distributed(m)
}

impl Collective for InProcess {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<Vec<Tensor>> {
        let mine = tensors
            .iter()
            .map(|t| t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let (lock, cv) = &*self.shared;
        let mut b = lock
            .lock()
            .map_err(|_| dist_err("a rank panicked during an all-reduce".into()))?;
        let round = b.round;
        b.parts[self.rank] = Some(mine);
        if b.parts.iter().all(Option::is_some) {
            // The last to arrive sums, in rank order, so every rank gets the same bits.
            let parts: Vec<Vec<Vec<f32>>> = b.parts.iter_mut().map(|p| p.take().unwrap()).collect();
            let mut sums = parts[0].clone();
            for (r, p) in parts.iter().enumerate().skip(1) {
                if p.len() != sums.len() || p.iter().zip(&sums).any(|(a, s)| a.len() != s.len()) {
                    let m = format!(
                        "rank {r} passed tensors of other sizes than rank 0 to all-reduce \
                         #{round}"
                    );
                    b.failed = Some(m.clone());
                    b.round += 1;
                    cv.notify_all();
                    return Err(dist_err(m));
                }
                for (s, a) in sums.iter_mut().zip(p) {
                    for (x, y) in s.iter_mut().zip(a) {
                        *x += y;
                    }
                }
            }
            b.sums = Arc::new(sums);
            b.round += 1;
            cv.notify_all();
        } else {
            let deadline = std::time::Instant::now() + self.timeout;
            while b.round == round {
                if !b.gone.is_empty() {
                    return Err(dist_err(format!(
                        "rank {} left the run before all-reduce #{round}",
                        b.gone[0]
                    )));
                }
                let left = deadline.saturating_duration_since(std::time::Instant::now());
                if left.is_zero() {
                    let missing: Vec<String> = b
                        .parts
                        .iter()
                        .enumerate()
                        .filter(|(_, p)| p.is_none())
                        .map(|(r, _)| r.to_string())
                        .collect();
                    return Err(dist_err(format!(
                        "rank(s) {} did not reach all-reduce #{round} within {:?}",
                        missing.join(", "),
                        self.timeout
                    )));
                }
                b = cv
                    .wait_timeout(b, left)
                    .map_err(|_| dist_err("a rank panicked during an all-reduce".into()))?
                    .0;
            }
        }
        if let Some(m) = &b.failed {
            return Err(dist_err(m.clone()));
        }
        let sums = b.sums.clone();
        drop(b);
        tensors
            .iter()
            .zip(sums.iter())
            .map(|(t, s)| {
                Tensor::from_slice(s, t.shape(), t.device())?
                    .to_dtype(t.dtype())
                    .map_err(Into::into)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranks_get_the_same_sums_and_a_missing_rank_is_named() {
        let group = InProcess::group(3, Duration::from_secs(10));
        let out: Vec<Vec<f32>> = std::thread::scope(|s| {
            let hs: Vec<_> = group
                .iter()
                .map(|c| {
                    s.spawn(move || {
                        let t = Tensor::new(&[c.rank() as f32, 1.0], &candle_core::Device::Cpu)
                            .unwrap();
                        c.all_reduce_sum(&[t]).unwrap()[0].to_vec1().unwrap()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(out.iter().all(|o| o == &vec![3.0, 3.0]), "{out:?}");

        let mut group = InProcess::group(2, Duration::from_millis(200));
        let lone = group.remove(0);
        std::mem::forget(group); // rank 1 never arrives, and never says it left
        let t = Tensor::new(&[1f32], &candle_core::Device::Cpu).unwrap();
        let e = lone.all_reduce_sum(&[t]).unwrap_err().to_string();
        assert!(e.contains("rank(s) 1 did not reach all-reduce #0"), "{e}");
    }

    #[test]
    fn ranks_with_other_configs_are_refused() {
        let group = InProcess::group(2, Duration::from_secs(10));
        let errs: Vec<bool> = std::thread::scope(|s| {
            let hs: Vec<_> = group
                .iter()
                .map(|c| s.spawn(move || check_same(c, "configs", 7 + c.rank() as u64).is_err()))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert_eq!(errs, vec![true, true]);
        let group = InProcess::group(2, Duration::from_secs(10));
        std::thread::scope(|s| {
            for c in &group {
                s.spawn(move || check_same(c, "configs", 0xdead_beef).unwrap());
            }
        });
    }
}
