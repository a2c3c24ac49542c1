//! The perceiver resampler's key/value projection, `kv = [LN(f + p); l] W^T`, as one autograd
//! node for training on the CPU in f32: `f` the frozen image features `(b, n, d)`, `p`
//! `media_pos_emb`, one vector added to every patch, `LN` the layer's `norm_media`, `l` the
//! normalised latents `(b, m, d)`, `W` `to_kv` `(2 inner, d)`, no bias.
//!
//! Built from its layers, the backward pass of this projection computes the gradient of every
//! normalised media row, `G W` (as many multiply-adds as the projection itself), runs
//! LayerNorm's backward pass over all of them, and lets candle zero-fill and add media-sized
//! gradients at the concatenation and at the broadcast of `p`, only to sum them all into the
//! gradient of one vector, `p`. The features are frozen, so nothing else needs those rows.
//! With `x̂_r` the normalised row `r`, `rstd_r` its reciprocal deviation, `g_r` its gradient
//! and `kv_r` its output, LayerNorm's backward pass summed over the rows is
//!
//! ```text
//! dp = Σ_r rstd_r (γ ⊙ W^T g_r - a_r - c_r x̂_r),
//! a_r = g_r · (W γ) / d,    c_r = g_r · W (γ ⊙ x̂_r) / d = g_r · (kv_r - W β) / d,
//! ```
//!
//! so `dp = γ ⊙ W^T (Σ_r rstd_r g_r) - Σ_r rstd_r a_r - Σ_r rstd_r c_r x̂_r`: matrix-vector
//! products and per-row dot products instead of a matrix product. The weight gradients come
//! from one product `M = G^T X̂` over the media rows: `dW = M diag(γ) + (Σ_r g_r) β^T` (plus
//! the latents' `G^T l`), `dγ_i = Σ_j W_ji M_ji`, `dβ = W^T Σ_r g_r`. The forward pass is the
//! layers' own kernels in their order, so the output is the same bit for bit; the gradients
//! agree with the layers' to float rounding (tests below).

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::kernels::gemm::{f32_data, linear_values, product, row_sum_product, slice, Operand};
use crate::kernels::{filled, math, Pending};
use crate::{LayerNorm, Linear};

/// `to_kv([norm_media(features + pos); latents])`, `(b, n + m, 2 inner)`: `features`
/// `(b, n, d)`, `pos` `d` values broadcast to every row (or None when `features` already holds
/// it), `latents` `(b, m, d)` (already normalised). In training on the CPU in f32, with frozen
/// features and one `pos` vector, one node with the backward pass above; otherwise the layers.
pub fn media_latent_kv(
    features: &Tensor,
    pos: Option<&Tensor>,
    norm_media: &LayerNorm,
    latents: &Tensor,
    to_kv: &Linear,
) -> Result<Tensor> {
    if let Some(pos) = pos.filter(|p| node_applies(features, p, norm_media, latents, to_kv)) {
        return apply_node(features, pos, norm_media, latents, to_kv);
    }
    let media = match pos {
        Some(p) => features.broadcast_add(p)?,
        None => features.clone(),
    };
    let media = norm_media.forward(&media)?;
    to_kv.forward(&Tensor::cat(&[&media, latents], 1)?)
}

fn node_applies(
    features: &Tensor,
    pos: &Tensor,
    norm: &LayerNorm,
    latents: &Tensor,
    to_kv: &Linear,
) -> bool {
    let w = to_kv.weight();
    let params = [pos, norm.weight(), norm.bias(), w, latents];
    let (Ok((b, _, d)), Ok((lb, _, ld)), Ok((_, wd))) =
        (features.dims3(), latents.dims3(), w.dims2())
    else {
        return false;
    };
    crate::kernels::fast_f32_cpu(&[features, pos, norm.weight(), norm.bias(), w, latents])
        && !features.track_op()
        && params.iter().any(|t| t.track_op())
        && to_kv.bias().is_none()
        && lb == b
        && features.dim(1).is_ok_and(|n| n > 0)
        && ld == d
        && wd == d
        && pos.elem_count() == d
        && norm.weight().dims() == [d]
        && norm.bias().dims() == [d]
}

/// The contiguous f32 values of a small tensor.
fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.detach().flatten_all()?.to_vec1::<f32>()
}

fn apply_node(
    features: &Tensor,
    pos: &Tensor,
    norm: &LayerNorm,
    latents: &Tensor,
    to_kv: &Linear,
) -> Result<Tensor> {
    let features = features.detach().contiguous()?;
    let latents_in = latents.contiguous()?;
    let (b, n, d) = features.dims3()?;
    let m = latents_in.dims3()?.1;
    let (gamma, beta) = (values(norm.weight())?, values(norm.bias())?);
    let pos_v = values(pos)?;
    let eps = norm.eps() as f32;
    let rows = n + m;
    let (fs, fa, fb) = f32_data(&features).ok_or_else(|| msg("features"))?;
    let fd = slice(&fs, fa, fb);
    let lat = latents_in.detach();
    let (ls, la, lb) = f32_data(&lat).ok_or_else(|| msg("latents"))?;
    let ld = slice(&ls, la, lb);
    // y: the projection's input, [LN(f + p); l] per batch element; x̂ the normalised media
    // rows with zero rows where the latents sit (so that one product over all rows gives M).
    let mut rstd = vec![0f32; b * n];
    let mut xhat = vec![0f32; b * rows * d];
    let y = filled(b * rows * d, |y| {
        y.par_chunks_mut(rows * d)
            .zip(xhat.par_chunks_mut(rows * d))
            .zip(rstd.par_chunks_mut(n.max(1)))
            .enumerate()
            .for_each(|(bi, ((yb, xb), rb))| {
                let (ym, yl) = yb.split_at_mut(n * d);
                let xm = &mut xb[..n * d];
                // SAFETY: f32 and MaybeUninit<f32> share a layout; the kernel writes all.
                let (xm, rb) = unsafe {
                    (
                        &mut *(xm as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]),
                        &mut *(rb as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]),
                    )
                };
                math::layer_norm_rows_shifted(
                    &fd[bi * n * d..(bi + 1) * n * d],
                    &pos_v,
                    (&gamma, &beta),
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
    let y = Tensor::from_vec(y, (b, rows, d), features.device())?;
    let (kv, kv_shape) = linear_values(&y, to_kv.weight(), None, true)?;
    let packed = Tensor::cat(
        &[
            norm.weight().flatten_all()?,
            norm.bias().flatten_all()?,
            to_kv.weight().flatten_all()?,
        ],
        0,
    )?;
    let node = MediaKvNode {
        dims: (b, n, m, d, to_kv.weight().dims2()?.0),
        xhat,
        rstd,
        out: Pending::values(kv, kv_shape),
    };
    pos.flatten_all()?
        .apply_op3_arc(&packed, &latents_in, Arc::new(Box::new(node)))
}

fn msg(what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!(
        "media kv: {what} is not a contiguous f32 CPU tensor"
    ))
}

/// The node over `pos` `(d)`, the packed `[γ, β, W]` and the latents; it keeps the normalised
/// media rows (zero rows for the latents) and their reciprocal deviations.
struct MediaKvNode {
    /// `(b, n, m, d, 2 inner)`.
    dims: (usize, usize, usize, usize, usize),
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    out: Pending,
}

/// Per batch element: `Σ_r g_r`, `Σ_r rstd_r g_r`, `Σ_r rstd_r a_r`, `Σ_r rstd_r c_r x̂_r`.
struct RowSums {
    g: Vec<f32>,
    rstd_g: Vec<f32>,
    a: f32,
    cx: Vec<f32>,
}

impl MediaKvNode {
    /// `(dpos, [dγ, dβ, dW] packed, dlatents)` for the output's gradient `grad`.
    fn grads(
        &self,
        packed: &Tensor,
        latents: &Tensor,
        kv: &Tensor,
        grad: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, n, m, d, o) = self.dims;
        let rows = n + m;
        let p = values(packed)?;
        let (gamma, beta, w) = (&p[..d], &p[d..2 * d], &p[2 * d..]);
        let g = grad.detach().contiguous()?;
        let (kv, lat) = (kv.detach().contiguous()?, latents.detach().contiguous()?);
        let (gs, ga, gb) = f32_data(&g).ok_or_else(|| msg("gradient"))?;
        let (ks, ka, kb) = f32_data(&kv).ok_or_else(|| msg("output"))?;
        let (ls, la, lb) = f32_data(&lat).ok_or_else(|| msg("latents"))?;
        let (gd, kd, ld) = (slice(&gs, ga, gb), slice(&ks, ka, kb), slice(&ls, la, lb));
        if gd.len() != b * rows * o || kd.len() != gd.len() || w.len() != o * d {
            candle_core::bail!("media kv backward: gradient {:?}", g.dims())
        }
        // W γ and W β, (o).
        let w_times = |v: &[f32]| -> Vec<f32> {
            w.chunks_exact(d)
                .map(|row| row.iter().zip(v).map(|(a, b)| a * b).sum())
                .collect()
        };
        let (w_gamma, w_beta) = (w_times(gamma), w_times(beta));
        // M = G^T X̂ over all rows (the latents' rows of X̂ are zero), (o x d).
        let mm = row_sum_product(gd, &self.xhat, (o, d, b * rows));
        // The latents' rows of G, (b m x o): their part of dW and their own gradient.
        let mut gl = Vec::with_capacity(b * m * o);
        for bi in 0..b {
            gl.extend_from_slice(&gd[(bi * rows + n) * o..(bi + 1) * rows * o]);
        }
        let dw_lat = product(Operand::t(&gl), Operand::plain(ld), o, d, b * m);
        let dlat = product(Operand::plain(&gl), Operand::plain(w), b * m, d, o);
        // The row sums, per batch element in parallel, added in batch order.
        let inv_d = 1.0 / d as f32;
        let partial: Vec<RowSums> = (0..b)
            .into_par_iter()
            .map(|bi| {
                let mut s = RowSums {
                    g: vec![0f32; o],
                    rstd_g: vec![0f32; o],
                    a: 0.0,
                    cx: vec![0f32; d],
                };
                for r in 0..n {
                    let at = (bi * rows + r) * o;
                    let (gr, kr) = (&gd[at..at + o], &kd[at..at + o]);
                    let xr = &self.xhat[(bi * rows + r) * d..(bi * rows + r + 1) * d];
                    let rs = self.rstd[bi * n + r];
                    let (mut a, mut c) = (0f32, 0f32);
                    for j in 0..o {
                        a += gr[j] * w_gamma[j];
                        c += gr[j] * (kr[j] - w_beta[j]);
                        s.g[j] += gr[j];
                        s.rstd_g[j] += rs * gr[j];
                    }
                    s.a += rs * a * inv_d;
                    let rc = rs * c * inv_d;
                    s.cx.iter_mut().zip(xr).for_each(|(t, &x)| *t += rc * x);
                }
                s
            })
            .collect();
        let mut sums = RowSums {
            g: vec![0f32; o],
            rstd_g: vec![0f32; o],
            a: 0.0,
            cx: vec![0f32; d],
        };
        for s in partial {
            sums.g.iter_mut().zip(&s.g).for_each(|(t, v)| *t += v);
            sums.rstd_g
                .iter_mut()
                .zip(&s.rstd_g)
                .for_each(|(t, v)| *t += v);
            sums.a += s.a;
            sums.cx.iter_mut().zip(&s.cx).for_each(|(t, v)| *t += v);
        }
        // dW = M diag(γ) + (Σ g) β^T + G_l^T l; dγ_i = Σ_j W_ji M_ji; dβ = W^T Σ g;
        // dp = γ ⊙ W^T (Σ rstd g) - Σ rstd a - Σ rstd c x̂.
        let mut dw = vec![0f32; o * d];
        let (mut dgamma, mut dbeta, mut wt_rg) = (vec![0f32; d], vec![0f32; d], vec![0f32; d]);
        for j in 0..o {
            let (wr, mr) = (&w[j * d..(j + 1) * d], &mm[j * d..(j + 1) * d]);
            let (gj, rgj) = (sums.g[j], sums.rstd_g[j]);
            let (dwr, lr) = (&mut dw[j * d..(j + 1) * d], &dw_lat[j * d..(j + 1) * d]);
            for i in 0..d {
                dwr[i] = mr[i] * gamma[i] + gj * beta[i] + lr[i];
                dgamma[i] += wr[i] * mr[i];
                dbeta[i] += wr[i] * gj;
                wt_rg[i] += wr[i] * rgj;
            }
        }
        let dpos: Vec<f32> = (0..d)
            .map(|i| gamma[i] * wt_rg[i] - sums.a - sums.cx[i])
            .collect();
        let dev = grad.device();
        let mut dpacked = dgamma;
        dpacked.extend_from_slice(&dbeta);
        dpacked.extend_from_slice(&dw);
        Ok((
            Tensor::from_vec(dpos, d, dev)?,
            Tensor::from_vec(dpacked, packed.dims(), dev)?,
            Tensor::from_vec(dlat, (b, m, d), dev)?,
        ))
    }
}

impl CustomOp3 for MediaKvNode {
    fn name(&self) -> &'static str {
        "gr1-media-kv"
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
        self.out.take("media kv")
    }

    fn bwd(
        &self,
        pos: &Tensor,
        packed: &Tensor,
        latents: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dpos, dpacked, dlat) = self.grads(packed, latents, res, grad)?;
        Ok((
            pos.track_op().then_some(dpos),
            packed.track_op().then_some(dpacked),
            latents.track_op().then_some(dlat),
        ))
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Module, Tensor, Var};

    use super::*;
    use crate::kernels::{set_kernel_set, KernelSet};

    fn data(n: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0) * scale)
            .collect()
    }

    /// The node's output equals the layers' bit for bit, and its gradients of `pos`, the
    /// LayerNorm, `W` and the latents agree with the layers' (LayerNorm node, concatenation,
    /// linear node) to float rounding, on sizes that are not multiples of the vector width.
    #[test]
    fn node_matches_the_layers() -> Result<()> {
        set_kernel_set(KernelSet::Fast);
        let dev = Device::Cpu;
        let (b, n, m, d, o) = (3usize, 23usize, 5usize, 37usize, 26usize);
        let features = Tensor::from_vec(data(b * n * d, 1, 2.0), (b, n, d), &dev)?;
        let pos = Var::from_vec(data(d, 2, 0.5), (1, 1, d), &dev)?;
        let gamma = Var::from_vec(data(d, 3, 0.4).iter().map(|v| v + 1.0).collect(), d, &dev)?;
        let beta = Var::from_vec(data(d, 4, 0.3), d, &dev)?;
        let w = Var::from_vec(data(o * d, 5, 0.3), (o, d), &dev)?;
        let lat = Var::from_vec(data(b * m * d, 6, 1.0), (b, m, d), &dev)?;
        let norm =
            LayerNorm::from_tensors(gamma.as_tensor().clone(), beta.as_tensor().clone(), 1e-5);
        let to_kv = Linear::from_tensors(w.as_tensor().clone(), None);
        // A weighting of the output, so that every element's gradient differs.
        let r = Tensor::from_vec(data(b * (n + m) * o, 7, 1.0), (b, n + m, o), &dev)?;

        assert!(node_applies(
            &features,
            pos.as_tensor(),
            &norm,
            lat.as_tensor(),
            &to_kv
        ));
        let fused = media_latent_kv(
            &features,
            Some(pos.as_tensor()),
            &norm,
            lat.as_tensor(),
            &to_kv,
        )?;
        let media = norm.forward(&features.broadcast_add(pos.as_tensor())?)?;
        let layers = to_kv.forward(&Tensor::cat(&[&media, lat.as_tensor()], 1)?)?;
        let (fv, lv) = (
            fused.flatten_all()?.to_vec1::<f32>()?,
            layers.flatten_all()?.to_vec1::<f32>()?,
        );
        assert!(
            fv.iter().zip(&lv).all(|(a, b)| a.to_bits() == b.to_bits()),
            "output"
        );

        let gf = fused.mul(&r)?.sum_all()?.backward()?;
        let gl = layers.mul(&r)?.sum_all()?.backward()?;
        for (name, v) in [
            ("pos", &pos),
            ("gamma", &gamma),
            ("beta", &beta),
            ("W", &w),
            ("latents", &lat),
        ] {
            let (a, e) = (
                gf.get(v.as_tensor()).unwrap(),
                gl.get(v.as_tensor()).unwrap(),
            );
            assert_eq!(a.dims(), e.dims(), "{name}");
            let scale = e.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            let diff = crate::test_util::max_abs_diff(a, e);
            assert!(
                scale > 0.0 && diff <= 2e-5 * scale.max(1.0),
                "{name}: {diff} of {scale}"
            );
        }
        Ok(())
    }

    /// Without a gradient to record, or with features that track one, the layers run.
    #[test]
    fn the_layers_run_where_the_node_does_not_apply() -> Result<()> {
        set_kernel_set(KernelSet::Fast);
        let dev = Device::Cpu;
        let (b, n, m, d, o) = (2usize, 4usize, 3usize, 8usize, 6usize);
        let features = Tensor::from_vec(data(b * n * d, 1, 1.0), (b, n, d), &dev)?;
        let pos = Tensor::from_vec(data(d, 2, 0.5), (1, 1, d), &dev)?;
        let norm = LayerNorm::from_tensors(
            Tensor::ones(d, candle_core::DType::F32, &dev)?,
            Tensor::zeros(d, candle_core::DType::F32, &dev)?,
            1e-5,
        );
        let to_kv =
            Linear::from_tensors(Tensor::from_vec(data(o * d, 5, 0.3), (o, d), &dev)?, None);
        let lat = Tensor::from_vec(data(b * m * d, 6, 1.0), (b, m, d), &dev)?;
        assert!(
            !node_applies(&features, &pos, &norm, &lat, &to_kv),
            "inference"
        );
        let tracked = Var::from_tensor(&features)?;
        let lat_var = Var::from_tensor(&lat)?;
        assert!(
            !node_applies(
                tracked.as_tensor(),
                &pos,
                &norm,
                lat_var.as_tensor(),
                &to_kv
            ),
            "trainable features"
        );
        let kv = media_latent_kv(&features, Some(&pos), &norm, &lat, &to_kv)?;
        assert_eq!(kv.dims(), &[b, n + m, o]);
        Ok(())
    }
}
