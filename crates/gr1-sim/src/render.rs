//! The cameras: a static camera looking down on the desk (CALVIN's `rgb_static`), a camera in
//! the gripper looking down past the fingers (`rgb_gripper`), and free viewpoints for the
//! video clips of the pre-training stand-in. Rendering is a per-pixel painter over the scene's
//! flat shapes: no floating-point order dependence, so the same state gives the same pixels on
//! every run and platform.

use gr1_preprocess::Image;

use crate::scene::{
    BLOCK_SIDE, BULB_X, DESK_X, DESK_Y, DRAWER_WIDTH, SLIDER_HANDLE_Y, SLIDER_TRAVEL, SLIDER_WIDTH,
    SWITCH_TRAVEL,
};
use crate::world::{BlockColor, World};

/// Who is seen doing the task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Embodiment {
    /// The robot's gripper (a ring with two fingers).
    Robot,
    /// A human hand and forearm (the pre-training clips).
    Human,
    /// Nothing drawn (the gripper camera, which sits in the hand).
    None,
}

/// A top-down view: which point of the desk is at the image centre, how many metres the image
/// spans, how it is turned, and a brightness factor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Desk point at the centre.
    pub center: (f32, f32),
    /// Metres across the image.
    pub span: f32,
    /// Rotation of the image (radians).
    pub angle: f32,
    /// Brightness multiplier.
    pub light: f32,
    /// Who is drawn.
    pub embodiment: Embodiment,
}

impl View {
    /// The static camera: the whole desk, the wall at the top, the drawer's pull-out zone at the
    /// bottom.
    pub fn static_camera() -> Self {
        Self {
            center: (0.0, -0.04),
            span: 0.84,
            angle: 0.0,
            light: 1.0,
            embodiment: Embodiment::Robot,
        }
    }

    /// The gripper camera of the hand in `w`: centred on the hand, turned with it, zooming in
    /// as the hand goes down.
    pub fn gripper_camera(w: &World) -> Self {
        Self {
            center: (w.hand[0], w.hand[1]),
            span: 0.1 + 1.0 * w.hand[2],
            angle: w.yaw,
            light: 1.0,
            embodiment: Embodiment::None,
        }
    }
}

fn shade(c: [u8; 3], f: f32) -> [u8; 3] {
    c.map(|v| (v as f32 * f).round().clamp(0.0, 255.0) as u8)
}

fn in_rect(p: (f32, f32), c: (f32, f32), half: (f32, f32)) -> bool {
    (p.0 - c.0).abs() <= half.0 && (p.1 - c.1).abs() <= half.1
}

fn in_disc(p: (f32, f32), c: (f32, f32), r: f32) -> bool {
    (p.0 - c.0).powi(2) + (p.1 - c.1).powi(2) <= r * r
}

/// The colour of desk point `p` as `view` sees it.
fn paint(w: &World, p: (f32, f32), view: &View) -> [u8; 3] {
    let l = w.layout();
    let mut c: [u8; 3] = if p.1 > DESK_Y {
        [170, 170, 182]
    } else if p.1 < -DESK_Y || p.0.abs() > DESK_X {
        [58, 58, 68]
    } else {
        l.desk
    };
    // Lightbulb on the wall.
    if in_disc(p, (BULB_X, DESK_Y + 0.04), 0.025) {
        c = if w.bulb() {
            [255, 230, 80]
        } else {
            [95, 95, 85]
        };
    }
    // Sliding door: rail, door, handle.
    let x0 = l.slider_x0;
    let rail_len = SLIDER_TRAVEL + SLIDER_WIDTH;
    if in_rect(p, (x0 + rail_len / 2.0, 0.225), (rail_len / 2.0, 0.02)) {
        c = [90, 70, 50];
    }
    let door_c = x0 + w.slider + SLIDER_WIDTH / 2.0;
    if in_rect(p, (door_c, 0.22), (SLIDER_WIDTH / 2.0, 0.028)) {
        c = [150, 100, 60];
    }
    if in_rect(p, (door_c, SLIDER_HANDLE_Y), (0.018, 0.008)) {
        c = [35, 35, 35];
    }
    // Drawer: body pulled out of the front edge, front panel, handle.
    let dx = l.drawer_x;
    if w.drawer > 0.0
        && in_rect(
            p,
            (dx, -DESK_Y - w.drawer / 2.0),
            (DRAWER_WIDTH / 2.0, w.drawer / 2.0),
        )
    {
        c = if in_rect(
            p,
            (dx, -DESK_Y - w.drawer / 2.0),
            (DRAWER_WIDTH / 2.0 - 0.012, w.drawer / 2.0 - 0.006),
        ) {
            [70, 50, 30]
        } else {
            [115, 82, 50]
        };
    }
    if in_rect(
        p,
        (dx, -DESK_Y - w.drawer - 0.006),
        (DRAWER_WIDTH / 2.0, 0.006),
    ) {
        c = [140, 100, 62];
    }
    let (hx, hy) = w.drawer_handle();
    if in_rect(p, (hx, hy), (0.03, 0.006)) {
        c = [35, 35, 35];
    }
    // Button with its LED.
    if in_disc(p, l.button, 0.025) {
        c = [205, 205, 205];
    }
    if in_disc(p, l.button, 0.015) {
        c = if w.led { [60, 230, 60] } else { [30, 70, 30] };
    }
    // Switch: slot and knob.
    let (sx, sy) = l.switch;
    if in_rect(
        p,
        (sx, sy + SWITCH_TRAVEL / 2.0),
        (0.01, SWITCH_TRAVEL / 2.0 + 0.012),
    ) {
        c = [55, 55, 55];
    }
    if in_rect(p, w.switch_knob(), (0.017, 0.017)) {
        c = [235, 235, 235];
    }
    // Blocks: shadows first, then the blocks, lifted ones larger (closer to the camera).
    let mut order: Vec<usize> = (0..3).collect();
    order.sort_by(|&a, &b| w.blocks[a].pos[2].total_cmp(&w.blocks[b].pos[2]));
    for &i in &order {
        let b = &w.blocks[i];
        if b.pos[2] > 0.005 && in_disc(p, (b.pos[0] + 0.3 * b.pos[2], b.pos[1]), 0.024) {
            c = shade(c, 0.6);
        }
    }
    for &i in &order {
        let b = &w.blocks[i];
        let half = BLOCK_SIDE / 2.0 * (1.0 + 2.0 * b.pos[2]);
        let (s, co) = b.yaw.sin_cos();
        let (qx, qy) = (p.0 - b.pos[0], p.1 - b.pos[1]);
        let (u, v) = (co * qx + s * qy, -s * qx + co * qy);
        if u.abs() <= half && v.abs() <= half {
            let base = BlockColor::ALL[i].rgb();
            c = if u > 0.45 * half {
                shade(base, 0.45)
            } else {
                base
            };
        }
    }
    // Who acts.
    let h = w.hand;
    match view.embodiment {
        Embodiment::Robot => {
            let r = 0.018 + 0.12 * h[2];
            let d = ((p.0 - h[0]).powi(2) + (p.1 - h[1]).powi(2)).sqrt();
            if (d - r).abs() < 0.0065 {
                c = [40, 40, 48];
            }
            let gap = if w.open { 0.026 } else { 0.012 } * (1.0 + 2.0 * h[2]);
            let (s, co) = w.yaw.sin_cos();
            for side in [-1.0f32, 1.0] {
                let f = (h[0] + side * gap * co, h[1] + side * gap * s);
                if in_disc(p, f, 0.009 * (1.0 + 2.0 * h[2])) {
                    c = [25, 25, 30];
                }
            }
        }
        Embodiment::Human => {
            // Forearm from the bottom of the picture to the hand, then the hand.
            let base = (h[0] * 0.6, -0.6);
            let (vx, vy) = (h[0] - base.0, h[1] - base.1);
            let t = (((p.0 - base.0) * vx + (p.1 - base.1) * vy) / (vx * vx + vy * vy).max(1e-6))
                .clamp(0.0, 1.0);
            let (cx, cy) = (base.0 + t * vx, base.1 + t * vy);
            if in_disc(p, (cx, cy), 0.028) {
                c = [196, 140, 110];
            }
            if in_disc(
                p,
                (h[0], h[1]),
                0.03 + 0.12 * h[2] - if w.open { 0.0 } else { 0.008 },
            ) {
                c = [232, 182, 142];
            }
        }
        Embodiment::None => {}
    }
    c
}

/// Renders `w` through `view` at `size x size` pixels.
pub fn render(w: &World, view: &View, size: usize) -> Image {
    let mut pixels = Vec::with_capacity(size * size * 3);
    let (s, co) = view.angle.sin_cos();
    for row in 0..size {
        for col in 0..size {
            // Pixel centre in [-0.5, 0.5], image up = desk +y.
            let u = ((col as f32 + 0.5) / size as f32 - 0.5) * view.span;
            let v = (0.5 - (row as f32 + 0.5) / size as f32) * view.span;
            let p = (
                view.center.0 + co * u - s * v,
                view.center.1 + s * u + co * v,
            );
            let c = shade(paint(w, p, view), view.light);
            pixels.extend_from_slice(&c);
        }
    }
    Image {
        height: size,
        width: size,
        pixels,
    }
}

/// The static camera image.
pub fn render_static(w: &World, size: usize) -> Image {
    render(w, &View::static_camera(), size)
}

/// The gripper camera image: the desk below the hand, with the two fingers in front.
pub fn render_gripper(w: &World, size: usize) -> Image {
    let mut img = render(w, &View::gripper_camera(w), size);
    let gap = if w.open { 0.3 } else { 0.13 };
    for row in 0..size {
        let v = (row as f32 + 0.5) / size as f32;
        if v < 0.72 {
            continue;
        }
        for col in 0..size {
            let u = (col as f32 + 0.5) / size as f32 - 0.5;
            if (u.abs() - gap).abs() < 0.05 {
                let i = (row * size + col) * 3;
                img.pixels[i..i + 3].copy_from_slice(&[70, 70, 80]);
            }
        }
    }
    img
}
