//! NumPy files: `.npy` arrays and `.npz` archives (plain `np.savez` and `np.savez_compressed`),
//! and the pickle payload of a 0-d object array (`np.save` of a dict).
//!
//! Numeric arrays are read with their stored dtype and converted by the caller's request
//! ([`Array::to_f32`], [`Array::to_i64`]); object arrays are refused except
//! through [`object_payload`].

use std::io::Read as _;
use std::path::Path;

use crate::error::{DataError, Result};

/// A numeric array read from a `.npy` entry.
#[derive(Debug, Clone)]
pub struct Array {
    /// numpy dtype descriptor (`<f4`, `|u1`, `<i8`...).
    pub descr: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Raw little-endian C-order bytes.
    pub data: Vec<u8>,
}

fn parse_header(
    bytes: &[u8],
    path: &Path,
    field: &str,
) -> Result<(String, Vec<usize>, bool, usize)> {
    let bad = |m: &str| DataError::field(path, field, m.to_string());
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not a .npy array (no \\x93NUMPY magic)"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated .npy header"));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        v => return Err(bad(&format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + hlen)
        .ok_or_else(|| bad("truncated .npy header"))?;
    let header = String::from_utf8_lossy(header);
    let value = |key: &str| -> Option<String> {
        let i = header.find(&format!("'{key}'"))? + key.len() + 2;
        let rest = header[i..].trim_start().strip_prefix(':')?.trim_start();
        Some(rest.to_string())
    };
    let descr = value("descr")
        .and_then(|v| {
            v.strip_prefix('\'')
                .and_then(|v| v.split('\'').next())
                .map(str::to_string)
        })
        .ok_or_else(|| bad("no descr in the .npy header"))?;
    let fortran = value("fortran_order").is_some_and(|v| v.starts_with("True"));
    let shape_text = value("shape").ok_or_else(|| bad("no shape in the .npy header"))?;
    let inner = shape_text
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("malformed shape in the .npy header"))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| bad("malformed shape in the .npy header"))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((descr, shape, fortran, start + hlen))
}

fn itemsize(descr: &str) -> Option<usize> {
    let kind = descr.trim_start_matches(['<', '|', '=']);
    if descr.starts_with('>') {
        return None;
    }
    match kind {
        "u1" | "i1" | "b1" => Some(1),
        "f2" | "i2" | "u2" => Some(2),
        "f4" | "i4" | "u4" => Some(4),
        "f8" | "i8" | "u8" => Some(8),
        _ => None,
    }
}

/// Parses the bytes of one `.npy` file (or npz entry) `field` of `path`.
pub fn parse_npy(bytes: &[u8], path: &Path, field: &str) -> Result<Array> {
    let (descr, shape, fortran, offset) = parse_header(bytes, path, field)?;
    let size = itemsize(&descr).ok_or_else(|| {
        DataError::field(
            path,
            field,
            format!("dtype {descr}: expected a little-endian number array"),
        )
    })?;
    if fortran && shape.len() > 1 {
        return Err(DataError::field(
            path,
            field,
            "Fortran-ordered arrays are not supported",
        ));
    }
    let n: usize = shape.iter().product();
    let data = bytes
        .get(offset..offset + n * size)
        .ok_or_else(|| {
            DataError::field(
                path,
                field,
                format!(
                    "truncated: {} data bytes for shape {shape:?} of {descr}",
                    bytes.len() - offset.min(bytes.len())
                ),
            )
        })?
        .to_vec();
    Ok(Array { descr, shape, data })
}

impl Array {
    fn kind(&self) -> &str {
        self.descr.trim_start_matches(['<', '|', '='])
    }

    /// The values as f32 (from any float or integer dtype).
    pub fn to_f32(&self) -> Vec<f32> {
        let d = &self.data;
        match self.kind() {
            "f4" => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                .collect(),
            "f8" => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32)
                .collect(),
            "f2" => d
                .chunks_exact(2)
                .map(|c| half_to_f32(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            "i8" => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f32)
                .collect(),
            "i4" => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as f32)
                .collect(),
            "u1" | "b1" => d.iter().map(|&v| v as f32).collect(),
            _ => d.iter().map(|&v| v as f32).collect(),
        }
    }

    /// The values as i64 (integer dtypes; floats are truncated).
    pub fn to_i64(&self) -> Vec<i64> {
        let d = &self.data;
        match self.kind() {
            "i8" | "u8" => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
                .collect(),
            "i4" => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as i64)
                .collect(),
            "u4" => d
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(c.try_into().expect("4")) as i64)
                .collect(),
            _ => self.to_f32().iter().map(|&v| v as i64).collect(),
        }
    }

    /// Whether the dtype is uint8.
    pub fn is_u8(&self) -> bool {
        self.kind() == "u1"
    }
}

fn half_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match exp {
        0 if frac == 0 => sign,
        0 => {
            let v = frac as f32 * 2f32.powi(-24);
            return if sign != 0 { -v } else { v };
        }
        31 => sign | 0x7f80_0000 | (frac << 13),
        e => sign | ((e + 112) << 23) | (frac << 13),
    };
    f32::from_bits(bits)
}

/// Reads a `.npy` file.
pub fn read_npy(path: &Path) -> Result<Array> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    parse_npy(&bytes, path, "<file>")
}

/// Reads the entries `names` (without `.npy`) of an `.npz` archive, stored or deflated.
pub fn read_npz(path: &Path, names: &[&str]) -> Result<Vec<Array>> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| {
        DataError::field(
            path,
            "<file>",
            format!("not a readable .npz (zip) archive: {e}"),
        )
    })?;
    names
        .iter()
        .map(|name| {
            let mut entry = zip
                .by_name(&format!("{name}.npy"))
                .map_err(|_| DataError::field(path, *name, "missing from the archive"))?;
            let mut bytes = Vec::with_capacity(entry.size() as usize);
            entry
                .read_to_end(&mut bytes)
                .map_err(|e| DataError::field(path, *name, format!("cannot decompress: {e}")))?;
            parse_npy(&bytes, path, name)
        })
        .collect()
}

/// The pickle bytes of a 0-d object array (`np.save(path, obj, allow_pickle=True)`).
pub fn object_payload(path: &Path) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let (descr, shape, _, offset) = parse_header(&bytes, path, "<file>")?;
    if descr != "|O" || !shape.is_empty() {
        return Err(DataError::field(
            path,
            "<file>",
            format!("expected a 0-d object array (np.save of a dict), found dtype {descr} shape {shape:?}"),
        ));
    }
    Ok(bytes[offset..].to_vec())
}
