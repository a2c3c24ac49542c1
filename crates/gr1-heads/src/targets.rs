//! Pixel targets of the video-prediction loss: patchify, then per-patch normalisation.
//!
//! bytedance/GR-1@4a2e956:models/gr1.py: the ImageNet-normalised image `(3, 224, 224)` is cut into
//! 14 x 14 patches of 16 x 16; patch `n = row * 14 + col`; within a patch the values are ordered
//! `(py, px, c)` (MAE's `patchify`, not the Conv2d `(c, py, px)` order). Unless
//! `without_norm_pixel_loss`, each patch is normalised as `(t - mean) / (sqrt(var) + 1e-6)` with
//! the **unbiased** variance and the epsilon added after the square root (MAE itself uses
//! `sqrt(var + 1e-6)`; GR-1 differs).

use candle_core::{Result, Tensor, D};
use gr1_kernels::Kernels;

/// `(..., c, h, w)` images -> `(..., (h/p) * (w/p), p * p * c)` patches in `(py, px, c)` order.
pub fn patchify(images: &Tensor, patch: usize) -> Result<Tensor> {
    let dims = images.dims();
    if dims.len() < 3 {
        candle_core::bail!("patchify needs (..., c, h, w), got {dims:?}")
    }
    let (lead, tail) = dims.split_at(dims.len() - 3);
    let (c, h, w) = (tail[0], tail[1], tail[2]);
    if h % patch != 0 || w % patch != 0 {
        candle_core::bail!("image {h}x{w} is not a multiple of the patch size {patch}")
    }
    let (gh, gw) = (h / patch, w / patch);
    let n: usize = lead.iter().product();
    let ys = images
        .reshape((n, c, gh, patch, gw, patch))?
        .permute((0, 2, 4, 3, 5, 1))? // (n, gh, gw, py, px, c)
        .reshape((n, gh * gw, patch * patch * c))?;
    let mut out_shape = lead.to_vec();
    out_shape.extend([gh * gw, patch * patch * c]);
    ys.reshape(out_shape)
}

/// GR-1's per-patch normalisation over the last dimension.
pub fn normalize_patches(patches: &Tensor) -> Result<Tensor> {
    let mean = patches.mean_keepdim(D::Minus1)?;
    let std = patches.var_keepdim(D::Minus1)?.sqrt()?; // unbiased, as torch.var(unbiased=True)
    patches.broadcast_sub(&mean)?.broadcast_div(&(std + 1e-6)?)
}

/// The video target for images `(..., c, h, w)`: patchified and, if `normalize`, normalised.
///
/// For contiguous f32 CPU images with gr1's kernels this is one parallel pass
/// ([`gr1_kernels::pixel_targets`]); otherwise the composition of [`patchify`] and
/// [`normalize_patches`] (a strided copy and five passes over the patches, on one thread).
pub fn pixel_targets(images: &Tensor, patch: usize, normalize: bool, k: Kernels) -> Result<Tensor> {
    if let Some(targets) = gr1_kernels::pixel_targets(k, images, patch, normalize) {
        return targets;
    }
    let patches = patchify(images, patch)?;
    if normalize {
        normalize_patches(&patches)
    } else {
        Ok(patches)
    }
}

/// Undoes [`normalize_patches`] for display with a reference patch's statistics, as MAE's
/// visualisation does: `pred * (std_ref + 1e-6) + mean_ref`.
pub fn denormalize_patches(pred: &Tensor, reference: &Tensor) -> Result<Tensor> {
    let mean = reference.mean_keepdim(D::Minus1)?;
    let std = reference.var_keepdim(D::Minus1)?.sqrt()?;
    pred.broadcast_mul(&(std + 1e-6)?)?.broadcast_add(&mean)
}

/// Inverse of [`patchify`]: `(..., gh * gw, p * p * c)` -> `(..., c, gh * p, gw * p)`.
pub fn unpatchify(
    patches: &Tensor,
    patch: usize,
    channels: usize,
    grid_h: usize,
) -> Result<Tensor> {
    let dims = patches.dims();
    let (lead, tail) = dims.split_at(dims.len() - 2);
    let grid_w = tail[0] / grid_h;
    let n: usize = lead.iter().product();
    let ys = patches
        .reshape((n, grid_h, grid_w, patch, patch, channels))?
        .permute((0, 5, 1, 3, 2, 4))? // (n, c, gh, py, gw, px)
        .reshape((n, channels, grid_h * patch, grid_w * patch))?;
    let mut out_shape = lead.to_vec();
    out_shape.extend([channels, grid_h * patch, grid_w * patch]);
    ys.reshape(out_shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn patch_order_is_row_col_then_py_px_c() -> Result<()> {
        // 2 channels, 4x4 image, patch 2: value = c * 100 + y * 10 + x.
        let v: Vec<f32> = (0..2)
            .flat_map(|c| {
                (0..4).flat_map(move |y| (0..4).map(move |x| (c * 100 + y * 10 + x) as f32))
            })
            .collect();
        let img = Tensor::from_vec(v, (1, 2, 4, 4), &Device::Cpu)?;
        let p = patchify(&img, 2)?;
        assert_eq!(p.dims(), &[1, 4, 8]);
        let rows = p.squeeze(0)?.to_vec2::<f32>()?;
        // patch 1 = row 0, col 1 (x 2..4): (py 0, px 0, c 0), (py 0, px 0, c 1), (py 0, px 1, c 0) ...
        assert_eq!(rows[1], vec![2., 102., 3., 103., 12., 112., 13., 113.]);
        // patch 2 = row 1, col 0.
        assert_eq!(rows[2][0], 20.);
        let back = unpatchify(&p, 2, 2, 2)?;
        assert_eq!(
            back.flatten_all()?.to_vec1::<f32>()?,
            img.flatten_all()?.to_vec1::<f32>()?
        );
        Ok(())
    }

    /// The one-pass kernel against the composition of patchify and normalisation, on two
    /// leading dimensions, 3 channels and a patch that leaves no remainder.
    #[test]
    fn one_pass_targets_match_the_composition() -> Result<()> {
        let dims = [2usize, 3, 3, 12, 8];
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919) % 1013) as f32 / 97.0 - 5.0)
            .collect();
        let img = Tensor::from_vec(v, &dims[..], &Device::Cpu)?;
        for normalize in [false, true] {
            let fast = pixel_targets(&img, 4, normalize, Kernels::FAST)?;
            let reference = pixel_targets(&img, 4, normalize, Kernels::CANDLE)?;
            assert_eq!(fast.dims(), reference.dims());
            let (a, e) = (
                fast.flatten_all()?.to_vec1::<f32>()?,
                reference.flatten_all()?.to_vec1::<f32>()?,
            );
            let diff = a
                .iter()
                .zip(&e)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(diff < 2e-6, "normalize {normalize}: {diff}");
        }
        Ok(())
    }

    #[test]
    fn normalisation_uses_unbiased_std_plus_eps() -> Result<()> {
        let p = Tensor::new(&[[1f32, 2., 3., 6.]], &Device::Cpu)?;
        let n = normalize_patches(&p)?.to_vec2::<f32>()?;
        let mean = 3.0f64;
        let std = ((4. + 1. + 0. + 9.) / 3.0f64).sqrt();
        for (g, x) in n[0].iter().zip([1., 2., 3., 6.]) {
            assert!((*g as f64 - (x - mean) / (std + 1e-6)).abs() < 1e-6);
        }
        let back = denormalize_patches(&normalize_patches(&p)?, &p)?.to_vec2::<f32>()?;
        assert!((back[0][3] - 6.0).abs() < 1e-4);
        Ok(())
    }
}
