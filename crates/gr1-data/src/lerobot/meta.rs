//! A LeRobot dataset's `meta/` folder: `info.json` (features, fps, path templates), the tasks,
//! the episode table and the statistics, for both layouts in use (v3.0 and v2.1).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use super::table::{self, Table};
use crate::error::{DataError, Result};

/// The most bytes gr1 reads from one JSON metadata file.
const MAX_JSON: u64 = 256 << 20;

/// The layouts gr1 reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Layout {
    /// `codebase_version` v3.0: many episodes per parquet and mp4 file.
    V30,
    /// `codebase_version` v2.0 / v2.1: one parquet and one mp4 per episode.
    V21,
}

/// One feature of `info.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Feature {
    /// `video`, `image`, `float32`, `int64`, ...
    pub dtype: String,
    /// Shape; images are `[H, W, C]` (or `[C, H, W]` where `names` says so).
    pub shape: Vec<usize>,
    /// Dimension names, when given (a list, or the first list of a `{"motors": [...]}` map).
    pub names: Vec<String>,
}

impl Feature {
    /// Whether it is a camera.
    pub fn is_camera(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }

    /// `(height, width)` of a camera feature.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        if self.shape.len() != 3 {
            return None;
        }
        let channels_first = self
            .names
            .first()
            .is_some_and(|n| n == "channels" || n == "channel")
            || (self.shape[0] == 3 && self.shape[2] != 3);
        Some(if channels_first {
            (self.shape[1], self.shape[2])
        } else {
            (self.shape[0], self.shape[1])
        })
    }

    /// Values per frame of a vector feature.
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }
}

/// `meta/info.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Info {
    /// `codebase_version`.
    pub codebase_version: String,
    /// The layout it implies.
    pub layout: Layout,
    /// Frames per second.
    pub fps: f64,
    /// `robot_type`, when given.
    pub robot_type: Option<String>,
    /// `total_episodes`.
    pub total_episodes: usize,
    /// `total_frames`.
    pub total_frames: usize,
    /// `chunks_size` (episodes per chunk in v2.1).
    pub chunks_size: usize,
    /// `data_path` template.
    pub data_path: String,
    /// `video_path` template, when the dataset has videos.
    pub video_path: Option<String>,
    /// Features by key.
    pub features: BTreeMap<String, Feature>,
}

/// Reads a JSON file of at most [`MAX_JSON`] bytes.
pub fn read_json(path: &Path) -> Result<Value> {
    let text = read_text(path)?;
    serde_json::from_str(&text)
        .map_err(|e| DataError::field(path, "<json>", format!("not valid JSON: {e}")))
}

fn read_text(path: &Path) -> Result<String> {
    let len = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    if len > MAX_JSON {
        return Err(DataError::field(
            path,
            "<file>",
            format!("{len} bytes; gr1 reads metadata files of at most {MAX_JSON}"),
        ));
    }
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    String::from_utf8(bytes).map_err(|_| DataError::field(path, "<file>", "not UTF-8 text"))
}

fn get<'a>(v: &'a Value, path: &Path, field: &str) -> Result<&'a Value> {
    v.get(field)
        .ok_or_else(|| DataError::field(path, field, "missing"))
}

fn get_usize(v: &Value, path: &Path, field: &str) -> Result<usize> {
    get(v, path, field)?
        .as_u64()
        .map(|n| n as usize)
        .ok_or_else(|| DataError::field(path, field, "expected a non-negative integer"))
}

fn get_str(v: &Value, path: &Path, field: &str) -> Result<String> {
    get(v, path, field)?
        .as_str()
        .map(str::to_owned)
        .ok_or_else(|| DataError::field(path, field, "expected a string"))
}

fn names_of(v: Option<&Value>) -> Vec<String> {
    let strings = |a: &Vec<Value>| -> Vec<String> {
        a.iter()
            .filter_map(|x| x.as_str().map(str::to_owned))
            .collect()
    };
    match v {
        Some(Value::Array(a)) => strings(a),
        Some(Value::Object(m)) => m
            .values()
            .find_map(|x| x.as_array().map(strings))
            .unwrap_or_default(),
        _ => Vec::new(),
    }
}

impl Info {
    /// Reads `root/meta/info.json`.
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta").join("info.json");
        if !path.is_file() {
            return Err(DataError::Dataset {
                path: root.to_path_buf(),
                message: "not a LeRobot dataset (no meta/info.json)".into(),
            });
        }
        let v = read_json(&path)?;
        let codebase_version = get_str(&v, &path, "codebase_version")?;
        let layout = match codebase_version.as_str() {
            "v3.0" => Layout::V30,
            "v2.0" | "v2.1" => Layout::V21,
            other => {
                return Err(DataError::field(
                    &path,
                    "codebase_version",
                    format!("{other}: gr1 reads LeRobot v3.0 and v2.1 (and v2.0)"),
                ))
            }
        };
        let fps = get(&v, &path, "fps")?
            .as_f64()
            .filter(|f| f.is_finite() && *f > 0.0 && *f <= 10_000.0)
            .ok_or_else(|| DataError::field(&path, "fps", "expected a positive number"))?;
        let mut features = BTreeMap::new();
        let fv = get(&v, &path, "features")?
            .as_object()
            .ok_or_else(|| DataError::field(&path, "features", "expected an object"))?;
        for (k, f) in fv {
            let field = format!("features.{k}");
            let dtype = get_str(f, &path, "dtype")
                .map_err(|_| DataError::field(&path, &field, "no `dtype` string"))?;
            let shape: Vec<usize> = get(f, &path, "shape")
                .ok()
                .and_then(Value::as_array)
                .ok_or_else(|| DataError::field(&path, &field, "no `shape` list"))?
                .iter()
                .map(|d| d.as_u64().filter(|&d| d <= 1 << 20).map(|d| d as usize))
                .collect::<Option<_>>()
                .ok_or_else(|| {
                    DataError::field(&path, &field, "`shape` holds a value that is not a size")
                })?;
            let feature = Feature {
                dtype,
                shape,
                names: names_of(f.get("names")),
            };
            if feature.is_camera() {
                let ok = feature
                    .image_size()
                    .is_some_and(|(h, w)| (1..=8192).contains(&h) && (1..=8192).contains(&w));
                if !ok {
                    return Err(DataError::field(
                        &path,
                        format!("{field}.shape"),
                        format!(
                            "{:?}: expected [height, width, 3] with sides of 1 to 8192",
                            feature.shape
                        ),
                    ));
                }
            }
            features.insert(k.clone(), feature);
        }
        let video_path = v
            .get("video_path")
            .and_then(Value::as_str)
            .map(str::to_owned);
        Ok(Self {
            codebase_version,
            layout,
            fps,
            robot_type: v
                .get("robot_type")
                .and_then(Value::as_str)
                .map(str::to_owned),
            total_episodes: get_usize(&v, &path, "total_episodes")?,
            total_frames: get_usize(&v, &path, "total_frames")?,
            chunks_size: get_usize(&v, &path, "chunks_size")?.max(1),
            data_path: get_str(&v, &path, "data_path")?,
            video_path,
            features,
        })
    }

    /// The camera keys, sorted.
    pub fn cameras(&self) -> Vec<&str> {
        self.features
            .iter()
            .filter(|(_, f)| f.is_camera())
            .map(|(k, _)| k.as_str())
            .collect()
    }
}

/// Fills a LeRobot path template (`data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`):
/// `{name}` and `{name:0Nd}` with the integer or string values of `vars`.
pub fn fill(template: &str, vars: &[(&str, TemplateValue)]) -> std::result::Result<String, String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("`{template}`: an unclosed `{{`"))?
            + open;
        let spec = &rest[open + 1..close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        let value = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| format!("`{template}`: unknown field `{name}`"))?;
        match value {
            TemplateValue::Int(i) => {
                let width: usize = match fmt.strip_prefix('0').and_then(|f| f.strip_suffix('d')) {
                    Some(w) => w
                        .parse()
                        .map_err(|_| format!("`{template}`: format `{fmt}`"))?,
                    None if fmt.is_empty() || fmt == "d" => 0,
                    None => return Err(format!("`{template}`: format `{fmt}`")),
                };
                out.push_str(&format!("{i:0width$}"));
            }
            TemplateValue::Str(s) => out.push_str(s),
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// A value put into a path template.
#[derive(Debug, Clone)]
pub enum TemplateValue {
    /// `{episode_index:06d}`.
    Int(u64),
    /// `{video_key}`.
    Str(String),
}

/// Where one episode's frames are.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Episode {
    /// `episode_index`.
    pub index: u64,
    /// Frames.
    pub length: u64,
    /// The task strings.
    pub tasks: Vec<String>,
    /// Its parquet file, relative to the dataset folder.
    pub data_file: PathBuf,
    /// Per camera key: the mp4 (relative) and the time of the episode's first frame in it.
    pub videos: BTreeMap<String, (PathBuf, f64)>,
}

fn resolve(root: &Path, rel: &str, what: &str) -> Result<PathBuf> {
    gr1_io::relative_path(rel)
        .map(|p| root.join(p))
        .ok_or_else(|| DataError::field(root, what, format!("`{rel}` leaves the dataset folder")))
}

/// Reads the episode table of `root` (`meta/episodes/chunk-*/file-*.parquet` in v3.0,
/// `meta/episodes.jsonl` in v2.1), sorted by episode index.
pub fn read_episodes(root: &Path, info: &Info) -> Result<Vec<Episode>> {
    let videos: Vec<&str> = info
        .features
        .iter()
        .filter(|(_, f)| f.dtype == "video")
        .map(|(k, _)| k.as_str())
        .collect();
    let mut episodes = match info.layout {
        Layout::V30 => read_episodes_v30(root, info, &videos)?,
        Layout::V21 => read_episodes_v21(root, info, &videos)?,
    };
    episodes.sort_by_key(|e| e.index);
    for (i, e) in episodes.iter().enumerate() {
        if e.index != i as u64 {
            return Err(DataError::Dataset {
                path: root.join("meta"),
                message: format!(
                    "episode indices are not 0..{}: found {} at position {i}",
                    episodes.len(),
                    e.index
                ),
            });
        }
    }
    Ok(episodes)
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let chunks = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for c in chunks {
        let c = c.map_err(|e| DataError::io(dir, e))?.path();
        if !c.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&c).map_err(|e| DataError::io(&c, e))? {
            let f = f.map_err(|e| DataError::io(&c, e))?.path();
            if f.extension().is_some_and(|x| x == "parquet") {
                files.push(f);
            }
        }
    }
    files.sort();
    Ok(files)
}

fn read_episodes_v30(root: &Path, info: &Info, videos: &[&str]) -> Result<Vec<Episode>> {
    let dir = root.join("meta").join("episodes");
    let files = parquet_files(&dir)?;
    if files.is_empty() {
        return Err(DataError::Dataset {
            path: dir,
            message: "no chunk-*/file-*.parquet episode table".into(),
        });
    }
    let mut out = Vec::new();
    for f in files {
        let t = Table::open(&f)?;
        let index = t.integers("episode_index")?;
        let length = t.integers("length")?;
        let tasks = {
            let col = t.read(&["tasks"], None)?.remove(0);
            table::string_lists(&col, &f, "tasks")?
        };
        let data_chunk = t.integers("data/chunk_index")?;
        let data_file = t.integers("data/file_index")?;
        let mut cams = Vec::new();
        for k in videos {
            let chunk = t.integers(&format!("videos/{k}/chunk_index"))?;
            let file = t.integers(&format!("videos/{k}/file_index"))?;
            let from = t.numbers(&format!("videos/{k}/from_timestamp"))?.values;
            cams.push((k, chunk, file, from));
        }
        for i in 0..index.len() {
            let field = |name: &str| format!("row {i}: {name}");
            let nonneg = |v: i64, name: &str| -> Result<u64> {
                u64::try_from(v)
                    .map_err(|_| DataError::field(&f, field(name), format!("{v} is negative")))
            };
            let int = |v: u64| TemplateValue::Int(v);
            let data_rel = fill(
                &info.data_path,
                &[
                    (
                        "chunk_index",
                        int(nonneg(data_chunk[i], "data/chunk_index")?),
                    ),
                    ("file_index", int(nonneg(data_file[i], "data/file_index")?)),
                ],
            )
            .map_err(|m| DataError::field(&root.join("meta/info.json"), "data_path", m))?;
            let mut v = BTreeMap::new();
            for (k, chunk, file, from) in &cams {
                let template = info.video_path.as_deref().ok_or_else(|| {
                    DataError::field(&root.join("meta/info.json"), "video_path", "missing")
                })?;
                let rel = fill(
                    template,
                    &[
                        ("video_key", TemplateValue::Str(k.to_string())),
                        ("chunk_index", int(nonneg(chunk[i], "videos chunk_index")?)),
                        ("file_index", int(nonneg(file[i], "videos file_index")?)),
                    ],
                )
                .map_err(|m| DataError::field(&root.join("meta/info.json"), "video_path", m))?;
                if from[i] < 0.0 {
                    return Err(DataError::field(
                        &f,
                        field(&format!("videos/{k}/from_timestamp")),
                        format!("{} is negative", from[i]),
                    ));
                }
                v.insert(k.to_string(), (resolve(root, &rel, "video_path")?, from[i]));
            }
            out.push(Episode {
                index: nonneg(index[i], "episode_index")?,
                length: nonneg(length[i], "length")?,
                tasks: tasks[i].clone(),
                data_file: resolve(root, &data_rel, "data_path")?,
                videos: v,
            });
        }
    }
    Ok(out)
}

/// Lines of a JSON-lines file, parsed.
fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    read_text(path)?
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| {
                DataError::field(
                    path,
                    format!("line {}", i + 1),
                    format!("not valid JSON: {e}"),
                )
            })
        })
        .collect()
}

fn read_episodes_v21(root: &Path, info: &Info, videos: &[&str]) -> Result<Vec<Episode>> {
    let path = root.join("meta").join("episodes.jsonl");
    let mut out = Vec::new();
    for (i, v) in read_jsonl(&path)?.iter().enumerate() {
        let line = |name: &str| format!("line {}: {name}", i + 1);
        let index = v
            .get("episode_index")
            .and_then(Value::as_u64)
            .ok_or_else(|| DataError::field(&path, line("episode_index"), "expected an integer"))?;
        let length = v
            .get("length")
            .and_then(Value::as_u64)
            .ok_or_else(|| DataError::field(&path, line("length"), "expected an integer"))?;
        let tasks = v
            .get("tasks")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|t| t.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default();
        let chunk = index / info.chunks_size as u64;
        let vars = |key: Option<&str>| {
            let mut v = vec![
                ("episode_chunk", TemplateValue::Int(chunk)),
                ("episode_index", TemplateValue::Int(index)),
            ];
            if let Some(k) = key {
                v.push(("video_key", TemplateValue::Str(k.to_string())));
            }
            v
        };
        let info_path = root.join("meta/info.json");
        let data_rel = fill(&info.data_path, &vars(None))
            .map_err(|m| DataError::field(&info_path, "data_path", m))?;
        let mut vids = BTreeMap::new();
        for k in videos {
            let template = info
                .video_path
                .as_deref()
                .ok_or_else(|| DataError::field(&info_path, "video_path", "missing"))?;
            let rel = fill(template, &vars(Some(k)))
                .map_err(|m| DataError::field(&info_path, "video_path", m))?;
            vids.insert(k.to_string(), (resolve(root, &rel, "video_path")?, 0.0));
        }
        out.push(Episode {
            index,
            length,
            tasks,
            data_file: resolve(root, &data_rel, "data_path")?,
            videos: vids,
        });
    }
    Ok(out)
}

/// The task strings by `task_index` (`meta/tasks.parquet` in v3.0, `meta/tasks.jsonl` in
/// v2.1).
pub fn read_tasks(root: &Path, info: &Info) -> Result<BTreeMap<i64, String>> {
    let mut out = BTreeMap::new();
    match info.layout {
        Layout::V30 => {
            let path = root.join("meta").join("tasks.parquet");
            let t = Table::open(&path)?;
            let index = t.integers("task_index")?;
            // pandas writes the task strings as the frame's index: a column named `task`, or
            // `__index_level_0__` when the index has no name.
            let name = ["task", "__index_level_0__"]
                .into_iter()
                .find(|n| t.has(n))
                .ok_or_else(|| {
                    DataError::field(
                        &path,
                        "task",
                        format!(
                            "no task string column (columns: {})",
                            t.columns().join(", ")
                        ),
                    )
                })?;
            let tasks = t.strings(name)?;
            for (i, s) in index.into_iter().zip(tasks) {
                out.insert(i, s);
            }
        }
        Layout::V21 => {
            let path = root.join("meta").join("tasks.jsonl");
            for (i, v) in read_jsonl(&path)?.iter().enumerate() {
                let line = |name: &str| format!("line {}: {name}", i + 1);
                let idx = v.get("task_index").and_then(Value::as_i64).ok_or_else(|| {
                    DataError::field(&path, line("task_index"), "expected an integer")
                })?;
                let task = v
                    .get("task")
                    .and_then(Value::as_str)
                    .ok_or_else(|| DataError::field(&path, line("task"), "expected a string"))?;
                out.insert(idx, task.to_string());
            }
        }
    }
    Ok(out)
}

/// Per-dimension statistics of one feature.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FeatureStats {
    /// Mean.
    pub mean: Vec<f64>,
    /// Standard deviation.
    pub std: Vec<f64>,
    /// Minimum.
    pub min: Vec<f64>,
    /// Maximum.
    pub max: Vec<f64>,
}

fn floats(v: Option<&Value>) -> Option<Vec<f64>> {
    v?.as_array()?.iter().map(Value::as_f64).collect()
}

fn stats_of(v: &Value) -> Option<FeatureStats> {
    Some(FeatureStats {
        mean: floats(v.get("mean"))?,
        std: floats(v.get("std"))?,
        min: floats(v.get("min"))?,
        max: floats(v.get("max"))?,
    })
}

/// The statistics of the vector features `keys`: `meta/stats.json`, or in v2.1 without it, the
/// per-episode `meta/episodes_stats.jsonl` pooled (counts weight the means and variances).
/// The second value names the file they came from.
pub fn read_stats(
    root: &Path,
    keys: &[&str],
) -> Result<(BTreeMap<String, FeatureStats>, &'static str)> {
    let path = root.join("meta").join("stats.json");
    let mut out = BTreeMap::new();
    if path.is_file() {
        let v = read_json(&path)?;
        for k in keys {
            if let Some(s) = v.get(*k) {
                let s = stats_of(s).ok_or_else(|| {
                    DataError::field(
                        &path,
                        *k,
                        "expected mean, std, min and max lists of numbers",
                    )
                })?;
                out.insert(k.to_string(), s);
            }
        }
        return Ok((out, "meta/stats.json"));
    }
    let path = root.join("meta").join("episodes_stats.jsonl");
    if !path.is_file() {
        return Ok((out, "none"));
    }
    // Per feature: frames, then per dimension the sum, the sum of squares, the min and the max.
    type Pool = (f64, Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);
    let mut acc: BTreeMap<String, Pool> = BTreeMap::new();
    for (i, line) in read_jsonl(&path)?.iter().enumerate() {
        let Some(stats) = line.get("stats") else {
            continue;
        };
        for k in keys {
            let Some(s) = stats.get(*k) else { continue };
            let field = format!("line {}: stats.{k}", i + 1);
            let f = stats_of(s)
                .ok_or_else(|| DataError::field(&path, &field, "expected mean, std, min, max"))?;
            let n = floats(s.get("count"))
                .and_then(|c| c.first().copied())
                .unwrap_or(1.0);
            let d = f.mean.len();
            let e = acc.entry(k.to_string()).or_insert_with(|| {
                (
                    0.0,
                    vec![0.0; d],
                    vec![0.0; d],
                    vec![f64::INFINITY; d],
                    vec![f64::NEG_INFINITY; d],
                )
            });
            if e.1.len() != d || f.std.len() != d || f.min.len() != d || f.max.len() != d {
                return Err(DataError::field(
                    &path,
                    &field,
                    "lists of different lengths",
                ));
            }
            e.0 += n;
            for j in 0..d {
                e.1[j] += n * f.mean[j];
                e.2[j] += n * (f.std[j].powi(2) + f.mean[j].powi(2));
                e.3[j] = e.3[j].min(f.min[j]);
                e.4[j] = e.4[j].max(f.max[j]);
            }
        }
    }
    for (k, (n, sum, sq, min, max)) in acc {
        let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
        let std = sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| (q / n - m * m).max(0.0).sqrt())
            .collect();
        out.insert(
            k,
            FeatureStats {
                mean,
                std,
                min,
                max,
            },
        );
    }
    Ok((out, "meta/episodes_stats.jsonl (pooled)"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_as_python_format_does() {
        let s = fill(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                (
                    "video_key",
                    TemplateValue::Str("observation.images.top".into()),
                ),
                ("chunk_index", TemplateValue::Int(2)),
                ("file_index", TemplateValue::Int(17)),
            ],
        )
        .unwrap();
        assert_eq!(s, "videos/observation.images.top/chunk-002/file-017.mp4");
        assert!(fill("a/{nope}.parquet", &[])
            .unwrap_err()
            .contains("unknown field `nope`"));
        assert!(fill("a/{x", &[]).unwrap_err().contains("unclosed"));
    }
}
