//! Closed-loop evaluation with CALVIN's long-horizon protocol: for every chain, reset the
//! world to its start state, give the policy the first subtask's instruction, step until the
//! oracle sees success or the step budget runs out, go on to the next subtask from where the
//! world is, and stop the chain at its first failure. The result is the paper's Table 1 row
//! (tasks completed in a row, 1..5, and the average length) plus per-task success rates.

use std::collections::BTreeMap;

use gr1_preprocess::Image;
use serde::{Deserialize, Serialize};

use crate::chain::{Chain, CHAIN_LEN};
use crate::error::{ControllerError, SimError};
use crate::lang::{instruction, Phrasing};
use crate::render::{render_gripper, render_static};
use crate::world::World;

/// What a policy sees at a step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Static camera (uint8 HxWx3).
    pub rgb_static: Image,
    /// Gripper camera.
    pub rgb_gripper: Image,
    /// CALVIN's 15-value `robot_obs`.
    pub robot_obs: [f32; 15],
}

/// A policy driving the world.
pub trait Controller {
    /// A new subtask starts with `instruction` (the history is cleared, as in CALVIN).
    fn reset(&mut self, instruction: &str) -> Result<(), ControllerError>;
    /// The 7-D relative action for `obs`.
    fn act(&mut self, obs: &Observation) -> Result<[f32; 7], ControllerError>;
}

/// The baseline that never moves (gripper kept open).
#[derive(Debug, Clone, Copy, Default)]
pub struct ZeroPolicy;

impl Controller for ZeroPolicy {
    fn reset(&mut self, _: &str) -> Result<(), ControllerError> {
        Ok(())
    }
    fn act(&mut self, _: &Observation) -> Result<[f32; 7], ControllerError> {
        Ok([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    }
}

/// Evaluation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Step budget per subtask (CALVIN: 360 at 30 Hz; this world moves 2 cm a step).
    pub max_steps: usize,
    /// Static camera side.
    pub static_size: usize,
    /// Gripper camera side.
    pub gripper_size: usize,
    /// Which instructions.
    pub phrasing: Phrasing,
}

/// The observation of `w` at the configured sizes.
pub fn observe(w: &World, cfg: &EvalConfig) -> Observation {
    Observation {
        rgb_static: render_static(w, cfg.static_size),
        rgb_gripper: render_gripper(w, cfg.gripper_size),
        robot_obs: w.robot_obs(),
    }
}

/// One chain's outcome.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChainResult {
    /// The chain's task names.
    pub tasks: Vec<String>,
    /// Subtasks completed in a row.
    pub completed: usize,
    /// Steps spent on each attempted subtask.
    pub steps: Vec<usize>,
}

/// Evaluates one chain; `on_frame(subtask, observation)` sees every observation (for strips).
pub fn run_chain(
    chain: &Chain,
    policy: &mut dyn Controller,
    cfg: &EvalConfig,
    mut on_frame: impl FnMut(usize, &Observation),
) -> Result<ChainResult, SimError> {
    let mut w = chain.start.clone();
    let mut steps = Vec::new();
    let mut completed = 0;
    for (k, &task) in chain.tasks.iter().enumerate() {
        let failed = |step: usize| {
            move |source| SimError::Policy {
                subtask: k,
                task: task.name(),
                step,
                source,
            }
        };
        policy
            .reset(&instruction(task, cfg.phrasing))
            .map_err(failed(0))?;
        let start = w.clone();
        let mut done = false;
        let mut n = 0;
        while n < cfg.max_steps {
            let obs = observe(&w, cfg);
            on_frame(k, &obs);
            let a = policy.act(&obs).map_err(failed(n))?;
            w.step(&a);
            n += 1;
            if task.succeeded(&start, &w) {
                done = true;
                break;
            }
        }
        steps.push(n);
        if !done {
            break;
        }
        completed += 1;
    }
    Ok(ChainResult {
        tasks: chain.tasks.iter().map(|t| t.name()).collect(),
        completed,
        steps,
    })
}

/// The Table 1 row and per-task rates over many chains.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Fraction of chains with at least k+1 tasks done in a row, k = 0..5.
    pub success_in_a_row: [f64; CHAIN_LEN],
    /// Average number of tasks done in a row.
    pub avg_len: f64,
    /// Per task: successes / attempts.
    pub per_task: BTreeMap<String, f64>,
    /// Chains evaluated.
    pub chains: usize,
}

/// Summarises chain results.
pub fn summarize(results: &[ChainResult]) -> EvalSummary {
    let n = results.len().max(1) as f64;
    let mut row = [0f64; CHAIN_LEN];
    let mut tried: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for r in results {
        for (k, slot) in row.iter_mut().enumerate() {
            if r.completed > k {
                *slot += 1.0 / n;
            }
        }
        for (k, t) in r.tasks.iter().enumerate().take(r.steps.len()) {
            let e = tried.entry(t.clone()).or_default();
            e.1 += 1;
            if k < r.completed {
                e.0 += 1;
            }
        }
    }
    EvalSummary {
        success_in_a_row: row,
        avg_len: results.iter().map(|r| r.completed as f64).sum::<f64>() / n,
        per_task: tried
            .into_iter()
            .map(|(t, (s, a))| (t, s as f64 / a as f64))
            .collect(),
        chains: results.len(),
    }
}
