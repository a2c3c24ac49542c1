//! The tiny fixture model and deterministic observations shared by the policy tests.

use std::sync::Arc;

use candle_core::Device;
use gr1_encoders::ClipTokenizer;
use gr1_model::{build_model, Gr1, Gr1Config, Kernels, WeightStore};
use gr1_policy::{Gr1Policy, Image, InferenceMode, Observation};
pub use gr1_testkit::tiny as fixture;

/// The tiny official model with the fixture's random weights, but a 10-step history so that
/// windows slide as in CALVIN.
pub fn model() -> Arc<Gr1> {
    let mut cfg = Gr1Config::tiny();
    cfg.seq_len = 10;
    let mut tensors = gr1_testkit::load_tensors(&fixture("model.safetensors"));
    // Ten timestep rows: the fixture's three, then seven more derived from them.
    let t = &tensors["embed_timestep.weight"];
    let rows: Vec<_> = (0..10)
        .map(|i| (t.get(i % 3).unwrap() * (1.0 + i as f64 * 0.1)).unwrap())
        .collect();
    tensors.insert(
        "embed_timestep.weight".into(),
        candle_core::Tensor::stack(&rows, 0).unwrap(),
    );
    Arc::new(
        build_model(
            &cfg,
            &WeightStore::from_tensors("fixture", tensors),
            &Device::Cpu,
            Kernels::FAST,
        )
        .unwrap()
        .0,
    )
}

pub fn tokenizer() -> Arc<ClipTokenizer> {
    Arc::new(ClipTokenizer::embedded())
}

pub fn policy(model: &Arc<Gr1>, mode: InferenceMode) -> Gr1Policy {
    Gr1Policy::new(Arc::clone(model), tokenizer(), mode)
}

/// A deterministic frame: the same in Rust and in scripts/gr1_client.py
/// (`pixel[y, x, c] = (7 * y + 3 * x + 11 * c + 13 * step + salt) % 256`).
pub fn frame(side: usize, step: usize, salt: usize) -> Image {
    let mut pixels = Vec::with_capacity(side * side * 3);
    for y in 0..side {
        for x in 0..side {
            for c in 0..3 {
                pixels.push(((7 * y + 3 * x + 11 * c + 13 * step + salt) % 256) as u8);
            }
        }
    }
    Image {
        height: side,
        width: side,
        pixels,
    }
}

/// The deterministic robot_obs of a step (15 values, gripper alternating every 4 steps).
pub fn robot_obs(step: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..15).map(|i| ((i + step) as f32 * 0.37).sin()).collect();
    v[14] = if (step / 4).is_multiple_of(2) {
        1.0
    } else {
        -1.0
    };
    v
}

pub fn observation(step: usize, salt: usize) -> Observation {
    let (arm, gripper) = Observation::state_from_slice(&robot_obs(step)).unwrap();
    Observation {
        rgb_static: frame(200, step, salt),
        rgb_gripper: Some(frame(84, step, salt + 1)),
        arm,
        gripper,
    }
}
