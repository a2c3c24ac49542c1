//! Long-horizon chains of 5 tasks, drawn as CALVIN draws its evaluation sequences: each task
//! must be feasible in the state the previous ones leave, and no task repeats in a chain.
//! The state after a task is found by letting the noiseless expert do it.

use serde::{Deserialize, Serialize};

use crate::expert::{Expert, ExpertConfig};
use crate::rng::SimRng;
use crate::scene::Scene;
use crate::task::{Task, TaskSet};
use crate::world::World;

/// Tasks per chain.
pub const CHAIN_LEN: usize = 5;

/// A start state and its 5 tasks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Chain {
    /// The start state.
    pub start: World,
    /// The tasks, in order.
    pub tasks: Vec<Task>,
}

/// Lets the expert do `task` from `w` (changing `w`), calling `on_step(state before, label)`
/// for every step (the label is the action to record: see [`ExpertConfig::clean_labels`]; the
/// world is driven with the executed one); returns whether the oracle saw success, after at most
/// `max_steps` steps. The expert keeps going after success until its plan is done (releasing,
/// moving up).
pub fn run_expert(
    w: &mut World,
    task: Task,
    cfg: ExpertConfig,
    rng: SimRng,
    max_steps: usize,
    mut on_step: impl FnMut(&World, &[f32; 7]),
) -> (bool, usize) {
    let start = w.clone();
    let mut expert = Expert::new(task, w, cfg, rng);
    let mut ok = false;
    let mut n = 0;
    while !expert.done() && n < max_steps {
        let (label, a) = expert.act_labelled(w);
        if expert.done() {
            break;
        }
        on_step(w, &label);
        w.step(&a);
        n += 1;
        ok |= task.succeeded(&start, w);
    }
    (ok, n)
}

/// A feasible task of `set` for `w` that is not in `used`, or None; tasks that leave a block in
/// the hand are only drawn when `last` (this world has no placing tasks to follow them).
pub fn draw_task(
    w: &World,
    set: TaskSet,
    used: &[Task],
    last: bool,
    rng: &mut SimRng,
) -> Option<Task> {
    let options: Vec<Task> = set
        .tasks()
        .into_iter()
        .filter(|t| !used.contains(t) && t.feasible(w) && (last || !t.ends_holding()))
        .collect();
    (!options.is_empty()).then(|| options[rng.below(options.len())])
}

/// Draws chain `index` of a seeded set in `scene`, its tasks from `set`.
pub fn draw_chain(scene: Scene, set: TaskSet, seed: u64, index: u64) -> Chain {
    let mut attempt = 0u64;
    loop {
        let mut rng = SimRng::derive(seed, index * 1000 + attempt);
        attempt += 1;
        let start = World::random(scene, &mut rng);
        let mut w = start.clone();
        let mut tasks = Vec::new();
        let mut ok = true;
        for k in 0..CHAIN_LEN {
            let Some(t) = draw_task(&w, set, &tasks, k == CHAIN_LEN - 1, &mut rng) else {
                ok = false;
                break;
            };
            let noiseless = ExpertConfig {
                noise: 0.0,
                jitter: 0.0,
                ..ExpertConfig::default()
            };
            let (done, _) = run_expert(&mut w, t, noiseless, SimRng::new(0), 400, |_, _| {});
            if !done {
                ok = false;
                break;
            }
            tasks.push(t);
        }
        if ok {
            return Chain { start, tasks };
        }
    }
}

/// `n` chains of `scene` from `seed`, their tasks from `set` (the same seed and set, the same
/// chains).
pub fn draw_chains(scene: Scene, set: TaskSet, seed: u64, n: usize) -> Vec<Chain> {
    (0..n as u64)
        .map(|i| draw_chain(scene, set, seed, i))
        .collect()
}
