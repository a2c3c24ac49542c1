//! The product count of `gr1_kernels::flops` adds exactly `2 m n k` per product. Its own test
//! binary (one process, one test), so no other test's products enter the count.

use candle_core::{Device, Tensor, Var};
use gr1_kernels::flops::product_flops;
use gr1_kernels::{Bf16Weight, Kernels};

#[test]
fn linear_layers_count_two_m_n_k_per_product() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let (rows, d_in, d_out) = (5usize, 7usize, 3usize);
    let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (rows, d_in), &dev)?)?;
    let w = Var::from_tensor(&Tensor::randn(0f32, 1.0, (d_out, d_in), &dev)?)?;
    let b = Tensor::zeros(d_out, candle_core::DType::F32, &dev)?;
    let cache = Bf16Weight::default();
    let layer = |x: &Tensor| {
        gr1_kernels::linear(Kernels::FAST, x, w.as_tensor(), Some(&b), true, &cache)
            .expect("f32 on the CPU")
    };
    let one = (2 * rows * d_in * d_out) as u64;

    // Inference: one product.
    let before = product_flops();
    let y = layer(&x.as_tensor().detach())?;
    assert_eq!(y.dims(), [rows, d_out]);
    assert_eq!(product_flops() - before, one);

    // Training: the forward product, then dX = G W and dW = G^T X in the backward pass.
    let before = product_flops();
    let grads = layer(x.as_tensor())?.sum_all()?.backward()?;
    assert!(grads.get(x.as_tensor()).is_some() && grads.get(w.as_tensor()).is_some());
    assert_eq!(product_flops() - before, 3 * one);
    Ok(())
}
