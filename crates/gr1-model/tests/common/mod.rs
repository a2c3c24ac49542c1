//! Shared helpers of the gr1-model integration tests: the tiny fixture and tensor comparisons.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use gr1_model::io::read_inputs;
use gr1_model::{build_model, Gr1, Gr1Config, Gr1Inputs, LoadedWeights, WeightStore};

pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/gr1-tiny")
        .join(name)
}

pub fn fixture_tensors() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture("model.safetensors"), &Device::Cpu).unwrap()
}

/// The fixture model built from `tensors` with the strict check.
pub fn model_from(tensors: HashMap<String, Tensor>) -> (Gr1, LoadedWeights) {
    build_model(
        &Gr1Config::tiny(),
        &WeightStore::from_tensors("fixture", tensors),
        &Device::Cpu,
    )
    .unwrap()
}

pub fn fixture_model() -> Gr1 {
    model_from(fixture_tensors()).0
}

pub fn fixture_inputs() -> Gr1Inputs {
    read_inputs(
        &fixture("inputs.safetensors"),
        &Gr1Config::tiny(),
        &Device::Cpu,
    )
    .unwrap()
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape");
    let a = a.to_dtype(DType::F32).unwrap();
    let b = b.to_dtype(DType::F32).unwrap();
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// `t` with `delta` added to index `i` of dimension `dim` (e.g. one timestep).
pub fn bump(t: &Tensor, dim: usize, i: usize, delta: f64) -> Tensor {
    let n = t.dim(dim).unwrap();
    let mut parts = Vec::new();
    if i > 0 {
        parts.push(t.narrow(dim, 0, i).unwrap());
    }
    parts.push((t.narrow(dim, i, 1).unwrap() + delta).unwrap());
    if i + 1 < n {
        parts.push(t.narrow(dim, i + 1, n - i - 1).unwrap());
    }
    Tensor::cat(&parts, dim).unwrap()
}
