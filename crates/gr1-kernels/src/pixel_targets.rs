//! GR-1's pixel targets in one parallel pass: each patch gathered from the images in
//! `(py, px, c)` order and, with `normalize`, normalised where it lies, its mean and unbiased
//! deviation summed in f64 (`(t - mean) / (sqrt(var) + 1e-6)`, GR-1's form).

use candle_core::{Result, Tensor};

/// [`crate::pixel_targets`] for images of rank 3 or more; None where they are not contiguous
/// f32 CPU values.
pub(crate) fn pixel_targets(
    images: &Tensor,
    patch: usize,
    normalize: bool,
) -> Option<Result<Tensor>> {
    let shape = match patch_shape(images.dims(), patch) {
        Ok(shape) => shape,
        Err(e) => return Some(Err(e)),
    };
    let values = crate::util::with_f32_values(images, |v| {
        gather_patches(v, images.dims(), patch, normalize)
    })?;
    Some(Tensor::from_vec(values, shape, images.device()))
}

/// The shape GR-1's `patchify` gives images of `dims`.
fn patch_shape(dims: &[usize], patch: usize) -> Result<Vec<usize>> {
    let (lead, tail) = dims.split_at(dims.len() - 3);
    let (c, h, w) = (tail[0], tail[1], tail[2]);
    if patch == 0 || h % patch != 0 || w % patch != 0 {
        candle_core::bail!("image {h}x{w} is not a multiple of the patch size {patch}")
    }
    let mut shape = lead.to_vec();
    shape.extend([(h / patch) * (w / patch), patch * patch * c]);
    Ok(shape)
}

/// The patches of row-major images `(..., c, h, w)` in `patchify`'s order, each normalised
/// as GR-1 does when `normalize`; one task per row of patches.
fn gather_patches(images: &[f32], dims: &[usize], patch: usize, normalize: bool) -> Vec<f32> {
    use rayon::prelude::*;
    let (c, h, w) = (
        dims[dims.len() - 3],
        dims[dims.len() - 2],
        dims[dims.len() - 1],
    );
    let (gw, p) = (w / patch, patch);
    let per_patch = p * p * c;
    let mut out = vec![0f32; images.len()];
    out.par_chunks_mut((gw * per_patch).max(1))
        .enumerate()
        .for_each(|(row, out_row)| {
            // row = image * gh + gy
            let (img, gy) = (row / (h / p), row % (h / p));
            let image = &images[img * c * h * w..(img + 1) * c * h * w];
            for (gx, target) in out_row.chunks_exact_mut(per_patch).enumerate() {
                for py in 0..p {
                    for px in 0..p {
                        let (y, x) = (gy * p + py, gx * p + px);
                        for ch in 0..c {
                            target[(py * p + px) * c + ch] = image[(ch * h + y) * w + x];
                        }
                    }
                }
                if normalize {
                    let n = per_patch as f64;
                    let mean = target.iter().map(|&v| v as f64).sum::<f64>() / n;
                    let var = target
                        .iter()
                        .map(|&v| (v as f64 - mean).powi(2))
                        .sum::<f64>()
                        / (n - 1.0);
                    let denom = var.sqrt() + 1e-6;
                    for v in target.iter_mut() {
                        *v = ((*v as f64 - mean) / denom) as f32;
                    }
                }
            }
        });
    out
}
