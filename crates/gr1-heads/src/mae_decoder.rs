//! The decoder of masked-autoencoder pre-training (He et al., "Masked Autoencoders Are Scalable
//! Vision Learners", 2022), which trains an image encoder such as GR-1's MAE ViT before GR-1
//! uses it frozen.
//!
//! facebookresearch/mae `models_mae.py` `forward_decoder`: the encoder's tokens of the visible
//! patches go through `decoder_embed`; one shared `mask_token` stands in for every masked patch;
//! the tokens are put back in patch order (`ids_restore`), `[CLS]` first; a fixed 2-D sin-cos
//! `decoder_pos_embed` (a zero row for `[CLS]`) is added; `decoder_blocks`, `decoder_norm`,
//! `decoder_pred` to `patch^2 * channels` values per patch; `[CLS]` is dropped. The loss
//! ([`masked_patch_loss`]) is the mean squared error of the masked patches only, against the
//! per-patch normalised pixels ([`crate::targets::pixel_targets`]).

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use gr1_transformer::{Kernels, LayerNorm, Linear, VitBlock, VitBlockConfig};
use serde::{Deserialize, Serialize};

use crate::sincos::sincos_2d;

/// Hyper-parameters of the MAE decoder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MaeDecoderConfig {
    /// Width of the encoder's tokens.
    pub encoder_dim: usize,
    /// Decoder width (MAE: 512).
    pub dim: usize,
    /// Decoder blocks (MAE: 8).
    pub depth: usize,
    /// Attention heads (MAE: 16).
    pub num_heads: usize,
    /// Patches per image side.
    pub grid: usize,
    /// Patch side in pixels.
    pub patch_size: usize,
    /// Image channels.
    pub channels: usize,
}

impl MaeDecoderConfig {
    /// Patches per image.
    pub fn num_patches(&self) -> usize {
        self.grid * self.grid
    }
}

/// MAE's decoder.
#[derive(Debug, Clone)]
pub struct MaeDecoder {
    decoder_embed: Linear,
    mask_token: Tensor,
    decoder_pos_embed: Tensor,
    decoder_blocks: Vec<VitBlock>,
    decoder_norm: LayerNorm,
    decoder_pred: Linear,
    cfg: MaeDecoderConfig,
}

impl MaeDecoder {
    /// Builds the decoder from `vb` (its own root: `decoder_embed`, `mask_token`, ...).
    pub fn new(cfg: &MaeDecoderConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let (e, d) = (cfg.encoder_dim, cfg.dim);
        let block = VitBlockConfig {
            dim: d,
            num_heads: cfg.num_heads,
            mlp_ratio: 4.0,
            qkv_bias: true,
            layer_norm_eps: 1e-6,
        };
        let table = sincos_2d(d, cfg.grid, vb.device())?;
        let cls_row = Tensor::zeros((1, 1, d), table.dtype(), vb.device())?;
        Ok(Self {
            decoder_embed: Linear::new(e, d, k, vb.pp("decoder_embed"))?,
            mask_token: vb.get_with_hints(
                (1, 1, d),
                "mask_token",
                Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            )?,
            decoder_pos_embed: Tensor::cat(&[&cls_row, &table], 1)?.to_dtype(vb.dtype())?,
            decoder_blocks: (0..cfg.depth)
                .map(|i| VitBlock::new(&block, k, vb.pp("decoder_blocks").pp(i)))
                .collect::<Result<Vec<_>>>()?,
            decoder_norm: LayerNorm::new(d, 1e-6, k, vb.pp("decoder_norm"))?,
            decoder_pred: Linear::new(
                d,
                cfg.patch_size * cfg.patch_size * cfg.channels,
                k,
                vb.pp("decoder_pred"),
            )?,
            cfg: cfg.clone(),
        })
    }

    /// The configuration the decoder was built with.
    pub fn config(&self) -> &MaeDecoderConfig {
        &self.cfg
    }

    /// The encoder's `[CLS]` and visible tokens `(n, 1 + k, encoder_dim)` and `restore`
    /// `(n, num_patches)` (u32: for each patch in row-major order, its position in the
    /// shuffled order whose first `k` entries were kept) -> predicted patches
    /// `(n, num_patches, patch^2 * channels)` in `(py, px, c)` order.
    pub fn forward(&self, encoded: &Tensor, restore: &Tensor) -> Result<Tensor> {
        let xs = self.decoder_embed.forward(encoded)?;
        let (n, kept, d) = xs.dims3()?;
        let l = self.cfg.num_patches();
        if restore.dims() != [n, l] || kept == 0 || kept > l + 1 {
            candle_core::bail!(
                "MAE decoder: tokens {:?} and restore indices {:?} for {l} patches",
                encoded.dims(),
                restore.dims()
            )
        }
        let k = kept - 1;
        let masked = self.mask_token.broadcast_as((n, l - k, d))?;
        let shuffled = Tensor::cat(&[&xs.narrow(1, 1, k)?, &masked], 1)?.contiguous()?;
        let index = restore
            .unsqueeze(2)?
            .broadcast_as((n, l, d))?
            .contiguous()?;
        let patches = shuffled.gather(&index, 1)?;
        let mut xs = Tensor::cat(&[&xs.narrow(1, 0, 1)?, &patches], 1)?
            .broadcast_add(&self.decoder_pos_embed)?;
        for block in &self.decoder_blocks {
            xs = block.forward(&xs)?;
        }
        let xs = self.decoder_norm.forward(&xs)?;
        self.decoder_pred.forward(&xs.narrow(1, 1, l)?)
    }
}

/// MAE's loss: the mean over the masked patches (`mask` `(n, num_patches)`, 1 where masked) of
/// each patch's mean squared error between `pred` and `target` `(n, num_patches, values)`.
pub fn masked_patch_loss(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    if pred.dims() != target.dims() || pred.rank() != 3 || mask.dims() != &pred.dims()[..2] {
        candle_core::bail!(
            "masked patch loss: prediction {:?}, target {:?}, mask {:?}",
            pred.dims(),
            target.dims(),
            mask.dims()
        )
    }
    let per_patch = (pred - target)?.sqr()?.mean(D::Minus1)?; // (n, L)
    let masked = mask.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64;
    (per_patch * mask)?.sum_all()?.affine(1.0 / masked, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    fn decoder(depth: usize) -> (MaeDecoder, VarMap) {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let cfg = MaeDecoderConfig {
            encoder_dim: 8,
            dim: 16,
            depth,
            num_heads: 2,
            grid: 3,
            patch_size: 2,
            channels: 3,
        };
        (MaeDecoder::new(&cfg, Kernels::CANDLE, vb).unwrap(), varmap)
    }

    #[test]
    fn visible_tokens_and_the_mask_token_land_on_their_patches() -> Result<()> {
        let dev = Device::Cpu;
        // Patches 4 and 7 kept: shuffled order [4, 7, 0, 1, 2, 3, 5, 6, 8].
        let shuffle = [4u32, 7, 0, 1, 2, 3, 5, 6, 8];
        let mut restore = [0u32; 9];
        for (pos, &p) in shuffle.iter().enumerate() {
            restore[p as usize] = pos as u32;
        }
        let restore = Tensor::new(&restore, &dev)?.unsqueeze(0)?;
        let encoded = Tensor::randn(0f32, 1.0, (1, 3, 8), &dev)?;
        // Without blocks each patch's prediction is its own token's: patch p gets
        // pred(norm(token + pos[1 + p])).
        let (dec, _) = decoder(0);
        let pred = dec.forward(&encoded, &restore)?;
        assert_eq!(pred.dims(), &[1, 9, 12]);
        let token = |t: &Tensor, p: usize| -> Result<Tensor> {
            let x = t.broadcast_add(&dec.decoder_pos_embed.narrow(1, 1 + p, 1)?)?;
            dec.decoder_pred.forward(&dec.decoder_norm.forward(&x)?)
        };
        let embedded = dec.decoder_embed.forward(&encoded)?;
        for (patch, expected) in [
            (4, token(&embedded.narrow(1, 1, 1)?, 4)?),
            (7, token(&embedded.narrow(1, 2, 1)?, 7)?),
            (0, token(&dec.mask_token, 0)?),
            (8, token(&dec.mask_token, 8)?),
        ] {
            let got = pred.narrow(1, patch, 1)?;
            let diff = (got - expected)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(diff < 1e-6, "patch {patch}: {diff}");
        }
        // With blocks the patches see each other; wrong shapes are refused.
        let (dec, _) = decoder(1);
        assert_eq!(dec.forward(&encoded, &restore)?.dims(), &[1, 9, 12]);
        assert!(dec.forward(&encoded, &restore.narrow(1, 0, 8)?).is_err());
        Ok(())
    }

    #[test]
    fn the_loss_counts_the_masked_patches_only() -> Result<()> {
        let dev = Device::Cpu;
        let pred = Tensor::zeros((1, 3, 2), DType::F32, &dev)?;
        let target = Tensor::new(&[[[1f32, 1.0], [2.0, 2.0], [3.0, 3.0]]], &dev)?;
        let mask = Tensor::new(&[[0f32, 1.0, 1.0]], &dev)?;
        let loss = masked_patch_loss(&pred, &target, &mask)?.to_scalar::<f32>()?;
        assert!((loss - (4.0 + 9.0) / 2.0).abs() < 1e-6);
        assert!(masked_patch_loss(&pred, &target, &mask.narrow(1, 0, 2)?).is_err());
        Ok(())
    }
}
