//! NumPy files: `.npy` arrays and `.npz` archives (plain `np.savez` and `np.savez_compressed`),
//! and the pickle payload of a 0-d object array (`np.save` of a dict).
//!
//! Numeric arrays are read with their stored dtype (every little-endian integer, float and bool
//! type) and converted by the caller's request ([`Array::to_f32`], [`Array::to_i64`]); object
//! arrays are refused except through [`object_payload`]. A header's shape is checked for
//! overflow and against the bytes that follow it, and an npz member's declared size against
//! [`gr1_io::Limits::max_bytes`], before anything is allocated; an npz member's CRC-32 is
//! verified.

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
    let total = gr1_io::bytes_of(&shape, size).ok_or_else(|| {
        DataError::field(
            path,
            field,
            format!("shape {shape:?} of {descr} overflows the address space"),
        )
    })?;
    let data = offset
        .checked_add(total)
        .and_then(|end| bytes.get(offset..end))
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

    /// The values as f64, each read as its stored type.
    fn to_f64(&self) -> Vec<f64> {
        fn each<const N: usize>(d: &[u8], f: impl Fn([u8; N]) -> f64) -> Vec<f64> {
            d.chunks_exact(N)
                .map(|c| f(c.try_into().expect("chunks of N")))
                .collect()
        }
        let d = &self.data;
        match self.kind() {
            "f8" => each(d, |b: [u8; 8]| f64::from_le_bytes(b)),
            "f4" => each(d, |b: [u8; 4]| f32::from_le_bytes(b) as f64),
            "f2" => each(d, |b: [u8; 2]| half_to_f32(u16::from_le_bytes(b)) as f64),
            "i8" => each(d, |b: [u8; 8]| i64::from_le_bytes(b) as f64),
            "u8" => each(d, |b: [u8; 8]| u64::from_le_bytes(b) as f64),
            "i4" => each(d, |b: [u8; 4]| i32::from_le_bytes(b) as f64),
            "u4" => each(d, |b: [u8; 4]| u32::from_le_bytes(b) as f64),
            "i2" => each(d, |b: [u8; 2]| i16::from_le_bytes(b) as f64),
            "u2" => each(d, |b: [u8; 2]| u16::from_le_bytes(b) as f64),
            "i1" => d.iter().map(|&v| v as i8 as f64).collect(),
            // u1 and b1 (numpy stores a bool as one byte, 0 or 1).
            _ => d.iter().map(|&v| v as f64).collect(),
        }
    }

    /// The values as f32 (from any float, integer or bool dtype, each read as its type).
    pub fn to_f32(&self) -> Vec<f32> {
        match self.kind() {
            "f4" => self
                .data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                .collect(),
            _ => self.to_f64().into_iter().map(|v| v as f32).collect(),
        }
    }

    /// The values as i64: integer dtypes exactly (uint64 values above `i64::MAX` saturate),
    /// floats truncated.
    pub fn to_i64(&self) -> Vec<i64> {
        let d = &self.data;
        match self.kind() {
            "i8" => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
                .collect(),
            "u8" => d
                .chunks_exact(8)
                .map(|c| {
                    let v = u64::from_le_bytes(c.try_into().expect("8"));
                    i64::try_from(v).unwrap_or(i64::MAX)
                })
                .collect(),
            _ => self.to_f64().into_iter().map(|v| v as i64).collect(),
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
    let limit = gr1_io::Limits::default().max_bytes;
    names
        .iter()
        .map(|name| {
            let bytes = gr1_io::read_member(&mut zip, &format!("{name}.npy"), limit)
                .map_err(|e| DataError::field(path, *name, e.to_string()))?;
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
