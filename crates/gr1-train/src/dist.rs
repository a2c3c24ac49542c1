//! Data parallelism: the collective a run's ranks share.
//!
//! Each rank (one process per GPU, as torchrun starts them) runs the same [`crate::Trainer`]
//! on its shard of every global batch; after the backward passes the gradients are summed
//! over the ranks by a [`Collective`], so that every rank applies the same update and N ranks
//! at batch b take the step one rank takes at batch N*b (see
//! [`crate::Trainer::accumulate_over`]). Two implementations: [`Single`], the one-rank run,
//! and [`InProcess`], N ranks as threads of one process summing through shared memory, which
//! tests the data-parallel logic without a GPU; and, with the `nccl` feature, `nccl::Nccl`
//! for GPUs, one process each.

#[cfg(feature = "nccl")]
pub mod nccl;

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

/// What a rank learns from its environment.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RankEnv {
    /// `RANK`.
    pub rank: usize,
    /// `WORLD_SIZE`.
    pub world: usize,
    /// `LOCAL_RANK`: the GPU of this process on its host.
    pub local_rank: usize,
    /// `MASTER_ADDR:MASTER_PORT`.
    pub master: String,
}

impl RankEnv {
    /// Reads torchrun's variables; `None` when `WORLD_SIZE` is unset (a one-process run).
    pub fn from_env() -> Result<Option<RankEnv>> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// [`Self::from_env`] with the variables looked up by `var`.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<RankEnv>> {
        let Some(world) = var("WORLD_SIZE") else {
            return Ok(None);
        };
        let num = |k: &str, v: Option<String>| -> Result<usize> {
            let v = v.ok_or_else(|| dist_err(format!("{k} is unset (WORLD_SIZE is {world})")))?;
            v.trim()
                .parse()
                .map_err(|_| dist_err(format!("{k}={v} is not a non-negative integer")))
        };
        let world_n = num("WORLD_SIZE", Some(world.clone()))?;
        let rank = num("RANK", var("RANK"))?;
        let local_rank = match var("LOCAL_RANK") {
            Some(v) => num("LOCAL_RANK", Some(v))?,
            None => rank,
        };
        if world_n == 0 || rank >= world_n {
            return Err(dist_err(format!("RANK={rank} with WORLD_SIZE={world_n}")));
        }
        let addr = var("MASTER_ADDR").unwrap_or_else(|| "127.0.0.1".into());
        let port = num(
            "MASTER_PORT",
            Some(var("MASTER_PORT").unwrap_or("29500".into())),
        )?;
        Ok(Some(RankEnv {
            rank,
            world: world_n,
            local_rank,
            master: format!("{addr}:{port}"),
        }))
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
    fn torchrun_variables_give_the_rank_and_bad_ones_are_named() {
        let vars = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|(n, _)| *n == k)
                    .map(|(_, v)| v.to_string())
            }
        };
        assert_eq!(RankEnv::from_vars(vars(&[])).unwrap(), None);
        let env = RankEnv::from_vars(vars(&[
            ("WORLD_SIZE", "4"),
            ("RANK", "3"),
            ("LOCAL_RANK", "1"),
            ("MASTER_ADDR", "10.0.0.2"),
            ("MASTER_PORT", "29501"),
        ]))
        .unwrap()
        .unwrap();
        assert_eq!(
            env,
            RankEnv {
                rank: 3,
                world: 4,
                local_rank: 1,
                master: "10.0.0.2:29501".into()
            }
        );
        for (pairs, want) in [
            (&[("WORLD_SIZE", "2")][..], "RANK is unset"),
            (
                &[("WORLD_SIZE", "2"), ("RANK", "2")][..],
                "RANK=2 with WORLD_SIZE=2",
            ),
            (
                &[("WORLD_SIZE", "two"), ("RANK", "0")][..],
                "WORLD_SIZE=two",
            ),
        ] {
            let e = RankEnv::from_vars(vars(pairs)).unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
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
