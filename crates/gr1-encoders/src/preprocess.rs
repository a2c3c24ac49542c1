//! The image pre-processing the MAE encoder expects: ImageNet mean/std normalisation.
//!
//! The official evaluation applies `ToTensor()` (uint8 / 255 in f32) and then
//! `Normalize(mean, std)`, i.e. `((u8 / 255) - mean[c]) / std[c]` in f32. [`normalize_u8_images`]
//! computes exactly that arithmetic, through a 256-entry table per channel.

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
}
