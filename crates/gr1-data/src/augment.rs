//! Random-shift augmentation (DrQ's `RandomShiftsAug`, the one CALVIN policies use): pad the
//! frame by replicating its border, then crop a window of the original size at a random offset.
//!
//! Choices, documented here since the GR-1 release has no training code: the shift is applied
//! to the camera's raw frame (CALVIN 200 x 200 static, 84 x 84 gripper) before resizing to 224,
//! with pad 10 for the static and 4 for the gripper camera (about 5% of the side), and one
//! offset per camera per sample, so a window moves as a whole and motion between frames is kept.

use gr1_preprocess::Image;

use crate::rng::Rng;

/// Pad sizes of the random shift, in pixels of the raw frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ShiftAugment {
    /// Pad of the static camera.
    pub pad_static: usize,
    /// Pad of the gripper camera.
    pub pad_gripper: usize,
}

impl Default for ShiftAugment {
    fn default() -> Self {
        Self {
            pad_static: 10,
            pad_gripper: 4,
        }
    }
}

/// An offset `(dy, dx)` in `0..=2 * pad`.
pub fn draw_shift(rng: &mut Rng, pad: usize) -> (usize, usize) {
    let n = 2 * pad as u64 + 1;
    (rng.below(n) as usize, rng.below(n) as usize)
}

/// The frame shifted by `(dy, dx) - pad`, borders replicated.
pub fn shift(img: &Image, pad: usize, (dy, dx): (usize, usize)) -> Image {
    let (h, w) = (img.height as isize, img.width as isize);
    let mut out = Vec::with_capacity(img.pixels.len());
    for y in 0..h {
        let sy = (y + dy as isize - pad as isize).clamp(0, h - 1);
        for x in 0..w {
            let sx = (x + dx as isize - pad as isize).clamp(0, w - 1);
            let i = ((sy * w + sx) * 3) as usize;
            out.extend_from_slice(&img.pixels[i..i + 3]);
        }
    }
    Image {
        height: img.height,
        width: img.width,
        pixels: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shift_moves_content_and_replicates_borders() {
        let img = Image {
            height: 2,
            width: 3,
            pixels: (0..18).collect(),
        };
        // No shift: dy = dx = pad.
        assert_eq!(shift(&img, 2, (2, 2)), img);
        // Shift right by one (dx = pad - 1): column 0 repeats.
        let s = shift(&img, 2, (2, 1));
        assert_eq!(&s.pixels[..9], &[0, 1, 2, 0, 1, 2, 3, 4, 5]);
        let mut r = Rng::new(1);
        for _ in 0..100 {
            let (a, b) = draw_shift(&mut r, 4);
            assert!(a <= 8 && b <= 8);
        }
    }
}
