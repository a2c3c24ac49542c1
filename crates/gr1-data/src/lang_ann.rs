//! CALVIN's `lang_annotations/auto_lang_ann.npy`: which frame ranges carry which instruction.
//!
//! The file is `np.save` of a dict, i.e. a 0-d object array whose payload is a pickle
//! (protocol 3 with numpy 1.x, 4 with numpy 2.x):
//! `{'info': {'episodes': [], 'indx': [(start, end), ...]}, 'language': {'ann': [str],
//! 'task': [str], 'emb': ndarray (N, 1, 384)}}`, `start`/`end` inclusive global frame indices
//! (numpy int64 scalars). It is read in Rust with serde-pickle (numpy's reconstruction calls
//! are kept as raw tuples; an int64 scalar is a tuple ending in its 8 little-endian bytes),
//! after [`gr1_io::pickle::check`] has bounded its nesting and its memo reuse.

use std::collections::BTreeMap;
use std::path::Path;

use serde_pickle::{HashableValue, Value};

use crate::error::{DataError, Result};
use crate::npy::object_payload;

/// One annotated frame range.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Segment {
    /// First frame (global index, inclusive).
    pub start: u64,
    /// Last frame (inclusive).
    pub end: u64,
    /// The instruction.
    pub instruction: String,
    /// The task name (`open_drawer`, ...).
    pub task: String,
}

fn key<'a>(map: &'a BTreeMap<HashableValue, Value>, name: &str) -> Option<&'a Value> {
    map.get(&HashableValue::String(name.to_string()))
}

/// Finds the first dict with a `language` key anywhere in the reconstructed object.
fn find_root(v: &Value) -> Option<&BTreeMap<HashableValue, Value>> {
    match v {
        Value::Dict(d) if key(d, "language").is_some() => Some(d),
        Value::Dict(d) => d.values().find_map(find_root),
        Value::List(items) | Value::Tuple(items) => items.iter().find_map(find_root),
        _ => None,
    }
}

/// An integer: a plain pickle int or a numpy scalar (a tuple ending in its raw bytes).
fn int(v: &Value) -> Option<i64> {
    match v {
        Value::I64(i) => Some(*i),
        Value::Tuple(items) | Value::List(items) => match items.last()? {
            Value::Bytes(b) if b.len() == 8 => {
                Some(i64::from_le_bytes(b.as_slice().try_into().ok()?))
            }
            Value::Bytes(b) if b.len() == 4 => {
                Some(i32::from_le_bytes(b.as_slice().try_into().ok()?) as i64)
            }
            _ => None,
        },
        _ => None,
    }
}

fn strings(v: Option<&Value>, path: &Path, field: &str) -> Result<Vec<String>> {
    match v {
        Some(Value::List(items)) | Some(Value::Tuple(items)) => items
            .iter()
            .map(|i| match i {
                Value::String(s) => Ok(s.clone()),
                other => Err(DataError::field(
                    path,
                    field,
                    format!("expected strings, found {other:?}"),
                )),
            })
            .collect(),
        _ => Err(DataError::field(
            path,
            field,
            "missing or not a list of strings",
        )),
    }
}

/// Reads the annotated segments of `auto_lang_ann.npy`.
pub fn read_lang_annotations(path: &Path) -> Result<Vec<Segment>> {
    let payload = object_payload(path)?;
    // Nesting and memo reuse are bounded before serde-pickle builds (and recurses over) it.
    gr1_io::pickle::check(&payload, &gr1_io::Limits::default())
        .map_err(|e| DataError::field(path, "<pickle>", e.to_string()))?;
    let opts = serde_pickle::DeOptions::new()
        .replace_unresolved_globals()
        .keep_restore_state();
    let value = serde_pickle::value_from_slice(&payload, opts).map_err(|e| {
        DataError::field(
            path,
            "<pickle>",
            format!("cannot decode the pickled annotations: {e}"),
        )
    })?;
    let root = find_root(&value).ok_or_else(|| {
        DataError::field(
            path,
            "language",
            "no dict with a `language` key in the pickle",
        )
    })?;
    let info = match key(root, "info") {
        Some(Value::Dict(d)) => d,
        _ => return Err(DataError::field(path, "info", "missing or not a dict")),
    };
    let lang = match key(root, "language") {
        Some(Value::Dict(d)) => d,
        _ => return Err(DataError::field(path, "language", "not a dict")),
    };
    let indx = match key(info, "indx") {
        Some(Value::List(items)) | Some(Value::Tuple(items)) => items,
        _ => {
            return Err(DataError::field(
                path,
                "info.indx",
                "missing or not a list of (start, end)",
            ))
        }
    };
    let ann = strings(key(lang, "ann"), path, "language.ann")?;
    let task = strings(key(lang, "task"), path, "language.task")?;
    if ann.len() != indx.len() || task.len() != indx.len() {
        return Err(DataError::field(
            path,
            "language",
            format!(
                "{} ranges, {} instructions and {} task names: they must match",
                indx.len(),
                ann.len(),
                task.len()
            ),
        ));
    }
    indx.iter()
        .zip(ann)
        .zip(task)
        .enumerate()
        .map(|(i, ((range, instruction), task))| {
            let pair = match range {
                Value::Tuple(p) | Value::List(p) if p.len() == 2 => (int(&p[0]), int(&p[1])),
                _ => (None, None),
            };
            match pair {
                (Some(s), Some(e)) if s >= 0 && e >= s => Ok(Segment {
                    start: s as u64,
                    end: e as u64,
                    instruction,
                    task,
                }),
                _ => Err(DataError::field(
                    path,
                    format!("info.indx[{i}]"),
                    format!("expected (start, end) integers with start <= end, found {range:?}"),
                )),
            }
        })
        .collect()
}
