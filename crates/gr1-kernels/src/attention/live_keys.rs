//! Keys that no query can see, dropped before attention. GR-1 masks the keys of its query
//! tokens (\[ACT\], \[OBS\], \[OBS_HAND\]) for every row with a bias of -1e4: 21 of every 43 keys
//! in the trunk, whose probabilities are exactly 0 in f32, yet the attention computes their
//! scores, softmax and products. [`LiveKeys::find`] names the columns whose bias is at most
//! [`DEAD_BIAS`] in every row of every batch element, and proves per row that dropping them
//! changes nothing: a dropped score is at most its bias plus `scale |q_r| max_t |k_t|`
//! (Cauchy-Schwarz, with a margin for rounding), and it must lie more than 88 below a score
//! the row keeps (its first key, or its own), where the exponential of both gr1's kernels and
//! PyTorch's is exactly 0. Where the proof fails for any row, nothing is dropped. The
//! attention then runs on the live keys only, and the dropped keys' gradients are exactly 0.

use std::mem::MaybeUninit;

use candle_core::{Result, Tensor};
use rayon::prelude::*;

use super::fused::{with_view, View};

/// A bias at or below this masks a key (GR-1's masks are -1e4).
pub(crate) const DEAD_BIAS: f32 = -1e3;

/// How far below a kept score a dropped one must lie (the exponential is exactly 0 below
/// -87.34 in gr1's kernels and below -103.97 in PyTorch's f32).
const MARGIN: f32 = -88.0;

/// The live key columns of one attention and its masks restricted to them.
pub(crate) struct LiveKeys {
    /// Indices of the live columns, in order.
    pub(crate) live: std::sync::Arc<[usize]>,
    /// How many keys there were.
    pub(crate) keys: usize,
    /// `keep` and `bias` restricted to the live columns.
    pub(crate) keep: Option<Tensor>,
    pub(crate) bias: Option<Tensor>,
}

fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// What a pair of masks says, whatever the queries and keys: computed once for all the layers
/// that share the masks (the trunk's 12).
struct DeadColumns {
    nq: usize,
    nk: usize,
    /// Bias blocks: 1, or one per batch element.
    blocks: usize,
    dead: Vec<bool>,
    /// Per block and row: the largest bias among the dead columns.
    dead_bias: Vec<f32>,
    /// Per block and row, the kept scores' columns (the first live key, and the row's own when
    /// live) with their keep and bias.
    kept: Vec<Vec<(usize, f32, f32)>>,
    live: std::sync::Arc<[usize]>,
    keep: Option<Tensor>,
    bias: Tensor,
}

impl DeadColumns {
    fn new(
        keep: Option<&Tensor>,
        bias: &Tensor,
        (b, nq, nk): (usize, usize, usize),
    ) -> Result<Option<Self>> {
        let blocks = match bias.elem_count() {
            n if n == nq * nk => 1,
            n if n == b * nq * nk => b,
            _ => return Ok(None),
        };
        let bv = values(bias)?;
        let dead: Vec<bool> = (0..nk)
            .map(|t| (0..blocks * nq).all(|r| bv[r * nk + t] <= DEAD_BIAS))
            .collect();
        let live: Vec<u32> = (0..nk as u32).filter(|&t| !dead[t as usize]).collect();
        if live.len() == nk || live.is_empty() {
            return Ok(None);
        }
        let kv = keep.map(values).transpose()?;
        if kv.as_ref().is_some_and(|kv| kv.len() != nq * nk) {
            return Ok(None);
        }
        let keep_at = |r: usize, t: usize| kv.as_ref().map_or(1.0, |kv| kv[r * nk + t]);
        let mut dead_bias = Vec::with_capacity(blocks * nq);
        let mut kept = Vec::with_capacity(blocks * nq);
        for (br, row) in bv.chunks_exact(nk).enumerate() {
            let r = br % nq;
            dead_bias.push(
                row.iter()
                    .zip(&dead)
                    .filter(|(_, &dd)| dd)
                    .fold(f32::NEG_INFINITY, |m, (&v, _)| m.max(v)),
            );
            let cols = [live[0] as usize, r.min(nk - 1)];
            kept.push(
                cols.into_iter()
                    .filter(|&t| !dead[t])
                    .map(|t| (t, keep_at(r, t), row[t]))
                    .collect(),
            );
        }
        let index = Tensor::new(live.as_slice(), bias.device())?;
        let select = |t: &Tensor| t.contiguous()?.index_select(&index, t.rank() - 1);
        Ok(Some(Self {
            nq,
            nk,
            blocks,
            dead,
            dead_bias,
            kept,
            live: live.iter().map(|&t| t as usize).collect(),
            keep: keep.map(select).transpose()?,
            bias: select(bias)?,
        }))
    }

    /// Whether every row of `q` `(b, nq, h d)` against `k` `(b, nk, h d)` provably gives the
    /// dead columns probability 0: one task per batch element and head, each row's sums in
    /// element order (the same bound on any thread count).
    fn proven(&self, q: &View<'_>, k: &View<'_>, heads: usize, scale: f32) -> bool {
        let (b, nq, c) = q.dims();
        let (nk, d) = (self.nk, c / heads);
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        (0..b * heads).into_par_iter().all(|task| {
            let (bi, h) = (task / heads, task % heads);
            let blk = if self.blocks == 1 { 0 } else { bi };
            let key = |t: usize| head(k.row(bi, t), h * d, d);
            let k_max = (0..nk)
                .filter(|&t| self.dead[t])
                .map(|t| dot(key(t), key(t)).sqrt())
                .fold(0f32, f32::max);
            (0..nq).all(|r| {
                let qr = head(q.row(bi, r), h * d, d);
                let at = blk * nq + r;
                let dropped =
                    self.dead_bias[at] + (scale * dot(qr, qr).sqrt() * k_max).max(0.0) * 1.001;
                let kept = self.kept[at]
                    .iter()
                    .map(|&(t, kp, bias)| scale * dot(qr, key(t)) * kp + bias)
                    .fold(f32::NEG_INFINITY, f32::max);
                let slack = 1e-3 * (dropped.abs() + kept.abs());
                // (NaN fails the proof too.)
                dropped - kept < MARGIN - slack
            })
        })
    }
}

type MaskIds = (Option<candle_core::TensorId>, candle_core::TensorId);

thread_local! {
    // A cache, not a switch: keyed by the masks' tensor ids, it saves the trunk's 12 layers from
    // finding the same dead columns 12 times, and no result depends on it.
    /// The dead columns of the masks seen last (the layers of one forward pass share them).
    static LAST: std::cell::RefCell<Option<(MaskIds, std::sync::Arc<Option<DeadColumns>>)>> =
        const { std::cell::RefCell::new(None) };
}

impl LiveKeys {
    /// The live keys of `softmax(q k^T scale ⊙ keep + bias)` for `q` `(b, nq, h d)` and `k`
    /// `(b, nk, h d)`, `keep` `(nq, nk)` and `bias` `(nq, nk)` or `(b, 1, nq, nk)`; None when
    /// no column is dead or a row's proof fails.
    pub(crate) fn find(
        q: &Tensor,
        k: &Tensor,
        heads: usize,
        scale: f64,
        (keep, bias): (Option<&Tensor>, Option<&Tensor>),
    ) -> Result<Option<Self>> {
        let Some(bias) = bias else { return Ok(None) };
        let (b, nq, c) = q.dims3()?;
        let nk = k.dim(1)?;
        if heads == 0 || c % heads != 0 || k.dims() != [b, nk, c] || nq == 0 || nk == 0 {
            return Ok(None);
        }
        let ids = (keep.map(|t| t.id()), bias.id());
        let cached = LAST.with(|l| {
            l.borrow()
                .as_ref()
                .filter(|(i, _)| *i == ids)
                .map(|(_, d)| d.clone())
        });
        let columns = match cached {
            Some(d) => d,
            None => {
                let d = std::sync::Arc::new(DeadColumns::new(keep, bias, (b, nq, nk))?);
                LAST.with(|l| *l.borrow_mut() = Some((ids, d.clone())));
                d
            }
        };
        let Some(columns) = columns.as_ref() else {
            return Ok(None);
        };
        if columns.nq != nq || columns.nk != nk || (columns.blocks != 1 && columns.blocks != b) {
            return Ok(None);
        }
        let proven = with_view(q, |q| {
            with_view(k, |k| columns.proven(q, k, heads, scale as f32))
        });
        if proven.flatten() != Some(true) {
            return Ok(None);
        }
        Ok(Some(Self {
            live: columns.live.clone(),
            keys: nk,
            keep: columns.keep.clone(),
            bias: Some(columns.bias.clone()),
        }))
    }

    /// The live columns as a u32 index tensor, for candle's `index_select` / `index_add` on
    /// tensors that are not f32 views.
    pub(crate) fn index(&self, device: &candle_core::Device) -> Result<Tensor> {
        let live: Vec<u32> = self.live.iter().map(|&t| t as u32).collect();
        Tensor::new(live.as_slice(), device)
    }

    /// `(b, nk, c)` keys or values restricted to the live columns: the rows gathered in
    /// parallel from where they lie (a slice of the packed projection, say).
    pub(crate) fn select(&self, t: &Tensor) -> Result<Tensor> {
        let gathered = with_view(t, |v| {
            let (b, _, c) = v.dims();
            let n = self.live.len();
            let out = crate::util::filled(b * n * c, |out| {
                out.par_chunks_mut(c.max(1))
                    .enumerate()
                    .for_each(|(i, row)| {
                        for (o, &x) in row.iter_mut().zip(v.row(i / n, self.live[i % n])) {
                            o.write(x);
                        }
                    })
            });
            Tensor::from_vec(out, (b, n, c), t.device())
        });
        match gathered {
            Some(t) => t,
            None => t.contiguous()?.index_select(&self.index(t.device())?, 1),
        }
    }

    /// The packed `(b, nk, 3 c)` gradient of a self-attention's q|k|v from `dq` `(b, nk, c)`
    /// and the live keys' `dk`, `dv` `(b, live, c)`: the dropped keys' rows of `dk` and `dv`
    /// are 0. One parallel pass over the rows.
    pub(crate) fn packed_grad(&self, dq: &Tensor, dk: &Tensor, dv: &Tensor) -> Result<Tensor> {
        let (b, nk, c) = dq.dims3()?;
        let n = self.live.len();
        if nk != self.keys || dk.dims() != [b, n, c] || dv.dims() != [b, n, c] {
            candle_core::bail!(
                "live keys: gradients {:?}, {:?}, {:?} for {} keys, {n} live",
                dq.dims(),
                dk.dims(),
                dv.dims(),
                self.keys
            )
        }
        // Where each key's row lies among the live ones.
        let mut at = vec![None; nk];
        for (i, &t) in self.live.iter().enumerate() {
            at[t] = Some(i);
        }
        let packed = with_view(dq, |q| {
            with_view(dk, |k| {
                with_view(dv, |v| {
                    crate::util::filled(b * nk * 3 * c, |out| {
                        out.par_chunks_mut((3 * c).max(1))
                            .enumerate()
                            .for_each(|(i, row)| {
                                let (bi, t) = (i / nk, i % nk);
                                let (rq, rest) = row.split_at_mut(c);
                                let (rk, rv) = rest.split_at_mut(c);
                                let put = |o: &mut [MaybeUninit<f32>], x: Option<&[f32]>| match x {
                                    Some(x) => o.iter_mut().zip(x).for_each(|(o, &x)| {
                                        o.write(x);
                                    }),
                                    None => o.iter_mut().for_each(|o| {
                                        o.write(0.0);
                                    }),
                                };
                                put(rq, Some(q.row(bi, t)));
                                put(rk, at[t].map(|j| k.row(bi, j)));
                                put(rv, at[t].map(|j| v.row(bi, j)));
                            })
                    })
                })
            })
        })
        .flatten()
        .flatten();
        match packed {
            Some(out) => Tensor::from_vec(out, (b, nk, 3 * c), dq.device()),
            None => {
                let index = self.index(dq.device())?;
                let scatter = |g: &Tensor| {
                    Tensor::zeros((b, nk, c), g.dtype(), g.device())?.index_add(&index, g, 1)
                };
                Tensor::cat(&[dq.clone(), scatter(dk)?, scatter(dv)?], 2)
            }
        }
    }
}

/// `d` values of `x` from `at`.
fn head(x: &[f32], at: usize, d: usize) -> &[f32] {
    &x[at..at + d]
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor, Var};

    use super::*;
    use crate::attention::ScoreMask;
    use gr1_testkit::{max_abs_diff, ramp};

    /// GR-1's trunk mask for `b` sequences of `steps` timesteps of `tokens`, the last `queries`
    /// of each step key-masked for every row (-1e4 added), the causal part replaced: `(keep,
    /// bias)` as the trunk builds them.
    fn trunk_mask(b: usize, steps: usize, tokens: usize, queries: usize) -> (Tensor, Tensor) {
        let n = steps * tokens;
        let keep: Vec<f32> = (0..n * n).map(|i| (i % n <= i / n) as u8 as f32).collect();
        let mut bias = Vec::with_capacity(b * n * n);
        for _ in 0..b {
            for (i, &kp) in keep.iter().enumerate() {
                let key_masked = (i % n) % tokens >= tokens - queries;
                bias.push((1.0 - kp) * -1e4 + if key_masked { -1e4 } else { 0.0 });
            }
        }
        let dev = Device::Cpu;
        (
            Tensor::from_vec(keep, (n, n), &dev).unwrap(),
            Tensor::from_vec(bias, (b, 1, n, n), &dev).unwrap(),
        )
    }

    /// Self-attention over GR-1's trunk mask: dropping the keys that no query sees gives the
    /// output and the gradient of the packed projection of all keys, to float rounding, with
    /// the dropped keys' gradients exactly 0.
    #[test]
    fn dropping_dead_keys_changes_nothing_but_rounding() {
        let (b, steps, tokens, queries, heads, d) = (2, 3, 11, 5, 2, 16);
        let (n, c) = (steps * tokens, heads * d);
        let (keep, bias) = trunk_mask(b, steps, tokens, queries);
        let qkv0 = Tensor::from_vec(ramp(b * n * 3 * c, 3, 1.5), (b, n, 3 * c), &Device::Cpu);
        let qkv = Var::from_tensor(&qkv0.unwrap()).unwrap();
        let (q, k) = (
            qkv.as_tensor().narrow(2, 0, c).unwrap(),
            qkv.as_tensor().narrow(2, c, c).unwrap(),
        );
        let scale = 1.0 / (d as f64).sqrt();
        let live = LiveKeys::find(&q, &k, heads, scale, (Some(&keep), Some(&bias)))
            .unwrap()
            .expect("the query tokens' keys are dead");
        assert_eq!(live.live.len(), steps * (tokens - queries));
        let weights = Tensor::from_vec(ramp(b * n * c, 4, 1.0), (b, n, c), &Device::Cpu).unwrap();
        let run = |all: bool| {
            crate::attention::tests::KEEP_ALL_KEYS.with(|f| f.set(all));
            let mask = ScoreMask {
                keep: Some(&keep),
                bias: Some(&bias),
            };
            let out = crate::self_attention(
                crate::Kernels::FAST,
                qkv.as_tensor(),
                heads,
                scale,
                mask,
                None,
            )
            .expect("the attention node")
            .unwrap();
            crate::attention::tests::KEEP_ALL_KEYS.with(|f| f.set(false));
            let grads = out
                .mul(&weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            (out, grads.get(qkv.as_tensor()).unwrap().clone())
        };
        let ((out, grad), (out_all, grad_all)) = (run(false), run(true));
        assert!(max_abs_diff(&out, &out_all) < 1e-5, "output");
        let g_max = max_abs_diff(&grad_all, &grad_all.zeros_like().unwrap());
        let g_diff = max_abs_diff(&grad, &grad_all);
        assert!(
            g_diff < 1e-5 * g_max.max(1.0),
            "gradient: {g_diff} of {g_max}"
        );
        // The dropped keys' rows of dk and dv: exactly 0.
        let g = grad.to_vec3::<f32>().unwrap();
        for row in g.iter().flat_map(|s| s.iter().enumerate()) {
            let (t, v) = row;
            if t % tokens >= tokens - queries {
                assert!(v[c..].iter().all(|&x| x == 0.0), "key {t}");
            }
        }
        assert!(g.iter().flatten().any(|v| v[c..].iter().any(|&x| x != 0.0)));
    }

    /// The parallel gather of the live keys from a slice of the packed projection, and the
    /// packed gradient with the dropped keys' rows 0, equal candle's `index_select` and
    /// `index_add` + `cat` bit for bit; a gradient of the wrong shape is refused.
    #[test]
    fn gathers_and_scatters_like_index_select_and_index_add() {
        let dev = Device::Cpu;
        let (b, steps, tokens, queries, heads, d) = (2, 3, 7, 3, 2, 8);
        let (n, c) = (steps * tokens, heads * d);
        let (keep, bias) = trunk_mask(b, steps, tokens, queries);
        let qkv = Tensor::from_vec(ramp(b * n * 3 * c, 5, 1.0), (b, n, 3 * c), &dev).unwrap();
        let (q, k) = (qkv.narrow(2, 0, c).unwrap(), qkv.narrow(2, c, c).unwrap());
        let live = LiveKeys::find(&q, &k, heads, 0.25, (Some(&keep), Some(&bias)))
            .unwrap()
            .expect("dead keys");
        let m = steps * (tokens - queries);
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        let gathered = live.select(&k).unwrap();
        let expected = k
            .contiguous()
            .unwrap()
            .index_select(&live.index(&dev).unwrap(), 1)
            .unwrap();
        assert_eq!(gathered.dims(), &[b, m, c]);
        assert_eq!(bits(&gathered), bits(&expected));

        let dq = Tensor::from_vec(ramp(b * n * c, 6, 1.0), (b, n, c), &dev).unwrap();
        let dk = Tensor::from_vec(ramp(b * m * c, 7, 1.0), (b, m, c), &dev).unwrap();
        let dv = Tensor::from_vec(ramp(b * m * c, 8, 1.0), (b, m, c), &dev).unwrap();
        let scatter = |g: &Tensor| {
            Tensor::zeros((b, n, c), g.dtype(), &dev)
                .unwrap()
                .index_add(&live.index(&dev).unwrap(), g, 1)
                .unwrap()
        };
        let expected = Tensor::cat(&[dq.clone(), scatter(&dk), scatter(&dv)], 2).unwrap();
        let packed = live.packed_grad(&dq, &dk, &dv).unwrap();
        assert_eq!(packed.dims(), &[b, n, 3 * c]);
        assert_eq!(bits(&packed), bits(&expected));
        let err = live.packed_grad(&dq, &dq, &dv).unwrap_err().to_string();
        assert!(err.contains("live keys: gradients"), "{err}");
    }

    /// No dead column, or a row whose bound fails (a query so large that a masked score could
    /// come within 88 of the kept ones), and nothing is dropped.
    #[test]
    fn keeps_every_key_unless_it_can_prove_the_dropped_ones_zero() {
        let dev = Device::Cpu;
        let (b, steps, tokens, queries, heads, d) = (1, 2, 6, 2, 1, 16);
        let n = steps * tokens;
        let (keep, bias) = trunk_mask(b, steps, tokens, queries);
        let q = Tensor::from_vec(ramp(n * d, 1, 1.0), (1, n, d), &dev).unwrap();
        let k = Tensor::from_vec(ramp(n * d, 2, 1.0), (1, n, d), &dev).unwrap();
        let found = |q: &Tensor, bias: &Tensor| {
            LiveKeys::find(q, &k, heads, 0.25, (Some(&keep), Some(bias)))
                .unwrap()
                .is_some()
        };
        assert!(found(&q, &bias));
        assert!(!found(&(&q * 1e4).unwrap(), &bias), "huge queries");
        let plain = (keep.ones_like().unwrap() - &keep)
            .unwrap()
            .affine(-1e4, 0.0)
            .unwrap();
        assert!(!found(&q, &plain), "only the causal mask");
    }
}
