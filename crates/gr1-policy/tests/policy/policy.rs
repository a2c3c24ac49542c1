//! The policy's history rules and the equality of cached and uncached steps.

use crate::common::*;
use gr1_policy::{InferenceMode, PolicyError};

#[test]
fn cached_and_uncached_steps_give_the_same_actions_over_30_steps() {
    let model = model();
    let mut cached = policy(&model, InferenceMode::Cached);
    let mut uncached = policy(&model, InferenceMode::Uncached);
    let mut worst = 0f32;
    let mut seen = Vec::new();
    for subtask in ["open the drawer", "lift the red block from the table"] {
        cached.reset(subtask).unwrap();
        uncached.reset(subtask).unwrap();
        for step in 0..15 {
            let obs = observation(step, subtask.len());
            let a = cached.step(&obs).unwrap();
            let b = uncached.step(&obs).unwrap();
            for (x, y) in a.arm.iter().zip(b.arm) {
                worst = worst.max((x - y).abs());
            }
            worst = worst.max((a.gripper_logit - b.gripper_logit).abs());
            assert_eq!(a.gripper, b.gripper, "step {step}");
            seen.push(a.arm[0]);
            assert_eq!(cached.history_len(), (step + 1).min(10));
        }
    }
    assert!(worst <= 1e-5, "cached and uncached differ by {worst}");
    // The comparison means something only if the actions move with the window.
    let spread = seen.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
        - seen.iter().cloned().fold(f32::INFINITY, f32::min);
    assert!(spread > 1e-2, "actions barely change: {seen:?}");
    eprintln!("cached vs uncached: max |diff| {worst:.2e} over 30 steps");
}

#[test]
fn reset_clears_the_history_and_changes_the_instruction() {
    let model = model();
    let mut p = policy(&model, InferenceMode::Cached);
    assert!(matches!(
        p.step(&observation(0, 0)),
        Err(PolicyError::NoInstruction)
    ));
    p.reset("open the drawer").unwrap();
    let first = p.step(&observation(0, 0)).unwrap();
    p.step(&observation(1, 0)).unwrap();
    assert_eq!(p.history_len(), 2);
    p.reset("open the drawer").unwrap();
    assert_eq!(p.history_len(), 0);
    // After a reset the same first observation gives the same first action.
    assert_eq!(p.step(&observation(0, 0)).unwrap(), first);
    // Another instruction changes the action.
    p.reset("push the sliding door to the left side").unwrap();
    let other = p.step(&observation(0, 0)).unwrap();
    assert_ne!(other.arm, first.arm);
}

#[test]
fn bad_observations_are_named() {
    let model = model();
    let mut p = policy(&model, InferenceMode::Cached);
    p.reset("open the drawer").unwrap();
    let mut obs = observation(0, 0);
    obs.rgb_gripper = None;
    let e = p.step(&obs).unwrap_err().to_string();
    assert!(e.contains("`rgb_gripper`: missing"), "{e}");
    let mut obs = observation(0, 0);
    obs.rgb_static.pixels.truncate(10);
    let e = p.step(&obs).unwrap_err().to_string();
    assert!(
        e.contains("`rgb_static`: 10 bytes for 200 x 200 x 3"),
        "{e}"
    );
    let mut obs = observation(0, 0);
    obs.arm[2] = f32::NAN;
    assert!(p
        .step(&obs)
        .unwrap_err()
        .to_string()
        .contains("`state`: not finite"));
    assert_eq!(p.history_len(), 0, "a rejected observation is not appended");
    let e = p.reset(&"word ".repeat(80)).unwrap_err().to_string();
    assert!(e.contains("more than the context length 77"), "{e}");
}
