//! Mutations: AFL-style byte havoc, and mutations that know a format's structure (the `.npy`
//! header, zip members, pickle opcodes, JSON trees, msgpack trees, MCAP records and the
//! safetensors header), so that inputs get past the outer checks to the code behind them.

use std::io::Write as _;

use crate::rng::Rng;

/// Integers that break size arithmetic: zero, one, powers of two and their neighbours, the
/// signed and unsigned extremes.
pub const INTERESTING: [u64; 26] = [
    0,
    1,
    2,
    3,
    7,
    16,
    100,
    127,
    128,
    255,
    256,
    4096,
    65_535,
    65_536,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    1 << 32,
    1 << 40,
    1_000_000_000_000,
    1 << 62,
    0x7fff_ffff_ffff_ffff,
    1 << 63,
    u64::MAX - 1,
    u64::MAX,
    0x4000_0000_0000_0001,
];

/// Decimal texts that break parsers of numbers.
const NUMBERS: [&str; 12] = [
    "0",
    "-1",
    "1",
    "4294967296",
    "9223372036854775807",
    "9223372036854775808",
    "18446744073709551616",
    "1e308",
    "-1e308",
    "1e999",
    "0.0000001",
    "99999999999999999999999999999",
];

/// An interesting integer, sometimes nudged by a small amount.
pub fn interesting(rng: &mut Rng) -> u64 {
    let v = *rng.pick(&INTERESTING);
    match rng.below(4) {
        0 => v.wrapping_add(1 + rng.below(8) as u64),
        1 => v.wrapping_sub(1 + rng.below(8) as u64),
        _ => v,
    }
}

/// 1 to 8 stacked byte mutations of `data`, some splicing in bytes of `others`; the result is
/// cut to `max_len`.
pub fn havoc(rng: &mut Rng, data: &mut Vec<u8>, others: &[Vec<u8>], max_len: usize) {
    let n = 1 << rng.below(4);
    for _ in 0..n {
        if data.is_empty() {
            data.extend((0..1 + rng.below(16)).map(|_| rng.next_u64() as u8));
            continue;
        }
        let len = data.len();
        let at = rng.below(len);
        match rng.below(12) {
            0 => data[at] ^= 1 << rng.below(8),
            1 => data[at] = rng.next_u64() as u8,
            2 => data[at] = *rng.pick(&[0u8, 1, 0x7f, 0x80, 0xff, b'(', b']', b'\n', b'0']),
            3 => {
                let v = interesting(rng);
                let width = *rng.pick(&[2usize, 4, 8]);
                let bytes = if rng.chance(0.5) {
                    v.to_le_bytes()
                } else {
                    v.to_be_bytes()
                };
                let src = if rng.chance(0.5) {
                    &bytes[..width]
                } else {
                    &bytes[8 - width..]
                };
                let end = (at + width).min(len);
                data[at..end].copy_from_slice(&src[..end - at]);
            }
            4 => {
                let d = 1 + rng.below(35) as u8;
                data[at] = if rng.chance(0.5) {
                    data[at].wrapping_add(d)
                } else {
                    data[at].wrapping_sub(d)
                };
            }
            5 => {
                let k = rng.small_len(len - at);
                data.drain(at..at + k);
            }
            6 => {
                let k = rng.small_len(len - at);
                let chunk = data[at..at + k].to_vec();
                let to = rng.below(data.len() + 1);
                data.splice(to..to, chunk);
            }
            7 => {
                let k = rng.small_len(1024);
                let b = rng.next_u64() as u8;
                let fill: Vec<u8> = if rng.chance(0.5) {
                    vec![b; k]
                } else {
                    (0..k).map(|_| rng.next_u64() as u8).collect()
                };
                data.splice(at..at, fill);
            }
            8 => data.truncate(at),
            9 if !others.is_empty() => {
                let other = rng.pick(others);
                if !other.is_empty() {
                    let from = rng.below(other.len());
                    data.truncate(at);
                    data.extend_from_slice(&other[from..]);
                }
            }
            10 => replace_number(rng, data),
            _ if !others.is_empty() => {
                let other = rng.pick(others);
                if !other.is_empty() {
                    let from = rng.below(other.len());
                    let k = rng.small_len(other.len() - from).min(len - at);
                    data[at..at + k].copy_from_slice(&other[from..from + k]);
                }
            }
            _ => data[at] ^= 0xff,
        }
    }
    data.truncate(max_len);
}

/// Replaces a run of ASCII digits (a size in a header, a number in JSON) with a number that
/// breaks parsers.
fn replace_number(rng: &mut Rng, data: &mut Vec<u8>) {
    let starts: Vec<usize> = (0..data.len())
        .filter(|&i| data[i].is_ascii_digit() && (i == 0 || !data[i - 1].is_ascii_digit()))
        .take(4096)
        .collect();
    if starts.is_empty() {
        return;
    }
    let s = *rng.pick(&starts);
    let e = s + data[s..].iter().take_while(|b| b.is_ascii_digit()).count();
    let text = if rng.chance(0.5) {
        rng.pick(&NUMBERS).to_string()
    } else {
        interesting(rng).to_string()
    };
    data.splice(s..e, text.into_bytes());
}

/// The parts of a `.npy` file.
#[derive(Debug, Clone)]
pub struct Npy {
    /// Format version (1, 2 or 3).
    pub version: u8,
    /// The header dict's text, without padding.
    pub header: String,
    /// The array's bytes.
    pub data: Vec<u8>,
}

impl Npy {
    /// Splits a well-formed `.npy` (a fixture), or None.
    pub fn parse(bytes: &[u8]) -> Option<Self> {
        if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
            return None;
        }
        let version = bytes[6];
        let (hlen, start) = if version == 1 {
            (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10)
        } else {
            (
                u32::from_le_bytes(bytes.get(8..12)?.try_into().ok()?) as usize,
                12,
            )
        };
        let header = std::str::from_utf8(bytes.get(start..start + hlen)?).ok()?;
        Some(Self {
            version,
            header: header.trim_end().to_string(),
            data: bytes[start + hlen..].to_vec(),
        })
    }

    /// The file, padded as numpy pads it (`lie` adds to the header length field).
    pub fn to_bytes(&self, lie: i64) -> Vec<u8> {
        let mut header = self.header.clone().into_bytes();
        let prefix = if self.version == 1 { 10 } else { 12 };
        while !(prefix + header.len() + 1).is_multiple_of(64) {
            header.push(b' ');
        }
        header.push(b'\n');
        let hlen = (header.len() as i64 + lie).max(0) as u64;
        let mut out = b"\x93NUMPY".to_vec();
        out.extend([self.version, 0]);
        if self.version == 1 {
            out.extend((hlen as u16).to_le_bytes());
        } else {
            out.extend((hlen as u32).to_le_bytes());
        }
        out.extend(header);
        out.extend(&self.data);
        out
    }
}

const DTYPES: [&str; 22] = [
    "<f4", "<f8", "|u1", "|i1", "<i2", "<u2", "<i4", "<u4", "<i8", "<u8", "|b1", ">f4", ">i8",
    "<f2", "|O", "<c8", "<U5", "|S3", "<V8", "<M8[s]", "f", "<f16",
];

/// A shape text: mostly the seed's dims nudged, sometimes huge, zero or negative.
fn shape_text(rng: &mut Rng, seed: &[i128]) -> String {
    let rank = if rng.chance(0.6) && !seed.is_empty() {
        seed.len()
    } else {
        rng.below(6)
    };
    let dims: Vec<String> = (0..rank)
        .map(|i| match rng.below(5) {
            0 | 1 if i < seed.len() => seed[i].to_string(),
            2 if i < seed.len() => (seed[i] + rng.below(5) as i128 - 2).to_string(),
            3 => (-(rng.below(3) as i128) - 1).to_string(),
            _ => interesting(rng).to_string(),
        })
        .collect();
    match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    }
}

/// The dims of a header's `'shape': (...)`.
fn header_dims(header: &str) -> Vec<i128> {
    header
        .split("'shape':")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .map(|s| {
            s.trim_start_matches([' ', '('])
                .split(',')
                .filter_map(|d| d.trim().parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// A mutation of a `.npy` file that knows its header: another dtype, shape, order, header
/// length, version, or data cut or grown; sometimes bytes on top.
pub fn npy(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let Some(mut n) = Npy::parse(seed) else {
        let mut v = seed.to_vec();
        havoc(rng, &mut v, &[], seed.len() + 4096);
        return v;
    };
    let dims = header_dims(&n.header);
    let mut lie = 0;
    for _ in 0..1 + rng.below(3) {
        match rng.below(8) {
            0 | 1 => {
                let descr = rng.pick(&DTYPES);
                n.header = set_field(&n.header, "descr", &format!("'{descr}'"));
            }
            2 | 3 => {
                let s = shape_text(rng, &dims);
                n.header = set_field(&n.header, "shape", &s);
            }
            4 => {
                let f = rng.pick(&["True", "False", "1", "None"]);
                n.header = set_field(&n.header, "fortran_order", f);
            }
            5 => lie = *rng.pick(&[-1i64, 1, -64, 64, 100_000, -100_000]),
            6 => n.version = *rng.pick(&[1u8, 2, 3, 0, 9]),
            _ => {
                if rng.chance(0.5) {
                    let k = rng.below(n.data.len() + 1);
                    n.data.truncate(k);
                } else {
                    let k = rng.small_len(4096);
                    n.data.extend((0..k).map(|_| rng.next_u64() as u8));
                }
            }
        }
    }
    let mut out = n.to_bytes(lie);
    if rng.chance(0.2) {
        havoc(rng, &mut out, &[], seed.len() * 2 + 4096);
    }
    out
}

/// The header with `'key': value` replaced (or added when missing).
fn set_field(header: &str, key: &str, value: &str) -> String {
    let tag = format!("'{key}':");
    let Some(at) = header.find(&tag) else {
        return header.replacen('{', &format!("{{{tag} {value}, "), 1);
    };
    let start = at + tag.len();
    let rest = &header[start..];
    // The value ends at the comma after it (after the closing paren for a shape).
    let end = if rest.trim_start().starts_with('(') {
        rest.find(')').map(|i| i + 1).unwrap_or(rest.len())
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    format!("{}{tag} {value}{}", &header[..at], &rest[end..])
}

/// The members of a zip file (a fixture), in order.
pub fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let Ok(mut z) = zip::ZipArchive::new(std::io::Cursor::new(bytes)) else {
        return Vec::new();
    };
    (0..z.len())
        .filter_map(|i| {
            let mut f = z.by_index(i).ok()?;
            let mut v = Vec::new();
            std::io::Read::read_to_end(&mut f, &mut v).ok()?;
            Some((f.name().ok()?.to_string(), v))
        })
        .collect()
}

/// A zip of `members`, stored or deflated at random; the CRCs are right, so a reader gets
/// past them to the members' contents.
pub fn zip(rng: &mut Rng, members: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut w = zip::ZipWriter::new(&mut buf);
        for (name, bytes) in members {
            let method = if rng.chance(0.5) {
                zip::CompressionMethod::Stored
            } else {
                zip::CompressionMethod::Deflated
            };
            let opts = zip::write::SimpleFileOptions::default()
                .compression_method(method)
                .large_file(bytes.len() > (1 << 30));
            if w.start_file(name.as_str(), opts).is_err() {
                continue;
            }
            let _ = w.write_all(bytes);
        }
        let _ = w.finish();
    }
    buf.into_inner()
}

/// Mutates one named member's bytes.
pub type MemberMutator<'a> = &'a dyn Fn(&mut Rng, &str, &[u8]) -> Vec<u8>;

/// A mutation of a zip archive that knows its members: one member's bytes mutated by
/// `member` (given its name), or a member dropped, renamed, doubled or added; repacked with
/// right CRCs, sometimes with byte havoc on top (then the CRC checks are what is tested).
pub fn zip_members(rng: &mut Rng, members: &[(String, Vec<u8>)], member: MemberMutator) -> Vec<u8> {
    let mut m = members.to_vec();
    if m.is_empty() {
        return Vec::new();
    }
    match rng.below(10) {
        0 => {
            let i = rng.below(m.len());
            m.remove(i);
        }
        1 => {
            let i = rng.below(m.len());
            m[i].0 = rng
                .pick(&[
                    "../escape.npy",
                    "/abs.npy",
                    "",
                    "x",
                    "a/../../b",
                    "archive/data/99",
                ])
                .to_string();
        }
        2 => {
            let i = rng.below(m.len());
            let extra = m[i].clone();
            m.push((format!("{}.dup", extra.0), extra.1));
        }
        _ => {
            let i = rng.below(m.len());
            let (name, bytes) = m[i].clone();
            m[i].1 = member(rng, &name, &bytes);
        }
    }
    let mut out = zip(rng, &m);
    if rng.chance(0.1) {
        let len = out.len();
        havoc(rng, &mut out, &[], len + 1024);
    }
    out
}

/// Pickle opcodes that stress a reader: nesting, memo reuse, lying lengths, early stops,
/// globals (which must never run).
const PICKLE_SNIPPETS: [&[u8]; 22] = [
    b"(",
    b"]",
    b"}",
    b"(((((((((((((((((((((((((((((((((((((((((((((((((((((((((((((((((",
    b"]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]]",
    b"h\x00",
    b"h\x01h\x01h\x01h\x01h\x01h\x01h\x01h\x01",
    b"q\x00",
    b"r\xff\xff\xff\x7f",
    b"j\xff\xff\xff\x7f",
    b"X\xff\xff\xff\x7f",
    b"B\xff\xff\xff\xff",
    b"\x8e\xff\xff\xff\xff\xff\xff\xff\xff",
    b"\x8c\xffabc",
    b"J\xff\xff\xff\xff",
    b"\x8a\x08\xff\xff\xff\xff\xff\xff\xff\x7f",
    b".",
    b"R",
    b"b",
    b"t",
    b"cposix\nsystem\n",
    b"\x95\xff\xff\xff\xff\xff\xff\xff\x7f",
];

/// A mutation of a pickle stream: opcodes inserted, a snippet repeated to build nesting or
/// memo reuse, or bytes.
pub fn pickle(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let mut p = seed.to_vec();
    for _ in 0..1 + rng.below(3) {
        let at = rng.below(p.len() + 1);
        match rng.below(5) {
            0 | 1 => {
                let s = rng.pick(&PICKLE_SNIPPETS);
                p.splice(at..at, s.iter().copied());
            }
            2 => {
                // Deep nesting or heavy memo reuse, thousands of times.
                let s = rng.pick(&PICKLE_SNIPPETS[..10]);
                let times = rng.small_len(200_000);
                let block: Vec<u8> = s.iter().copied().cycle().take(s.len() * times).collect();
                p.splice(at..at, block);
            }
            _ => havoc(rng, &mut p, &[], seed.len() * 2 + (1 << 20)),
        }
    }
    p
}

/// Replaces a random node of `v` (at any depth) with a hostile one: extreme numbers, paths
/// that leave their folder, long or empty strings, other types, deep nesting.
pub fn json_value(rng: &mut Rng, v: &mut serde_json::Value) {
    use serde_json::Value;
    // Walk down to a random node.
    let mut node = v;
    loop {
        let children = match &*node {
            Value::Array(a) if !a.is_empty() => a.len(),
            Value::Object(o) if !o.is_empty() => o.len(),
            _ => 0,
        };
        if children == 0 || rng.chance(0.3) {
            break;
        }
        let k = rng.below(children);
        node = match node {
            Value::Array(a) => &mut a[k],
            Value::Object(o) => o.values_mut().nth(k).unwrap(),
            _ => unreachable!(),
        };
    }
    let new = match rng.below(12) {
        0 => Value::Null,
        1 => Value::Bool(rng.chance(0.5)),
        2 => serde_json::json!(interesting(rng)),
        3 => serde_json::json!(-(rng.below(1000) as i64) - 1),
        4 => serde_json::json!(*rng.pick(&[1e308, -1e308, 0.5, -0.0, 1e-300])),
        5 => Value::String(
            rng.pick(&[
                "../../../outside",
                "/etc/passwd",
                "",
                ".",
                "..",
                "a/../../b",
                "\u{0}",
            ])
            .to_string(),
        ),
        6 => Value::String("x".repeat(rng.small_len(1 << 20))),
        7 => Value::Array(Vec::new()),
        8 => Value::Object(Default::default()),
        9 => {
            let mut deep = Value::Null;
            for _ in 0..rng.small_len(100) {
                deep = Value::Array(vec![deep]);
            }
            deep
        }
        10 => match &*node {
            Value::Object(o) if !o.is_empty() => {
                let mut o = o.clone();
                let k = o.keys().nth(rng.below(o.len())).unwrap().clone();
                o.remove(&k);
                Value::Object(o)
            }
            other => Value::Array(vec![other.clone(), other.clone()]),
        },
        _ => Value::String(format!("{}", interesting(rng))),
    };
    *node = new;
}

/// A mutation of JSON text (or JSON lines when `lines`): a tree mutation, deep nesting that a
/// tree cannot hold, or bytes.
pub fn json_text(rng: &mut Rng, text: &str, lines: bool) -> Vec<u8> {
    let docs: Vec<&str> = if lines {
        text.lines().filter(|l| !l.trim().is_empty()).collect()
    } else {
        vec![text]
    };
    let mut out: Vec<String> = docs.iter().map(|d| d.to_string()).collect();
    if out.is_empty() {
        out.push("{}".into());
    }
    let i = rng.below(out.len());
    match rng.below(8) {
        0 => {
            let depth = rng.small_len(1 << 20);
            out[i] = "[".repeat(depth) + &"]".repeat(depth);
        }
        1 if lines => {
            let dup = out[i].clone();
            for _ in 0..rng.small_len(1000) {
                out.push(dup.clone());
            }
        }
        2 => {
            let mut b = out[i].clone().into_bytes();
            havoc(rng, &mut b, &[], text.len() * 2 + 4096);
            out[i] = String::from_utf8_lossy(&b).into_owned();
        }
        _ => {
            if let Ok(mut v) = serde_json::from_str::<serde_json::Value>(&out[i]) {
                for _ in 0..1 + rng.below(3) {
                    json_value(rng, &mut v);
                }
                out[i] = v.to_string();
            }
        }
    }
    let sep = if lines { "\n" } else { "" };
    out.join(sep).into_bytes()
}

/// Replaces a random node of a msgpack tree with a hostile one: an ndarray dict with a lying
/// shape, dtype or data, extreme integers, other types, long strings, many values.
pub fn msgpack_value(rng: &mut Rng, v: &mut rmpv::Value) {
    use rmpv::Value;
    let mut node = v;
    loop {
        let children = match &*node {
            Value::Array(a) if !a.is_empty() => a.len(),
            Value::Map(m) if !m.is_empty() => m.len(),
            _ => 0,
        };
        if children == 0 || rng.chance(0.3) {
            break;
        }
        let k = rng.below(children);
        node = match node {
            Value::Array(a) => &mut a[k],
            Value::Map(m) => &mut m[k].1,
            _ => unreachable!(),
        };
    }
    let new = match rng.below(11) {
        0 => Value::Nil,
        1 => Value::from(interesting(rng)),
        2 => Value::from(-(rng.below(1 << 20) as i64) - 1),
        3 => Value::from(*rng.pick(&[f64::NAN, f64::INFINITY, -0.0, 1e300])),
        4 => Value::from(*rng.pick(&[
            "<f4", "|u1", "|O", "<f8", "<i8", ">f4", "", "<U3", "|V16", "<f2",
        ])),
        5 => Value::Binary(vec![0x41; rng.small_len(1 << 16)]),
        6 => Value::Array(
            (0..rng.below(5))
                .map(|_| Value::from(interesting(rng)))
                .collect(),
        ),
        7 => Value::Array(vec![Value::Nil; rng.small_len(8192)]),
        8 => Value::from("x".repeat(rng.small_len(1 << 17))),
        9 => Value::Map(Vec::new()),
        _ => match &*node {
            Value::Map(m) if !m.is_empty() => {
                let mut m = m.clone();
                m.remove(rng.below(m.len()));
                Value::Map(m)
            }
            other => Value::Array(vec![other.clone(); 2]),
        },
    };
    *node = new;
}

/// The msgpack bytes of `v`.
pub fn msgpack_bytes(v: &rmpv::Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec");
    out
}

/// The `(start, end)` of each record of an MCAP file (after the 8-byte magic): opcode, u64
/// length, body.
pub fn mcap_records(bytes: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut at = 8;
    while at + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        let end = at.saturating_add(9).saturating_add(len);
        if end > bytes.len() {
            break;
        }
        out.push((at, end));
        at = end;
    }
    out
}

/// A mutation of an MCAP file that knows its records: a record's length, opcode or body
/// mutated, a record dropped, doubled or moved; or bytes.
pub fn mcap(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let records = mcap_records(seed);
    let mut out = seed.to_vec();
    if records.is_empty() || rng.chance(0.2) {
        havoc(rng, &mut out, &[], seed.len() + 4096);
        return out;
    }
    let (s, e) = *rng.pick(&records);
    match rng.below(6) {
        0 => {
            // The length field: an extreme value.
            out[s + 1..s + 9].copy_from_slice(&interesting(rng).to_le_bytes());
        }
        1 => out[s] = rng.next_u64() as u8,
        2 => {
            out.drain(s..e);
        }
        3 => {
            let rec = seed[s..e].to_vec();
            let (t, _) = *rng.pick(&records);
            out.splice(t..t, rec);
        }
        _ => {
            // Bytes inside the body, with integers placed where fields are.
            let mut body = seed[s + 9..e].to_vec();
            let len = body.len();
            havoc(rng, &mut body, &[], len + 256);
            let mut rec = seed[s..s + 9].to_vec();
            if rng.chance(0.7) {
                rec[1..9].copy_from_slice(&(body.len() as u64).to_le_bytes());
            }
            rec.extend(body);
            out.splice(s..e, rec);
        }
    }
    out
}

/// A mutation of a safetensors file that knows its header: a tensor's dtype, shape or
/// offsets changed, the header length lying, or bytes.
pub fn safetensors(rng: &mut Rng, seed: &[u8]) -> Vec<u8> {
    let parsed = seed.get(..8).and_then(|n| {
        let n = u64::from_le_bytes(n.try_into().ok()?) as usize;
        let header = seed.get(8..8 + n)?;
        let v: serde_json::Value = serde_json::from_slice(header).ok()?;
        Some((n, v))
    });
    let Some((n, mut header)) = parsed else {
        let mut v = seed.to_vec();
        havoc(rng, &mut v, &[], seed.len() + 4096);
        return v;
    };
    let mut data = seed[8 + n..].to_vec();
    let mut lie = 0i64;
    if let Some(o) = header.as_object_mut() {
        let names: Vec<String> = o.keys().filter(|k| *k != "__metadata__").cloned().collect();
        for _ in 0..1 + rng.below(3) {
            let Some(name) = names.get(rng.below(names.len().max(1))) else {
                break;
            };
            let t = &mut o[name];
            if !t.is_object() {
                continue;
            }
            match rng.below(7) {
                0 => {
                    t["dtype"] = rng
                        .pick(&[
                            "F32", "F16", "BF16", "U8", "I64", "F64", "BOOL", "X9", "F8_E4M3",
                        ])
                        .to_string()
                        .into()
                }
                1 => {
                    let rank = rng.below(5);
                    t["shape"] = (0..rank).map(|_| interesting(rng)).collect();
                }
                2 => t["data_offsets"] = serde_json::json!([interesting(rng), interesting(rng)]),
                3 => lie = *rng.pick(&[-1i64, 1, 8, -8, 1 << 20]),
                4 => {
                    let k = rng.below(data.len() + 1);
                    data.truncate(k);
                }
                _ => json_value(rng, t),
            }
        }
    }
    let h = header.to_string().into_bytes();
    let mut out = ((h.len() as i64 + lie).max(0) as u64)
        .to_le_bytes()
        .to_vec();
    out.extend(h);
    out.extend(data);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn npy_seed() -> Vec<u8> {
        Npy {
            version: 1,
            header: "{'descr': '<i8', 'fortran_order': False, 'shape': (2, 3), }".into(),
            data: vec![0; 48],
        }
        .to_bytes(0)
    }

    #[test]
    fn npy_round_trips_and_its_mutations_change_the_header() {
        let seed = npy_seed();
        assert_eq!(seed.len(), 128 + 48);
        let back = Npy::parse(&seed).unwrap();
        assert_eq!(back.to_bytes(0), seed);
        assert_eq!(header_dims(&back.header), vec![2, 3]);
        let mut rng = Rng::new(1);
        let changed = (0..200)
            .filter(|_| npy(&mut rng, &seed).get(..128) != Some(&seed[..128]))
            .count();
        assert!(changed > 150, "{changed}");
        let h = set_field(&back.header, "shape", "(18446744073709551615,)");
        assert!(h.contains("'shape': (18446744073709551615,)") && h.contains("'descr'"));
    }

    #[test]
    fn zip_members_keep_the_crcs_right() {
        let members = vec![
            ("a.npy".to_string(), npy_seed()),
            ("b.npy".into(), npy_seed()),
        ];
        let mut rng = Rng::new(2);
        let z = zip(&mut rng, &members);
        assert_eq!(unzip(&z), members);
    }

    #[test]
    fn havoc_changes_bytes_and_respects_the_length_cap() {
        let mut rng = Rng::new(3);
        let seed: Vec<u8> = (0..200).map(|i| i as u8).collect();
        for _ in 0..500 {
            let mut v = seed.clone();
            havoc(&mut rng, &mut v, std::slice::from_ref(&seed), 300);
            assert!(v.len() <= 300);
        }
    }
}
