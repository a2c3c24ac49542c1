//! Writes a robot [`FrameSource`] (a CALVIN split, MCAP logs) as a LeRobot v3.0 dataset that
//! LeRobot's own `LeRobotDataset` opens: one episode per annotated segment (its instruction is
//! the task), `observation.state` = arm state + gripper, `action` = arm action + gripper, both
//! cameras as AV1 video (ffmpeg's SVT-AV1 with LeRobot's settings: `-g 2 -crf 30`, yuv420p),
//! all episodes of a camera in one mp4.
//!
//! Nothing is left half-written: the dataset is assembled in `OUT.tmp/` and renamed to `OUT`
//! when complete; an existing `OUT` is refused.

use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use crate::error::{DataError, Result};
use crate::source::{FrameSource, Step};

/// How the dataset is written.
#[derive(Debug, Clone)]
pub struct WriteOptions {
    /// Frames per second (CALVIN records at 30).
    pub fps: u32,
    /// `robot_type` in info.json.
    pub robot_type: String,
    /// The ffmpeg program.
    pub ffmpeg: PathBuf,
    /// AV1 constant rate factor (LeRobot's default 30).
    pub crf: u32,
    /// Keyframe interval (LeRobot's default 2).
    pub gop: u32,
}

impl WriteOptions {
    /// LeRobot's defaults (30 fps, AV1 at crf 30, a keyframe every 2 frames) for `robot_type`,
    /// encoded by `ffmpeg`.
    pub fn new(robot_type: impl Into<String>, ffmpeg: PathBuf) -> Self {
        Self {
            fps: 30,
            robot_type: robot_type.into(),
            ffmpeg,
            crf: 30,
            gop: 2,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Written {
    /// The dataset folder.
    pub root: PathBuf,
    /// Episodes (annotated segments).
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Distinct tasks.
    pub tasks: usize,
}

const STATIC_KEY: &str = "observation.images.static";
const WRIST_KEY: &str = "observation.images.wrist";

fn names(prefix: &[&str], width: usize, fallback: &str) -> Vec<String> {
    if width == prefix.len() {
        prefix.iter().map(|s| s.to_string()).collect()
    } else {
        (0..width).map(|i| format!("{fallback}_{i}")).collect()
    }
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    let err = |e: parquet::errors::ParquetError| DataError::field(path, "<parquet>", e.to_string());
    std::fs::create_dir_all(path.parent().expect("a parent"))
        .map_err(|e| DataError::io(path, e))?;
    let file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(err)?;
    w.write(batch).map_err(err)?;
    w.close().map_err(err)?;
    Ok(())
}

fn fixed_list(values: Vec<f32>, width: usize) -> ArrayRef {
    let field = Arc::new(Field::new("element", DataType::Float32, true));
    Arc::new(
        FixedSizeListArray::try_new(
            field,
            width as i32,
            Arc::new(Float32Array::from(values)),
            None,
        )
        .expect("lengths agree"),
    )
}

fn list_type(width: usize) -> DataType {
    DataType::FixedSizeList(
        Arc::new(Field::new("element", DataType::Float32, true)),
        width as i32,
    )
}

/// Per-dimension min, max, mean, std and count of `rows`, as LeRobot's stats.json has them.
fn vector_stats(rows: &[&[f32]]) -> Value {
    let d = rows.first().map_or(0, |r| r.len());
    let n = rows.len().max(1) as f64;
    let (mut lo, mut hi, mut sum, mut sq) = (
        vec![f64::INFINITY; d],
        vec![f64::NEG_INFINITY; d],
        vec![0.0; d],
        vec![0.0; d],
    );
    for r in rows {
        for (j, &v) in r.iter().enumerate() {
            let v = v as f64;
            lo[j] = lo[j].min(v);
            hi[j] = hi[j].max(v);
            sum[j] += v;
            sq[j] += v * v;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std: Vec<f64> = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| (q / n - m * m).max(0.0).sqrt())
        .collect();
    json!({"min": lo, "max": hi, "mean": mean, "std": std, "count": [rows.len()]})
}

/// Per-channel statistics of images in [0, 1], shaped `(3, 1, 1)` as LeRobot's.
fn image_stats(images: &[&gr1_preprocess::Image]) -> Value {
    let mut rows: Vec<[f32; 3]> = Vec::new();
    for img in images {
        // Every 7th pixel: the statistics of a camera, not of every pixel.
        for p in img.pixels.chunks_exact(3).step_by(7) {
            rows.push([
                p[0] as f32 / 255.0,
                p[1] as f32 / 255.0,
                p[2] as f32 / 255.0,
            ]);
        }
    }
    let refs: Vec<&[f32]> = rows.iter().map(|r| &r[..]).collect();
    let v = vector_stats(&refs);
    let nest = |k: &str| -> Value {
        Value::Array(
            v[k].as_array()
                .unwrap()
                .iter()
                .map(|x| json!([[x]]))
                .collect(),
        )
    };
    json!({"min": nest("min"), "max": nest("max"), "mean": nest("mean"), "std": nest("std"),
        "count": [images.len()]})
}

/// An ffmpeg encoding raw RGB frames of one size from its stdin into an AV1 mp4.
struct Encoder {
    child: std::process::Child,
    file: PathBuf,
    size: (usize, usize),
}

impl Encoder {
    fn start(opts: &WriteOptions, file: &Path, (h, w): (usize, usize)) -> Result<Self> {
        std::fs::create_dir_all(file.parent().expect("a parent"))
            .map_err(|e| DataError::io(file, e))?;
        let child = Command::new(&opts.ffmpeg)
            .args([
                "-loglevel",
                "error",
                "-nostdin",
                "-y",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgb24",
                "-s",
            ])
            .arg(format!("{w}x{h}"))
            .args([
                "-r",
                &opts.fps.to_string(),
                "-i",
                "-",
                "-c:v",
                "libsvtav1",
                "-g",
            ])
            .arg(opts.gop.to_string())
            .args(["-crf", &opts.crf.to_string(), "-pix_fmt", "yuv420p"])
            .arg(file)
            .stdin(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| DataError::io(&opts.ffmpeg, e))?;
        Ok(Self {
            child,
            file: file.to_path_buf(),
            size: (h, w),
        })
    }

    fn push(&mut self, img: &gr1_preprocess::Image, label: &str) -> Result<()> {
        if (img.height, img.width) != self.size {
            return Err(DataError::field(
                Path::new(label),
                "<camera>",
                format!(
                    "a {} x {} frame in a video of {} x {}: every frame of a camera must have one size",
                    img.width, img.height, self.size.1, self.size.0
                ),
            ));
        }
        let stdin = self.child.stdin.as_mut().expect("piped");
        stdin
            .write_all(&img.pixels)
            .map_err(|e| DataError::io(&self.file, e))
    }

    fn finish(mut self) -> Result<()> {
        drop(self.child.stdin.take());
        let out = self
            .child
            .wait_with_output()
            .map_err(|e| DataError::io(&self.file, e))?;
        if !out.status.success() {
            return Err(DataError::field(
                &self.file,
                "<ffmpeg>",
                format!(
                    "encoding failed (an ffmpeg with libsvtav1 is needed): {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                ),
            ));
        }
        Ok(())
    }
}

/// Writes `source` as a LeRobot v3.0 dataset at `out`; `progress(done, total)` after each
/// episode.
pub fn write_v30(
    source: &dyn FrameSource,
    out: &Path,
    opts: &WriteOptions,
    mut progress: impl FnMut(usize, usize),
) -> Result<Written> {
    if out.exists() {
        return Err(DataError::Dataset {
            path: out.to_path_buf(),
            message: "exists already; gr1 writes a new dataset folder".into(),
        });
    }
    let tmp = out.with_extension("tmp");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    }
    let segments = source.segments();
    if segments.is_empty() {
        return Err(DataError::Dataset {
            path: source.location().to_path_buf(),
            message: "no annotated segment to write as an episode".into(),
        });
    }
    let mut task_ids: BTreeMap<String, i64> = BTreeMap::new();
    for s in segments {
        let n = task_ids.len() as i64;
        task_ids.entry(s.instruction.clone()).or_insert(n);
    }
    let fps = opts.fps as f64;
    // The first frame fixes the widths and the camera sizes.
    let first: Step = source.read_step(segments[0].start)?;
    let (ws, wa) = (first.arm_state.len() + 1, first.arm_action.len() + 1);
    let size = |img: &gr1_preprocess::Image| (img.height, img.width);
    let video = |key: &str| tmp.join(format!("videos/{key}/chunk-000/file-000.mp4"));
    let mut enc_static = Encoder::start(opts, &video(STATIC_KEY), size(&first.rgb_static))?;
    let mut enc_wrist = first
        .rgb_gripper
        .as_ref()
        .map(|g| Encoder::start(opts, &video(WRIST_KEY), size(g)))
        .transpose()?;

    let (mut state, mut action, mut ts, mut frame_index, mut episode_index, mut task_index) = (
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
        Vec::new(),
    );
    let mut episodes: Vec<(i64, String, i64, i64)> = Vec::new(); // (index, task, from, to)
    let mut stat_static = Vec::new();
    let mut stat_wrist = Vec::new();
    for (e, seg) in segments.iter().enumerate() {
        let end = source
            .episode_of(seg.start)
            .map_or(seg.end, |(_, end)| seg.end.min(end));
        let count = end - seg.start + 1;
        let from = state.len() as i64 / ws as i64;
        for chunk_start in (seg.start..=end).step_by(64) {
            let n = (end - chunk_start + 1).min(64);
            for step in source.read_steps(chunk_start, n)? {
                let label = source.frame_label(step.index);
                if step.arm_state.len() + 1 != ws || step.arm_action.len() + 1 != wa {
                    return Err(DataError::field(
                        Path::new(&label),
                        "<arm>",
                        "the arm widths change within the source",
                    ));
                }
                enc_static.push(&step.rgb_static, &label)?;
                match (&mut enc_wrist, &step.rgb_gripper) {
                    (Some(enc), Some(g)) => enc.push(g, &label)?,
                    (None, None) => {}
                    _ => {
                        return Err(DataError::field(
                            Path::new(&label),
                            "<wrist camera>",
                            "some frames have a wrist camera and some do not",
                        ))
                    }
                }
                let k = frame_index.len() as i64 - from;
                state.extend(&step.arm_state);
                state.push(step.gripper_state);
                action.extend(&step.arm_action);
                action.push(step.gripper_action);
                ts.push(k as f32 / fps as f32);
                frame_index.push(k);
                episode_index.push(e as i64);
                task_index.push(task_ids[&seg.instruction]);
                // Every 10th frame of each camera for the image statistics.
                if frame_index.len() % 10 == 1 {
                    stat_static.push(step.rgb_static.clone());
                    stat_wrist.extend(step.rgb_gripper.clone());
                }
            }
        }
        episodes.push((e as i64, seg.instruction.clone(), from, from + count as i64));
        progress(e + 1, segments.len());
    }
    enc_static.finish()?;
    if let Some(w) = enc_wrist {
        w.finish()?;
    }
    let n = frame_index.len();

    // data/chunk-000/file-000.parquet
    let data_schema = Arc::new(Schema::new(vec![
        Field::new("observation.state", list_type(ws), true),
        Field::new("action", list_type(wa), true),
        Field::new("timestamp", DataType::Float32, true),
        Field::new("frame_index", DataType::Int64, true),
        Field::new("episode_index", DataType::Int64, true),
        Field::new("index", DataType::Int64, true),
        Field::new("task_index", DataType::Int64, true),
    ]));
    let columns: Vec<ArrayRef> = vec![
        fixed_list(state.clone(), ws),
        fixed_list(action.clone(), wa),
        Arc::new(Float32Array::from(ts.clone())),
        Arc::new(Int64Array::from(frame_index.clone())),
        Arc::new(Int64Array::from(episode_index.clone())),
        Arc::new(Int64Array::from((0..n as i64).collect::<Vec<_>>())),
        Arc::new(Int64Array::from(task_index.clone())),
    ];
    let batch = RecordBatch::try_new(data_schema, columns).expect("columns fit the schema");
    write_parquet(&tmp.join("data/chunk-000/file-000.parquet"), &batch)?;

    // meta/tasks.parquet: the task strings are the pandas index, as LeRobot writes them.
    let mut tasks: Vec<(&String, &i64)> = task_ids.iter().collect();
    tasks.sort_by_key(|t| *t.1);
    let pandas = json!({"index_columns": ["__index_level_0__"], "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}],
        "attributes": {}, "creator": {"library": "gr1", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"});
    let task_schema = Arc::new(
        Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("__index_level_0__", DataType::Utf8, true),
        ])
        .with_metadata([("pandas".to_string(), pandas.to_string())].into()),
    );
    let batch = RecordBatch::try_new(
        task_schema,
        vec![
            Arc::new(Int64Array::from(
                tasks.iter().map(|t| *t.1).collect::<Vec<_>>(),
            )),
            Arc::new(StringArray::from(
                tasks.iter().map(|t| t.0.as_str()).collect::<Vec<_>>(),
            )),
        ],
    )
    .expect("columns fit the schema");
    write_parquet(&tmp.join("meta/tasks.parquet"), &batch)?;

    // meta/episodes/chunk-000/file-000.parquet
    let cams: Vec<&str> = if stat_wrist.is_empty() && first.rgb_gripper.is_none() {
        vec![STATIC_KEY]
    } else {
        vec![STATIC_KEY, WRIST_KEY]
    };
    let int = |v: Vec<i64>| -> ArrayRef { Arc::new(Int64Array::from(v)) };
    let float = |v: Vec<f64>| -> ArrayRef { Arc::new(Float64Array::from(v)) };
    let zeros = || int(vec![0; episodes.len()]);
    let mut task_lists = ListBuilder::new(StringBuilder::new());
    for e in &episodes {
        task_lists.values().append_value(&e.1);
        task_lists.append(true);
    }
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, true),
        Field::new(
            "tasks",
            DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
            true,
        ),
        Field::new("length", DataType::Int64, true),
        Field::new("data/chunk_index", DataType::Int64, true),
        Field::new("data/file_index", DataType::Int64, true),
        Field::new("dataset_from_index", DataType::Int64, true),
        Field::new("dataset_to_index", DataType::Int64, true),
    ];
    let mut cols: Vec<ArrayRef> = vec![
        int(episodes.iter().map(|e| e.0).collect()),
        Arc::new(task_lists.finish()),
        int(episodes.iter().map(|e| e.3 - e.2).collect()),
        zeros(),
        zeros(),
        int(episodes.iter().map(|e| e.2).collect()),
        int(episodes.iter().map(|e| e.3).collect()),
    ];
    for k in &cams {
        for (name, t) in [
            ("chunk_index", DataType::Int64),
            ("file_index", DataType::Int64),
            ("from_timestamp", DataType::Float64),
            ("to_timestamp", DataType::Float64),
        ] {
            fields.push(Field::new(format!("videos/{k}/{name}"), t, true));
        }
        cols.push(zeros());
        cols.push(zeros());
        cols.push(float(episodes.iter().map(|e| e.2 as f64 / fps).collect()));
        cols.push(float(episodes.iter().map(|e| e.3 as f64 / fps).collect()));
    }
    fields.push(Field::new(
        "meta/episodes/chunk_index",
        DataType::Int64,
        true,
    ));
    fields.push(Field::new(
        "meta/episodes/file_index",
        DataType::Int64,
        true,
    ));
    cols.push(zeros());
    cols.push(zeros());
    let batch =
        RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).expect("columns fit the schema");
    write_parquet(
        &tmp.join("meta/episodes/chunk-000/file-000.parquet"),
        &batch,
    )?;

    // meta/stats.json
    let rows =
        |v: &[f32], w: usize| -> Vec<Vec<f32>> { v.chunks(w).map(<[f32]>::to_vec).collect() };
    let stat = |rows: &[Vec<f32>]| vector_stats(&rows.iter().map(|r| &r[..]).collect::<Vec<_>>());
    let scalar_i = |v: &[i64]| stat(&v.iter().map(|&x| vec![x as f32]).collect::<Vec<_>>());
    let mut stats = serde_json::Map::new();
    stats.insert("observation.state".into(), stat(&rows(&state, ws)));
    stats.insert("action".into(), stat(&rows(&action, wa)));
    stats.insert(
        "timestamp".into(),
        stat(&ts.iter().map(|&x| vec![x]).collect::<Vec<_>>()),
    );
    stats.insert("frame_index".into(), scalar_i(&frame_index));
    stats.insert("episode_index".into(), scalar_i(&episode_index));
    stats.insert("index".into(), scalar_i(&(0..n as i64).collect::<Vec<_>>()));
    stats.insert("task_index".into(), scalar_i(&task_index));
    stats.insert(
        STATIC_KEY.into(),
        image_stats(&stat_static.iter().collect::<Vec<_>>()),
    );
    if cams.len() == 2 {
        stats.insert(
            WRIST_KEY.into(),
            image_stats(&stat_wrist.iter().collect::<Vec<_>>()),
        );
    }
    let write_json = |rel: &str, v: &Value| -> Result<()> {
        let p = tmp.join(rel);
        std::fs::create_dir_all(p.parent().expect("a parent")).map_err(|e| DataError::io(&p, e))?;
        std::fs::write(&p, serde_json::to_string_pretty(v).expect("json"))
            .map_err(|e| DataError::io(&p, e))
    };
    write_json("meta/stats.json", &Value::Object(stats))?;

    // meta/info.json
    let video_feature = |img: (usize, usize)| {
        json!({"dtype": "video", "shape": [img.0, img.1, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": img.0, "video.width": img.1, "video.codec": "av1",
                "video.pix_fmt": "yuv420p", "video.is_depth_map": false, "video.fps": opts.fps,
                "video.channels": 3, "has_audio": false}})
    };
    let scalar = |dtype: &str| json!({"dtype": dtype, "shape": [1], "names": null});
    let mut features = serde_json::Map::new();
    features.insert(STATIC_KEY.into(), video_feature(size(&first.rgb_static)));
    if let Some(g) = &first.rgb_gripper {
        features.insert(WRIST_KEY.into(), video_feature(size(g)));
    }
    let arm_names = ["x", "y", "z", "roll", "pitch", "yaw"];
    let act_names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw"];
    let with_gripper = |mut v: Vec<String>| {
        v.push("gripper".into());
        v
    };
    features.insert(
        "observation.state".into(),
        json!({"dtype": "float32", "shape": [ws],
        "names": with_gripper(names(&arm_names, ws - 1, "arm"))}),
    );
    features.insert(
        "action".into(),
        json!({"dtype": "float32", "shape": [wa],
        "names": with_gripper(names(&act_names, wa - 1, "arm"))}),
    );
    features.insert("timestamp".into(), scalar("float32"));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        features.insert(k.into(), scalar("int64"));
    }
    let info = json!({
        "codebase_version": "v3.0",
        "robot_type": opts.robot_type,
        "total_episodes": episodes.len(),
        "total_frames": n,
        "total_tasks": task_ids.len(),
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 200,
        "fps": opts.fps,
        "splits": {"train": format!("0:{}", episodes.len())},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": features,
    });
    write_json("meta/info.json", &info)?;
    std::fs::rename(&tmp, out).map_err(|e| DataError::io(out, e))?;
    Ok(Written {
        root: out.to_path_buf(),
        episodes: episodes.len(),
        frames: n,
        tasks: task_ids.len(),
    })
}
