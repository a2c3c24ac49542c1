//! openpi's wire format: msgpack with numpy arrays as maps with *binary* marker keys.
//!
//! Physical-Intelligence/openpi `packages/openpi-client/src/openpi_client/msgpack_numpy.py`:
//! an array is `{b"__ndarray__": True, b"data": <C-order bytes>, b"dtype": "<f4", b"shape": [..]}`
//! and a numpy scalar `{b"__npgeneric__": True, b"data": value, b"dtype": ".."}`. The marker
//! keys are msgpack `bin`, not `str`; openpi's `unpack_array` only recognises them that way, so
//! [`array()`] writes them as bin. Reading accepts both. Outer dict keys are `str`.

use rmpv::Value;

/// A decoded numpy array.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// numpy dtype string (`<f4`, `|u1`, `<f8`, `<i8`, ...).
    pub dtype: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Raw C-order bytes.
    pub data: Vec<u8>,
}

/// A wire-format problem, naming the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}`: {message}")]
pub struct WireError {
    /// The field.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

fn wire_err(field: &str, message: impl Into<String>) -> WireError {
    WireError {
        field: field.to_string(),
        message: message.into(),
    }
}

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b.as_slice() == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// The value under `name` in a msgpack map (bin or str key).
pub fn get<'a>(map: &'a Value, name: &str) -> Option<&'a Value> {
    match map {
        Value::Map(items) => items.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v),
        _ => None,
    }
}

/// Encodes a C-order array.
pub fn array(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// Encodes an f32 array.
pub fn f32_array(shape: &[usize], values: &[f32]) -> Value {
    array(
        "<f4",
        shape,
        values.iter().flat_map(|v| v.to_le_bytes()).collect(),
    )
}

/// Decodes the array in field `field`.
pub fn ndarray(v: &Value, field: &str) -> Result<NdArray, WireError> {
    if get(v, "__ndarray__").and_then(Value::as_bool) != Some(true) {
        return Err(wire_err(
            field,
            "expected a numpy array (map with the __ndarray__ marker)",
        ));
    }
    let data = match get(v, "data") {
        Some(Value::Binary(b)) => b.clone(),
        _ => return Err(wire_err(field, "array without binary `data`")),
    };
    let dtype = match get(v, "dtype") {
        Some(Value::String(s)) => s.as_str().unwrap_or_default().to_string(),
        Some(Value::Binary(b)) => String::from_utf8_lossy(b).to_string(),
        _ => return Err(wire_err(field, "array without `dtype`")),
    };
    let shape = match get(v, "shape") {
        Some(Value::Array(dims)) => dims
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| wire_err(field, "array shape is not a list of integers"))?,
        _ => return Err(wire_err(field, "array without `shape`")),
    };
    let itemsize = match dtype.as_str() {
        "|u1" | "|i1" | "|b1" => 1,
        "<f2" | "<i2" | "<u2" => 2,
        "<f4" | "<i4" | "<u4" => 4,
        "<f8" | "<i8" | "<u8" => 8,
        other => {
            return Err(wire_err(
                field,
                format!("unsupported dtype {other:?} (little-endian numbers only)"),
            ))
        }
    };
    let count = shape
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .and_then(|n| n.checked_mul(itemsize));
    if count != Some(data.len()) {
        return Err(wire_err(
            field,
            format!("{} data bytes for shape {shape:?} of {dtype}", data.len()),
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

impl NdArray {
    /// The values as f32 (from any float or integer dtype).
    pub fn to_f32(&self, field: &str) -> Result<Vec<f32>, WireError> {
        let d = &self.data;
        Ok(match self.dtype.as_str() {
            "<f4" => d
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
                .collect(),
            "<f8" => d
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32)
                .collect(),
            "<i8" => d
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8")) as f32)
                .collect(),
            "<i4" => d
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as f32)
                .collect(),
            "|u1" => d.iter().map(|&v| v as f32).collect(),
            other => {
                return Err(wire_err(
                    field,
                    format!("expected numbers, found dtype {other}"),
                ))
            }
        })
    }
}

/// Serialises a value to msgpack bytes.
pub fn to_bytes(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// What one message may hold, checked before it is decoded ([`check_limits`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WireLimits {
    /// Values in all (a map entry counts its key and its value).
    pub max_values: usize,
    /// Nesting of maps and arrays.
    pub max_depth: usize,
    /// Bytes of one string.
    pub max_string: usize,
    /// Bytes of one binary blob (an array's data).
    pub max_binary: usize,
}

impl Default for WireLimits {
    fn default() -> Self {
        Self {
            max_values: 4096,
            max_depth: 16,
            max_string: 64 << 10,
            max_binary: 64 << 20,
        }
    }
}

/// Walks the msgpack `bytes` without building anything and refuses more values, deeper
/// nesting, or longer strings and blobs than `limits` allow, declared lengths past the end,
/// a reserved marker, and bytes after the one top-level value. A message that passes decodes
/// into about as many bytes as it has.
pub fn check_limits(bytes: &[u8], limits: &WireLimits) -> Result<(), WireError> {
    let bad = |m: String| wire_err("<message>", format!("not msgpack: {m}"));
    let over = |m: String| wire_err("<message>", format!("over the message limits: {m}"));
    let mut at = 0usize;
    // Values still to read in each open container, outermost first.
    let mut open: Vec<u64> = vec![1];
    let mut values = 0usize;
    let len = |at: &mut usize, n: usize| -> Result<u64, WireError> {
        let b = bytes
            .get(*at..*at + n)
            .ok_or_else(|| bad("a truncated length".into()))?;
        *at += n;
        Ok(b.iter().fold(0u64, |v, &x| (v << 8) | x as u64))
    };
    while let Some(top) = open.last_mut() {
        if *top == 0 {
            open.pop();
            continue;
        }
        *top -= 1;
        let marker = *bytes
            .get(at)
            .ok_or_else(|| bad("the message ends inside a value".into()))?;
        at += 1;
        values += 1;
        if values > limits.max_values {
            return Err(over(format!("more than {} values", limits.max_values)));
        }
        let (skip, children, kind): (u64, u64, &str) = match marker {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0, ""),
            0x80..=0x8f => (0, 2 * (marker & 0x0f) as u64, "map"),
            0x90..=0x9f => (0, (marker & 0x0f) as u64, "array"),
            0xa0..=0xbf => ((marker & 0x1f) as u64, 0, "string"),
            0xc4 => (len(&mut at, 1)?, 0, "binary"),
            0xc5 => (len(&mut at, 2)?, 0, "binary"),
            0xc6 => (len(&mut at, 4)?, 0, "binary"),
            0xc7 => (len(&mut at, 1)? + 1, 0, "ext"),
            0xc8 => (len(&mut at, 2)? + 1, 0, "ext"),
            0xc9 => (len(&mut at, 4)? + 1, 0, "ext"),
            0xca => (4, 0, ""),
            0xcb => (8, 0, ""),
            0xcc | 0xd0 => (1, 0, ""),
            0xcd | 0xd1 => (2, 0, ""),
            0xce | 0xd2 => (4, 0, ""),
            0xcf | 0xd3 => (8, 0, ""),
            0xd4 => (2, 0, "ext"),
            0xd5 => (3, 0, "ext"),
            0xd6 => (5, 0, "ext"),
            0xd7 => (9, 0, "ext"),
            0xd8 => (17, 0, "ext"),
            0xd9 => (len(&mut at, 1)?, 0, "string"),
            0xda => (len(&mut at, 2)?, 0, "string"),
            0xdb => (len(&mut at, 4)?, 0, "string"),
            0xdc => (0, len(&mut at, 2)?, "array"),
            0xdd => (0, len(&mut at, 4)?, "array"),
            0xde => (0, 2 * len(&mut at, 2)?, "map"),
            0xdf => (0, 2 * len(&mut at, 4)?, "map"),
            0xc1 => return Err(bad(format!("the reserved marker 0xc1 at byte {}", at - 1))),
        };
        let remaining = (bytes.len() - at) as u64;
        if skip > remaining {
            return Err(bad(format!(
                "a {kind} of {skip} bytes where {remaining} remain"
            )));
        }
        let cap = match kind {
            "string" => limits.max_string,
            "binary" | "ext" => limits.max_binary,
            _ => usize::MAX,
        };
        if skip > cap as u64 {
            return Err(over(format!("a {kind} of {skip} bytes, more than {cap}")));
        }
        at += skip as usize;
        if children > 0 {
            // Every value takes at least one byte: a count the bytes cannot hold is a lie.
            if children > (bytes.len() - at) as u64 {
                return Err(bad(format!(
                    "a {kind} of {children} values where {} bytes remain",
                    bytes.len() - at
                )));
            }
            if open.len() > limits.max_depth {
                return Err(over(format!(
                    "maps and arrays nested deeper than {}",
                    limits.max_depth
                )));
            }
            open.push(children);
        }
    }
    if at != bytes.len() {
        return Err(wire_err(
            "<message>",
            format!("{} bytes after the msgpack value", bytes.len() - at),
        ));
    }
    Ok(())
}

/// Parses msgpack bytes within `WireLimits::default()` ([`check_limits`] first, so that a
/// hostile message allocates nothing); trailing bytes are an error.
pub fn from_bytes(bytes: &[u8]) -> Result<Value, WireError> {
    from_bytes_within(bytes, &WireLimits::default())
}

/// [`from_bytes`] within `limits`.
pub fn from_bytes_within(bytes: &[u8], limits: &WireLimits) -> Result<Value, WireError> {
    check_limits(bytes, limits)?;
    let mut cursor = bytes;
    let v = rmpv::decode::read_value(&mut cursor)
        .map_err(|e| wire_err("<message>", format!("not msgpack: {e}")))?;
    if !cursor.is_empty() {
        return Err(wire_err(
            "<message>",
            format!("{} bytes after the msgpack value", cursor.len()),
        ));
    }
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arrays_use_binary_marker_keys_like_openpi() {
        let v = f32_array(&[1, 2], &[1.5, -2.0]);
        let bytes = to_bytes(&v);
        // c4 0b "__ndarray__": a bin8 key, as numpy-msgpack writes it.
        let marker = [
            0xc4u8, 0x0b, b'_', b'_', b'n', b'd', b'a', b'r', b'r', b'a', b'y', b'_', b'_',
        ];
        assert!(bytes.windows(marker.len()).any(|w| w == marker));
        let back = ndarray(&from_bytes(&bytes).unwrap(), "x").unwrap();
        assert_eq!(back.shape, vec![1, 2]);
        assert_eq!(back.to_f32("x").unwrap(), vec![1.5, -2.0]);
    }

    #[test]
    fn malformed_arrays_name_the_field() {
        let mut v = f32_array(&[3], &[1.0, 2.0]);
        if let Value::Map(items) = &mut v {
            items[3].1 = Value::Array(vec![Value::from(3u64)]);
        }
        let e = ndarray(&v, "observation/state").unwrap_err();
        assert_eq!(e.field, "observation/state");
        assert!(e.message.contains("8 data bytes for shape [3]"), "{e}");
        assert!(from_bytes(&[0x92, 0x01]).is_err());
        assert!(from_bytes(&[0x01, 0x02])
            .unwrap_err()
            .message
            .contains("1 bytes after"));
        assert!(ndarray(&Value::from(3), "x")
            .unwrap_err()
            .message
            .contains("numpy array"));
    }
}
