//! The pre-norm ViT block of timm, as copied into bytedance/GR-1@4a2e956:models/vision_transformer.py.
//!
//! One block type serves the MAE image encoder (ViT-B/16, LayerNorm eps 1e-6) and GR-1's video
//! decoder (16 heads, plain `nn.LayerNorm`, eps 1e-5). Keys: `norm1`, `attn.qkv`, `attn.proj`,
//! `norm2`, `mlp.fc1`, `mlp.fc2`. Attention is bidirectional with no mask; there is no dropout
//! or drop-path in any configuration GR-1 uses.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;
use gr1_kernels::{BlockActivation, Kernels};
use serde::{Deserialize, Serialize};

use crate::activation::Activation;
use crate::attention::{multi_head_self_attention, ScoreMask};
use crate::linear::Linear;
use crate::norm::LayerNorm;

/// Hyper-parameters of one ViT block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VitBlockConfig {
    /// Token width.
    pub dim: usize,
    /// Attention heads (head dim = `dim / num_heads`, scale `head_dim^-0.5`).
    pub num_heads: usize,
    /// MLP width as a multiple of `dim` (4).
    pub mlp_ratio: f64,
    /// Whether `attn.qkv` has a bias (true in GR-1's uses).
    pub qkv_bias: bool,
    /// LayerNorm epsilon of `norm1` and `norm2`.
    pub layer_norm_eps: f64,
}

impl VitBlockConfig {
    /// MLP hidden width, `int(dim * mlp_ratio)` as timm computes it.
    pub fn mlp_hidden(&self) -> usize {
        (self.dim as f64 * self.mlp_ratio) as usize
    }
}

/// timm `Attention`: packed `qkv` (q|k|v blocks, each head-major) and `proj`.
#[derive(Debug, Clone)]
struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
    kernels: Kernels,
}

impl Attention {
    fn new(cfg: &VitBlockConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            qkv: Linear::with_bias(cfg.dim, 3 * cfg.dim, cfg.qkv_bias, k, vb.pp("qkv"))?,
            proj: Linear::new(cfg.dim, cfg.dim, k, vb.pp("proj"))?,
            num_heads: cfg.num_heads,
            scale: ((cfg.dim / cfg.num_heads) as f64).powf(-0.5),
            kernels: k,
        })
    }
}

impl Module for Attention {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let qkv = self.qkv.forward(xs)?; // (b, n, 3c)
        let (heads, scale, mask) = (self.num_heads, self.scale, ScoreMask::default());
        let ys = multi_head_self_attention(&qkv, heads, scale, mask, None, self.kernels)?;
        self.proj.forward(&ys)
    }
}

/// A timm ViT block: `x + attn(norm1(x))`, then `x + mlp(norm2(x))` with exact GELU.
#[derive(Debug, Clone)]
pub struct VitBlock {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    kernels: Kernels,
}

impl VitBlock {
    /// Loads one block from `vb` (e.g. `blocks.3` or `decoder_blocks.0`).
    pub fn new(cfg: &VitBlockConfig, k: Kernels, vb: VarBuilder) -> Result<Self> {
        let (dim, hidden, eps) = (cfg.dim, cfg.mlp_hidden(), cfg.layer_norm_eps);
        Ok(Self {
            norm1: LayerNorm::new(dim, eps, k, vb.pp("norm1"))?,
            attn: Attention::new(cfg, k, vb.pp("attn"))?,
            norm2: LayerNorm::new(dim, eps, k, vb.pp("norm2"))?,
            fc1: Linear::new(dim, hidden, k, vb.pp("mlp").pp("fc1"))?,
            fc2: Linear::new(hidden, dim, k, vb.pp("mlp").pp("fc2"))?,
            kernels: k,
        })
    }

    /// The block layer by layer: `x + attn(norm1(x))`, then `x + fc2(gelu(fc1(norm2(x))))`.
    pub fn forward_layers(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = (xs + self.attn.forward(&self.norm1.forward(xs)?)?)?;
        let hidden = self.fc1.forward(&self.norm2.forward(&xs)?)?;
        let hidden = Activation::Gelu.apply(&hidden, self.kernels)?;
        &xs + self.fc2.forward(&hidden)?
    }

    /// The block on `[head; tail]`: `head` `(b, q, dim)` and one `tail` `(n, dim)` repeated for
    /// every batch element (the video decoders' mask tokens). In training on the CPU gr1's
    /// kernels run the tail's `norm1` and q|k|v projection once rather than `b` times
    /// ([`gr1_kernels::block_shared_tail`]); otherwise it is [`Module::forward`] on the
    /// concatenation.
    pub fn forward_with_shared_tail(&self, head: &Tensor, tail: &Tensor) -> Result<Tensor> {
        if let Some(ys) = gr1_kernels::block_shared_tail(self.kernels, &self.spec(), head, tail) {
            return ys;
        }
        let (b, _, _) = head.dims3()?;
        let (n, c) = tail.dims2()?;
        let tail = tail.unsqueeze(0)?.broadcast_as((b, n, c))?; // (b, n, c)
        self.forward(&Tensor::cat(&[head, &tail], 1)?)
    }

    /// The block's parameters as gr1's block node takes them.
    fn spec(&self) -> gr1_kernels::Block<'_> {
        gr1_kernels::Block {
            ln_1: self.norm1.kernel_args(),
            ln_2: self.norm2.kernel_args(),
            qkv: self.attn.qkv.kernel_args(),
            proj: self.attn.proj.kernel_args(),
            fc1: self.fc1.kernel_args(),
            fc2: self.fc2.kernel_args(),
            transposed: true,
            activation: Some(BlockActivation::Gelu),
            heads: self.attn.num_heads,
            scale: self.attn.scale,
            mask: ScoreMask::default(),
            attn_dropout: 0.0,
            resid_dropout: (0.0, 0.0),
        }
    }
}

impl Module for VitBlock {
    /// `(b, n, dim)` -> `(b, n, dim)`: [`VitBlock::forward_layers`], or in training on the CPU
    /// (f32, gr1's kernels) the same as one autograd node ([`gr1_kernels::block`]), bit for bit.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        if let Some(ys) = gr1_kernels::block(self.kernels, &self.spec(), xs, None) {
            return ys;
        }
        self.forward_layers(xs)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Module, Tensor, Var};
    use candle_nn::{VarBuilder, VarMap};
    use gr1_kernels::Kernels;
    use gr1_testkit::{assert_same, outputs_and_grads, values};

    use crate::{VitBlock, VitBlockConfig};

    /// Block nodes of gr1's kernels built on this thread so far.
    fn calls() -> usize {
        gr1_kernels::blocks_applied()
    }

    /// `count` ViT blocks (`blocks.{i}`) of fresh variables, their norms and biases moved off
    /// the default 1 and 0 so that their gradients matter.
    fn vit_blocks(cfg: &VitBlockConfig, count: usize) -> (VarMap, Vec<VitBlock>) {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let blocks = (0..count)
            .map(|i| VitBlock::new(cfg, Kernels::FAST, vb.pp(format!("blocks.{i}"))).unwrap())
            .collect();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            if name.contains("norm") || name.ends_with("bias") {
                let t = Tensor::randn(0f32, 0.5, var.dims(), &dev).unwrap();
                var.set(&(var.as_tensor() + t).unwrap()).unwrap();
            }
        }
        (varmap, blocks)
    }

    /// Two blocks in a row, fused and layer by layer: the same outputs, input gradient and
    /// parameter gradients, bit for bit.
    #[test]
    fn fused_vit_blocks_equal_the_per_layer_nodes_bit_for_bit() {
        let dev = Device::Cpu;
        let cfg = VitBlockConfig {
            dim: 32,
            num_heads: 4,
            mlp_ratio: 4.0,
            qkv_bias: true,
            layer_norm_eps: 1e-5,
        };
        let (varmap, blocks) = vit_blocks(&cfg, 2);
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (3, 13, 32), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (3, 13, 32), &dev).unwrap();
        let run = |fused: bool| {
            let mut h = x.as_tensor().clone();
            for b in &blocks {
                h = if fused {
                    b.forward(&h).unwrap()
                } else {
                    b.forward_layers(&h).unwrap()
                };
            }
            outputs_and_grads(&h, &r, &x, &varmap)
        };
        let before = calls();
        let fused = run(true);
        assert_eq!(calls(), before + 2, "both blocks ran fused");
        let layers = run(false);
        assert_eq!(calls(), before + 2, "forward_layers runs no fused block");
        assert_eq!(fused.len(), 2 + 2 * 12);
        assert_same(&fused, &layers);
    }

    /// A shared tail (the decoders' mask tokens): the node's output and the gradients of the
    /// head, the tail and every parameter agree with the block layer by layer on the
    /// concatenation, to float rounding; none of them is all zero.
    #[test]
    fn shared_tail_equals_the_block_on_the_concatenation() {
        let dev = Device::Cpu;
        let cfg = VitBlockConfig {
            dim: 24,
            num_heads: 3,
            mlp_ratio: 2.0,
            qkv_bias: true,
            layer_norm_eps: 1e-5,
        };
        let (varmap, mut blocks) = vit_blocks(&cfg, 1);
        let block = blocks.remove(0);
        let head = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 3, 24), &dev).unwrap()).unwrap();
        let tail = Var::from_tensor(&Tensor::randn(0f32, 1.0, (17, 24), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (5, 20, 24), &dev).unwrap();
        let run = |shared: bool| {
            let y = if shared {
                block
                    .forward_with_shared_tail(head.as_tensor(), tail.as_tensor())
                    .unwrap()
            } else {
                let t = tail
                    .as_tensor()
                    .unsqueeze(0)
                    .unwrap()
                    .broadcast_as((5, 17, 24))
                    .unwrap();
                block
                    .forward_layers(&Tensor::cat(&[head.as_tensor(), &t], 1).unwrap())
                    .unwrap()
            };
            let grads = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
            let mut out = vec![("output".to_string(), values(&y))];
            out.push(("head".into(), values(grads.get(head.as_tensor()).unwrap())));
            out.push(("tail".into(), values(grads.get(tail.as_tensor()).unwrap())));
            for (name, var) in varmap.data().lock().unwrap().iter() {
                out.push((name.clone(), values(grads.get(var.as_tensor()).unwrap())));
            }
            out
        };
        let before = calls();
        let shared = run(true);
        assert_eq!(calls(), before + 1, "the shared-tail node ran");
        let layers = run(false);
        assert_eq!(shared.len(), 3 + 12);
        for ((name, a), (_, b)) in shared.iter().zip(&layers) {
            assert_eq!(a.len(), b.len(), "{name}");
            let scale = b.iter().fold(1f32, |m, v| m.max(v.abs()));
            let diff = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff <= 2e-6 * scale, "{name}: {diff} (scale {scale})");
            assert!(a.iter().any(|v| *v != 0.0), "{name} is all zero");
        }
    }

    /// Inside `param_grads::collect`, the blocks (plain and with a shared tail) hand their
    /// parameters' gradients over: the same values bit for bit as through the packed input,
    /// none of them left in candle's store; differentiated outside `collect`, a clear error.
    #[test]
    fn handed_over_gradients_equal_the_packed_ones_bit_for_bit() {
        use gr1_kernels::param_grads;
        let dev = Device::Cpu;
        let cfg = VitBlockConfig {
            dim: 24,
            num_heads: 3,
            mlp_ratio: 2.0,
            qkv_bias: true,
            layer_norm_eps: 1e-5,
        };
        let (varmap, blocks) = vit_blocks(&cfg, 2);
        let head = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 3, 24), &dev).unwrap()).unwrap();
        let tail = Var::from_tensor(&Tensor::randn(0f32, 1.0, (17, 24), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1.0, (5, 20, 24), &dev).unwrap();
        let forward = || {
            let y = blocks[0]
                .forward_with_shared_tail(head.as_tensor(), tail.as_tensor())
                .unwrap();
            blocks[1].forward(&y).unwrap()
        };
        let named = |y: &Tensor, grad: &dyn Fn(&Tensor) -> Option<Tensor>| {
            let mut out = vec![("output".to_string(), values(y))];
            for (name, t) in [("head", head.as_tensor()), ("tail", tail.as_tensor())] {
                out.push((name.into(), values(&grad(t).unwrap())));
            }
            for (name, var) in varmap.data().lock().unwrap().iter() {
                let g = grad(var.as_tensor()).unwrap_or_else(|| panic!("{name}"));
                out.push((name.clone(), values(&g)));
            }
            out
        };
        let before = calls();
        let y = forward();
        let store = y.mul(&r).unwrap().sum_all().unwrap().backward().unwrap();
        let packed = named(&y, &|t| store.get(t).cloned());

        let ((y, store), sunk) = param_grads::collect(|| {
            let y = forward();
            let store = y.mul(&r)?.sum_all()?.backward()?;
            candle_core::Result::Ok((y, store))
        })
        .unwrap();
        assert_eq!(calls(), before + 4, "all four blocks ran fused");
        assert_eq!(sunk.len(), 2 * 12, "every parameter handed over");
        for var in varmap.all_vars() {
            assert!(store.get(var.as_tensor()).is_none(), "left in the store");
        }
        let handed = named(&y, &|t| param_grads::gradient(t, &store, &sunk).unwrap());
        assert_eq!(handed.len(), 3 + 2 * 12);
        assert_same(&handed, &packed);

        let (y, _) = param_grads::collect(|| candle_core::Result::Ok(forward())).unwrap();
        let err = y.sum_all().unwrap().backward().unwrap_err().to_string();
        assert!(err.contains("differentiated outside it"), "{err}");
    }

    /// With frozen parameters only the input's gradient is made, and it is the same.
    #[test]
    fn frozen_parameters_get_no_gradient() {
        let dev = Device::Cpu;
        let cfg = VitBlockConfig {
            dim: 16,
            num_heads: 2,
            mlp_ratio: 2.0,
            qkv_bias: false,
            layer_norm_eps: 1e-6,
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        VitBlock::new(&cfg, Kernels::FAST, vb).unwrap();
        let frozen: std::collections::HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), (v.as_tensor().detach() + 0.1).unwrap()))
            .collect();
        let vb = VarBuilder::from_tensors(frozen, DType::F32, &dev);
        let block = VitBlock::new(&cfg, Kernels::FAST, vb).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (2, 5, 16), &dev).unwrap()).unwrap();
        let grad_of = |fused: bool| {
            let y = if fused {
                block.forward(x.as_tensor()).unwrap()
            } else {
                block.forward_layers(x.as_tensor()).unwrap()
            };
            let g = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
            values(g.get(x.as_tensor()).unwrap())
        };
        let before = calls();
        let fused = grad_of(true);
        assert_eq!(calls(), before + 1);
        let layers = grad_of(false);
        assert_eq!(fused, layers);
        let y = block.forward(x.as_tensor()).unwrap();
        assert_ne!(
            values(&y),
            values(x.as_tensor()),
            "the block does something"
        );
    }
}
