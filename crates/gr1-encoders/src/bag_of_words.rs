//! A bag-of-words start for a CLIP text tower that has no pre-trained weights.
//!
//! GR-1 relies on CLIP having seen enough language that a new phrasing of a known instruction
//! lands near it. A text tower initialised at random has no such property: its features are
//! dominated by positions and word order, so "take the red block and rotate it left" lands
//! nowhere near "rotate the red block to the left". [`bag_of_words_init`] rewrites the weights
//! of a freshly initialised tower so that its output depends only on which tokens the
//! instruction contains, not where:
//!
//! * the positional embedding is zero;
//! * every block's query and key projections are zero, so causal attention is uniform: the
//!   end-of-text position averages the (layer-normalised) tokens before it;
//! * blocks after the first have a zero attention output projection, so only the first block
//!   mixes positions, and it mixes them symmetrically.
//!
//! The MLPs, the value projections, `ln_final` and `text_projection` keep their random values,
//! so the feature is a fixed random non-linear function of the bag of tokens. Kept frozen, the
//! tower stays exactly order-invariant. The architecture and the parameter names are CLIP's,
//! so the weights load and export like any other GR-1 checkpoint.

use std::collections::BTreeMap;

use candle_core::{Result, Tensor};

use crate::ClipTextConfig;

fn get<'a>(tensors: &'a mut BTreeMap<String, Tensor>, key: &str) -> Result<&'a mut Tensor> {
    tensors.get_mut(key).ok_or_else(|| {
        candle_core::Error::Msg(format!("bag-of-words init: the weights have no `{key}`"))
    })
}

fn zero(tensors: &mut BTreeMap<String, Tensor>, key: &str) -> Result<()> {
    let t = get(tensors, key)?;
    *t = t.zeros_like()?;
    Ok(())
}

/// Zeroes the first `rows` rows of `key` (the query and key parts of `in_proj_*`).
fn zero_rows(tensors: &mut BTreeMap<String, Tensor>, key: &str, rows: usize) -> Result<()> {
    let t = get(tensors, key)?;
    let n = t.dim(0)?;
    if n < rows {
        candle_core::bail!("bag-of-words init: `{key}` has {n} rows, expected at least {rows}")
    }
    let kept = t.narrow(0, rows, n - rows)?;
    let zeros = t.narrow(0, 0, rows)?.zeros_like()?;
    *t = Tensor::cat(&[&zeros, &kept], 0)?;
    Ok(())
}

/// Rewrites the text tower's tensors in `tensors` (keys `prefix` + OpenAI's names, e.g.
/// `prefix = "model_clip."`) into the bag-of-words start described in the module docs.
/// Errors name a missing tensor.
///
/// ```
/// use std::collections::BTreeMap;
/// use candle_core::{DType, Device, Tensor};
/// use candle_nn::{VarBuilder, VarMap};
/// use gr1_encoders::{bag_of_words_init, ClipTextConfig, ClipTextEncoder, ClipTokenizer};
///
/// let cfg = ClipTextConfig { embed_dim: 16, context_length: 77, vocab_size: 49408,
///     transformer_width: 16, transformer_heads: 2, transformer_layers: 2, layer_norm_eps: 1e-5 };
/// let varmap = VarMap::new();
/// let k = gr1_transformer::Kernels::FAST;
/// ClipTextEncoder::new(&cfg, k, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
/// let mut tensors: BTreeMap<String, Tensor> = varmap.data().lock().unwrap().iter()
///     .map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
/// bag_of_words_init(&mut tensors, "", &cfg)?;
/// let vb = VarBuilder::from_tensors(tensors.into_iter().collect(), DType::F32, &Device::Cpu);
/// let text = ClipTextEncoder::new(&cfg, k, vb)?;
///
/// let tok = ClipTokenizer::embedded();
/// let ids = |s: &str| Tensor::new(tok.encode(s, true).unwrap(), &Device::Cpu)?.unsqueeze(0);
/// let a = text.forward(&ids("open the drawer")?)?;
/// let b = text.forward(&ids("the drawer open")?)?;
/// let gap = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
/// assert!(gap < 1e-5, "word order changed the feature by {gap}");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn bag_of_words_init(
    tensors: &mut BTreeMap<String, Tensor>,
    prefix: &str,
    cfg: &ClipTextConfig,
) -> Result<()> {
    let w = cfg.transformer_width;
    zero(tensors, &format!("{prefix}positional_embedding"))?;
    for i in 0..cfg.transformer_layers {
        let attn = format!("{prefix}transformer.resblocks.{i}.attn");
        zero_rows(tensors, &format!("{attn}.in_proj_weight"), 2 * w)?;
        zero_rows(tensors, &format!("{attn}.in_proj_bias"), 2 * w)?;
        if i > 0 {
            zero(tensors, &format!("{attn}.out_proj.weight"))?;
            zero(tensors, &format!("{attn}.out_proj.bias"))?;
        }
        let mlp = format!("{prefix}transformer.resblocks.{i}.mlp.c_proj");
        zero(tensors, &format!("{mlp}.weight"))?;
        zero(tensors, &format!("{mlp}.bias"))?;
    }
    Ok(())
}
