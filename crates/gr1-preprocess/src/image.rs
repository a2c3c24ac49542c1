//! The image pre-processing the MAE encoder expects, as the official evaluation does it
//! (bytedance/GR-1@4a2e956:evaluation/calvin_evaluation.py): `ToTensor()` (uint8 / 255 in f32),
//! `Resize((224, 224), BICUBIC)` **on the float tensor**, then `Normalize(mean, std)`.
//!
//! * [`normalize_u8_images`]: `((u8 / 255) - mean[c]) / std[c]` in f32 through a 256-entry table
//!   per channel, for images already at the model's size.
//! * [`resize_bicubic`]: PyTorch's `upsample_bicubic2d` with `align_corners=False` (what
//!   torchvision 0.13 applies to float tensors): cubic convolution with A = -0.75, source
//!   coordinate `scale * (x + 0.5) - 0.5` with `scale = in / out`, border indices clamped, no
//!   antialiasing and **no clamping of the result** to [0, 1]. Not the `image` crate's filters,
//!   whose Catmull-Rom kernel uses A = -0.5.
//! * [`preprocess_u8_hwc`]: the whole chain for one camera frame (`H x W x 3` uint8).

use candle_core::{DType, Result, Tensor};

/// ImageNet channel means (RGB).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The normalised value of a uint8 pixel of channel `c`.
pub fn normalize_u8(v: u8, c: usize) -> f32 {
    ((v as f32 / 255.0) - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
}

/// uint8 RGB images `(..., 3, h, w)` -> normalised f32 images of the same shape.
pub fn normalize_u8_images(images: &Tensor) -> Result<Tensor> {
    if images.dtype() != DType::U8 {
        candle_core::bail!("expected uint8 images, found {:?}", images.dtype())
    }
    let dims = images.dims().to_vec();
    if dims.len() < 3 || dims[dims.len() - 3] != 3 {
        candle_core::bail!("expected (..., 3, h, w) images, found {dims:?}")
    }
    let plane = dims[dims.len() - 1] * dims[dims.len() - 2];
    let table: Vec<[f32; 256]> = (0..3)
        .map(|c| std::array::from_fn(|v| normalize_u8(v as u8, c)))
        .collect();
    let raw = images.flatten_all()?.to_vec1::<u8>()?;
    let out: Vec<f32> = raw
        .iter()
        .enumerate()
        .map(|(i, &v)| table[(i / plane) % 3][v as usize])
        .collect();
    Tensor::from_vec(out, dims, images.device())
}

/// An RGB camera frame, `height x width x 3` uint8, row-major (as numpy and cameras give it).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes, RGB.
    pub pixels: Vec<u8>,
}

/// The cubic convolution weights of the 4 taps around a sample at fraction `t` (PyTorch's
/// `get_cubic_upsample_coefficients`, A = -0.75).
fn cubic_weights(t: f32) -> [f32; 4] {
    const A: f32 = -0.75;
    let near = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each output index: the 4 clamped input indices and their weights.
fn taps(input: usize, output: usize) -> Vec<([usize; 4], [f32; 4])> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| {
            let real = scale * (o as f32 + 0.5) - 0.5;
            let floor = real.floor();
            let w = cubic_weights(real - floor);
            let base = floor as i64;
            let idx =
                std::array::from_fn(|k| (base - 1 + k as i64).clamp(0, input as i64 - 1) as usize);
            (idx, w)
        })
        .collect()
}

/// Bicubic resize of planar f32 images: `src` holds `planes` planes of `h x w`, the result
/// `planes` planes of `out_h x out_w` (PyTorch `interpolate(mode='bicubic',
/// align_corners=False)`; see the module docs).
pub fn resize_bicubic(
    src: &[f32],
    planes: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<f32> {
    assert_eq!(src.len(), planes * h * w, "resize_bicubic: buffer size");
    let (ty, tx) = (taps(h, out_h), taps(w, out_w));
    let mut out = vec![0f32; planes * out_h * out_w];
    for p in 0..planes {
        let plane = &src[p * h * w..(p + 1) * h * w];
        let dst = &mut out[p * out_h * out_w..(p + 1) * out_h * out_w];
        for (oy, (iy, wy)) in ty.iter().enumerate() {
            for (ox, (ix, wx)) in tx.iter().enumerate() {
                let mut acc = 0f32;
                for j in 0..4 {
                    let row = &plane[iy[j] * w..(iy[j] + 1) * w];
                    let v = wx[0] * row[ix[0]]
                        + wx[1] * row[ix[1]]
                        + wx[2] * row[ix[2]]
                        + wx[3] * row[ix[3]];
                    acc += wy[j] * v;
                }
                dst[oy * out_w + ox] = acc;
            }
        }
    }
    out
}

/// One camera frame, `H x W x 3` uint8 RGB (row-major, as cameras and numpy give it), to the
/// model's input: `(3, size, size)` f32, resized with [`resize_bicubic`] unless already
/// `size x size`, then ImageNet-normalised.
pub fn preprocess_u8_hwc(
    pixels: &[u8],
    h: usize,
    w: usize,
    size: usize,
    dev: &candle_core::Device,
) -> Result<Tensor> {
    if pixels.len() != h * w * 3 {
        candle_core::bail!(
            "image buffer of {} bytes, expected {h} x {w} x 3 = {}",
            pixels.len(),
            h * w * 3
        )
    }
    if h == 0 || w == 0 {
        candle_core::bail!("empty image ({h} x {w})")
    }
    // ToTensor: HWC uint8 -> CHW f32 in [0, 1].
    let mut chw = vec![0f32; 3 * h * w];
    for (i, px) in pixels.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * h * w + i] = px[c] as f32 / 255.0;
        }
    }
    let resized = if h == size && w == size {
        chw
    } else {
        resize_bicubic(&chw, 3, h, w, size, size)
    };
    let plane = size * size;
    let normalised: Vec<f32> = resized
        .iter()
        .enumerate()
        .map(|(i, v)| {
            let c = i / plane;
            (v - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
        })
        .collect();
    Tensor::from_vec(normalised, (3, size, size), dev)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn normalises_each_channel_with_its_statistics() -> Result<()> {
        let img = Tensor::from_vec(vec![0u8, 255, 128, 0, 255, 64], (1, 3, 1, 2), &Device::Cpu)?;
        let out = normalize_u8_images(&img)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(out[0], (0.0 - 0.485) / 0.229);
        assert_eq!(out[1], (1.0 - 0.485) / 0.229);
        assert_eq!(out[2], ((128.0f32 / 255.0) - 0.456) / 0.224);
        assert_eq!(out[5], ((64.0f32 / 255.0) - 0.406) / 0.225);
        assert!(normalize_u8_images(&img.to_dtype(DType::F32)?).is_err());
        Ok(())
    }

    #[test]
    fn cubic_weights_sum_to_one_and_interpolate() {
        for t in [0.0f32, 0.25, 0.5, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn bicubic_resize_keeps_constants_and_overshoots_at_edges() {
        // A constant image stays constant at any size.
        let out = resize_bicubic(&[0.3f32; 5 * 7], 1, 5, 7, 11, 3);
        assert!(out.iter().all(|v| (v - 0.3).abs() < 1e-6));
        // Same size is the identity (samples fall on pixel centres).
        let src: Vec<f32> = (0..12).map(|i| (i * i) as f32 / 10.0).collect();
        assert_eq!(resize_bicubic(&src, 1, 3, 4, 3, 4), src);
        // Upsampling a step overshoots (A = -0.75, no clamping): values leave [0, 1].
        let step = [0f32, 0., 1., 1.];
        let up = resize_bicubic(&step, 1, 1, 4, 1, 16);
        assert!(
            up.iter().any(|v| *v < 0.0) && up.iter().any(|v| *v > 1.0),
            "{up:?}"
        );
        // 2x upsampling at output 0: real = 0.5 * 0.5 - 0.5 = -0.25, floor -1, t = 0.75,
        // taps clamped to [0, 0, 0, 1] of [a, b, ...].
        let w = cubic_weights(0.75);
        let got = resize_bicubic(&[1.0, 3.0], 1, 1, 2, 1, 4)[0];
        assert!((got - (w[0] + w[1] + w[2] + 3.0 * w[3])).abs() < 1e-6);
    }
}
