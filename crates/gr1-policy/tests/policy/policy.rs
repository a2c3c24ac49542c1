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

const KNOWN: [&str; 3] = [
    "open the drawer",
    "push the sliding door to the left side",
    "turn on the led light",
];

fn known(model: &gr1_model::Gr1) -> std::sync::Arc<gr1_policy::KnownInstructions> {
    let texts = KNOWN.iter().map(|s| s.to_string()).collect();
    std::sync::Arc::new(gr1_policy::KnownInstructions::new(model, &tokenizer(), texts).unwrap())
}

#[test]
fn a_new_phrasing_is_read_as_the_nearest_known_one_in_both_modes() {
    let model = model();
    let k = known(&model);
    let tok = tokenizer();
    // A known phrasing is read as itself.
    let exact = k.nearest(&model, &tok, "open the drawer").unwrap();
    assert!(exact.exact && exact.text == "open the drawer" && exact.distance == 0.0);
    for new in [
        "please open that drawer",
        "turn the led on",
        "slide the door left",
    ] {
        let snap = k.nearest(&model, &tok, new).unwrap();
        assert!(
            !snap.exact && KNOWN.contains(&snap.text.as_str()),
            "{snap:?}"
        );
        // The nearest: no known phrasing is closer than the one chosen.
        let token = |t: &str| {
            let ids =
                candle_core::Tensor::new(tok.encode(t, false).unwrap(), &candle_core::Device::Cpu)
                    .unwrap()
                    .unsqueeze(0)
                    .unwrap();
            let f = model.encoders.encode_language(&ids).unwrap();
            model
                .core
                .embed_language(&f)
                .unwrap()
                .flatten_all()
                .unwrap()
        };
        let q = token(new);
        for other in KNOWN {
            let d: f32 = (token(other) - &q)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                .sqrt();
            assert!(
                d >= snap.distance - 1e-4,
                "{other} at {d} is nearer than {snap:?}"
            );
        }
        // The policy acts on the phrasing as if it had been sent, cached and uncached alike.
        for mode in [InferenceMode::Cached, InferenceMode::Uncached] {
            let mut snapping =
                policy(&model, mode).with_known_instructions(std::sync::Arc::clone(&k));
            let mut plain = policy(&model, mode);
            snapping.reset(new).unwrap();
            plain.reset(&snap.text).unwrap();
            assert_eq!(snapping.instruction(), Some(new));
            assert_eq!(snapping.snapped(), Some(&snap));
            for step in 0..3 {
                let (a, b) = (
                    snapping.step(&observation(step, 5)).unwrap(),
                    plain.step(&observation(step, 5)).unwrap(),
                );
                assert_eq!(a.arm, b.arm, "{new}, {mode:?}, step {step}");
            }
        }
    }
}

#[test]
fn with_a_bag_of_words_tower_a_reordered_phrasing_is_read_at_distance_zero() {
    let mut cfg = gr1_model::Gr1Config::tiny();
    cfg.seq_len = 3;
    let mut tensors: std::collections::BTreeMap<_, _> =
        gr1_testkit::load_tensors(&fixture("model.safetensors"))
            .into_iter()
            .collect();
    gr1_encoders::bag_of_words_init(&mut tensors, "model_clip.", &cfg.clip).unwrap();
    let (model, _) = gr1_model::build_model(
        &cfg,
        &gr1_model::WeightStore::from_tensors("fixture", tensors.into_iter().collect()),
        &candle_core::Device::Cpu,
        gr1_model::Kernels::FAST,
    )
    .unwrap();
    let k = known(&model);
    let snap = k.nearest(&model, &tokenizer(), "the drawer open").unwrap();
    assert_eq!(snap.text, "open the drawer");
    assert!(!snap.exact && snap.distance < 1e-3, "{snap:?}");
}

#[test]
fn a_bad_known_instructions_file_is_refused_naming_the_file_and_the_entry() {
    let dir = tempfile::tempdir().unwrap();
    let read = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        gr1_policy::known::read_known_instructions(&p)
    };
    assert_eq!(
        read("list.json", r#"["open the drawer", "close the drawer"]"#).unwrap(),
        ["open the drawer", "close the drawer"]
    );
    assert_eq!(
        read(
            "tasks.json",
            r#"{"open_drawer": ["open the drawer", "pull the drawer"]}"#
        )
        .unwrap(),
        ["open the drawer", "pull the drawer"]
    );
    for (name, text, expected) in [
        ("notjson.json", "open the drawer", "is not JSON"),
        (
            "number.json",
            r#"{"open_drawer": ["open the drawer", 3]}"#,
            "`open_drawer`[1] is not a non-empty string",
        ),
        (
            "nolist.json",
            r#"{"open_drawer": "open the drawer"}"#,
            "`open_drawer` is not a list",
        ),
        ("empty.json", "[]", "no phrasing"),
    ] {
        let e = read(name, text).unwrap_err();
        assert!(e.contains(name) && e.contains(expected), "{e}");
    }
}
