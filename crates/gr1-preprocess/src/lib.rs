//! # gr1-preprocess
//!
//! What GR-1 does to its inputs before the network sees them, shared by the embedded world
//! (`gr1-sim` renders [`Image`]s), the data readers (`gr1-data`), the encoders
//! (`gr1-encoders`) and the policy (`gr1-policy`), so that training data and a robot's camera
//! go through the same steps as the official evaluation:
//!
//! * [`image`]: camera frames (`H x W x 3` uint8) to the MAE's input, PyTorch's float bicubic
//!   resize to 224 and ImageNet normalisation (checked against torch within 1e-5);
//! * [`gripper_one_hot`]: the gripper's state as the two classes the state encoder reads.
//!
//! ```
//! use candle_core::Device;
//! use gr1_preprocess::{gripper_one_hot, Image};
//!
//! # fn main() -> candle_core::Result<()> {
//! let frame = Image { height: 84, width: 84, pixels: vec![128; 84 * 84 * 3] };
//! let input = gr1_preprocess::image::preprocess_u8_hwc(&frame.pixels, 84, 84, 224, &Device::Cpu)?;
//! assert_eq!(input.dims(), &[3, 224, 224]);
//! assert_eq!(gripper_one_hot(1.0), [0.0, 1.0]); // open
//! # Ok(())
//! # }
//! ```

pub mod image;

pub use image::Image;

/// The one-hot gripper state of a CALVIN `robot_obs[14]` value (-1 closed, +1 open):
/// `(g + 1) / 2` truncated to a class, as the official evaluation computes it.
pub fn gripper_one_hot(gripper_action: f32) -> [f32; 2] {
    if ((gripper_action + 1.0) / 2.0) as i64 >= 1 {
        [0.0, 1.0]
    } else {
        [1.0, 0.0]
    }
}
