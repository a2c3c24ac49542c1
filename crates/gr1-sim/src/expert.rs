//! The scripted, noisy expert: a plan of way-points per task (above the target, down, grasp or
//! press, move, release, up), followed with a proportional controller in CALVIN's relative
//! action units plus Gaussian noise, so demonstrations vary like human teleoperation does.

use crate::rng::SimRng;
use crate::scene::{DRAWER_TRAVEL, SLIDER_TRAVEL, SWITCH_TRAVEL};
use crate::task::Task;
use crate::world::{World, POS_SCALE, YAW_SCALE};

/// One way-point: where the hand goes, the gripper command on the way, and how many steps to
/// stay at least (for grasps and releases).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Hand target.
    pub target: [f32; 3],
    /// Yaw target, if the way-point turns the hand.
    pub yaw: Option<f32>,
    /// +1 open, -1 closed.
    pub gripper: f32,
    /// Steps to spend at least.
    pub dwell: usize,
}

/// The expert's noise and speed.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExpertConfig {
    /// Standard deviation of the noise on each executed position/yaw action (action units).
    pub noise: f32,
    /// Record the action the expert meant (before the noise) rather than the one executed:
    /// DART (Laskey et al., 2017). The noise then only widens the states the data visits, and
    /// every one of them is labelled with how the expert gets back on course.
    pub clean_labels: bool,
    /// Random offset of the way-points (metres).
    pub jitter: f32,
    /// Largest action magnitude used for moving.
    pub speed: f32,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            noise: 0.1,
            clean_labels: true,
            jitter: 0.004,
            speed: 1.0,
        }
    }
}

/// A task being executed.
#[derive(Debug, Clone)]
pub struct Expert {
    plan: Vec<Waypoint>,
    at: usize,
    dwelt: usize,
    cfg: ExpertConfig,
    rng: SimRng,
}

const TOL: f32 = 0.006;

fn wp(target: [f32; 3], gripper: f32) -> Waypoint {
    Waypoint {
        target,
        yaw: None,
        gripper,
        dwell: 0,
    }
}

fn dwell(mut w: Waypoint, n: usize) -> Waypoint {
    w.dwell = n;
    w
}

/// The way-points of `task` from state `w`; `high` is the travel height.
pub fn plan(task: Task, w: &World, high: f32) -> Vec<Waypoint> {
    const OPEN: f32 = 1.0;
    const CLOSED: f32 = -1.0;
    let h = w.hand;
    let up = [h[0], h[1], high];
    let mut v = vec![wp(up, if w.open { OPEN } else { CLOSED })];
    let handle = |v: &mut Vec<Waypoint>, (x, y): (f32, f32), d: [f32; 2]| {
        v.push(wp([x, y, high], OPEN));
        v.push(wp([x, y, 0.04], OPEN));
        v.push(dwell(wp([x, y, 0.04], CLOSED), 2));
        v.push(wp([x + d[0], y + d[1], 0.04], CLOSED));
        v.push(dwell(wp([x + d[0], y + d[1], 0.04], OPEN), 1));
        v.push(wp([x + d[0], y + d[1], high], OPEN));
    };
    match task {
        Task::MoveSliderLeft | Task::MoveSliderRight => {
            let left = task == Task::MoveSliderLeft;
            let target = if left { 0.0 } else { SLIDER_TRAVEL };
            let d = target - w.slider + if left { -0.01 } else { 0.01 };
            handle(&mut v, w.slider_handle(), [d, 0.0]);
        }
        Task::OpenDrawer | Task::CloseDrawer => {
            let target = if task == Task::OpenDrawer {
                DRAWER_TRAVEL
            } else {
                0.0
            };
            let d = -(target - w.drawer)
                + if task == Task::OpenDrawer {
                    -0.01
                } else {
                    0.01
                };
            handle(&mut v, w.drawer_handle(), [0.0, d]);
        }
        Task::TurnOnLed | Task::TurnOffLed => {
            let (x, y) = w.layout().button;
            v.push(wp([x, y, high], OPEN));
            v.push(wp([x, y, 0.01], OPEN));
            v.push(wp([x, y, high], OPEN));
        }
        Task::TurnOnLightbulb | Task::TurnOffLightbulb => {
            let (x, y) = w.switch_knob();
            let d = if task == Task::TurnOnLightbulb {
                SWITCH_TRAVEL + 0.01
            } else {
                -SWITCH_TRAVEL - 0.01
            };
            v.push(wp([x, y, high], OPEN));
            v.push(wp([x, y, 0.025], OPEN));
            v.push(wp([x, y + d, 0.025], OPEN));
            v.push(wp([x, y + d, high], OPEN));
        }
        Task::LiftBlock(c) => {
            let b = w.blocks[c as usize].pos;
            v.push(wp([b[0], b[1], high], OPEN));
            v.push(wp([b[0], b[1], 0.015], OPEN));
            v.push(dwell(wp([b[0], b[1], 0.015], CLOSED), 2));
            v.push(wp([b[0], b[1], high], CLOSED));
        }
        Task::PushBlockLeft(c) | Task::PushBlockRight(c) => {
            let b = w.blocks[c as usize].pos;
            let s = if matches!(task, Task::PushBlockLeft(_)) {
                -1.0
            } else {
                1.0
            };
            let from = [b[0] - s * 0.075, b[1], 0.02];
            let to = [b[0] + s * 0.06, b[1], 0.02];
            v.push(wp([from[0], from[1], high], CLOSED));
            v.push(wp(from, CLOSED));
            v.push(wp(to, CLOSED));
            v.push(wp([to[0], to[1], high], CLOSED));
        }
        Task::RotateBlockLeft(c) | Task::RotateBlockRight(c) => {
            let b = w.blocks[c as usize].pos;
            let s = if matches!(task, Task::RotateBlockLeft(_)) {
                1.0
            } else {
                -1.0
            };
            v.push(wp([b[0], b[1], high], OPEN));
            v.push(wp([b[0], b[1], 0.015], OPEN));
            v.push(dwell(wp([b[0], b[1], 0.015], CLOSED), 2));
            let mut turn = wp([b[0], b[1], 0.015], CLOSED);
            turn.yaw = Some(w.yaw + s * 1.1);
            v.push(turn);
            v.push(dwell(wp([b[0], b[1], 0.015], OPEN), 1));
            v.push(wp([b[0], b[1], high], OPEN));
        }
    }
    v
}

impl Expert {
    /// Starts `task` from `w`, noise drawn from `rng`.
    pub fn new(task: Task, w: &World, cfg: ExpertConfig, mut rng: SimRng) -> Self {
        let high = rng.uniform(0.08, 0.12);
        let mut plan = plan(task, w, high);
        for p in plan.iter_mut().skip(1) {
            p.target[0] += cfg.jitter * rng.normal();
            p.target[1] += cfg.jitter * rng.normal();
        }
        Self {
            plan,
            at: 0,
            dwelt: 0,
            cfg,
            rng,
        }
    }

    /// Has the plan been followed to its end?
    pub fn done(&self) -> bool {
        self.at >= self.plan.len()
    }

    /// The next action for state `w` (zero motion, gripper unchanged once the plan is done).
    pub fn act(&mut self, w: &World) -> [f32; 7] {
        self.act_labelled(w).1
    }

    /// `(label, executed)` for state `w`: the executed action carries the noise; the label is
    /// the same action without it when `clean_labels`, else the executed one.
    pub fn act_labelled(&mut self, w: &World) -> ([f32; 7], [f32; 7]) {
        while let Some(p) = self.plan.get(self.at) {
            let err = [
                p.target[0] - w.hand[0],
                p.target[1] - w.hand[1],
                p.target[2] - w.hand[2],
            ];
            let yaw_err = p.yaw.map_or(0.0, |y| y - w.yaw);
            let near = err.iter().all(|e| e.abs() < TOL) && yaw_err.abs() < 0.02;
            let gripper_done = (p.gripper < 0.0) != w.open;
            if near && gripper_done && self.dwelt >= p.dwell {
                self.at += 1;
                self.dwelt = 0;
                continue;
            }
            if near && gripper_done {
                self.dwelt += 1;
            }
            let s = self.cfg.speed;
            let mut clean = [0f32; 7];
            for k in 0..3 {
                clean[k] = (err[k] / POS_SCALE).clamp(-s, s);
            }
            clean[5] = (yaw_err / YAW_SCALE).clamp(-s, s);
            clean[6] = p.gripper;
            let mut noisy = clean;
            for x in noisy.iter_mut().take(3) {
                *x += self.cfg.noise * self.rng.normal();
            }
            if p.yaw.is_some() {
                noisy[5] += self.cfg.noise * self.rng.normal();
            }
            let clamp = |a: [f32; 7]| a.map(|x| x.clamp(-1.0, 1.0));
            let noisy = clamp(noisy);
            return (
                if self.cfg.clean_labels {
                    clamp(clean)
                } else {
                    noisy
                },
                noisy,
            );
        }
        let rest = [
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            if w.open { 1.0 } else { -1.0 },
        ];
        (rest, rest)
    }
}
