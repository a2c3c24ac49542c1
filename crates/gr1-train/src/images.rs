//! Predicted against true future frames, as a PNG grid: for each valid step of the first sample,
//! the true frame `t + delta_t` above the model's prediction. With normalised pixel targets the
//! prediction is de-normalised with the true patch's mean and std for display, as MAE's
//! visualisation does; the image says so.

use candle_core::{Result, Tensor};
use gr1_data::sheet::contact_sheet;
use gr1_heads::targets::{denormalize_patches, patchify, unpatchify};
use gr1_preprocess::image::{Image, IMAGENET_MEAN, IMAGENET_STD};

fn to_image(chw: &Tensor) -> Result<Image> {
    let (_, h, w) = chw.dims3()?;
    let v = chw.flatten_all()?.to_vec1::<f32>()?;
    let mut pixels = vec![0u8; h * w * 3];
    for c in 0..3 {
        for i in 0..h * w {
            let x = v[c * h * w + i] * IMAGENET_STD[c] + IMAGENET_MEAN[c];
            pixels[i * 3 + c] = (x.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
    }
    Ok(Image {
        height: h,
        width: w,
        pixels,
    })
}

/// The grid of sample 0: `preds` `(b, l, n, p*p*3)`, `future` `(b, l, 3, S, S)`, `mask` `(b, l)`.
pub fn prediction_grid(
    preds: &Tensor,
    future: &Tensor,
    mask: &Tensor,
    patch: usize,
    normalized: bool,
    title: &str,
) -> Result<gr1_data::sheet::Canvas> {
    let (_, l, _, s, _) = future.dims5()?;
    let grid = s / patch;
    let m = mask
        .get(0)?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?;
    let (mut truth, mut pred) = (Vec::new(), Vec::new());
    for t in (0..l).filter(|&t| m[t] > 0.0) {
        let target = future.get(0)?.get(t)?;
        let p = preds.get(0)?.get(t)?;
        let p = if normalized {
            denormalize_patches(&p, &patchify(&target, patch)?)?
        } else {
            p
        };
        truth.push(to_image(&target)?);
        pred.push(to_image(&unpatchify(&p, patch, 3, grid)?)?);
    }
    let note = if normalized {
        " (prediction de-normalised with the true patch mean/std)"
    } else {
        ""
    };
    Ok(contact_sheet(
        &[
            (format!("{title}: true frame t+dt"), truth),
            (format!("predicted{note}"), pred),
        ],
        1,
    ))
}
