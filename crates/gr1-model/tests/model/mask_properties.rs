//! Properties of GR-1's token layout and attention mask (spec section 1.5), checked on the
//! whole model with the tiny fixture weights.

use crate::common::*;
use candle_core::{IndexOp, Tensor};
use gr1_model::{Gr1Inputs, Gr1Outputs, RobotState, TrainingTargets};

fn run(inputs: &Gr1Inputs, targets: TrainingTargets) -> Gr1Outputs {
    let model = fixture_model();
    let layout = model.config().layout(targets);
    model.forward(inputs, &layout, None, None).unwrap()
}

/// Max difference of every prediction at timesteps `ts` of batch row `b`.
fn diff_at(a: &Gr1Outputs, b: &Gr1Outputs, row: usize, ts: std::ops::Range<usize>) -> f32 {
    let preds = |o: &Gr1Outputs| {
        vec![
            o.arm_action_preds.clone(),
            o.gripper_action_preds.clone(),
            o.obs_preds.clone(),
            o.obs_hand_preds.clone(),
        ]
    };
    let mut worst = 0f32;
    for (x, y) in preds(a).into_iter().zip(preds(b)) {
        if let (Some(x), Some(y)) = (x, y) {
            let (x, y) = (x.i(row).unwrap(), y.i(row).unwrap());
            let (x, y) = (
                x.narrow(0, ts.start, ts.len()).unwrap(),
                y.narrow(0, ts.start, ts.len()).unwrap(),
            );
            worst = worst.max(max_abs_diff(&x, &y));
        }
    }
    worst
}

fn with_step_changed(inputs: &Gr1Inputs, t: usize) -> Gr1Inputs {
    let state = inputs.state.as_ref().unwrap();
    Gr1Inputs {
        rgb: bump(&inputs.rgb, 1, t, 0.7),
        hand_rgb: inputs.hand_rgb.as_ref().map(|h| bump(h, 1, t, -0.4)),
        state: Some(RobotState {
            arm: bump(&state.arm, 1, t, 1.5),
            gripper: bump(&state.gripper, 1, t, 0.3),
        }),
        language: inputs.language.clone(),
        attention_mask: inputs.attention_mask.clone(),
    }
}

#[test]
fn future_inputs_never_change_earlier_outputs() {
    let inputs = fixture_inputs();
    let base = run(&inputs, TrainingTargets::ALL);
    let l = inputs.rgb.dim(1).unwrap();
    for t in 1..l {
        let changed = run(&with_step_changed(&inputs, t), TrainingTargets::ALL);
        for row in 0..2 {
            let before = diff_at(&base, &changed, row, 0..t);
            assert!(
                before <= 1e-6,
                "row {row}: step {t} changed earlier outputs by {before}"
            );
        }
        // Row 0 has every step real: the change must be visible from step t on.
        assert!(
            diff_at(&base, &changed, 0, t..l) > 1e-3,
            "step {t} had no effect at all"
        );
    }
}

#[test]
fn padded_timesteps_never_change_real_ones() {
    // Row 1 of the fixture is right-padded (mask [1, 1, 0]).
    let inputs = fixture_inputs();
    assert_eq!(
        inputs.attention_mask.to_vec2::<i64>().unwrap()[1],
        vec![1, 1, 0]
    );
    let base = run(&inputs, TrainingTargets::ALL);
    let changed = run(&with_step_changed(&inputs, 2), TrainingTargets::ALL);
    assert!(diff_at(&base, &changed, 1, 0..2) <= 1e-6);
    // The padded step's own queries see only real keys, so its predictions do not move either.
    assert!(diff_at(&base, &changed, 1, 2..3) <= 1e-6);
    // Turning the padded step into a real one does change its predictions.
    let mut unmasked = inputs.clone();
    unmasked.attention_mask =
        Tensor::ones((2, 3), candle_core::DType::I64, &candle_core::Device::Cpu).unwrap();
    let real = run(&unmasked, TrainingTargets::ALL);
    assert!(diff_at(&base, &real, 1, 0..2) <= 1e-6);
    assert!(diff_at(&base, &real, 1, 2..3) > 1e-3);
}

#[test]
fn evaluation_and_finetuning_layouts_give_the_same_actions() {
    let inputs = fixture_inputs();
    let full = run(&inputs, TrainingTargets::ALL);
    let eval = run(&inputs, TrainingTargets::ACT_ONLY);
    assert!(eval.obs_preds.is_none() && eval.obs_targets.is_none());
    let d_arm = max_abs_diff(
        full.arm_action_preds.as_ref().unwrap(),
        eval.arm_action_preds.as_ref().unwrap(),
    );
    let d_grip = max_abs_diff(
        full.gripper_action_preds.as_ref().unwrap(),
        eval.gripper_action_preds.as_ref().unwrap(),
    );
    assert!(d_arm <= 1e-5 && d_grip <= 1e-5, "{d_arm} {d_grip}");
}

#[test]
fn query_tokens_never_change_observation_tokens() {
    let inputs = fixture_inputs();
    let base_model = fixture_model();
    let mut tensors = fixture_tensors();
    for key in [
        "action_queries.weight",
        "obs_queries.weight",
        "obs_hand_queries.weight",
    ] {
        let t = &tensors[key];
        // Not a constant shift or scale: embed_ln would normalise those away.
        tensors.insert(key.to_string(), t.sqr().unwrap());
    }
    let (changed_model, _) = model_from(tensors);
    let layout = base_model.config().layout(TrainingTargets::ALL);
    let hidden = |m: &gr1_model::Gr1| {
        let mut trace = gr1_model::Trace::new();
        m.forward(&inputs, &layout, None, Some(&mut trace)).unwrap();
        trace.remove("inter.last_hidden_state").unwrap()
    };
    let (a, b) = (hidden(&base_model), hidden(&changed_model));
    let n = layout.tokens_per_step();
    let kinds = layout.kinds();
    let mut query_moved = 0f32;
    for pos in 0..a.dim(1).unwrap() {
        let d = max_abs_diff(&a.narrow(1, pos, 1).unwrap(), &b.narrow(1, pos, 1).unwrap());
        if kinds[pos % n].is_query() {
            query_moved = query_moved.max(d);
        } else {
            assert!(d <= 1e-6, "observation token {pos} moved by {d}");
        }
    }
    assert!(
        query_moved > 1e-3,
        "the query outputs should depend on the query embeddings"
    );
}
