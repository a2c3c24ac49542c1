//! The world's state and its kinematic rules, driven by CALVIN's 7-D `rel_actions`.
//!
//! An action is `[dx, dy, dz, droll, dpitch, dyaw, gripper]` in [-1, 1]: the end effector moves
//! by `0.02 m` per unit of `dx, dy, dz` and turns by `0.05 rad` per unit of `dyaw` (CALVIN's
//! scaling: relative actions are the absolute deltas times 50 and 20); `gripper < 0` closes the
//! gripper, otherwise it opens. The desk is planar, so roll and pitch are accepted and ignored.
//!
//! Rules, applied after every move (all kinematic, no physics engine):
//! * grasp: closing the gripper within [`GRASP_RADIUS`] of a block at its height holds it; a
//!   held block follows the hand (position and yaw) until the gripper opens, then drops to the
//!   desk. Closing at the sliding door's or the drawer's handle holds the handle; the door then
//!   follows the hand along `x`, the drawer along `y`, until the gripper opens or the hand leaves.
//! * push: a hand below [`PUSH_HEIGHT`] that overlaps a free block carries it along.
//! * press: lowering the hand onto the button toggles the LED (once per press).
//! * slide: a low hand on the switch knob moves the lever along `y`; the bulb is on above half
//!   way.

use serde::{Deserialize, Serialize};

use crate::scene::{
    Layout, Scene, DESK_X, DESK_Y, DRAWER_TRAVEL, SLIDER_HANDLE_Y, SLIDER_TRAVEL, SLIDER_WIDTH,
    SWITCH_TRAVEL,
};

/// Metres per unit of a position action.
pub const POS_SCALE: f32 = 0.02;
/// Radians per unit of a yaw action.
pub const YAW_SCALE: f32 = 0.05;
/// Horizontal reach of a grasp.
pub const GRASP_RADIUS: f32 = 0.03;
/// Vertical reach of a grasp around a block's centre height.
pub const GRASP_HEIGHT: f32 = 0.03;
/// Height below which the hand pushes blocks and works handles, the switch and the button.
pub const PUSH_HEIGHT: f32 = 0.035;
/// Hand-block distance at which a push starts.
pub const PUSH_RADIUS: f32 = 0.045;
/// Reach of a handle grasp.
pub const HANDLE_RADIUS: f32 = 0.035;
/// Height below which the button counts as pressed.
pub const PRESS_HEIGHT: f32 = 0.02;
/// Limits of the hand.
pub const HAND_LIMITS: [(f32, f32); 3] = [(-0.45, 0.45), (-0.4, 0.3), (0.0, 0.25)];

/// Where blocks start (x, y): apart from each other and at least 12 cm from every desk's
/// button and switch.
pub const BLOCK_SLOTS: [(f32, f32); 4] = [(-0.2, -0.06), (-0.04, 0.06), (0.08, -0.1), (0.16, 0.05)];

/// The three blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum BlockColor {
    /// Red.
    Red,
    /// Blue.
    Blue,
    /// Pink.
    Pink,
}

impl BlockColor {
    /// Red, blue, pink.
    pub const ALL: [BlockColor; 3] = [BlockColor::Red, BlockColor::Blue, BlockColor::Pink];

    /// The colour's name in task names (`red`).
    pub fn name(self) -> &'static str {
        match self {
            BlockColor::Red => "red",
            BlockColor::Blue => "blue",
            BlockColor::Pink => "pink",
        }
    }

    /// RGB.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            BlockColor::Red => [200, 30, 30],
            BlockColor::Blue => [30, 60, 210],
            BlockColor::Pink => [240, 110, 200],
        }
    }
}

/// A block: centre position (z = 0 on the desk) and yaw (radians, not wrapped).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Block {
    /// Centre.
    pub pos: [f32; 3],
    /// Yaw, accumulated (so a rotation can be measured).
    pub yaw: f32,
}

/// What the closed gripper holds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Held {
    /// Nothing.
    Nothing,
    /// Block `i` with its offset from the hand.
    Block(usize, [f32; 3]),
    /// The sliding door's handle.
    Slider,
    /// The drawer's handle.
    Drawer,
}

/// The whole state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    /// Which desk.
    pub scene: Scene,
    /// Hand position.
    pub hand: [f32; 3],
    /// Hand yaw.
    pub yaw: f32,
    /// Gripper open?
    pub open: bool,
    /// The last gripper command (-1 close, +1 open).
    pub gripper_action: f32,
    /// What is held.
    pub held: Held,
    /// Sliding door position along its rail, 0 (left) ..= [`SLIDER_TRAVEL`] (right).
    pub slider: f32,
    /// Drawer opening, 0 (closed) ..= [`DRAWER_TRAVEL`].
    pub drawer: f32,
    /// Switch lever, 0 (down) ..= 1 (up).
    pub switch: f32,
    /// LED on?
    pub led: bool,
    /// Whether the button is held down (a press toggles once).
    pub button_down: bool,
    /// Red, blue, pink.
    pub blocks: [Block; 3],
    /// Steps taken.
    pub steps: u64,
}

fn clamp(v: f32, (lo, hi): (f32, f32)) -> f32 {
    v.clamp(lo, hi)
}

fn dist2(a: [f32; 3], b: (f32, f32)) -> f32 {
    ((a[0] - b.0).powi(2) + (a[1] - b.1).powi(2)).sqrt()
}

impl World {
    /// The fixtures of this world's scene.
    pub fn layout(&self) -> Layout {
        self.scene.layout()
    }

    /// Is the lightbulb on?
    pub fn bulb(&self) -> bool {
        self.switch > 0.5
    }

    /// The sliding door's handle (x, y).
    pub fn slider_handle(&self) -> (f32, f32) {
        let l = self.layout();
        (
            l.slider_x0 + self.slider + SLIDER_WIDTH / 2.0,
            SLIDER_HANDLE_Y,
        )
    }

    /// The drawer's handle (x, y).
    pub fn drawer_handle(&self) -> (f32, f32) {
        (self.layout().drawer_x, -DESK_Y - 0.015 - self.drawer)
    }

    /// The switch knob (x, y).
    pub fn switch_knob(&self) -> (f32, f32) {
        let (x, y) = self.layout().switch;
        (x, y + SWITCH_TRAVEL * self.switch)
    }

    /// Is block `i` resting on the desk (not held, not lifted)?
    pub fn on_table(&self, i: usize) -> bool {
        !matches!(self.held, Held::Block(j, _) if j == i) && self.blocks[i].pos[2] < 0.005
    }

    /// Index of the held block, if any.
    pub fn held_block(&self) -> Option<usize> {
        match self.held {
            Held::Block(i, _) => Some(i),
            _ => None,
        }
    }

    /// CALVIN's `robot_obs`: tcp xyz, tcp Euler (0, 0, yaw), gripper width, 7 joint values
    /// (this arm has none: the hand pose repeated), gripper action.
    pub fn robot_obs(&self) -> [f32; 15] {
        let width = if self.open { 0.08 } else { 0.0 };
        let [x, y, z] = self.hand;
        let pose = [x, y, z, 0.0, 0.0, wrap(self.yaw), width];
        let mut obs = [0.0; 15];
        obs[..7].copy_from_slice(&pose);
        obs[7..14].copy_from_slice(&pose);
        obs[14] = self.gripper_action;
        obs
    }

    /// CALVIN's `scene_obs` (24): sliding door, drawer, button, switch, lightbulb, green light,
    /// then red, blue and pink block as xyz + Euler xyz.
    pub fn scene_obs(&self) -> [f32; 24] {
        let mut o = [0f32; 24];
        o[0] = self.slider;
        o[1] = self.drawer;
        o[2] = self.button_down as u8 as f32;
        o[3] = self.switch;
        o[4] = self.bulb() as u8 as f32;
        o[5] = self.led as u8 as f32;
        for (i, b) in self.blocks.iter().enumerate() {
            o[6 + 6 * i..9 + 6 * i].copy_from_slice(&b.pos);
            o[11 + 6 * i] = wrap(b.yaw);
        }
        o
    }

    /// Applies one 7-D relative action.
    pub fn step(&mut self, action: &[f32; 7]) {
        let a: [f32; 7] = std::array::from_fn(|i| {
            if action[i].is_finite() {
                action[i].clamp(-1.0, 1.0)
            } else {
                0.0
            }
        });
        self.steps += 1;
        let close = a[6] < 0.0;
        self.gripper_action = if close { -1.0 } else { 1.0 };
        if close && self.open {
            self.open = false;
            self.grasp();
        } else if !close && !self.open {
            self.open = true;
            self.release();
        }
        let old = self.hand;
        for k in 0..3 {
            self.hand[k] = clamp(self.hand[k] + a[k] * POS_SCALE, HAND_LIMITS[k]);
        }
        let dyaw = a[5] * YAW_SCALE;
        self.yaw += dyaw;
        let d = [
            self.hand[0] - old[0],
            self.hand[1] - old[1],
            self.hand[2] - old[2],
        ];
        self.carry(d, dyaw);
        self.press();
    }

    fn grasp(&mut self) {
        let h = self.hand;
        let block = (0..3)
            .filter(|&i| {
                let b = self.blocks[i].pos;
                dist2(h, (b[0], b[1])) < GRASP_RADIUS && (h[2] - b[2]).abs() < GRASP_HEIGHT
            })
            .min_by(|&i, &j| {
                let bi = self.blocks[i].pos;
                let bj = self.blocks[j].pos;
                dist2(h, (bi[0], bi[1])).total_cmp(&dist2(h, (bj[0], bj[1])))
            });
        self.held = if let Some(i) = block {
            let b = self.blocks[i].pos;
            Held::Block(i, [b[0] - h[0], b[1] - h[1], b[2] - h[2]])
        } else if h[2] < 0.07 && dist2(h, self.slider_handle()) < HANDLE_RADIUS {
            Held::Slider
        } else if h[2] < 0.07 && dist2(h, self.drawer_handle()) < HANDLE_RADIUS {
            Held::Drawer
        } else {
            Held::Nothing
        };
    }

    fn release(&mut self) {
        if let Held::Block(i, _) = self.held {
            self.blocks[i].pos[2] = 0.0;
        }
        self.held = Held::Nothing;
    }

    fn carry(&mut self, d: [f32; 3], dyaw: f32) {
        let h = self.hand;
        match self.held {
            Held::Block(i, off) => {
                let b = &mut self.blocks[i];
                b.pos = [h[0] + off[0], h[1] + off[1], (h[2] + off[2]).max(0.0)];
                b.yaw += dyaw;
            }
            Held::Slider => {
                self.slider = (self.slider + d[0]).clamp(0.0, SLIDER_TRAVEL);
                if dist2(h, self.slider_handle()) > 2.0 * HANDLE_RADIUS || h[2] > 0.09 {
                    self.held = Held::Nothing;
                }
            }
            Held::Drawer => {
                self.drawer = (self.drawer - d[1]).clamp(0.0, DRAWER_TRAVEL);
                if dist2(h, self.drawer_handle()) > 2.0 * HANDLE_RADIUS || h[2] > 0.09 {
                    self.held = Held::Nothing;
                }
            }
            Held::Nothing => {}
        }
        if h[2] < PUSH_HEIGHT {
            let held = self.held_block();
            for (i, b) in self.blocks.iter_mut().enumerate() {
                if Some(i) == held || b.pos[2] > 0.005 {
                    continue;
                }
                if dist2(h, (b.pos[0], b.pos[1])) < PUSH_RADIUS {
                    b.pos[0] = (b.pos[0] + d[0]).clamp(-DESK_X + 0.03, DESK_X - 0.03);
                    b.pos[1] = (b.pos[1] + d[1]).clamp(-DESK_Y + 0.03, DESK_Y - 0.03);
                }
            }
            let (kx, ky) = self.switch_knob();
            if (h[0] - kx).abs() < 0.03 && (h[1] - ky).abs() < 0.035 {
                self.switch = (self.switch + d[1] / SWITCH_TRAVEL).clamp(0.0, 1.0);
            }
        }
    }

    fn press(&mut self) {
        let down = self.hand[2] < PRESS_HEIGHT && dist2(self.hand, self.layout().button) < 0.03;
        if down && !self.button_down {
            self.led = !self.led;
        }
        self.button_down = down;
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut w = a % t;
    if w > std::f32::consts::PI {
        w -= t
    } else if w <= -std::f32::consts::PI {
        w += t
    }
    w
}

impl World {
    /// A random start state of `scene`: door, drawer, lever and LED near one end of their
    /// range (as CALVIN's start states are), the blocks in 3 of the 4 [`BLOCK_SLOTS`], the hand
    /// above the middle of the desk, gripper open.
    pub fn random(scene: Scene, rng: &mut crate::SimRng) -> Self {
        let end = |rng: &mut crate::SimRng, max: f32| {
            if rng.chance(0.5) {
                rng.uniform(0.0, 0.02 * max / 0.15)
            } else {
                max - rng.uniform(0.0, 0.02 * max / 0.15)
            }
        };
        let slider = end(rng, SLIDER_TRAVEL);
        let drawer = end(rng, DRAWER_TRAVEL);
        let switch = if rng.chance(0.5) { 0.0 } else { 1.0 };
        let led = rng.chance(0.5);
        // The blocks start in 3 of 4 places on the desk (CALVIN's blocks also start in a few
        // places: the desk, the drawer, behind the door), colours shuffled, jittered.
        let mut slots = BLOCK_SLOTS;
        for i in (1..slots.len()).rev() {
            slots.swap(i, rng.below(i + 1));
        }
        let blocks: [Block; 3] = std::array::from_fn(|i| Block {
            pos: [
                slots[i].0 + rng.uniform(-0.012, 0.012),
                slots[i].1 + rng.uniform(-0.012, 0.012),
                0.0,
            ],
            yaw: rng.uniform(-0.3, 0.3),
        });
        Self {
            scene,
            hand: [
                rng.uniform(-0.1, 0.1),
                rng.uniform(-0.12, 0.0),
                rng.uniform(0.12, 0.16),
            ],
            yaw: 0.0,
            open: true,
            gripper_action: 1.0,
            held: Held::Nothing,
            slider,
            drawer,
            switch,
            led,
            button_down: false,
            blocks,
            steps: 0,
        }
    }
}
