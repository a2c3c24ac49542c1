//! Tasks named as CALVIN names them, when each is feasible, and the oracle that judges success
//! from the state at the start of the task and the current state (CALVIN's `Tasks` oracle does
//! the same with its start and current `info` dicts).

use serde::{Deserialize, Serialize};

use crate::scene::{DRAWER_TRAVEL, SLIDER_TRAVEL};
use crate::world::{BlockColor, World};

/// The manipulation tasks of this world (23 of CALVIN's 34).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Task {
    /// `move_slider_left`
    MoveSliderLeft,
    /// `move_slider_right`
    MoveSliderRight,
    /// `open_drawer`
    OpenDrawer,
    /// `close_drawer`
    CloseDrawer,
    /// `turn_on_led`
    TurnOnLed,
    /// `turn_off_led`
    TurnOffLed,
    /// `turn_on_lightbulb`
    TurnOnLightbulb,
    /// `turn_off_lightbulb`
    TurnOffLightbulb,
    /// `lift_<color>_block_table`
    LiftBlock(BlockColor),
    /// `push_<color>_block_left`
    PushBlockLeft(BlockColor),
    /// `push_<color>_block_right`
    PushBlockRight(BlockColor),
    /// `rotate_<color>_block_left`
    RotateBlockLeft(BlockColor),
    /// `rotate_<color>_block_right`
    RotateBlockRight(BlockColor),
}

/// How far a door or drawer must move to count (CALVIN: > 12 cm for the door, 10 cm for the
/// drawer on longer travels; here scaled to the shorter travels).
pub const SLIDE_SUCCESS: f32 = 0.10;
/// Drawer travel that counts.
pub const DRAWER_SUCCESS: f32 = 0.07;
/// Block displacement of a push.
pub const PUSH_SUCCESS: f32 = 0.06;
/// Block rotation that counts (radians, 50 degrees).
pub const ROTATE_SUCCESS: f32 = 0.87;
/// Height of a lifted block.
pub const LIFT_SUCCESS: f32 = 0.05;

/// Which tasks recorded data and evaluation chains are drawn from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskSet {
    /// Every task of [`Task::all`] (23).
    #[default]
    All,
    /// The 8 tasks of the desk's articulated parts (sliding door, drawer, LED button, lightbulb
    /// switch), whose places are fixed on a desk; no block tasks.
    Articulated,
}

impl TaskSet {
    /// Does the set hold `task`?
    pub fn contains(self, task: Task) -> bool {
        match self {
            TaskSet::All => true,
            TaskSet::Articulated => task.block().is_none(),
        }
    }

    /// The set's tasks, in [`Task::all`]'s order.
    pub fn tasks(self) -> Vec<Task> {
        Task::all()
            .into_iter()
            .filter(|t| self.contains(*t))
            .collect()
    }

    /// The set of a name (`all`, `articulated`).
    pub fn from_name(name: &str) -> Option<TaskSet> {
        match name {
            "all" => Some(TaskSet::All),
            "articulated" => Some(TaskSet::Articulated),
            _ => None,
        }
    }

    /// The set's name.
    pub fn name(self) -> &'static str {
        match self {
            TaskSet::All => "all",
            TaskSet::Articulated => "articulated",
        }
    }
}

impl Task {
    /// Every task, in a fixed order.
    pub fn all() -> Vec<Task> {
        let mut v = vec![
            Task::MoveSliderLeft,
            Task::MoveSliderRight,
            Task::OpenDrawer,
            Task::CloseDrawer,
            Task::TurnOnLed,
            Task::TurnOffLed,
            Task::TurnOnLightbulb,
            Task::TurnOffLightbulb,
        ];
        for c in BlockColor::ALL {
            v.extend([
                Task::LiftBlock(c),
                Task::PushBlockLeft(c),
                Task::PushBlockRight(c),
                Task::RotateBlockLeft(c),
                Task::RotateBlockRight(c),
            ]);
        }
        v
    }

    /// CALVIN's name of the task.
    pub fn name(self) -> String {
        match self {
            Task::MoveSliderLeft => "move_slider_left".into(),
            Task::MoveSliderRight => "move_slider_right".into(),
            Task::OpenDrawer => "open_drawer".into(),
            Task::CloseDrawer => "close_drawer".into(),
            Task::TurnOnLed => "turn_on_led".into(),
            Task::TurnOffLed => "turn_off_led".into(),
            Task::TurnOnLightbulb => "turn_on_lightbulb".into(),
            Task::TurnOffLightbulb => "turn_off_lightbulb".into(),
            Task::LiftBlock(c) => format!("lift_{}_block_table", c.name()),
            Task::PushBlockLeft(c) => format!("push_{}_block_left", c.name()),
            Task::PushBlockRight(c) => format!("push_{}_block_right", c.name()),
            Task::RotateBlockLeft(c) => format!("rotate_{}_block_left", c.name()),
            Task::RotateBlockRight(c) => format!("rotate_{}_block_right", c.name()),
        }
    }

    /// The task of a CALVIN name.
    pub fn from_name(name: &str) -> Option<Task> {
        Task::all().into_iter().find(|t| t.name() == name)
    }

    /// The block the task is about.
    pub fn block(self) -> Option<BlockColor> {
        match self {
            Task::LiftBlock(c)
            | Task::PushBlockLeft(c)
            | Task::PushBlockRight(c)
            | Task::RotateBlockLeft(c)
            | Task::RotateBlockRight(c) => Some(c),
            _ => None,
        }
    }

    /// Whether the task leaves a block in the hand. This world has no placing tasks, so such
    /// a task can only end a chain.
    pub fn ends_holding(self) -> bool {
        matches!(self, Task::LiftBlock(_))
    }

    /// Can the task be done from `w` (CALVIN's preconditions: the door is on the other side,
    /// the drawer closed before opening, the LED off before turning it on, the block free on
    /// the desk with room to move, nothing in the hand)?
    pub fn feasible(self, w: &World) -> bool {
        let free = w.held_block().is_none();
        let block_ok = |c: BlockColor| free && w.on_table(c as usize);
        match self {
            Task::MoveSliderLeft => free && w.slider > SLIDER_TRAVEL - 0.03,
            Task::MoveSliderRight => free && w.slider < 0.03,
            Task::OpenDrawer => free && w.drawer < 0.02,
            Task::CloseDrawer => free && w.drawer > DRAWER_TRAVEL - 0.03,
            Task::TurnOnLed => free && !w.led,
            Task::TurnOffLed => free && w.led,
            Task::TurnOnLightbulb => free && !w.bulb(),
            Task::TurnOffLightbulb => free && w.bulb(),
            Task::LiftBlock(c) | Task::RotateBlockLeft(c) | Task::RotateBlockRight(c) => {
                block_ok(c)
            }
            Task::PushBlockLeft(c) => block_ok(c) && w.blocks[c as usize].pos[0] > -0.22,
            Task::PushBlockRight(c) => block_ok(c) && w.blocks[c as usize].pos[0] < 0.22,
        }
    }

    /// The oracle: has the task been done between `start` and `now`?
    pub fn succeeded(self, start: &World, now: &World) -> bool {
        match self {
            Task::MoveSliderLeft => start.slider - now.slider > SLIDE_SUCCESS,
            Task::MoveSliderRight => now.slider - start.slider > SLIDE_SUCCESS,
            Task::OpenDrawer => now.drawer - start.drawer > DRAWER_SUCCESS,
            Task::CloseDrawer => start.drawer - now.drawer > DRAWER_SUCCESS,
            Task::TurnOnLed => !start.led && now.led,
            Task::TurnOffLed => start.led && !now.led,
            Task::TurnOnLightbulb => !start.bulb() && now.bulb(),
            Task::TurnOffLightbulb => start.bulb() && !now.bulb(),
            Task::LiftBlock(c) => {
                let i = c as usize;
                start.on_table(i)
                    && now.held_block() == Some(i)
                    && now.blocks[i].pos[2] > LIFT_SUCCESS
            }
            Task::PushBlockLeft(c) | Task::PushBlockRight(c) => {
                let i = c as usize;
                let dx = now.blocks[i].pos[0] - start.blocks[i].pos[0];
                let moved = if matches!(self, Task::PushBlockLeft(_)) {
                    -dx
                } else {
                    dx
                };
                start.on_table(i) && now.on_table(i) && moved > PUSH_SUCCESS
            }
            Task::RotateBlockLeft(c) | Task::RotateBlockRight(c) => {
                let i = c as usize;
                let d = now.blocks[i].yaw - start.blocks[i].yaw;
                let turned = if matches!(self, Task::RotateBlockLeft(_)) {
                    d
                } else {
                    -d
                };
                start.on_table(i) && now.blocks[i].pos[2] < 0.02 && turned > ROTATE_SUCCESS
            }
        }
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.name())
    }
}
