//! GR-1 robot episodes in MCAP, the logging format of ROS 2 and Foxglove: a documented schema
//! (docs/DATA.md) a robot team can record, a writer (`gr1 data convert` turns a CALVIN folder
//! into such logs) and a reader that serves the logs as a [`FrameSource`].
//!
//! Channels (all `json` message encoding with `jsonschema` schemas):
//!
//! | topic | schema | message |
//! | --- | --- | --- |
//! | `/camera/static` | `foxglove.CompressedImage` | `{timestamp: {sec, nsec}, frame_id, data: base64 PNG/JPEG, format}` |
//! | `/camera/gripper` | `foxglove.CompressedImage` | the same, gripper camera |
//! | `/gr1/state` | `gr1.RobotState` | `{timestamp, arm: [x, y, z, roll, pitch, yaw], gripper: -1 or 1}` (world frame, m and rad; CALVIN `robot_obs[0:6]`, `[14]`) |
//! | `/gr1/action` | `gr1.RelativeAction` | `{timestamp, arm: [6 relative deltas], gripper: -1 or 1}` (CALVIN `rel_actions`: position deltas x50, Euler deltas x20, clipped to [-1, 1]) |
//! | `/gr1/annotation` | `gr1.Annotation` | `{start: {sec, nsec}, end: {sec, nsec}, instruction, task}`: the instruction of a time range |
//!
//! Alternatively a whole file may carry one instruction in an MCAP metadata record named
//! `gr1.episode` with keys `instruction` and optional `task`. Streams are aligned on the static
//! camera: each static image is one frame; the gripper image, state and action nearest in log
//! time (within `tolerance_ns`) join it. One file is one episode.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use base64::Engine as _;
use gr1_preprocess::Image;
use serde_json::{json, Value};

use crate::calvin::RawFrame;
use crate::error::{DataError, Result};
use crate::lang_ann::Segment;
use crate::source::{FrameSource, Step};

/// Topic of the static camera.
pub const STATIC_TOPIC: &str = "/camera/static";
/// Topic of the gripper camera.
pub const GRIPPER_TOPIC: &str = "/camera/gripper";
/// Topic of the robot state.
pub const STATE_TOPIC: &str = "/gr1/state";
/// Topic of the actions.
pub const ACTION_TOPIC: &str = "/gr1/action";
/// Topic of the language annotations.
pub const ANNOTATION_TOPIC: &str = "/gr1/annotation";

const IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer"},"nsec":{"type":"integer"}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;
const STATE_SCHEMA: &str = r#"{"title":"gr1.RobotState","type":"object","properties":{"timestamp":{"type":"object"},"arm":{"type":"array","items":{"type":"number"},"minItems":6,"maxItems":6,"description":"tcp x, y, z (m) and Euler x, y, z (rad), world frame"},"gripper":{"type":"number","description":"-1 closed, 1 open"}}}"#;
const ACTION_SCHEMA: &str = r#"{"title":"gr1.RelativeAction","type":"object","properties":{"timestamp":{"type":"object"},"arm":{"type":"array","items":{"type":"number"},"minItems":6,"maxItems":6,"description":"CALVIN rel_actions: position deltas x50, Euler deltas x20, clipped to [-1, 1]"},"gripper":{"type":"number","description":"-1 close, 1 open"}}}"#;
const ANNOTATION_SCHEMA: &str = r#"{"title":"gr1.Annotation","type":"object","properties":{"start":{"type":"object"},"end":{"type":"object"},"instruction":{"type":"string"},"task":{"type":"string"}}}"#;

fn stamp(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn png(img: &Image) -> Vec<u8> {
    let mut out = Vec::new();
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, img.pixels.clone())
        .expect("buffer size");
    buf.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("encoding to memory");
    out
}

/// One frame to log.
#[derive(Debug, Clone)]
pub struct LogFrame {
    /// Log time, nanoseconds.
    pub time_ns: u64,
    /// The decoded frame.
    pub frame: RawFrame,
}

/// Writes one episode (`frames` in time order, `annotations` as `(start_ns, end_ns,
/// instruction, task)`) to an MCAP file, zstd-compressed chunks, atomically (temp + rename).
pub fn write_episode(
    path: &Path,
    frames: &[LogFrame],
    annotations: &[(u64, u64, String, String)],
) -> Result<()> {
    let tmp = path.with_extension("mcap.tmp");
    let err = |e: mcap::McapError| DataError::field(path, "<mcap>", e.to_string());
    {
        let file = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        let mut w = mcap::WriteOptions::new()
            .profile("gr1")
            .compression(Some(mcap::Compression::Zstd))
            .create(std::io::BufWriter::new(file))
            .map_err(err)?;
        let none = BTreeMap::new();
        let image_schema = w
            .add_schema(
                "foxglove.CompressedImage",
                "jsonschema",
                IMAGE_SCHEMA.as_bytes(),
            )
            .map_err(err)?;
        let mut channel = |topic: &str, schema: u16| w.add_channel(schema, topic, "json", &none);
        let cam_static = channel(STATIC_TOPIC, image_schema).map_err(err)?;
        let cam_gripper = channel(GRIPPER_TOPIC, image_schema).map_err(err)?;
        let state_schema = w
            .add_schema("gr1.RobotState", "jsonschema", STATE_SCHEMA.as_bytes())
            .map_err(err)?;
        let state = w
            .add_channel(state_schema, STATE_TOPIC, "json", &none)
            .map_err(err)?;
        let action_schema = w
            .add_schema("gr1.RelativeAction", "jsonschema", ACTION_SCHEMA.as_bytes())
            .map_err(err)?;
        let action = w
            .add_channel(action_schema, ACTION_TOPIC, "json", &none)
            .map_err(err)?;
        let ann_schema = w
            .add_schema("gr1.Annotation", "jsonschema", ANNOTATION_SCHEMA.as_bytes())
            .map_err(err)?;
        let ann = w
            .add_channel(ann_schema, ANNOTATION_TOPIC, "json", &none)
            .map_err(err)?;
        let mut seq = 0u32;
        let mut put = |w: &mut mcap::Writer<_>, channel: u16, t: u64, v: Value| -> Result<()> {
            seq += 1;
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: seq,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, v.to_string().as_bytes())
                .map_err(err)
        };
        let b64 = base64::engine::general_purpose::STANDARD;
        for f in frames {
            let t = f.time_ns;
            for (ch, img, id) in [
                (cam_static, &f.frame.rgb_static, "static"),
                (cam_gripper, &f.frame.rgb_gripper, "gripper"),
            ] {
                put(
                    &mut w,
                    ch,
                    t,
                    json!({"timestamp": stamp(t), "frame_id": id, "data": b64.encode(png(img)), "format": "png"}),
                )?;
            }
            let o = &f.frame.robot_obs;
            put(
                &mut w,
                state,
                t,
                json!({"timestamp": stamp(t), "arm": &o[..6], "gripper": o[14]}),
            )?;
            let a = &f.frame.rel_actions;
            put(
                &mut w,
                action,
                t,
                json!({"timestamp": stamp(t), "arm": &a[..6], "gripper": a[6]}),
            )?;
        }
        for (s, e, instruction, task) in annotations {
            put(
                &mut w,
                ann,
                *s,
                json!({"start": stamp(*s), "end": stamp(*e), "instruction": instruction, "task": task}),
            )?;
        }
        w.finish().map_err(err)?;
    }
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// A decoded-on-demand frame of a log: compressed images plus vectors.
#[derive(Debug, Clone)]
struct Logged {
    file: Arc<PathBuf>,
    time_ns: u64,
    static_img: Vec<u8>,
    gripper_img: Vec<u8>,
    robot_obs: [f32; 15],
    rel_actions: [f32; 7],
}

/// A folder (or one file) of GR-1 MCAP episodes, as a [`FrameSource`].
#[derive(Debug)]
pub struct RobotLogs {
    location: PathBuf,
    frames: Vec<Logged>,
    episodes: Vec<(u64, u64)>,
    segments: Vec<Segment>,
}

fn json_msg(path: &Path, topic: &str, t: u64, data: &[u8]) -> Result<Value> {
    serde_json::from_slice(data)
        .map_err(|e| DataError::field(path, topic, format!("message at {t} ns is not JSON: {e}")))
}

fn numbers<const N: usize>(v: &Value, path: &Path, field: &str) -> Result<[f32; N]> {
    let arr = v
        .as_array()
        .ok_or_else(|| DataError::field(path, field, "expected an array of numbers"))?;
    if arr.len() != N {
        return Err(DataError::field(
            path,
            field,
            format!("expected {N} numbers, found {}", arr.len()),
        ));
    }
    let mut out = [0f32; N];
    for (o, x) in out.iter_mut().zip(arr) {
        *o = x
            .as_f64()
            .ok_or_else(|| DataError::field(path, field, format!("{x} is not a number")))?
            as f32;
        if !o.is_finite() {
            return Err(DataError::field(path, field, "value is not finite"));
        }
    }
    Ok(out)
}

/// Nanoseconds of a `{sec, nsec}` time; `None` where a field is missing or the time does not
/// fit in 64 bits.
fn time_of(v: &Value) -> Option<u64> {
    v.get("sec")?
        .as_u64()?
        .checked_mul(1_000_000_000)?
        .checked_add(v.get("nsec")?.as_u64()?)
}

fn nearest<T>(items: &[(u64, T)], t: u64, tol: u64) -> Option<&T> {
    let i = items.partition_point(|(x, _)| *x < t);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| items.get(j))
        .filter(|(x, _)| x.abs_diff(t) <= tol)
        .min_by_key(|(x, _)| x.abs_diff(t))
        .map(|(_, v)| v)
}

impl RobotLogs {
    /// Opens every `*.mcap` under `location` (or that file). `tolerance_ns`: how far in log time
    /// the gripper image, state and action may lie from the static image they join.
    pub fn open(location: &Path, tolerance_ns: u64) -> Result<Self> {
        let files: Vec<PathBuf> = if location.is_dir() {
            let mut f: Vec<PathBuf> = std::fs::read_dir(location)
                .map_err(|e| DataError::io(location, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
                .collect();
            f.sort();
            f
        } else {
            vec![location.to_path_buf()]
        };
        if files.is_empty() {
            return Err(DataError::Dataset {
                path: location.to_path_buf(),
                message: "no .mcap files".into(),
            });
        }
        let mut out = Self {
            location: location.to_path_buf(),
            frames: Vec::new(),
            episodes: Vec::new(),
            segments: Vec::new(),
        };
        for f in files {
            out.read_file(&f, tolerance_ns)?;
        }
        Ok(out)
    }

    /// [`Self::read_file_checked`], with any panic of the `mcap` crate on a damaged file
    /// turned into an error naming the file (the offsets gr1 knows of are checked before).
    fn read_file(&mut self, path: &Path, tol: u64) -> Result<()> {
        let before = (self.frames.len(), self.episodes.len(), self.segments.len());
        let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            self.read_file_checked(path, tol)
        }));
        match run {
            Ok(r) => r,
            Err(_) => {
                self.frames.truncate(before.0);
                self.episodes.truncate(before.1);
                self.segments.truncate(before.2);
                Err(DataError::field(
                    path,
                    "<mcap>",
                    "damaged MCAP file: the MCAP reader gave up on its records",
                ))
            }
        }
    }

    fn read_file_checked(&mut self, path: &Path, tol: u64) -> Result<()> {
        let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
        let file = Arc::new(path.to_path_buf());
        let (mut stat, mut grip, mut state, mut action, mut ann) =
            (vec![], vec![], vec![], vec![], vec![]);
        let b64 = base64::engine::general_purpose::STANDARD;
        // The mcap crate trusts the lengths inside records: they are checked first.
        crate::mcap_check::check(&bytes, &gr1_io::Limits::default())
            .map_err(|m| DataError::field(path, "<mcap>", format!("damaged MCAP file: {m}")))?;
        let stream = mcap::MessageStream::new(&bytes).map_err(|e| {
            DataError::field(path, "<mcap>", format!("not a readable MCAP file: {e}"))
        })?;
        for msg in stream {
            let msg = msg.map_err(|e| {
                DataError::field(
                    path,
                    "<mcap>",
                    format!("truncated or damaged MCAP file: {e}"),
                )
            })?;
            let topic = msg.channel.topic.as_str();
            let t = msg.log_time;
            if msg.channel.message_encoding != "json" {
                return Err(DataError::field(
                    path,
                    topic,
                    format!(
                        "message encoding `{}`, expected json (docs/DATA.md)",
                        msg.channel.message_encoding
                    ),
                ));
            }
            match topic {
                STATIC_TOPIC | GRIPPER_TOPIC => {
                    let v = json_msg(path, topic, t, &msg.data)?;
                    let data = v.get("data").and_then(Value::as_str).ok_or_else(|| {
                        DataError::field(
                            path,
                            topic,
                            format!("message at {t} ns has no base64 `data`"),
                        )
                    })?;
                    let raw = b64.decode(data).map_err(|e| {
                        DataError::field(
                            path,
                            topic,
                            format!("`data` at {t} ns is not base64: {e}"),
                        )
                    })?;
                    if topic == STATIC_TOPIC {
                        stat.push((t, raw))
                    } else {
                        grip.push((t, raw))
                    }
                }
                STATE_TOPIC => {
                    let v = json_msg(path, topic, t, &msg.data)?;
                    let arm = numbers::<6>(&v["arm"], path, "/gr1/state.arm")?;
                    let g = numbers::<1>(&json!([v["gripper"]]), path, "/gr1/state.gripper")?[0];
                    state.push((t, (arm, g)));
                }
                ACTION_TOPIC => {
                    let v = json_msg(path, topic, t, &msg.data)?;
                    let arm = numbers::<6>(&v["arm"], path, "/gr1/action.arm")?;
                    let g = numbers::<1>(&json!([v["gripper"]]), path, "/gr1/action.gripper")?[0];
                    action.push((t, (arm, g)));
                }
                ANNOTATION_TOPIC => {
                    let v = json_msg(path, topic, t, &msg.data)?;
                    let field = |k: &str| v.get(k).and_then(Value::as_str).map(str::to_string);
                    let instruction = field("instruction").ok_or_else(|| {
                        DataError::field(path, topic, "annotation without `instruction`")
                    })?;
                    let (s, e) = (
                        v.get("start").and_then(time_of),
                        v.get("end").and_then(time_of),
                    );
                    let (s, e) = s.zip(e).ok_or_else(|| {
                        DataError::field(
                            path,
                            topic,
                            "annotation without `start`/`end` {sec, nsec}",
                        )
                    })?;
                    ann.push((s, e, instruction, field("task").unwrap_or_default()));
                }
                _ => {}
            }
        }
        let summary = match summary_offsets_fit(&bytes) {
            Ok(()) => mcap::Summary::read(&bytes).ok().flatten(),
            Err(m) => return Err(DataError::field(path, "<mcap summary>", m)),
        };
        if let Some(summary) = summary {
            for idx in &summary.metadata_indexes {
                let fits = idx
                    .offset
                    .checked_add(idx.length)
                    .is_some_and(|end| end <= bytes.len() as u64);
                if !fits {
                    return Err(DataError::field(
                        path,
                        "<mcap summary>",
                        format!(
                            "metadata index `{}` points at bytes {}..+{} of a {}-byte file",
                            idx.name,
                            idx.offset,
                            idx.length,
                            bytes.len()
                        ),
                    ));
                }
                if idx.name == "gr1.episode" {
                    if let Ok(meta) = mcap::read::metadata(&bytes, idx) {
                        if let Some(instruction) = meta.metadata.get("instruction") {
                            let task = meta.metadata.get("task").cloned().unwrap_or_default();
                            ann.push((0, u64::MAX, instruction.clone(), task));
                        }
                    }
                }
            }
        }
        for v in [&mut stat, &mut grip] {
            v.sort_by_key(|x| x.0);
        }
        state.sort_by_key(|x| x.0);
        action.sort_by_key(|x| x.0);
        if stat.is_empty() {
            return Err(DataError::field(
                path,
                STATIC_TOPIC,
                "no messages (every frame needs a static image)",
            ));
        }
        let first = self.frames.len() as u64;
        for (t, img) in stat {
            let missing = |topic: &str| {
                DataError::field(
                    path,
                    topic,
                    format!("no message within {tol} ns of the static image at {t} ns"),
                )
            };
            let g = nearest(&grip, t, tol).ok_or_else(|| missing(GRIPPER_TOPIC))?;
            let (arm, gs) = nearest(&state, t, tol).ok_or_else(|| missing(STATE_TOPIC))?;
            let (act, ga) = nearest(&action, t, tol).ok_or_else(|| missing(ACTION_TOPIC))?;
            let mut robot_obs = [0f32; 15];
            robot_obs[..6].copy_from_slice(arm);
            robot_obs[14] = *gs;
            let mut rel_actions = [0f32; 7];
            rel_actions[..6].copy_from_slice(act);
            rel_actions[6] = *ga;
            self.frames.push(Logged {
                file: Arc::clone(&file),
                time_ns: t,
                static_img: img,
                gripper_img: g.clone(),
                robot_obs,
                rel_actions,
            });
        }
        let last = self.frames.len() as u64 - 1;
        self.episodes.push((first, last));
        let times: Vec<u64> = self.frames[first as usize..]
            .iter()
            .map(|f| f.time_ns)
            .collect();
        for (s, e, instruction, task) in ann {
            let a = times.partition_point(|&x| x < s) as u64;
            let b = times.partition_point(|&x| x <= e) as u64;
            if b > a {
                self.segments.push(Segment {
                    start: first + a,
                    end: first + b - 1,
                    instruction,
                    task,
                });
            }
        }
        Ok(())
    }
}

/// The footer's summary offsets lie inside the file, before the footer (MCAP's footer: opcode
/// 0x02, length, `summary_start`, `summary_offset_start`, `summary_crc`, then the 8-byte magic).
fn summary_offsets_fit(bytes: &[u8]) -> std::result::Result<(), String> {
    const FOOTER: usize = 1 + 8 + 8 + 8 + 4;
    let Some(at) = bytes.len().checked_sub(8 + FOOTER) else {
        return Err("too short for an MCAP footer".into());
    };
    let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
    if bytes[at] != 0x02 {
        return Err("no footer record before the closing magic".into());
    }
    let (start, offsets) = (u64_at(at + 9), u64_at(at + 17));
    let footer = at as u64;
    if start > footer || offsets > footer || (offsets != 0 && offsets < start) {
        return Err(format!(
            "the footer places the summary at {start} and its offsets at {offsets}, outside the \
             {footer} bytes before it"
        ));
    }
    Ok(())
}

fn decode(bytes: &[u8], path: &Path, topic: &str, t: u64) -> Result<Image> {
    crate::image_file::decode(bytes, path, &format!("{topic} at {t} ns"))
}

impl RobotLogs {
    /// Decodes frame `index`.
    pub fn read_frame(&self, index: u64) -> Result<RawFrame> {
        let f = self
            .frames
            .get(index as usize)
            .ok_or_else(|| DataError::Dataset {
                path: self.location.clone(),
                message: format!("no frame {index}"),
            })?;
        Ok(RawFrame {
            index,
            rgb_static: decode(&f.static_img, &f.file, STATIC_TOPIC, f.time_ns)?,
            rgb_gripper: decode(&f.gripper_img, &f.file, GRIPPER_TOPIC, f.time_ns)?,
            robot_obs: f.robot_obs,
            rel_actions: f.rel_actions,
        })
    }
}

impl FrameSource for RobotLogs {
    fn location(&self) -> &Path {
        &self.location
    }
    fn episodes(&self) -> &[(u64, u64)] {
        &self.episodes
    }
    fn segments(&self) -> &[Segment] {
        &self.segments
    }
    fn read_step(&self, index: u64) -> Result<Step> {
        self.read_frame(index).map(Step::from)
    }
    fn frame_label(&self, index: u64) -> String {
        match self.frames.get(index as usize) {
            Some(f) => format!("{}@{}ns", f.file.display(), f.time_ns),
            None => format!("{}#{index}", self.location.display()),
        }
    }
}

/// Converts every episode of a CALVIN split into `out/episode_<start>.mcap` (30 Hz log times),
/// with the annotations that start in the episode. Returns the files written.
pub fn convert_calvin(
    split: &crate::calvin::CalvinSplit,
    out: &Path,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, e))?;
    const PERIOD_NS: u64 = 1_000_000_000 / 30;
    let mut written = Vec::new();
    for (i, &(s, e)) in split.episodes.iter().enumerate() {
        progress(i, split.episodes.len());
        use rayon::prelude::*;
        let frames = (s..=e)
            .into_par_iter()
            .map(|f| {
                Ok(LogFrame {
                    time_ns: (f - s) * PERIOD_NS,
                    frame: split.read_frame(f)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let ann: Vec<_> = split
            .segments
            .iter()
            .filter(|g| g.start >= s && g.start <= e)
            .map(|g| {
                (
                    (g.start - s) * PERIOD_NS,
                    (g.end.min(e) - s) * PERIOD_NS,
                    g.instruction.clone(),
                    g.task.clone(),
                )
            })
            .collect();
        let path = out.join(format!("episode_{s:07}.mcap"));
        write_episode(&path, &frames, &ann)?;
        written.push(path);
    }
    progress(split.episodes.len(), split.episodes.len());
    Ok(written)
}
