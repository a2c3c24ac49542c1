//! AdamW (Loshchilov & Hutter; PyTorch's `torch.optim.AdamW` update) over named parameters,
//! with decay only on matrices, gradient-norm clipping, gradient accumulation, and a state that
//! can be saved and restored (candle's own AdamW keeps its moments private).

use std::collections::BTreeMap;

use candle_core::{backprop::GradStore, DType, Result, Tensor, Var};
use gr1_kernels::adamw as optim_kernels;
use gr1_kernels::param_grads::{self, ParamGrads};

/// A contiguous copy of `t` that shares no storage with it.
fn owned(t: &Tensor) -> Result<Tensor> {
    t.contiguous()?.copy()
}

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
    /// Adds the gradients of `vars` from `store` and from those the fused blocks handed over
    /// (`sunk`, empty where the backward pass ran outside [`param_grads::collect`]).
    pub fn add(
        &mut self,
        vars: &BTreeMap<String, Var>,
        store: &GradStore,
        sunk: &ParamGrads,
    ) -> Result<()> {
        for (name, var) in vars {
            if let Some(g) = param_grads::gradient(var, store, sunk)? {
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

    /// The gradients, by parameter name.
    pub fn into_grads(self) -> BTreeMap<String, Tensor> {
        self.grads
    }

    /// An accumulator holding `grads`.
    pub fn from_grads(grads: BTreeMap<String, Tensor>) -> Self {
        Self { grads }
    }

    /// The global L2 norm, summed in f64: each gradient's squares in element order, then the
    /// gradients in name order (on the CPU in f32 the gradients in parallel, without a copy).
    pub fn norm(&self) -> Result<f64> {
        let grads: Vec<&Tensor> = self.grads.values().collect();
        let per_grad = if grads.iter().all(|g| optim_kernels::applies(g)) {
            optim_kernels::sums_of_squares(&grads)?
        } else {
            grads
                .iter()
                .map(|g| g.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_scalar::<f64>())
                .collect::<Result<Vec<f64>>>()?
        };
        Ok(per_grad.iter().fold(0f64, |sq, s| sq + s).sqrt())
    }

    /// Multiplies every gradient by `s` (f32 CPU gradients in place: each is this
    /// accumulator's own, or a view of a node's gradient that nothing else reads).
    pub fn scale(&mut self, s: f64) -> Result<()> {
        for g in self.grads.values_mut() {
            if optim_kernels::applies(g) && g.is_contiguous() {
                optim_kernels::scale_in_place(g, s)?;
            } else {
                *g = (&*g * s)?;
            }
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
    /// alone, as PyTorch does). On the CPU in f32 the moments and the parameter are updated in
    /// place, one pass each ([`gr1_kernels::adamw`]); elsewhere as tensor ops. Both give the
    /// same numbers.
    pub fn step(&mut self, grads: &BTreeMap<String, Tensor>, lr: f64) -> Result<()> {
        self.step_with(grads, lr, None, true)
    }

    /// [`Self::step`] with every gradient multiplied by `grad_scale` first (gradient clipping's
    /// rescale, folded into the update on the CPU: the same values as rescaling the gradients
    /// with [`Accumulated::scale`] and then stepping).
    pub fn step_scaled(
        &mut self,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
        grad_scale: Option<f64>,
    ) -> Result<()> {
        self.step_with(grads, lr, grad_scale, true)
    }

    /// [`Self::step_scaled`], with the in-place kernels or (`fused == false`) the tensor ops.
    pub fn step_with(
        &mut self,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
        grad_scale: Option<f64>,
        fused: bool,
    ) -> Result<()> {
        self.t += 1;
        let (b1, b2) = self.betas;
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for (name, var) in &self.vars {
            let Some(g) = grads.get(name) else { continue };
            let keep = (decays(name, var.rank()) && self.weight_decay > 0.0)
                .then_some(1.0 - lr * self.weight_decay);
            let (m, v) = (&self.m[name], &self.v[name]);
            let in_place = fused
                && [var.as_tensor(), g, m, v]
                    .iter()
                    .all(|t| optim_kernels::applies(t) && t.dims() == var.dims())
                && [var.as_tensor(), m, v].iter().all(|t| t.is_contiguous());
            if in_place {
                optim_kernels::adamw_update(
                    var.as_tensor(),
                    g,
                    m,
                    v,
                    self.betas,
                    (c1, c2),
                    self.eps,
                    lr,
                    keep,
                    grad_scale,
                )?;
                continue;
            }
            let scaled;
            let g = match grad_scale {
                Some(s) => {
                    scaled = (g * s)?;
                    &scaled
                }
                None => g,
            };
            let m = (m.affine(b1, 0.0)? + g.affine(1.0 - b1, 0.0)?)?;
            let v = (v.affine(b2, 0.0)? + g.sqr()?.affine(1.0 - b2, 0.0)?)?;
            let mut p = var.as_tensor().detach();
            if let Some(keep) = keep {
                p = p.affine(keep, 0.0)?;
            }
            let denom = ((&v / c2)?.sqrt()? + self.eps)?;
            let update = ((&m / c1)? / denom)?;
            var.set(&(p - (update * lr)?)?)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }

    /// The moments as named tensors (`m.<name>`, `v.<name>`), for a checkpoint. They are
    /// copies: [`Self::step`] updates the moments in place.
    pub fn state(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (prefix, moments) in [("m", &self.m), ("v", &self.v)] {
            for (name, t) in moments {
                out.insert(format!("{prefix}.{name}"), owned(t)?);
            }
        }
        Ok(out)
    }

    /// Restores moments written by [`Self::state`] and the update count (as copies, which the
    /// next steps update in place).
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
                dst.insert(name.clone(), owned(s)?);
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

    /// Clipping's rescale in place gives candle's `g * s` bit for bit, on a gradient that
    /// spans several kernel chunks (with -0 and a non-contiguous one, which take the
    /// composition), and scales the norm by `s`.
    #[test]
    fn scale_in_place_equals_the_composition() {
        let dev = Device::Cpu;
        let n = 70_001usize;
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919) % 2003) as f32 / 1001.5 - 1.0)
            .chain([-0.0])
            .collect();
        let g = Tensor::from_vec(v, n + 1, &dev).unwrap();
        let t = Tensor::from_vec((0..12).map(|i| i as f32).collect(), (3, 4), &dev)
            .unwrap()
            .t()
            .unwrap();
        let mut acc = Accumulated::default();
        acc.grads.insert("g".into(), g.copy().unwrap());
        acc.grads.insert("t".into(), t.clone());
        let before = acc.norm().unwrap();
        let s = 0.337_f64;
        acc.scale(s).unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            v.iter().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(&acc.grads["g"]), bits(&(&g * s).unwrap()));
        assert_eq!(bits(&acc.grads["t"]), bits(&(&t * s).unwrap()));
        let after = acc.norm().unwrap();
        assert!((after / before - s).abs() < 1e-6, "{after} / {before}");
    }

    fn params(seed: u64) -> (BTreeMap<String, Var>, Vec<BTreeMap<String, Tensor>>) {
        // Sizes that span several kernel chunks and end mid-chunk; a decaying matrix, a bias.
        let dev = Device::Cpu;
        let shapes = [("a.weight", (300usize, 251usize)), ("a.bias", (1, 77_777))];
        let mut rng = seed;
        let mut draw = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    rng = rng
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
                })
                .collect()
        };
        let mut vars = BTreeMap::new();
        for (name, (r, c)) in shapes {
            let t = Tensor::from_vec(draw(r * c), (r, c), &dev).unwrap();
            vars.insert(name.to_string(), Var::from_tensor(&t).unwrap());
        }
        let steps = (0..3)
            .map(|_| {
                shapes
                    .iter()
                    .map(|&(name, (r, c))| {
                        // The matrix's gradient arrives as a transposed (strided) view.
                        let g = if r > 1 {
                            Tensor::from_vec(draw(r * c), (c, r), &dev)
                                .unwrap()
                                .t()
                                .unwrap()
                        } else {
                            Tensor::from_vec(draw(r * c), (r, c), &dev).unwrap()
                        };
                        (name.to_string(), g)
                    })
                    .collect()
            })
            .collect();
        (vars, steps)
    }

    #[test]
    fn in_place_update_equals_the_tensor_ops_bit_for_bit() {
        let run = |fused: bool| {
            let (vars, steps) = params(7);
            let mut opt = AdamW::new(vars.clone(), (0.9, 0.999), 1e-8, 0.05).unwrap();
            let mut before = None;
            for (i, grads) in steps.iter().enumerate() {
                let id = opt.m["a.weight"].id();
                // Every other step rescales the gradients, as clipping does.
                let scale = (i % 2 == 1).then_some(0.37);
                opt.step_with(grads, 1e-3 * (i + 1) as f64, scale, fused)
                    .unwrap();
                // The kernels update the moment tensors in place; the tensor ops replace them.
                assert_eq!(opt.m["a.weight"].id() == id, fused);
                if i == 0 {
                    before = Some(opt.state().unwrap());
                }
            }
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let params: Vec<Vec<f32>> = vars.values().map(|v| flat(v.as_tensor())).collect();
            let state: Vec<Vec<f32>> = opt.state().unwrap().values().map(flat).collect();
            let before: Vec<Vec<f32>> = before.unwrap().values().map(flat).collect();
            (params, state, before)
        };
        let (p_fused, s_fused, b_fused) = run(true);
        let (p_ops, s_ops, b_ops) = run(false);
        assert_eq!(p_fused, p_ops, "parameters");
        assert_eq!(s_fused, s_ops, "moments");
        // A state taken after the first step is a copy: later in-place steps leave it alone.
        assert_eq!(b_fused, b_ops, "state after step 1");
        assert_ne!(b_fused, s_fused);
        // The parameters moved.
        let (vars, _) = params(7);
        let start: Vec<f32> = vars["a.bias"].flatten_all().unwrap().to_vec1().unwrap();
        assert_ne!(p_fused[0], start);
    }

    #[test]
    fn norm_equals_the_f64_tensor_ops() {
        let (vars, steps) = params(11);
        let acc = Accumulated {
            grads: steps[0].clone(),
        };
        let expected = steps[0]
            .values()
            .map(|g| {
                g.to_dtype(DType::F64)
                    .unwrap()
                    .sqr()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f64>()
                    .unwrap()
            })
            .sum::<f64>()
            .sqrt();
        assert_eq!(acc.norm().unwrap(), expected);
        assert!(expected > 100.0, "{expected}");
        drop(vars);
    }
}
