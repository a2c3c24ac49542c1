//! # gr1-io
//!
//! The rules every reader of gr1 follows for the containers its files come in, in one place:
//! a declared size is checked against the bytes that back it and against a stated limit before
//! anything is allocated, element counts are computed with overflow checks, a pickle stream is
//! checked (nesting, memo reuse, declared lengths) before a decoder builds it, and a zip member
//! is read whole with its CRC-32 verified. The readers of `gr1-data` (npy/npz, CALVIN's pickled
//! annotations) and `gr1-model` (PyTorch `.pt` zips) call these before they decode.
//!
//! ```
//! use gr1_io::{elements, pickle, Limits};
//!
//! assert_eq!(elements(&[2, 3, 4]), Some(24));
//! assert_eq!(elements(&[1 << 63, 2, 3]), None); // overflows instead of wrapping to 0
//!
//! // [[[...]]]: lists nested deeper than the limit are refused before any decoder runs.
//! let mut deep = vec![0x80, 4];
//! deep.extend(std::iter::repeat(b']').take(100_000));
//! deep.extend(std::iter::repeat(b'a').take(99_999));
//! deep.push(b'.');
//! let err = pickle::check(&deep, &Limits::default()).unwrap_err();
//! assert!(err.to_string().contains("nested"), "{err}");
//! ```

pub mod pickle;
pub mod zip_member;

pub use zip_member::read_member;

/// Limits a reader enforces on data it did not make.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Bytes of one decoded member or array (1 GiB: the largest official GR-1 tensor is 150 MB).
    pub max_bytes: u64,
    /// Nesting depth of containers in a pickle.
    pub max_depth: usize,
    /// Objects a pickle may build, counting every copy a memo reference makes (4 million:
    /// CALVIN's largest annotation file builds a few hundred thousand, an official checkpoint
    /// a few thousand; 4 million small objects stay under about 400 MB decoded).
    pub max_objects: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_bytes: 1 << 30,
            max_depth: 200,
            max_objects: 4_000_000,
        }
    }
}

/// The number of elements of `shape`, or None when the product overflows `usize`.
pub fn elements(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))
}

/// The bytes of `shape` elements of `itemsize` bytes each, or None when it overflows.
pub fn bytes_of(shape: &[usize], itemsize: usize) -> Option<usize> {
    elements(shape)?.checked_mul(itemsize)
}

/// The CRC-32 of the file at `path`, read in blocks (no allocation of its size).
pub fn crc32_file(path: &std::path::Path) -> std::io::Result<u32> {
    use std::io::Read as _;
    let mut f = std::fs::File::open(path)?;
    let mut h = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        match f.read(&mut buf)? {
            0 => return Ok(h.finalize()),
            n => h.update(&buf[..n]),
        }
    }
}

/// `path`, read from a data file, as a path inside the data's folder: relative, and made of
/// plain names only (no `..`, no root, no drive). None for anything that could leave the folder.
pub fn relative_path(path: &str) -> Option<std::path::PathBuf> {
    use std::path::Component;
    let p = std::path::Path::new(path);
    let plain = !path.is_empty()
        && !path.contains('\\')
        && p.components()
            .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    plain.then(|| p.to_path_buf())
}

/// Whether `name`, read from a data file, is one plain file name: not empty, no separator, not
/// `.` or `..`.
pub fn plain_name(name: &str) -> bool {
    !name.is_empty() && name != "." && name != ".." && !name.contains(['/', '\\', '\0'])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_from_data_files_stay_inside_their_folder() {
        assert!(relative_path("frames/clip_0001").is_some());
        assert!(relative_path("./frames/a").is_some());
        for bad in ["", "/etc", "../x", "frames/../../x", "a\\..\\b"] {
            assert!(relative_path(bad).is_none(), "{bad}");
        }
        assert!(plain_name("video_01"));
        for bad in ["", ".", "..", "../../../x", "a/b", "a\\b"] {
            assert!(!plain_name(bad), "{bad}");
        }
        assert_eq!(bytes_of(&[3, 4], 8), Some(96));
        assert_eq!(bytes_of(&[1 << 62, 4], 8), None);
    }
}
