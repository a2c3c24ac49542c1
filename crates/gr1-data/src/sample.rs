//! Training samples exactly as GR-1 consumes them, and batches of them as tensors.
//!
//! A [`Sample`] covers `seq_len + delta_t` consecutive frames: the first `seq_len` are the
//! model's input window, frames `delta_t..delta_t + seq_len` are the video targets (the frame
//! `delta_t` steps ahead of each input step). Frames are stored pre-processed (resized to the
//! model's size with PyTorch's bicubic, ImageNet-normalised). Masks:
//! * `attention_mask[t]` = 1 for real input steps; 0 marks right padding (the window ran past
//!   the annotated segment; padded steps have zero images, zero arm state and the "closed"
//!   gripper one-hot, as the official evaluation pads).
//! * `frame_valid[t]` = 1 where frame t exists in the episode (input and target frames alike);
//!   the video loss of step t uses target frame t + delta_t only where
//!   `attention_mask[t] * frame_valid[t + delta_t]` is 1 ([`Sample::target_mask`]).

use candle_core::{DType, Device, Tensor};

/// Robot-side fields of a sample (absent for video clips).
#[derive(Debug, Clone, PartialEq)]
pub struct RobotData {
    /// `(seq_len, state.arm_dim)`: the arm state (CALVIN: `robot_obs[0:6]`, raw).
    pub arm_state: Vec<f32>,
    /// `(seq_len, 2)`: one-hot of `robot_obs[14]` (closed `[1, 0]`, open `[0, 1]`).
    pub gripper_state: Vec<f32>,
    /// `(seq_len, action_head.arm_dim)`: the arm action (CALVIN: `rel_actions[0:6]`).
    pub arm_action: Vec<f32>,
    /// `(seq_len,)`: 1.0 for open (`rel_actions[6] > 0`), 0.0 for close: the BCE target.
    pub gripper_action: Vec<f32>,
}

/// One window.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The instruction.
    pub instruction: String,
    /// Task name when known.
    pub task: Option<String>,
    /// Input steps (`seq_len`).
    pub seq_len: usize,
    /// Steps between an input frame and its video target.
    pub delta_t: usize,
    /// Side of the pre-processed frames.
    pub image_size: usize,
    /// `(seq_len + delta_t, 3, S, S)` static-camera frames.
    pub static_frames: Vec<f32>,
    /// `(seq_len + delta_t, 3, S, S)` gripper-camera frames, when the source has them.
    pub gripper_frames: Option<Vec<f32>>,
    /// `(seq_len,)`.
    pub attention_mask: Vec<u8>,
    /// `(seq_len + delta_t,)`.
    pub frame_valid: Vec<u8>,
    /// Robot state and actions, for robot data.
    pub robot: Option<RobotData>,
    /// Where the window comes from (for messages): `file#frame`.
    pub origin: String,
    /// `(seq_len,)`: the source's global index of each input frame (robot data), None where the
    /// step is padding past the episode or the source has no frame indices (clips). A feature
    /// cache looks frames up by it.
    pub frame_ids: Vec<Option<u64>>,
}

impl Sample {
    /// `(seq_len,)`: steps whose video target exists.
    pub fn target_mask(&self) -> Vec<u8> {
        (0..self.seq_len)
            .map(|t| self.attention_mask[t] * self.frame_valid[t + self.delta_t])
            .collect()
    }
}

/// A batch of samples as tensors (`b` samples, `l = seq_len`, `S = image_size`).
#[derive(Debug, Clone)]
pub struct Batch {
    /// Instructions, one per sample.
    pub instructions: Vec<String>,
    /// `(b, l, 3, S, S)` f32.
    pub rgb: Tensor,
    /// `(b, l, 3, S, S)` f32, when every sample has the gripper camera.
    pub hand_rgb: Option<Tensor>,
    /// `(b, l, 3, S, S)` f32: frame `t + delta_t` of each input step.
    pub future_rgb: Tensor,
    /// Same for the gripper camera.
    pub future_hand_rgb: Option<Tensor>,
    /// `(b, l)` u8.
    pub attention_mask: Tensor,
    /// `(b, l)` u8: steps whose video target exists.
    pub target_mask: Tensor,
    /// `(b, l, state.arm_dim)` f32.
    pub arm_state: Option<Tensor>,
    /// `(b, l, 2)` f32.
    pub gripper_state: Option<Tensor>,
    /// `(b, l, action_head.arm_dim)` f32.
    pub arm_action: Option<Tensor>,
    /// `(b, l)` f32.
    pub gripper_action: Option<Tensor>,
    /// `b` x `l` source frame indices of the input frames ([`Sample::frame_ids`]).
    pub frame_ids: Vec<Vec<Option<u64>>>,
}

impl Batch {
    /// The batch with every tensor on `dev` (a batch is collated on the CPU, where the
    /// loader decodes, then moved to the device that trains on it).
    pub fn to_device(&self, dev: &Device) -> candle_core::Result<Self> {
        let on = |t: &Tensor| t.to_device(dev);
        let opt = |t: &Option<Tensor>| t.as_ref().map(on).transpose();
        Ok(Batch {
            instructions: self.instructions.clone(),
            rgb: on(&self.rgb)?,
            hand_rgb: opt(&self.hand_rgb)?,
            future_rgb: on(&self.future_rgb)?,
            future_hand_rgb: opt(&self.future_hand_rgb)?,
            attention_mask: on(&self.attention_mask)?,
            target_mask: on(&self.target_mask)?,
            arm_state: opt(&self.arm_state)?,
            gripper_state: opt(&self.gripper_state)?,
            arm_action: opt(&self.arm_action)?,
            gripper_action: opt(&self.gripper_action)?,
            frame_ids: self.frame_ids.clone(),
        })
    }

    /// Stacks samples of the same `seq_len`, `delta_t` and image size.
    pub fn collate(samples: &[Sample], dev: &Device) -> candle_core::Result<Self> {
        let first = samples
            .first()
            .ok_or_else(|| candle_core::Error::Msg("empty batch".into()))?;
        let (b, l, d, s) = (
            samples.len(),
            first.seq_len,
            first.delta_t,
            first.image_size,
        );
        if samples
            .iter()
            .any(|x| x.seq_len != l || x.delta_t != d || x.image_size != s)
        {
            candle_core::bail!("samples of different seq_len, delta_t or image size in one batch")
        }
        let frame = 3 * s * s;
        let frames = |get: &dyn Fn(&Sample) -> Option<&Vec<f32>>| -> candle_core::Result<Option<(Tensor, Tensor)>> {
            if samples.iter().any(|x| get(x).is_none()) {
                return Ok(None);
            }
            let mut now = Vec::with_capacity(b * l * frame);
            let mut next = Vec::with_capacity(b * l * frame);
            for x in samples {
                let f = get(x).expect("checked");
                now.extend_from_slice(&f[..l * frame]);
                next.extend_from_slice(&f[d * frame..(d + l) * frame]);
            }
            Ok(Some((
                Tensor::from_vec(now, (b, l, 3, s, s), dev)?,
                Tensor::from_vec(next, (b, l, 3, s, s), dev)?,
            )))
        };
        let (rgb, future_rgb) =
            frames(&|x| Some(&x.static_frames))?.expect("static frames always exist");
        let hand = frames(&|x| x.gripper_frames.as_ref())?;
        let mask: Vec<u8> = samples
            .iter()
            .flat_map(|x| x.attention_mask.clone())
            .collect();
        let target: Vec<u8> = samples.iter().flat_map(|x| x.target_mask()).collect();
        let robot = |f: &dyn Fn(&RobotData) -> &Vec<f32>,
                     squeeze: bool|
         -> candle_core::Result<Option<Tensor>> {
            if samples.iter().any(|x| x.robot.is_none()) {
                return Ok(None);
            }
            let width = f(first.robot.as_ref().expect("checked")).len() / l.max(1);
            let v: Vec<f32> = samples
                .iter()
                .flat_map(|x| f(x.robot.as_ref().expect("checked")).clone())
                .collect();
            if v.len() != b * l * width {
                candle_core::bail!("samples of different arm widths in one batch")
            }
            let t = Tensor::from_vec(v, (b, l, width), dev)?;
            Ok(Some(if squeeze { t.squeeze(2)? } else { t }))
        };
        Ok(Self {
            instructions: samples.iter().map(|x| x.instruction.clone()).collect(),
            rgb,
            hand_rgb: hand.as_ref().map(|h| h.0.clone()),
            future_rgb,
            future_hand_rgb: hand.map(|h| h.1),
            attention_mask: Tensor::from_vec(mask, (b, l), dev)?,
            target_mask: Tensor::from_vec(target, (b, l), dev)?.to_dtype(DType::U8)?,
            arm_state: robot(&|r| &r.arm_state, false)?,
            gripper_state: robot(&|r| &r.gripper_state, false)?,
            arm_action: robot(&|r| &r.arm_action, false)?,
            gripper_action: robot(&|r| &r.gripper_action, true)?,
            frame_ids: samples.iter().map(|x| x.frame_ids.clone()).collect(),
        })
    }
}
