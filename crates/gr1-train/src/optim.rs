//! AdamW (Loshchilov & Hutter; PyTorch's `torch.optim.AdamW` update) over named parameters,
//! with decay only on matrices, gradient-norm clipping, gradient accumulation, and a state that
//! can be saved and restored (candle's own AdamW keeps its moments private).

use std::collections::BTreeMap;

use candle_core::{backprop::GradStore, DType, Result, Tensor, Var};

/// Whether weight decay applies to a parameter: weight matrices of linear layers, not norms,
/// biases, embeddings, query tokens, latents or positional tables.
pub fn decays(name: &str, rank: usize) -> bool {
    let embedding = name.contains("embed_timestep")
        || name.contains("_queries")
        || name.ends_with("wte.weight")
        || name.contains("token_embedding")
        || name.contains("pos_embed")
        || name.contains("positional_embedding");
    rank >= 2 && name.ends_with(".weight") && !embedding
}

/// Gradients summed over micro-batches, by parameter name.
#[derive(Debug, Default)]
pub struct Accumulated {
    grads: BTreeMap<String, Tensor>,
}

impl Accumulated {
    /// Adds the gradients of `store` for `vars`.
    pub fn add(&mut self, vars: &BTreeMap<String, Var>, store: &GradStore) -> Result<()> {
        for (name, var) in vars {
            if let Some(g) = store.get(var) {
                let g = g.detach();
                let sum = match self.grads.remove(name) {
                    Some(prev) => (prev + g)?,
                    None => g,
                };
                self.grads.insert(name.clone(), sum);
            }
        }
        Ok(())
    }

    /// The summed gradients.
    pub fn grads(&self) -> &BTreeMap<String, Tensor> {
        &self.grads
    }

    /// The global L2 norm.
    pub fn norm(&self) -> Result<f64> {
        let mut sq = 0f64;
        for g in self.grads.values() {
            sq += g
                .to_dtype(DType::F64)?
                .sqr()?
                .sum_all()?
                .to_scalar::<f64>()?;
        }
        Ok(sq.sqrt())
    }

    /// Multiplies every gradient by `s`.
    pub fn scale(&mut self, s: f64) -> Result<()> {
        for g in self.grads.values_mut() {
            *g = (&*g * s)?;
        }
        Ok(())
    }
}

/// AdamW with per-parameter moments.
#[derive(Debug)]
pub struct AdamW {
    /// Parameters by checkpoint name.
    pub vars: BTreeMap<String, Var>,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
    /// Updates taken so far.
    pub t: u64,
    /// (beta1, beta2).
    pub betas: (f64, f64),
    /// Epsilon.
    pub eps: f64,
    /// Decoupled weight decay of the decaying group.
    pub weight_decay: f64,
}

impl AdamW {
    /// An optimiser over `vars` with zero moments.
    pub fn new(
        vars: BTreeMap<String, Var>,
        betas: (f64, f64),
        eps: f64,
        weight_decay: f64,
    ) -> Result<Self> {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in &vars {
            m.insert(name.clone(), var.zeros_like()?);
            v.insert(name.clone(), var.zeros_like()?);
        }
        Ok(Self {
            vars,
            m,
            v,
            t: 0,
            betas,
            eps,
            weight_decay,
        })
    }

    /// One update with learning rate `lr` from `grads` (parameters without a gradient are left
    /// alone, as PyTorch does).
    pub fn step(&mut self, grads: &BTreeMap<String, Tensor>, lr: f64) -> Result<()> {
        self.t += 1;
        let (b1, b2) = self.betas;
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (name, var) in &self.vars {
            let Some(g) = grads.get(name) else { continue };
            let m = (self.m[name].affine(b1, 0.0)? + g.affine(1.0 - b1, 0.0)?)?;
            let v = (self.v[name].affine(b2, 0.0)? + g.sqr()?.affine(1.0 - b2, 0.0)?)?;
            let mut p = var.as_tensor().detach();
            if decays(name, p.rank()) && self.weight_decay > 0.0 {
                p = p.affine(1.0 - lr * self.weight_decay, 0.0)?;
            }
            let denom = ((&v / c2)?.sqrt()? + self.eps)?;
            let update = ((&m / c1)? / denom)?;
            var.set(&(p - (update * lr)?)?)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`), for a checkpoint.
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (name, t) in &self.m {
            out.insert(format!("m.{name}"), t.clone());
        }
        for (name, t) in &self.v {
            out.insert(format!("v.{name}"), t.clone());
        }
        out
    }

    /// Restores moments written by [`Self::state`] and the update count.
    pub fn load_state(&mut self, state: &BTreeMap<String, Tensor>, t: u64) -> Result<()> {
        for (name, var) in &self.vars {
            for (prefix, dst) in [("m", &mut self.m), ("v", &mut self.v)] {
                let key = format!("{prefix}.{name}");
                let s = state.get(&key).ok_or_else(|| {
                    candle_core::Error::Msg(format!("optimizer state lacks `{key}`"))
                })?;
                if s.dims() != var.dims() {
                    candle_core::bail!(
                        "optimizer state `{key}` has shape {:?}, the parameter {:?}",
                        s.dims(),
                        var.dims()
                    )
                }
                dst.insert(name.clone(), s.clone());
            }
        }
        self.t = t;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn matches_the_pytorch_adamw_update() {
        // torch: p = 1.0, g = 0.5, lr 0.1, wd 0.1, betas (0.9, 0.999), eps 1e-8, one step:
        // p *= 1 - 0.1 * 0.1 -> 0.99; m_hat = 0.5, v_hat = 0.25; p -= 0.1 * 0.5 / 0.5 -> 0.89.
        let var = Var::from_tensor(&Tensor::new(&[[1.0f32]], &Device::Cpu).unwrap()).unwrap();
        let vars: BTreeMap<String, Var> = [("w.weight".to_string(), var.clone())].into();
        let mut opt = AdamW::new(vars, (0.9, 0.999), 1e-8, 0.1).unwrap();
        let grads: BTreeMap<String, Tensor> = [(
            "w.weight".to_string(),
            Tensor::new(&[[0.5f32]], &Device::Cpu).unwrap(),
        )]
        .into();
        opt.step(&grads, 0.1).unwrap();
        let p = var.as_tensor().to_vec2::<f32>().unwrap()[0][0];
        assert!((p - 0.89).abs() < 1e-6, "{p}");
        assert!(decays("transformer.h.0.attn.c_attn.weight", 2));
        assert!(!decays("transformer.h.0.ln_1.weight", 1));
        assert!(!decays("embed_timestep.weight", 2));
        assert!(!decays("obs_queries.weight", 2));
        assert!(!decays("perceiver_resampler.latents", 2));
    }
}
