//! # gr1-testkit
//!
//! What the gr1 crates' tests share, and only their tests (every crate takes it as a
//! dev-dependency): where the committed fixtures lie, the golden tensors read from them, and
//! the comparisons the tests assert with.
//!
//! ```
//! use candle_core::{Device, Tensor};
//!
//! let a = Tensor::new(&[1f32, 2.0, 3.0], &Device::Cpu).unwrap();
//! let b = Tensor::new(&[1f32, 2.5, 3.0], &Device::Cpu).unwrap();
//! assert_eq!(gr1_testkit::max_abs_diff(&a, &b), 0.5);
//! assert!(gr1_testkit::fixture("gr1-tiny/config.json").is_file());
//! ```

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};

/// The repository's root folder.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `tests/fixtures/<path>` of the repository.
pub fn fixture(path: &str) -> PathBuf {
    repo_root().join("tests/fixtures").join(path)
}

/// `tests/fixtures/gr1-tiny/<name>`: the golden files of the official code (tiny config).
pub fn tiny(name: &str) -> PathBuf {
    fixture("gr1-tiny").join(name)
}

/// The Python the tests run (`$GR1_PYTHON`, default `python3`) if it imports every one of
/// `modules`. Otherwise `None` after a `SKIPPED` note, or a panic where `GR1_REQUIRE_PYTHON=1`
/// (CI), so a test that needs Python never passes there without running.
pub fn python_with(modules: &[&str]) -> Option<String> {
    let python = std::env::var("GR1_PYTHON").unwrap_or_else(|_| "python3".into());
    let required = std::env::var("GR1_REQUIRE_PYTHON").is_ok_and(|v| v == "1");
    let probe = std::process::Command::new(&python)
        .args(["-c", &format!("import {}", modules.join(", "))])
        .output();
    if probe.as_ref().is_ok_and(|o| o.status.success()) {
        return Some(python);
    }
    let list = modules.join(", ");
    assert!(!required, "GR1_REQUIRE_PYTHON=1 but {python} lacks {list}");
    eprintln!(
        "SKIPPED: {python} lacks {list} (pip install {})",
        modules.join(" ")
    );
    None
}

/// Every tensor of a safetensors fixture, on the CPU.
pub fn load_tensors(path: &std::path::Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

/// The largest absolute elementwise difference of two tensors of one shape (as f32).
pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let d = |t: &Tensor| t.to_dtype(candle_core::DType::F32).unwrap();
    (d(a) - d(b))
        .and_then(|t| t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .unwrap_or(0.0)
}

/// The largest magnitude in a tensor (0 for an empty one).
pub fn max_abs(t: &Tensor) -> f32 {
    t.to_dtype(candle_core::DType::F32)
        .and_then(|t| t.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .unwrap_or(0.0)
}

/// The values of an f32 tensor, flattened.
pub fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// The bits of an f32 tensor's values, flattened, for comparisons that must be exact.
pub fn bits(t: &Tensor) -> Vec<u32> {
    values(t).iter().map(|v| v.to_bits()).collect()
}

/// `n` values spread over `[-scale, scale]` in a pattern fixed by `seed`.
pub fn ramp(n: usize, seed: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|i| (((i * 7919 + seed * 104_729) % 2003) as f32 / 1001.5 - 1.0) * scale)
        .collect()
}

/// A tensor of `shape` filled by [`ramp`].
pub fn ramp_tensor(shape: &[usize], seed: usize, scale: f32) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(ramp(n, seed, scale), shape, &Device::Cpu).unwrap()
}

/// Each named variable's gradient in `got` agrees with the one in `expected` to `tol` times the
/// larger of 1 and the expected gradient's largest magnitude, which must not be 0.
pub fn assert_grads_agree(got: &GradStore, expected: &GradStore, vars: &[(&str, &Var)], tol: f32) {
    for (name, v) in vars {
        let (a, e) = (
            got.get(v.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient")),
            expected
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no expected gradient")),
        );
        assert_eq!(a.dims(), e.dims(), "{name}");
        let scale = max_abs_diff(e, &e.zeros_like().unwrap());
        let diff = max_abs_diff(a, e);
        assert!(
            scale > 0.0 && diff <= tol * scale.max(1.0),
            "{name}: {diff} of {scale}"
        );
    }
}

/// The output `h` and the gradients of `sum(h * r)` for `x` and every variable of `varmap` but
/// GPT-2's unused `wte`, by name, as values: what tests compare between two paths of a model.
pub fn outputs_and_grads(
    h: &Tensor,
    r: &Tensor,
    x: &Var,
    varmap: &candle_nn::VarMap,
) -> Vec<(String, Vec<f32>)> {
    let grads = h.mul(r).unwrap().sum_all().unwrap().backward().unwrap();
    let mut out = vec![("output".to_string(), values(h))];
    out.push(("x".into(), values(grads.get(x.as_tensor()).unwrap())));
    for (name, var) in varmap.data().lock().unwrap().iter() {
        if name.ends_with("wte.weight") {
            continue;
        }
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        out.push((name.clone(), values(g)));
    }
    out
}

/// The same named values bit for bit, none of them all zero.
pub fn assert_same(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) {
    assert_eq!(a.len(), b.len());
    for ((name, a), (_, b)) in a.iter().zip(b) {
        assert_eq!(a, b, "{name}");
        assert!(a.iter().any(|v| *v != 0.0), "{name} is all zero");
    }
}
