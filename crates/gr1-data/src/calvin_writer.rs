//! Writing CALVIN split folders: `episode_%07d.npz` per frame (deflated, as
//! `np.savez_compressed` writes them), `ep_start_end_ids.npy` and
//! `lang_annotations/auto_lang_ann.npy` (a pickled dict in a 0-d object array, byte for byte
//! the structure `np.save` produces, so numpy and CALVIN's own loaders read it). Every file is
//! written to a temporary name and renamed, so an interrupted writer leaves no half file.
//!
//! The annotation dict holds `language.ann`, `language.task` and `info.indx` (inclusive
//! `(start, end)`), `info.episodes` empty as in CALVIN's releases. It has no `language.emb`
//! (CALVIN's MiniLM sentence embeddings): GR-1 embeds instructions with CLIP itself.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// The bytes of a version 1.0 `.npy` file with C-order `data`.
pub fn npy_bytes(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims = match shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", shape[0]),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat(total.next_multiple_of(64) - total));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// `.npy` bytes of f32 values.
pub fn npy_f32(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    npy_bytes("<f4", shape, &data)
}

/// `.npy` bytes of f64 values (CALVIN stores its vectors as float64).
pub fn npy_f64(shape: &[usize], values: &[f32]) -> Vec<u8> {
    let data: Vec<u8> = values
        .iter()
        .flat_map(|&v| (v as f64).to_le_bytes())
        .collect();
    npy_bytes("<f8", shape, &data)
}

fn atomic_write(
    path: &Path,
    write: impl FnOnce(&mut std::fs::File) -> std::io::Result<()>,
) -> Result<()> {
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    write(&mut f).map_err(|e| DataError::io(&tmp, e))?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Writes a `.npy` file.
pub fn write_npy(path: &Path, bytes: &[u8]) -> Result<()> {
    atomic_write(path, |f| f.write_all(bytes))
}

/// Writes a deflated `.npz` archive of `(name, npy bytes)` entries.
pub fn write_npz(path: &Path, entries: &[(&str, Vec<u8>)]) -> Result<()> {
    atomic_write(path, |f| {
        let mut zip = zip::ZipWriter::new(std::io::BufWriter::new(f));
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Deflated)
            .compression_level(Some(1));
        for (name, bytes) in entries {
            zip.start_file(format!("{name}.npy"), opts)
                .map_err(std::io::Error::other)?;
            zip.write_all(bytes)?;
        }
        zip.finish().map_err(std::io::Error::other)?.flush()
    })
}

/// A minimal pickle (protocol 3) writer for the values `auto_lang_ann.npy` holds.
struct Pickle(Vec<u8>);

impl Pickle {
    fn global(&mut self, module: &str, name: &str) {
        self.0.push(b'c');
        self.0
            .extend_from_slice(format!("{module}\n{name}\n").as_bytes());
    }
    fn str(&mut self, s: &str) {
        self.0.push(b'X');
        self.0.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.0.extend_from_slice(s.as_bytes());
    }
    fn int(&mut self, v: i64) {
        if (0..256).contains(&v) {
            self.0.extend_from_slice(&[b'K', v as u8]);
        } else if (i32::MIN as i64..=i32::MAX as i64).contains(&v) {
            self.0.push(b'J');
            self.0.extend_from_slice(&(v as i32).to_le_bytes());
        } else {
            self.0.extend_from_slice(&[0x8a, 8]);
            self.0.extend_from_slice(&v.to_le_bytes());
        }
    }
    fn op(&mut self, bytes: &[u8]) {
        self.0.extend_from_slice(bytes);
    }
    fn str_list(&mut self, items: &[String]) {
        self.op(b"]");
        if !items.is_empty() {
            self.op(b"(");
            for s in items {
                self.str(s);
            }
            self.op(b"e");
        }
    }
}

/// The pickle numpy writes for `np.save(path, {'language': {'ann', 'task'}, 'info':
/// {'episodes': [], 'indx'}})`: a 0-d object array whose one element is the dict.
fn lang_ann_pickle(segments: &[(u64, u64, String, String)]) -> Vec<u8> {
    let mut p = Pickle(vec![0x80, 3]);
    p.global("numpy.core.multiarray", "_reconstruct");
    p.global("numpy", "ndarray");
    p.int(0);
    p.op(&[0x85, b'C', 1, b'b', 0x87, b'R']);
    p.op(b"(");
    p.int(1);
    p.op(b")");
    p.global("numpy", "dtype");
    p.str("O8");
    p.op(&[0x89, 0x88, 0x87, b'R', b'(']);
    p.int(3);
    p.str("|");
    p.op(b"NNN");
    p.int(-1);
    p.int(-1);
    p.int(63);
    p.op(b"tb");
    p.op(&[0x89]);
    // The object list with the dict.
    p.op(b"]}(");
    p.str("language");
    p.op(b"}(");
    p.str("ann");
    p.str_list(&segments.iter().map(|s| s.2.clone()).collect::<Vec<_>>());
    p.str("task");
    p.str_list(&segments.iter().map(|s| s.3.clone()).collect::<Vec<_>>());
    p.op(b"u");
    p.str("info");
    p.op(b"}(");
    p.str("episodes");
    p.op(b"]");
    p.str("indx");
    p.op(b"]");
    if !segments.is_empty() {
        p.op(b"(");
        for s in segments {
            p.int(s.0 as i64);
            p.int(s.1 as i64);
            p.op(&[0x86]);
        }
        p.op(b"e");
    }
    p.op(b"uu");
    p.op(b"atb.");
    p.0
}

/// Writes a CALVIN split folder frame by frame.
#[derive(Debug)]
pub struct CalvinWriter {
    dir: PathBuf,
    episodes: Vec<(u64, u64)>,
    segments: Vec<(u64, u64, String, String)>,
    next: u64,
}

/// One frame's arrays.
#[derive(Debug, Clone)]
pub struct CalvinFrame<'a> {
    /// `rgb_static` (H x W x 3 uint8).
    pub rgb_static: (&'a [u8], usize, usize),
    /// `rgb_gripper`.
    pub rgb_gripper: (&'a [u8], usize, usize),
    /// `robot_obs` (15).
    pub robot_obs: &'a [f32; 15],
    /// `scene_obs` (24).
    pub scene_obs: &'a [f32; 24],
    /// `actions` (7, absolute).
    pub actions: &'a [f32; 7],
    /// `rel_actions` (7).
    pub rel_actions: &'a [f32; 7],
}

impl CalvinWriter {
    /// Starts a split folder (created if needed), frames numbered from `first_index`.
    pub fn create(dir: &Path, first_index: u64) -> Result<Self> {
        std::fs::create_dir_all(dir.join("lang_annotations")).map_err(|e| DataError::io(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            episodes: Vec::new(),
            segments: Vec::new(),
            next: first_index,
        })
    }

    /// The global index the next frame gets.
    pub fn next_index(&self) -> u64 {
        self.next
    }

    /// Writes the frames of one episode (in parallel) and its annotated segments (`start`,
    /// `end` inclusive, relative to the episode's first frame; instruction; task name).
    pub fn episode(
        &mut self,
        frames: &[CalvinFrame<'_>],
        segments: &[(usize, usize, String, String)],
    ) -> Result<()> {
        if frames.is_empty() {
            return Ok(());
        }
        for (s, e, _, _) in segments {
            if *e >= frames.len() || s > e {
                return Err(DataError::Dataset {
                    path: self.dir.clone(),
                    message: format!(
                        "segment ({s}, {e}) lies outside the episode of {} frames",
                        frames.len()
                    ),
                });
            }
        }
        let first = self.next;
        use rayon::prelude::*;
        frames
            .par_iter()
            .enumerate()
            .try_for_each(|(i, f)| self.frame(first + i as u64, f))?;
        let last = first + frames.len() as u64 - 1;
        self.episodes.push((first, last));
        for (s, e, ann, task) in segments {
            self.segments.push((
                first + *s as u64,
                first + *e as u64,
                ann.clone(),
                task.clone(),
            ));
        }
        self.next = last + 1;
        Ok(())
    }

    fn frame(&self, index: u64, f: &CalvinFrame<'_>) -> Result<()> {
        let img = |(px, h, w): (&[u8], usize, usize)| npy_bytes("|u1", &[h, w, 3], px);
        let entries = [
            ("actions", npy_f64(&[7], f.actions)),
            ("rel_actions", npy_f64(&[7], f.rel_actions)),
            ("robot_obs", npy_f64(&[15], f.robot_obs)),
            ("scene_obs", npy_f64(&[24], f.scene_obs)),
            ("rgb_static", img(f.rgb_static)),
            ("rgb_gripper", img(f.rgb_gripper)),
        ];
        write_npz(&self.dir.join(format!("episode_{index:07}.npz")), &entries)
    }

    /// Writes `ep_start_end_ids.npy` and `lang_annotations/auto_lang_ann.npy`.
    pub fn finish(self) -> Result<PathBuf> {
        let ids: Vec<u8> = self
            .episodes
            .iter()
            .flat_map(|&(s, e)| [s as i64, e as i64])
            .flat_map(|v| v.to_le_bytes())
            .collect();
        write_npy(
            &self.dir.join("ep_start_end_ids.npy"),
            &npy_bytes("<i8", &[self.episodes.len(), 2], &ids),
        )?;
        let mut ann = npy_bytes("|O", &[], &[]);
        ann.extend(lang_ann_pickle(&self.segments));
        write_npy(
            &self.dir.join("lang_annotations").join("auto_lang_ann.npy"),
            &ann,
        )?;
        Ok(self.dir)
    }
}
