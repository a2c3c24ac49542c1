//! The perceiver resampler's cross-attention, from `m` latents to `n` media rows and the
//! latents themselves, as one autograd node for training on the CPU in f32, with the
//! key/value projection absorbed into the queries and the outputs.
//!
//! Built from its layers, each layer projects every key row to keys and values,
//! `[LN(f + p); l] W^T` with `W = [W_k; W_v]` `(2 inner, d)`: for GR-1, 205 rows a frame times
//! 768 x 1024, against 9 queries. With the rows `y_t`, the queries `q_h` of head `h` and its
//! slices `W_k,h`, `W_v,h` `(dh, d)` of the projection, the attention is
//!
//! ```text
//! s_h(i, t) = scale q_h(i) · (W_k,h y_t) = q'_h(i) · y_t,   q'_h = scale q_h W_k,h  (m, d)
//! out_h(i)  = Σ_t p_h(i, t) W_v,h y_t = W_v,h z_h(i),        z_h  = p_h Y           (m, d)
//! ```
//!
//! so the `(heads m) x d` matrices `Q'` and `Z` stand in for the `(n + m) x 2 inner` keys and
//! values: for GR-1 (4 heads of 128, 9 latents, 196 patches of 768), 18 M multiply-adds a
//! frame instead of 161 M forward, and 37 M instead of the weight gradient's 161 M over all
//! rows backward. The backward pass, with `G_h` the output's gradient of head `h`:
//!
//! ```text
//! dZ_h = G_h W_v,h,   dW_v,h = Σ_frames G_h^T Z_h,   dP = dZ Y^T,   dS = P ⊙ (dP - rowsum(P ⊙ dP)),
//! dQ' = dS Y,   dY = P^T dZ + dS^T Q',   dq_h = scale dQ'_h W_k,h^T,   dW_k,h = scale Σ_frames q_h^T dQ'_h,
//! ```
//!
//! and `dY` of the media rows goes through LayerNorm's backward pass, summed over the rows,
//! into `dγ = Σ_r dy_r ⊙ x̂_r`, `dβ = Σ_r dy_r` and the one vector `p`:
//! `dp = Σ_r rstd_r (γ ⊙ dy_r - mean(γ ⊙ dy_r) - x̂_r mean(γ ⊙ dy_r ⊙ x̂_r))` (`dY` of the
//! latent rows is the latents' gradient). The rows `Y` are the ones the layers project, from
//! the same kernel; the products run in another order, so the output and gradients agree with
//! the layers' to float rounding (tested in gr1-encoders). Inference keeps the layers.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::block::Norm;
use crate::gemm::{f32_data, product, product_on, slice, Operand};
use crate::math;
use crate::util::{filled, Pending};
use crate::Kernels;

mod frames;

/// The arguments of [`crate::media_attention`]: `attention(q, to_kv([norm(features + pos);
/// latents]))` before `to_out`, `(b, m, inner)`.
#[derive(Debug, Clone, Copy)]
pub struct MediaAttention<'a> {
    /// The frozen media features `(b, n, d)`, without the media embedding.
    pub features: &'a Tensor,
    /// The media embedding: one `d` vector added to every media row.
    pub pos: &'a Tensor,
    /// `norm_media`.
    pub norm: Norm<'a>,
    /// The latents `(b, m, d)`, already normalised (`norm_latents`).
    pub latents: &'a Tensor,
    /// The unscaled queries `(b, m, inner)` (`to_q` of the latents).
    pub q: &'a Tensor,
    /// `to_kv`'s weight `(2 inner, d)` (no bias).
    pub to_kv: &'a Tensor,
    /// Attention heads.
    pub heads: usize,
    /// Score scale.
    pub scale: f64,
}

/// [`crate::media_attention`]: the node where it fits (gr1's kernels on f32 CPU tensors, frozen
/// features and something tracking a gradient), None otherwise.
pub(crate) fn media_attention(k: Kernels, a: &MediaAttention<'_>) -> Option<Result<Tensor>> {
    node_fits(k, a).then(|| apply_node(a))
}

/// Whether the node applies: gr1's kernels on f32 CPU tensors, frozen features, something
/// that tracks a gradient, one `pos` vector, `to_kv` `(2 inner, d)`, `q` `(b, m, inner)` and
/// whole heads.
fn node_fits(k: Kernels, a: &MediaAttention<'_>) -> bool {
    let MediaAttention {
        features,
        pos,
        norm,
        latents,
        q,
        to_kv: w,
        heads,
        ..
    } = *a;
    let (Ok((b, n, d)), Ok((lb, m, ld)), Ok((o, wd))) =
        (features.dims3(), latents.dims3(), w.dims2())
    else {
        return false;
    };
    let params = [pos, norm.weight, norm.bias, w, latents];
    k.apply_to(&[features, pos, norm.weight, norm.bias, w, latents, q])
        && !features.track_op()
        && params.iter().any(|t| t.track_op())
        && lb == b
        && n > 0
        && ld == d
        && wd == d
        && pos.elem_count() == d
        && norm.weight.dims() == [d]
        && norm.bias.dims() == [d]
        && q.dims() == [b, m, o / 2]
        && o % 2 == 0
        && heads > 0
        && (o / 2) % heads == 0
}

/// The key rows `y = [LN(f + p); l]` per batch element, `(b, n + m, d)`, with the normalised
/// media rows `x̂` `(b, n, d)` and their reciprocal deviations `(b, n)`:
/// `features` `fd` `(b, n, d)`, `latents` `ld` `(b, m, d)`.
fn normalise_media(
    fd: &[f32],
    ld: &[f32],
    pos_v: &[f32],
    (gamma, beta): (&[f32], &[f32]),
    eps: f32,
    (b, n, m, d): (usize, usize, usize, usize),
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let rows = n + m;
    let mut rstd = crate::util::unwritten(b * n);
    let mut xhat = crate::util::unwritten(b * n * d);
    let y = filled(b * rows * d, |y| {
        y.par_chunks_mut(rows * d)
            .zip(xhat.par_chunks_mut((n * d).max(1)))
            .zip(rstd.par_chunks_mut(n.max(1)))
            .enumerate()
            .for_each(|(bi, ((yb, xm), rb))| {
                let (ym, yl) = yb.split_at_mut(n * d);
                math::layer_norm_rows_shifted(
                    &fd[bi * n * d..(bi + 1) * n * d],
                    pos_v,
                    (gamma, beta),
                    ym,
                    xm,
                    rb,
                    eps,
                );
                for (o, &v) in yl.iter_mut().zip(&ld[bi * m * d..(bi + 1) * m * d]) {
                    o.write(v);
                }
            });
    });
    // SAFETY: the kernel wrote every media row's x̂ and rstd.
    unsafe {
        (
            y,
            crate::util::assume_written(xhat),
            crate::util::assume_written(rstd),
        )
    }
}

/// The contiguous f32 values of a small tensor.
fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.detach().flatten_all()?.to_vec1::<f32>()
}

fn msg(what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "media attention: {what} is not a contiguous f32 CPU tensor"
    ))
}

/// The sizes of one node: `b` frames, `n` media rows, `m` latents, width `d`, `heads` of
/// `dh` channels.
#[derive(Clone, Copy)]
struct Dims {
    b: usize,
    n: usize,
    m: usize,
    d: usize,
    heads: usize,
    dh: usize,
}

impl Dims {
    /// Key rows a frame.
    fn rows(&self) -> usize {
        self.n + self.m
    }

    /// Head-queries a frame, `heads * m`.
    fn hq(&self) -> usize {
        self.heads * self.m
    }

    fn inner(&self) -> usize {
        self.heads * self.dh
    }
}

/// Columns `h dh .. (h + 1) dh` of a `(rows x inner)` matrix, as a contiguous `(rows x dh)`.
fn head_columns(x: &[f32], dims: &Dims, h: usize) -> Vec<f32> {
    let (inner, dh) = (dims.inner(), dims.dh);
    x.chunks_exact(inner)
        .flat_map(|row| &row[h * dh..(h + 1) * dh])
        .copied()
        .collect()
}

/// Writes a `(rows x dh)` head's values into columns `h dh ..` of a `(rows x inner)` matrix.
fn set_head_columns(x: &mut [f32], dims: &Dims, h: usize, head: &[f32]) {
    let (inner, dh) = (dims.inner(), dims.dh);
    x.chunks_exact_mut(inner)
        .zip(head.chunks_exact(dh))
        .for_each(|(row, v)| row[h * dh..(h + 1) * dh].copy_from_slice(v));
}

/// Per head, the `(b m x d)` rows of a `(b, m, heads, d)` layout (row `j = i heads + h` of a
/// frame is head `h` of latent `i`), and back.
fn head_rows(x: &[f32], dims: &Dims, h: usize) -> Vec<f32> {
    x.chunks_exact(dims.d)
        .skip(h)
        .step_by(dims.heads)
        .flatten()
        .copied()
        .collect()
}

fn set_head_rows(x: &mut [f32], dims: &Dims, h: usize, rows: &[f32]) {
    x.chunks_exact_mut(dims.d)
        .skip(h)
        .step_by(dims.heads)
        .zip(rows.chunks_exact(dims.d))
        .for_each(|(o, r)| o.copy_from_slice(r));
}

/// Row-wise softmax of a `(rows x cols)` matrix in place.
fn softmax_rows(s: &mut [f32], cols: usize) {
    for row in s.chunks_exact_mut(cols) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for v in row.iter_mut() {
            *v = (*v - max).exp();
            sum += *v;
        }
        let inv = 1.0 / sum;
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

fn apply_node(a: &MediaAttention<'_>) -> Result<Tensor> {
    let MediaAttention {
        features,
        pos,
        norm,
        latents,
        q,
        to_kv,
        heads,
        scale,
    } = *a;
    let scale = scale as f32;
    let features = features.detach().contiguous()?;
    let latents_in = latents.contiguous()?;
    let q_in = q.contiguous()?;
    let (b, n, d) = features.dims3()?;
    let m = latents_in.dims3()?.1;
    let o = to_kv.dims2()?.0;
    let dims = Dims {
        b,
        n,
        m,
        d,
        heads,
        dh: o / 2 / heads,
    };
    let (gamma, beta) = (values(norm.weight)?, values(norm.bias)?);
    let (pos_v, w) = (values(pos)?, values(to_kv)?);
    let (fs, fa, fb) = f32_data(&features).ok_or_else(|| msg("features"))?;
    let lat = latents_in.detach();
    let (ls, la, lb) = f32_data(&lat).ok_or_else(|| msg("latents"))?;
    let qd = q_in.detach();
    let (qs, qa, qb) = f32_data(&qd).ok_or_else(|| msg("queries"))?;
    let (fd, ld, qv) = (slice(&fs, fa, fb), slice(&ls, la, lb), slice(&qs, qa, qb));
    let (y, xhat, rstd) = normalise_media(
        fd,
        ld,
        &pos_v,
        (&gamma, &beta),
        norm.eps as f32,
        (b, n, m, d),
    );
    let fast = frames::applies(d);
    let (forward, out) = if fast {
        frames::forward(&dims, &y, qv, &w, scale)
    } else {
        let forward = Forward::new(&dims, &y, qv, &w, scale);
        let out = forward.output(&dims, &w);
        (forward, out)
    };
    let packed = Tensor::cat(
        &[
            pos.flatten_all()?,
            norm.weight.flatten_all()?,
            norm.bias.flatten_all()?,
            to_kv.flatten_all()?,
        ],
        0,
    )?;
    let node = MediaAttentionNode {
        dims,
        scale,
        fast,
        y,
        xhat,
        rstd,
        forward,
        out: Pending::values(out, (b, m, dims.inner())),
    };
    packed.apply_op3_arc(&latents_in, &q_in, Arc::new(Box::new(node)))
}

/// What the forward pass keeps: `Q'`, `P` and `Z`, per frame, latent and head.
pub(crate) struct Forward {
    /// `(b, m, heads, d)`.
    pub(crate) q_abs: Vec<f32>,
    /// `(b, m, heads, n + m)`.
    pub(crate) p: Vec<f32>,
    /// `(b, m, heads, d)`.
    pub(crate) z: Vec<f32>,
}

impl Forward {
    fn new(dims: &Dims, y: &[f32], q: &[f32], w: &[f32], scale: f32) -> Self {
        let Dims { b, m, d, dh, .. } = *dims;
        let (rows, hq) = (dims.rows(), dims.hq());
        // Q'_h = scale q_h W_k,h over all frames at once: (b m x dh) (dh x d).
        let mut q_abs = vec![0f32; b * hq * d];
        for h in 0..dims.heads {
            let qh = head_columns(q, dims, h);
            let wk = &w[h * dh * d..(h + 1) * dh * d];
            let mut qa = product(Operand::plain(&qh), Operand::plain(wk), b * m, d, dh);
            qa.iter_mut().for_each(|v| *v *= scale);
            set_head_rows(&mut q_abs, dims, h, &qa);
        }
        // Per frame: S = Q' Y^T, P = softmax(S), Z = P Y.
        let mut p = vec![0f32; b * hq * rows];
        let mut z = vec![0f32; b * hq * d];
        p.par_chunks_mut(hq * rows)
            .zip(z.par_chunks_mut(hq * d))
            .enumerate()
            .for_each(|(bi, (pb, zb))| {
                let yb = &y[bi * rows * d..(bi + 1) * rows * d];
                let qb = &q_abs[bi * hq * d..(bi + 1) * hq * d];
                let s = product_on(Operand::plain(qb), Operand::t(yb), (hq, rows, d), 1);
                pb.copy_from_slice(&s);
                softmax_rows(pb, rows);
                let zv = product_on(Operand::plain(pb), Operand::plain(yb), (hq, d, rows), 1);
                zb.copy_from_slice(&zv);
            });
        Self { q_abs, p, z }
    }

    /// `out_h = Z_h W_v,h^T`, `(b, m, inner)`.
    fn output(&self, dims: &Dims, w: &[f32]) -> Vec<f32> {
        let Dims { b, m, d, dh, .. } = *dims;
        let inner = dims.inner();
        let mut out = vec![0f32; b * m * inner];
        for h in 0..dims.heads {
            let zh = head_rows(&self.z, dims, h);
            let wv = &w[(inner + h * dh) * d..(inner + (h + 1) * dh) * d];
            let oh = product(Operand::plain(&zh), Operand::t(wv), b * m, dh, d);
            set_head_columns(&mut out, dims, h, &oh);
        }
        out
    }
}

/// The node over the packed `[p, γ, β, W]`, the normalised latents and the queries.
struct MediaAttentionNode {
    dims: Dims,
    scale: f32,
    /// `(b, n + m, d)`: the key rows.
    y: Vec<f32>,
    /// `(b, n, d)`: the normalised media rows.
    xhat: Vec<f32>,
    /// `(b, n)`.
    rstd: Vec<f32>,
    forward: Forward,
    /// Whether the products run per frame as head products ([`frames`]).
    fast: bool,
    out: Pending,
}

/// One frame's share of the LayerNorm sums: `Σ_r dy_r ⊙ x̂_r`, `Σ_r dy_r`, and `p`'s
/// gradient `Σ_r rstd_r (γ ⊙ dy_r - a_r - c_r x̂_r)`.
struct NormSums {
    dgamma: Vec<f32>,
    dbeta: Vec<f32>,
    dpos: Vec<f32>,
}

impl NormSums {
    fn zeros(d: usize) -> Self {
        Self {
            dgamma: vec![0f32; d],
            dbeta: vec![0f32; d],
            dpos: vec![0f32; d],
        }
    }

    /// Adds media row `r`: its gradient `dy_r`, `x̂_r` and `rstd_r`. The row's two means are
    /// summed in 16 lanes, then across them (so that the loop vectorises).
    fn add_row(&mut self, dyr: &[f32], xr: &[f32], gamma: &[f32], rstd: f32) {
        const L: usize = 16;
        let (mut a, mut c) = ([0f32; L], [0f32; L]);
        let lanes = gamma
            .chunks_exact(L)
            .zip(dyr.chunks_exact(L))
            .zip(xr.chunks_exact(L));
        for ((g, y), x) in lanes {
            for l in 0..L {
                let gdy = g[l] * y[l];
                a[l] += gdy;
                c[l] += gdy * x[l];
            }
        }
        let (mut a, mut c): (f32, f32) = (a.iter().sum(), c.iter().sum());
        let tail = dyr.len() / L * L;
        for ((g, y), x) in gamma[tail..].iter().zip(&dyr[tail..]).zip(&xr[tail..]) {
            a += g * y;
            c += g * y * x;
        }
        let inv_d = 1.0 / dyr.len() as f32;
        let (a, c) = (a * inv_d, c * inv_d);
        let sums = self
            .dgamma
            .iter_mut()
            .zip(self.dbeta.iter_mut())
            .zip(self.dpos.iter_mut());
        for ((((dg, db), dp), (&y, &x)), &g) in sums.zip(dyr.iter().zip(xr)).zip(gamma) {
            *dg += y * x;
            *db += y;
            *dp += rstd * (g * y - a - c * x);
        }
    }

    fn add(&mut self, other: &Self) {
        for (a, b) in [
            (&mut self.dgamma, &other.dgamma),
            (&mut self.dbeta, &other.dbeta),
            (&mut self.dpos, &other.dpos),
        ] {
            a.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        }
    }
}

impl MediaAttentionNode {
    /// `(d[p, γ, β, W], dlatents, dq)` for the output's gradient `grad` `(b, m, inner)`.
    fn grads(
        &self,
        packed: &Tensor,
        q: &Tensor,
        grad: &Tensor,
    ) -> Result<(Vec<f32>, Vec<f32>, Vec<f32>)> {
        let dims = self.dims;
        let Dims { b, m, d, .. } = dims;
        let inner = dims.inner();
        let pk = values(packed)?;
        let (gamma, w) = (&pk[d..2 * d], &pk[3 * d..]);
        let g = grad.detach().contiguous()?;
        let qd = q.detach().contiguous()?;
        let (gs, ga, gb) = f32_data(&g).ok_or_else(|| msg("gradient"))?;
        let (qs, qa, qb) = f32_data(&qd).ok_or_else(|| msg("queries"))?;
        let (gd, qv) = (slice(&gs, ga, gb), slice(&qs, qa, qb));
        if gd.len() != b * m * inner || w.len() != 2 * inner * d {
            candle_core::bail!("media attention backward: gradient {:?}", g.dims())
        }
        let grads = if self.fast {
            let kept = (&self.y[..], &self.xhat[..], &self.rstd[..]);
            frames::backward(&dims, kept, &self.forward, (gd, qv), (w, gamma), self.scale)
        } else {
            self.gemm_backward((gd, qv), w, gamma)
        };
        let frames::Grads { dw, dlat, dq, sums } = grads;
        let mut dpacked = sums.dpos;
        dpacked.extend_from_slice(&sums.dgamma);
        dpacked.extend_from_slice(&sums.dbeta);
        dpacked.extend_from_slice(&dw);
        Ok((dpacked, dlat, dq))
    }

    /// The backward pass with the `gemm` crate's products over all frames per head, and per
    /// frame.
    fn gemm_backward(&self, (gd, qv): (&[f32], &[f32]), w: &[f32], gamma: &[f32]) -> frames::Grads {
        let dims = self.dims;
        let Dims { b, n, m, d, dh, .. } = dims;
        let (rows, hq, inner) = (dims.rows(), dims.hq(), dims.inner());
        let fwd = &self.forward;
        let mut dw = vec![0f32; 2 * inner * d];
        // dZ_h = G_h W_v,h and dW_v,h = G_h^T Z_h over all frames.
        let mut dz = vec![0f32; b * hq * d];
        for h in 0..dims.heads {
            let gh = head_columns(gd, &dims, h);
            let wv = &w[(inner + h * dh) * d..(inner + (h + 1) * dh) * d];
            let dzh = product(Operand::plain(&gh), Operand::plain(wv), b * m, d, dh);
            set_head_rows(&mut dz, &dims, h, &dzh);
            let zh = head_rows(&fwd.z, &dims, h);
            let dwv = product(Operand::t(&gh), Operand::plain(&zh), dh, d, b * m);
            dw[(inner + h * dh) * d..(inner + (h + 1) * dh) * d].copy_from_slice(&dwv);
        }
        // Per frame: dP, dS, dQ', dY and LayerNorm's sums; the latents' rows of dY.
        let mut dq_abs = vec![0f32; b * hq * d];
        let mut dlat = vec![0f32; b * m * d];
        let sums: Vec<NormSums> = dq_abs
            .par_chunks_mut(hq * d)
            .zip(dlat.par_chunks_mut(m * d))
            .enumerate()
            .map(|(bi, (dqb, dlb))| {
                let yb = &self.y[bi * rows * d..(bi + 1) * rows * d];
                let pb = &fwd.p[bi * hq * rows..(bi + 1) * hq * rows];
                let dzb = &dz[bi * hq * d..(bi + 1) * hq * d];
                let qab = &fwd.q_abs[bi * hq * d..(bi + 1) * hq * d];
                let mut ds = product_on(Operand::plain(dzb), Operand::t(yb), (hq, rows, d), 1);
                for (dsr, pr) in ds.chunks_exact_mut(rows).zip(pb.chunks_exact(rows)) {
                    let dot: f32 = dsr.iter().zip(pr).map(|(a, b)| a * b).sum();
                    dsr.iter_mut()
                        .zip(pr)
                        .for_each(|(v, &p)| *v = p * (*v - dot));
                }
                let dqa = product_on(Operand::plain(&ds), Operand::plain(yb), (hq, d, rows), 1);
                dqb.copy_from_slice(&dqa);
                // dY = [P; dS]^T [dZ; Q'] in one product over 2 heads m.
                let mut lhs = Vec::with_capacity(2 * hq * rows);
                lhs.extend_from_slice(pb);
                lhs.extend_from_slice(&ds);
                let mut rhs = Vec::with_capacity(2 * hq * d);
                rhs.extend_from_slice(dzb);
                rhs.extend_from_slice(qab);
                let dy = product_on(Operand::t(&lhs), Operand::plain(&rhs), (rows, d, 2 * hq), 1);
                dlb.copy_from_slice(&dy[n * d..]);
                let mut s = NormSums::zeros(d);
                for r in 0..n {
                    let xr = &self.xhat[(bi * n + r) * d..(bi * n + r + 1) * d];
                    let rs = self.rstd[bi * n + r];
                    s.add_row(&dy[r * d..(r + 1) * d], xr, gamma, rs);
                }
                s
            })
            .collect();
        let mut total = NormSums::zeros(d);
        sums.iter().for_each(|s| total.add(s));
        // dq_h = scale dQ'_h W_k,h^T and dW_k,h = scale q_h^T dQ'_h over all frames.
        let mut dq = vec![0f32; b * m * inner];
        for h in 0..dims.heads {
            let wk = &w[h * dh * d..(h + 1) * dh * d];
            let dqh_abs = head_rows(&dq_abs, &dims, h);
            let mut dqh = product(Operand::plain(&dqh_abs), Operand::t(wk), b * m, dh, d);
            dqh.iter_mut().for_each(|v| *v *= self.scale);
            set_head_columns(&mut dq, &dims, h, &dqh);
            let qh = head_columns(qv, &dims, h);
            let mut dwk = product(Operand::t(&qh), Operand::plain(&dqh_abs), dh, d, b * m);
            dwk.iter_mut().for_each(|v| *v *= self.scale);
            dw[h * dh * d..(h + 1) * dh * d].copy_from_slice(&dwk);
        }
        frames::Grads {
            dw,
            dlat,
            dq,
            sums: total,
        }
    }
}

impl CustomOp3 for MediaAttentionNode {
    fn name(&self) -> &'static str {
        "gr1-media-attention"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.out.take("media attention")
    }

    fn bwd(
        &self,
        packed: &Tensor,
        latents: &Tensor,
        q: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dpacked, dlat, dq) = self.grads(packed, q, grad)?;
        let dev = grad.device();
        Ok((
            packed
                .track_op()
                .then(|| Tensor::from_vec(dpacked, packed.dims(), dev))
                .transpose()?,
            latents
                .track_op()
                .then(|| Tensor::from_vec(dlat, latents.dims(), dev))
                .transpose()?,
            q.track_op()
                .then(|| Tensor::from_vec(dq, q.dims(), dev))
                .transpose()?,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The per-frame head products take widths of whole vectors on AVX-512 CPUs only; the
    /// node's agreement with the layers is tested in gr1-encoders (`perceiver`).
    #[test]
    fn frames_take_whole_vectors_on_avx512() {
        assert!(!frames::applies(37));
        assert_eq!(frames::applies(48), crate::head_products::available());
    }
}
