//! The four desks of the world, after CALVIN's environments A-D (CALVIN Fig. 4): the same
//! objects, a different desk colour and different places for the sliding door, the drawer, the
//! button and the switch.
//!
//! Coordinates are metres in the desk frame: `x` to the right, `y` away from the robot, `z` up
//! from the desk top. The desk spans `x` in [-0.4, 0.4] and `y` in [-0.25, 0.25]; the back wall
//! (with the lightbulb) stands at `y = 0.25`, the drawer slides out of the front edge
//! (`y = -0.25`) towards the robot.

use serde::{Deserialize, Serialize};

/// One of the four environments.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Scene {
    /// Environment A.
    A,
    /// Environment B.
    B,
    /// Environment C.
    C,
    /// Environment D (CALVIN's evaluation desk).
    D,
}

/// Where the fixtures of a scene are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    /// Desk colour (RGB).
    pub desk: [u8; 3],
    /// Left end of the sliding door's rail (the door's left edge when fully left).
    pub slider_x0: f32,
    /// Centre `x` of the drawer.
    pub drawer_x: f32,
    /// The button (toggles the LED).
    pub button: (f32, f32),
    /// The switch slot's lower end (lever off); the knob travels +y by [`SWITCH_TRAVEL`].
    pub switch: (f32, f32),
}

/// Desk half-extents.
pub const DESK_X: f32 = 0.4;
/// Desk half-depth.
pub const DESK_Y: f32 = 0.25;
/// The sliding door's travel along its rail.
pub const SLIDER_TRAVEL: f32 = 0.15;
/// The sliding door's width.
pub const SLIDER_WIDTH: f32 = 0.15;
/// `y` of the door's handle (the rail runs along the back).
pub const SLIDER_HANDLE_Y: f32 = 0.19;
/// How far the drawer opens.
pub const DRAWER_TRAVEL: f32 = 0.12;
/// The drawer's width.
pub const DRAWER_WIDTH: f32 = 0.18;
/// The switch lever's travel along `y`.
pub const SWITCH_TRAVEL: f32 = 0.08;
/// Side of a block.
pub const BLOCK_SIDE: f32 = 0.05;
/// Where the lightbulb hangs on the back wall (`x`).
pub const BULB_X: f32 = 0.0;

impl Scene {
    /// All four, in order.
    pub const ALL: [Scene; 4] = [Scene::A, Scene::B, Scene::C, Scene::D];

    /// The scene's letter.
    pub fn letter(self) -> char {
        match self {
            Scene::A => 'A',
            Scene::B => 'B',
            Scene::C => 'C',
            Scene::D => 'D',
        }
    }

    /// Parses `A`..`D` (any case).
    pub fn from_letter(c: char) -> Option<Self> {
        match c.to_ascii_uppercase() {
            'A' => Some(Scene::A),
            'B' => Some(Scene::B),
            'C' => Some(Scene::C),
            'D' => Some(Scene::D),
            _ => None,
        }
    }

    /// Parses a set of scenes such as `ABC` or `D`.
    pub fn parse_set(s: &str) -> Result<Vec<Self>, crate::SimError> {
        let v: Option<Vec<Scene>> = s.chars().map(Scene::from_letter).collect();
        match v {
            Some(v) if !v.is_empty() => Ok(v),
            _ => Err(crate::SimError::SceneSet(s.to_string())),
        }
    }

    /// The scene's fixtures.
    pub fn layout(self) -> Layout {
        match self {
            Scene::A => Layout {
                desk: [196, 160, 112],
                slider_x0: 0.05,
                drawer_x: -0.2,
                button: (-0.3, 0.12),
                switch: (0.32, -0.05),
            },
            Scene::B => Layout {
                desk: [150, 150, 160],
                slider_x0: -0.35,
                drawer_x: 0.22,
                button: (0.3, 0.1),
                switch: (-0.33, -0.08),
            },
            Scene::C => Layout {
                desk: [120, 150, 110],
                slider_x0: 0.05,
                drawer_x: 0.2,
                button: (-0.32, -0.1),
                switch: (-0.32, 0.06),
            },
            Scene::D => Layout {
                desk: [210, 200, 180],
                slider_x0: -0.35,
                drawer_x: -0.15,
                button: (0.3, 0.12),
                switch: (0.32, -0.12),
            },
        }
    }
}
