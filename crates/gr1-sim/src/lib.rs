//! # gr1-sim
//!
//! A small deterministic tabletop world with CALVIN's structure, fast on a CPU: a desk with a
//! sliding door, a drawer, a button that toggles an LED, a switch that toggles a lightbulb and
//! three blocks (red, blue, pink); an end effector with a parallel gripper driven by CALVIN's
//! 7-D `rel_actions`; four desks A-D that differ in colour and in where the fixtures are; a
//! static and a gripper camera at any size; 23 of CALVIN's tasks with its names, a task oracle,
//! a noisy scripted expert, phrasings (training, evaluation, unseen), 5-task chains drawn where
//! each task is feasible, CALVIN's long-horizon evaluation, and an Ego4D stand-in of narrated
//! human-hand clips for video pre-training.
//!
//! ```
//! use gr1_sim::{chain::draw_chain, lang::Phrasing, rollout::*, Scene, TaskSet};
//!
//! let chain = draw_chain(Scene::D, TaskSet::All, 7, 0);
//! assert_eq!(chain.tasks.len(), 5);
//! let cfg = EvalConfig { max_steps: 40, static_size: 32, gripper_size: 32, phrasing: Phrasing::Eval };
//! let result = run_chain(&chain, &mut ZeroPolicy, &cfg, |_, _| {}).unwrap();
//! assert_eq!(result.completed, 0); // standing still completes nothing
//! ```
//!
//! Modules: [`world`] (state and rules), [`scene`], [`task`] (names, preconditions, oracle),
//! [`expert`], [`render`], [`lang`], [`chain`], [`rollout`], [`episode`] (recorded play data),
//! [`clips`] (the pre-training videos).

pub mod chain;
pub mod clips;
pub mod episode;
pub mod error;
pub mod expert;
pub mod lang;
pub mod render;
pub mod rng;
pub mod rollout;
pub mod scene;
pub mod task;
pub mod world;

pub use error::{ControllerError, SimError};
pub use rng::SimRng;
pub use scene::Scene;
pub use task::{Task, TaskSet};
pub use world::World;
