//! The NCCL collective, for data parallelism over GPUs: one process per GPU, as torchrun
//! starts them (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`, `MASTER_PORT`).
//!
//! Rank 0 makes the NCCL unique id and hands it to the other ranks over TCP at
//! `MASTER_ADDR:MASTER_PORT`. That is only the bootstrap, as torch's TCP store is: the sums
//! themselves are NCCL's `ncclAllReduce`. The same holds on one host and on several. NCCL's
//! communicator may not leave the thread that made it, so it lives on a thread of its own
//! and every all-reduce is a request to it. A request that gets no answer within the
//! timeout (a rank died, and NCCL waits for it forever) is an error, never a hang.

use std::io::{Read as _, Write as _};
use std::net::{TcpListener, TcpStream};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use candle_core::backend::BackendStorage as _;
use candle_core::cuda_backend::cudarc::nccl::{Comm, Id, ReduceOp};
use candle_core::{CpuStorage, CudaStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};

use super::{Collective, RankEnv};
use crate::error::{Result, TrainError};

fn bad(m: String) -> TrainError {
    TrainError::Distributed(m)
}

/// The bootstrap's greeting, before the id: a format tag and the world size, so that a rank
/// of another run on the same port is refused instead of joined.
fn greeting(world: usize) -> [u8; 16] {
    let mut g = *b"gr1-nccl-id/1\0\0\0";
    g[13..16].copy_from_slice(&(world as u32).to_le_bytes()[..3]);
    g
}

/// Rank 0 serves the id to the `world - 1` other ranks; the others fetch it.
fn exchange_id(env: &RankEnv, timeout: Duration) -> Result<Id> {
    let io = |what: &str, e: std::io::Error| bad(format!("{what} {}: {e}", env.master));
    if env.rank == 0 {
        let id = Id::new().map_err(|e| bad(format!("ncclGetUniqueId: {e:?}")))?;
        let bytes: Vec<u8> = id.internal().iter().map(|&c| c as u8).collect();
        let listener =
            TcpListener::bind(&env.master).map_err(|e| io("rank 0 cannot listen on", e))?;
        listener
            .set_nonblocking(true)
            .map_err(|e| io("listen", e))?;
        let deadline = Instant::now() + timeout;
        let mut served = 0;
        while served + 1 < env.world {
            match listener.accept() {
                Ok((mut s, _)) => {
                    s.set_nonblocking(false).map_err(|e| io("accept", e))?;
                    s.write_all(&greeting(env.world))
                        .and_then(|_| s.write_all(&bytes))
                        .map_err(|e| io("sending the NCCL id from", e))?;
                    served += 1;
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() > deadline {
                        return Err(bad(format!(
                            "rank 0: only {served} of the {} other ranks connected to {} \
                             within {timeout:?}",
                            env.world - 1,
                            env.master
                        )));
                    }
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(e) => return Err(io("accept on", e)),
            }
        }
        Ok(id)
    } else {
        let deadline = Instant::now() + timeout;
        let mut s = loop {
            match TcpStream::connect(&env.master) {
                Ok(s) => break s,
                Err(e) if Instant::now() > deadline => {
                    return Err(bad(format!(
                        "rank {}: rank 0 did not answer at {} within {timeout:?} ({e})",
                        env.rank, env.master
                    )))
                }
                Err(_) => std::thread::sleep(Duration::from_millis(200)),
            }
        };
        s.set_read_timeout(Some(timeout))
            .map_err(|e| io("connect", e))?;
        let mut g = [0u8; 16];
        let mut id = [0u8; 128];
        s.read_exact(&mut g)
            .and_then(|_| s.read_exact(&mut id))
            .map_err(|e| io("reading the NCCL id from", e))?;
        if g != greeting(env.world) {
            return Err(bad(format!(
                "rank {}: {} serves another run (or another WORLD_SIZE)",
                env.rank, env.master
            )));
        }
        Ok(Id::uninit(id.map(|b| b as std::ffi::c_char)))
    }
}

/// One request to the communicator's thread.
type Request = (Vec<Tensor>, Sender<Result<Vec<Tensor>>>);

/// NCCL all-reduce over the ranks of a torchrun-style launch.
pub struct Nccl {
    device: Device,
    rank: usize,
    world: usize,
    timeout: Duration,
    requests: Mutex<Sender<Request>>,
    calls: std::sync::atomic::AtomicU64,
}

impl Nccl {
    /// Joins the run that `env` describes on `device` (the GPU `LOCAL_RANK` names, opened by
    /// the caller). Waits at most `timeout` for the other ranks, then and at every call.
    pub fn join(env: &RankEnv, device: &Device, timeout: Duration) -> Result<Nccl> {
        let Device::Cuda(cuda) = device else {
            return Err(bad(format!(
                "rank {}: NCCL needs a CUDA device, not {device:?}",
                env.rank
            )));
        };
        let id = exchange_id(env, timeout)?;
        let stream = cuda.cuda_stream();
        let (rank, world) = (env.rank, env.world);
        let (tx, rx) = channel::<Request>();
        let (ready_tx, ready_rx) = channel::<Result<()>>();
        std::thread::Builder::new()
            .name(format!("nccl-rank-{rank}"))
            .spawn(move || {
                let comm = match Comm::from_rank(stream, rank, world, id) {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = ready_tx
                            .send(Err(bad(format!("rank {rank}: ncclCommInitRank: {e:?}"))));
                        return;
                    }
                };
                let _ = ready_tx.send(Ok(()));
                serve(&comm, rx);
            })
            .map_err(|e| bad(format!("rank {rank}: cannot start the NCCL thread: {e}")))?;
        ready_rx.recv_timeout(timeout).map_err(|_| {
            bad(format!(
                "rank {rank}: ncclCommInitRank did not finish within {timeout:?}"
            ))
        })??;
        Ok(Nccl {
            device: device.clone(),
            rank,
            world,
            timeout,
            requests: Mutex::new(tx),
            calls: Default::default(),
        })
    }
}

/// The communicator's thread: sums each request's tensors in place of copies.
fn serve(comm: &Comm, rx: Receiver<Request>) {
    for (tensors, reply) in rx {
        let out = tensors
            .iter()
            .map(|t| {
                let t = t.to_dtype(DType::F32)?.contiguous()?;
                Ok(t.apply_op1_no_bwd(&AllReduce { comm })?)
            })
            .collect::<Result<Vec<_>>>();
        let _ = reply.send(out);
    }
}

/// `ncclAllReduce(sum)` of one contiguous f32 CUDA tensor into a new one.
struct AllReduce<'a> {
    comm: &'a Comm,
}

impl CustomOp1 for AllReduce<'_> {
    fn name(&self) -> &'static str {
        "nccl-all-reduce"
    }

    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        candle_core::bail!("NCCL all-reduce needs CUDA tensors")
    }

    fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
        let n = l.shape().elem_count();
        let src = s.as_cuda_slice::<f32>()?;
        let src = match l.contiguous_offsets() {
            Some((start, end)) if end - start == n => src.slice(start..end),
            _ => candle_core::bail!("NCCL all-reduce needs a contiguous tensor"),
        };
        let dev = s.device().clone();
        let mut dst = dev.alloc_zeros::<f32>(n)?;
        self.comm
            .all_reduce(&src, &mut dst, &ReduceOp::Sum)
            .map_err(|e| candle_core::Error::Msg(format!("ncclAllReduce: {e:?}")))?;
        Ok((CudaStorage::wrap_cuda_slice(dst, dev), l.shape().clone()))
    }
}

impl Collective for Nccl {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<Vec<Tensor>> {
        let call = self
            .calls
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let (tx, rx) = channel();
        self.requests
            .lock()
            .map_err(|_| bad(format!("rank {}: the NCCL thread panicked", self.rank)))?
            .send((
                tensors
                    .iter()
                    .map(|t| t.to_device(&self.device))
                    .collect::<candle_core::Result<_>>()?,
                tx,
            ))
            .map_err(|_| bad(format!("rank {}: the NCCL thread has stopped", self.rank)))?;
        let sums = rx.recv_timeout(self.timeout).map_err(|_| {
            bad(format!(
                "rank {}: all-reduce #{call} got no answer within {:?}: another rank stopped \
                 or diverged (NCCL does not say which)",
                self.rank, self.timeout
            ))
        })??;
        sums.into_iter()
            .zip(tensors)
            .map(|(s, t)| Ok(s.to_dtype(t.dtype())?.to_device(t.device())?))
            .collect()
    }
}
