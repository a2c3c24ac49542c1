//! Closed-loop evaluation of trained policies in the world, through `gr1 serve`'s server and
//! its openpi-style WebSocket client: the same wire format a robot or the CALVIN script uses.

use std::collections::BTreeMap;
use std::sync::Arc;

use gr1_encoders::ClipTokenizer;
use gr1_model::Gr1;
use gr1_policy::client::{actions, observation, PolicyClient};
use gr1_policy::server::{PolicyServer, ServerConfig};
use gr1_sim::chain::Chain;
use gr1_sim::rollout::{run_chain, ChainResult, Controller, EvalConfig, Observation};
use gr1_sim::ControllerError;

use crate::error::{DemoError, Result};
use crate::Ui;

/// A GR-1 policy behind a local `gr1 serve` server, driven over WebSocket.
pub struct ServedPolicy {
    client: PolicyClient,
    prompt: String,
    reset: bool,
    _server: Arc<PolicyServer>,
}

impl ServedPolicy {
    /// Starts a server for `model` on a free local port and connects to it.
    pub fn start(model: Arc<Gr1>, tokenizer: Arc<ClipTokenizer>) -> std::io::Result<Self> {
        let server = PolicyServer::new(model, tokenizer, ServerConfig::default());
        let addr = server.spawn("127.0.0.1:0")?;
        let client = PolicyClient::connect(&format!("ws://{addr}"))
            .map_err(|e| std::io::Error::other(e.to_string()))?;
        Ok(Self {
            client,
            prompt: String::new(),
            reset: true,
            _server: server,
        })
    }
}

impl Controller for ServedPolicy {
    fn reset(&mut self, instruction: &str) -> std::result::Result<(), ControllerError> {
        self.prompt = instruction.to_string();
        self.reset = true;
        Ok(())
    }

    fn act(&mut self, obs: &Observation) -> std::result::Result<[f32; 7], ControllerError> {
        let msg = observation(
            &obs.rgb_static,
            Some(&obs.rgb_gripper),
            &obs.robot_obs,
            &self.prompt,
            self.reset,
        );
        self.reset = false;
        let reply = self.client.infer(&msg)?;
        Ok(actions(&reply)?)
    }
}

/// A probe of what a policy reads from its cameras: `inner` sees the first frames of each
/// subtask until the subtask ends (the robot state stays live). A policy that does as well
/// this way does not use what its cameras show happening.
pub struct FrozenCameras<C> {
    /// The policy.
    pub inner: C,
    frames: Option<(gr1_preprocess::Image, gr1_preprocess::Image)>,
}

impl<C> FrozenCameras<C> {
    /// Wraps `inner`.
    pub fn new(inner: C) -> Self {
        Self {
            inner,
            frames: None,
        }
    }
}

impl<C: Controller> Controller for FrozenCameras<C> {
    fn reset(&mut self, instruction: &str) -> std::result::Result<(), ControllerError> {
        self.frames = None;
        self.inner.reset(instruction)
    }

    fn act(&mut self, obs: &Observation) -> std::result::Result<[f32; 7], ControllerError> {
        let (rgb_static, rgb_gripper) = self
            .frames
            .get_or_insert_with(|| (obs.rgb_static.clone(), obs.rgb_gripper.clone()))
            .clone();
        self.inner.act(&Observation {
            rgb_static,
            rgb_gripper,
            robot_obs: obs.robot_obs,
        })
    }
}

/// The static-camera frames of one chain, tagged with their subtask.
pub type ChainFrames = Vec<(usize, gr1_preprocess::Image)>;

/// Evaluates `policy` on every chain; `keep_frames` chains keep their static-camera frames
/// (for the rollout strips).
pub fn evaluate(
    name: &str,
    policy: &mut dyn Controller,
    chains: &[Chain],
    cfg: &EvalConfig,
    keep_frames: usize,
    ui: &mut dyn Ui,
) -> Result<(Vec<ChainResult>, Vec<ChainFrames>)> {
    ui.stage(&format!("evaluating `{name}`"), chains.len() as u64);
    let mut results = Vec::new();
    let mut frames = Vec::new();
    let mut done = 0usize;
    for (i, chain) in chains.iter().enumerate() {
        let mut kept = Vec::new();
        let r = run_chain(chain, policy, cfg, |k, o| {
            if i < keep_frames {
                kept.push((k, o.rgb_static.clone()));
            }
        })
        .map_err(|source| DemoError::Eval {
            policy: name.to_string(),
            source,
        })?;
        done += r.completed;
        results.push(r);
        if i < keep_frames {
            frames.push(kept);
        }
        ui.progress(
            (i + 1) as u64,
            &format!("avg len {:.2}", done as f64 / (i + 1) as f64),
        );
    }
    Ok((results, frames))
}

/// Per-task attempts of a set of results (how often each task came up).
pub fn attempts(results: &[ChainResult]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for r in results {
        for t in r.tasks.iter().take(r.steps.len()) {
            *m.entry(t.clone()).or_default() += 1;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use gr1_preprocess::Image;

    /// Records the first pixel of each static frame it is shown, and the arm state.
    #[derive(Default)]
    struct Seen(Vec<(u8, f32)>);

    impl Controller for Seen {
        fn reset(&mut self, _: &str) -> std::result::Result<(), ControllerError> {
            Ok(())
        }
        fn act(&mut self, obs: &Observation) -> std::result::Result<[f32; 7], ControllerError> {
            self.0.push((obs.rgb_static.pixels[0], obs.robot_obs[0]));
            Ok([0.0; 7])
        }
    }

    fn obs(v: u8) -> Observation {
        let image = Image {
            height: 1,
            width: 1,
            pixels: vec![v; 3],
        };
        let mut robot_obs = [0.0; 15];
        robot_obs[0] = v as f32;
        Observation {
            rgb_static: image.clone(),
            rgb_gripper: image,
            robot_obs,
        }
    }

    #[test]
    fn frozen_cameras_hold_each_subtasks_first_frames_and_pass_the_state() {
        let mut p = FrozenCameras::new(Seen::default());
        p.reset("open the drawer").unwrap();
        for v in [1, 2, 3] {
            p.act(&obs(v)).unwrap();
        }
        p.reset("close the drawer").unwrap();
        for v in [4, 5] {
            p.act(&obs(v)).unwrap();
        }
        assert_eq!(
            p.inner.0,
            [(1, 1.0), (1, 2.0), (1, 3.0), (4, 4.0), (4, 5.0)]
        );
    }
}
