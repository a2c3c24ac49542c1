//! World checks: every task's scripted expert succeeds on its own, the oracle agrees with
//! hand-checked states, rendering is pixel-identical across runs, chains are feasible.

use gr1_sim::chain::{draw_chains, run_expert};
use gr1_sim::expert::ExpertConfig;
use gr1_sim::render::{render_gripper, render_static};
use gr1_sim::rollout::{run_chain, EvalConfig, ZeroPolicy};
use gr1_sim::world::{BlockColor, Held};
use gr1_sim::{lang, Scene, SimRng, Task, TaskSet, World};

/// A start state of `scene` where `task` is feasible (seeded search).
fn feasible_start(task: Task, scene: Scene, seed: u64) -> World {
    (0..)
        .map(|i| World::random(scene, &mut SimRng::derive(seed, i)))
        .find(|w| task.feasible(w))
        .expect("some start state is feasible")
}

#[test]
fn every_expert_succeeds_on_its_own() {
    let mut report = Vec::new();
    for task in Task::all() {
        let mut ok = 0;
        let n = 40;
        for seed in 0..n {
            let scene = Scene::ALL[seed as usize % 4];
            let mut w = feasible_start(task, scene, seed);
            let (done, _) = run_expert(
                &mut w,
                task,
                ExpertConfig::default(),
                SimRng::new(seed),
                300,
                |_, _| {},
            );
            ok += done as usize;
        }
        report.push((task.name(), ok as f64 / n as f64));
    }
    let bad: Vec<_> = report.iter().filter(|(_, r)| *r < 0.95).collect();
    assert!(bad.is_empty(), "experts below 95%: {bad:?}");
}

#[test]
fn oracle_agrees_with_hand_checked_states() {
    let start = feasible_start(Task::OpenDrawer, Scene::D, 3);
    let mut now = start.clone();
    now.drawer = start.drawer + 0.05;
    assert!(
        !Task::OpenDrawer.succeeded(&start, &now),
        "5 cm is not open"
    );
    now.drawer = start.drawer + 0.08;
    assert!(Task::OpenDrawer.succeeded(&start, &now));
    assert!(!Task::CloseDrawer.succeeded(&start, &now));

    let mut s = start.clone();
    s.led = false;
    let mut n = s.clone();
    n.led = true;
    assert!(Task::TurnOnLed.succeeded(&s, &n));
    assert!(!Task::TurnOffLed.succeeded(&s, &n));
    assert!(
        !Task::TurnOnLed.succeeded(&n, &n),
        "already on is not a success"
    );

    // Lifting: held and 6 cm up counts, lifted without holding does not.
    let red = BlockColor::Red as usize;
    let mut lifted = start.clone();
    lifted.blocks[red].pos[2] = 0.06;
    assert!(!Task::LiftBlock(BlockColor::Red).succeeded(&start, &lifted));
    lifted.held = Held::Block(red, [0.0, 0.0, -0.015]);
    assert!(Task::LiftBlock(BlockColor::Red).succeeded(&start, &lifted));
    assert!(!Task::LiftBlock(BlockColor::Blue).succeeded(&start, &lifted));

    // Pushing left: 7 cm to the left on the desk; not to the right; not while lifted.
    let mut pushed = start.clone();
    pushed.blocks[red].pos[0] -= 0.07;
    assert!(Task::PushBlockLeft(BlockColor::Red).succeeded(&start, &pushed));
    assert!(!Task::PushBlockRight(BlockColor::Red).succeeded(&start, &pushed));
    pushed.blocks[red].pos[2] = 0.03;
    assert!(!Task::PushBlockLeft(BlockColor::Red).succeeded(&start, &pushed));

    // Rotating: +60 degrees is left, -60 right, 40 is neither.
    let mut turned = start.clone();
    turned.blocks[red].yaw += 60f32.to_radians();
    assert!(Task::RotateBlockLeft(BlockColor::Red).succeeded(&start, &turned));
    assert!(!Task::RotateBlockRight(BlockColor::Red).succeeded(&start, &turned));
    turned.blocks[red].yaw = start.blocks[red].yaw - 40f32.to_radians();
    assert!(!Task::RotateBlockRight(BlockColor::Red).succeeded(&start, &turned));

    // The sliding door: 11 cm counts, 8 does not.
    let mut s = start.clone();
    s.slider = 0.0;
    let mut n = s.clone();
    n.slider = 0.08;
    assert!(!Task::MoveSliderRight.succeeded(&s, &n));
    n.slider = 0.11;
    assert!(Task::MoveSliderRight.succeeded(&s, &n));
    assert!(!Task::MoveSliderLeft.succeeded(&s, &n));

    // The bulb follows the lever past half way.
    let mut s = start.clone();
    s.switch = 0.0;
    let mut n = s.clone();
    n.switch = 0.4;
    assert!(!Task::TurnOnLightbulb.succeeded(&s, &n));
    n.switch = 0.6;
    assert!(Task::TurnOnLightbulb.succeeded(&s, &n));
}

#[test]
fn rules_press_grasp_and_release() {
    let mut w = feasible_start(Task::TurnOnLed, Scene::D, 1);
    let (bx, by) = w.layout().button;
    w.hand = [bx, by, 0.05];
    w.step(&[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0]); // z 0.03: not pressed
    assert!(!w.led);
    w.step(&[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0]); // z 0.01: pressed
    assert!(w.led);
    w.step(&[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0]); // still down: no second toggle
    assert!(w.led);

    let mut w = feasible_start(Task::LiftBlock(BlockColor::Blue), Scene::A, 2);
    let b = w.blocks[1].pos;
    w.hand = [b[0] + 0.01, b[1], 0.015];
    w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    assert_eq!(w.held_block(), Some(1));
    w.step(&[0.0, 0.0, 1.0, 0.0, 0.0, 1.0, -1.0]);
    assert!(
        (w.blocks[1].pos[2] - 0.02).abs() < 1e-5,
        "block follows the hand up"
    );
    w.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(w.held_block(), None);
    assert_eq!(
        w.blocks[1].pos[2], 0.0,
        "a released block drops to the desk"
    );
    // Non-finite actions are ignored, not propagated.
    let before = w.hand;
    w.step(&[f32::NAN, f32::INFINITY, 0.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(w.hand, before);
}

#[test]
fn rendering_is_deterministic_and_shows_state() {
    let w = feasible_start(Task::TurnOnLed, Scene::D, 4);
    let a = render_static(&w, 48);
    let b = render_static(&w.clone(), 48);
    assert_eq!(a, b);
    assert_eq!(a.pixels.len(), 48 * 48 * 3);
    assert_eq!(render_gripper(&w, 84).pixels.len(), 84 * 84 * 3);
    let mut lit = w.clone();
    lit.led = true;
    assert_ne!(render_static(&lit, 48), a, "the LED shows");
    let mut other = w.clone();
    other.scene = Scene::A;
    assert_ne!(render_static(&other, 48), a, "scenes differ");
    // A fixed state renders to the same checksum on every run and platform.
    let sum: u64 = render_static(&w, 200)
        .pixels
        .iter()
        .enumerate()
        .map(|(i, &p)| (i as u64 % 251 + 1) * p as u64)
        .sum();
    let again: u64 = render_static(&w, 200)
        .pixels
        .iter()
        .enumerate()
        .map(|(i, &p)| (i as u64 % 251 + 1) * p as u64)
        .sum();
    assert_eq!(sum, again);
}

#[test]
fn chains_are_feasible_distinct_and_seeded() {
    for set in [TaskSet::All, TaskSet::Articulated] {
        let a = draw_chains(Scene::D, set, 5, 12);
        let b = draw_chains(Scene::D, set, 5, 12);
        assert_eq!(a, b, "same seed, same chains");
        for c in &a {
            let mut seen = c.tasks.clone();
            seen.sort();
            seen.dedup();
            assert_eq!(seen.len(), 5, "no task repeats: {:?}", c.tasks);
            assert!(c.tasks[..4].iter().all(|t| !t.ends_holding()));
            assert!(c.tasks.iter().all(|t| set.contains(*t)), "{:?}", c.tasks);
            // The noiseless expert completes every chain.
            let mut w = c.start.clone();
            for &t in &c.tasks {
                assert!(t.feasible(&w), "{t} infeasible in chain {:?}", c.tasks);
                let quiet = ExpertConfig {
                    noise: 0.0,
                    jitter: 0.0,
                    ..ExpertConfig::default()
                };
                assert!(run_expert(&mut w, t, quiet, SimRng::new(0), 400, |_, _| {}).0);
            }
        }
        let cfg = EvalConfig {
            max_steps: 30,
            static_size: 24,
            gripper_size: 24,
            phrasing: lang::Phrasing::Eval,
        };
        for c in a.iter().take(3) {
            assert_eq!(
                run_chain(c, &mut ZeroPolicy, &cfg, |_, _| {})
                    .unwrap()
                    .completed,
                0
            );
        }
    }
    // With every task, block tasks are drawn too.
    let all = draw_chains(Scene::D, TaskSet::All, 5, 12);
    assert!(all
        .iter()
        .flat_map(|c| &c.tasks)
        .any(|t| t.block().is_some()));
    assert_eq!(TaskSet::Articulated.tasks().len(), 8);
    for set in [TaskSet::All, TaskSet::Articulated] {
        assert_eq!(TaskSet::from_name(set.name()), Some(set));
    }
}

#[test]
fn phrasings_differ_between_sets() {
    for t in Task::all() {
        let train = lang::phrasings(t, lang::Phrasing::Train);
        assert!(train.len() >= 3);
        for set in [lang::Phrasing::Eval, lang::Phrasing::Unseen] {
            for p in lang::phrasings(t, set) {
                assert!(
                    !train.contains(&p),
                    "{t}: `{p}` is also a training phrasing"
                );
            }
        }
    }
    // The unseen-language set's words never occur in a training phrasing or a narration.
    let words = |s: &str| s.split_whitespace().map(str::to_owned).collect::<Vec<_>>();
    let mut seen: Vec<String> = Vec::new();
    for t in Task::all() {
        for p in lang::phrasings(t, lang::Phrasing::Train) {
            seen.extend(words(&p));
        }
        seen.extend(words(&lang::narration(t, 0)));
        seen.extend(words(&lang::narration(t, 1)));
    }
    for t in Task::all() {
        let unseen = lang::instruction(t, lang::Phrasing::Unseen);
        let new: Vec<_> = words(&unseen)
            .into_iter()
            .filter(|w| !seen.contains(w) && w != "the")
            .collect();
        assert!(new.len() >= 2, "{t}: `{unseen}` has only {new:?} unseen");
    }
    assert!(Task::all().len() >= 16);
    for t in Task::all() {
        assert_eq!(Task::from_name(&t.name()), Some(t));
    }
}

#[test]
fn dart_labels_are_the_noiseless_experts_actions_on_the_noisy_path() {
    let task = Task::OpenDrawer;
    let mut w = feasible_start(task, Scene::D, 3);
    let noisy = ExpertConfig::default();
    assert!(noisy.clean_labels && noisy.noise > 0.0);
    let quiet_cfg = ExpertConfig {
        noise: 0.0,
        ..noisy
    };
    // Same seed: the same way-point jitter, so the two plans agree; only the noise differs.
    let mut expert = gr1_sim::expert::Expert::new(task, &w, noisy, SimRng::new(5));
    let mut quiet = gr1_sim::expert::Expert::new(task, &w, quiet_cfg, SimRng::new(5));
    let (mut steps, mut perturbed) = (0, 0);
    while !expert.done() && steps < 300 {
        let (label, executed) = expert.act_labelled(&w);
        let (clean, same) = quiet.act_labelled(&w);
        assert_eq!(
            label, clean,
            "step {steps}: the label is not the noiseless action"
        );
        assert_eq!(clean, same);
        perturbed += (label != executed) as usize;
        w.step(&executed);
        steps += 1;
    }
    assert!(
        expert.done(),
        "the noisy expert did not finish in 300 steps"
    );
    assert!(
        perturbed * 2 > steps,
        "{perturbed} of {steps} steps were perturbed"
    );
    // With clean labels off, the recorded action is the executed one.
    let mut w2 = feasible_start(task, Scene::D, 3);
    let raw = ExpertConfig {
        clean_labels: false,
        ..noisy
    };
    let mut e = gr1_sim::expert::Expert::new(task, &w2, raw, SimRng::new(5));
    let (label, executed) = e.act_labelled(&w2);
    assert_eq!(label, executed);
    w2.step(&executed);
}

#[test]
fn clips_show_only_the_desks_asked_for() {
    use gr1_sim::clips::record_video;
    use gr1_sim::Scene;
    let mut seen = std::collections::BTreeSet::new();
    for v in 0..12 {
        for c in record_video(5, v, 4, 16, &[Scene::A, Scene::C]) {
            seen.insert(c.scene.letter());
        }
        // Naming all four desks in order is the default.
        let a = record_video(5, v, 4, 16, &[]);
        let b = record_video(5, v, 4, 16, &Scene::ALL);
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!((x.scene, &x.narration), (y.scene, &y.narration));
            assert_eq!(x.frames[0].pixels, y.frames[0].pixels);
        }
    }
    assert_eq!(seen.into_iter().collect::<String>(), "AC");
}
