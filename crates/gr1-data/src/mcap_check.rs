//! Checks an MCAP file's records before the `mcap` crate reads them.
//!
//! That crate trusts the lengths inside records: a 30-byte Channel record that declares a
//! 1.8 GB topic string makes it reserve 1.8 GB before it finds the bytes missing, and a record
//! cut by the end of the file makes it panic. Here every record must fit in the file, every
//! length-prefixed field in its record, and every chunk must decompress (within the limit) to
//! exactly the size it declares, its records checked the same way. The layouts are those of
//! the MCAP specification (mcap.dev/spec); unknown opcodes are skipped, as the spec says.

use gr1_io::Limits;

/// Records one file or chunk may hold (a day of five 30 Hz streams is 13 million).
pub const MAX_RECORDS: u64 = 100_000_000;

/// The MCAP magic that opens and closes a file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Checks `bytes` (a whole MCAP file); the error says which record and field is wrong.
pub fn check(bytes: &[u8], limits: &Limits) -> Result<(), String> {
    if bytes.len() < 16 || &bytes[..8] != MAGIC {
        return Err("does not start with the MCAP magic".into());
    }
    if &bytes[bytes.len() - 8..] != MAGIC {
        return Err("does not end with the MCAP magic (the file is cut short)".into());
    }
    records(&bytes[8..bytes.len() - 8], 8, limits, false)
}

/// Walks the records of `region` (which starts at file offset `base`).
fn records(region: &[u8], base: usize, limits: &Limits, in_chunk: bool) -> Result<(), String> {
    let mut at = 0usize;
    let mut count = 0u64;
    while at < region.len() {
        let head = region
            .get(at..at + 9)
            .ok_or_else(|| format!("a record at offset {} is cut short", base + at))?;
        let opcode = head[0];
        let len = u64::from_le_bytes(head[1..9].try_into().unwrap());
        let body = usize::try_from(len)
            .ok()
            .and_then(|l| at.checked_add(9)?.checked_add(l))
            .and_then(|end| region.get(at + 9..end))
            .ok_or_else(|| {
                format!(
                    "record 0x{opcode:02x} at offset {} declares {len} bytes, past the end of \
                     its {}",
                    base + at,
                    if in_chunk { "chunk" } else { "file" }
                )
            })?;
        record(opcode, body, limits, in_chunk)
            .map_err(|m| format!("record 0x{opcode:02x} at offset {}: {m}", base + at))?;
        count += 1;
        if count > MAX_RECORDS {
            return Err(format!("more than {MAX_RECORDS} records"));
        }
        at += 9 + body.len();
    }
    Ok(())
}

/// The fields of one record, read front to back.
struct Fields<'a> {
    body: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], String> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.body.len())
            .ok_or_else(|| {
                format!(
                    "`{what}` needs {n} bytes where {} remain",
                    self.body.len() - self.at
                )
            })?;
        let s = &self.body[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn fixed(&mut self, n: usize, what: &str) -> Result<(), String> {
        self.take(n, what).map(|_| ())
    }
    fn u32(&mut self, what: &str) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    /// A u32-prefixed string or byte array.
    fn prefixed32(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u32(what)?;
        self.take(n as usize, what)
    }
    /// A u64-prefixed byte array.
    fn prefixed64(&mut self, what: &str) -> Result<&'a [u8], String> {
        let n = self.u64(what)?;
        let n = usize::try_from(n).map_err(|_| format!("`{what}` declares {n} bytes"))?;
        self.take(n, what)
    }
    /// A map<string, string>: a u32 byte length, then key and value strings inside it.
    fn string_map(&mut self, what: &str) -> Result<(), String> {
        let region = self.prefixed32(what)?;
        let mut inner = Fields {
            body: region,
            at: 0,
        };
        while inner.at < region.len() {
            inner.prefixed32(what)?;
            inner.prefixed32(what)?;
        }
        Ok(())
    }
    /// An array (or map) of fixed-size entries behind a u32 byte length.
    fn fixed_entries(&mut self, entry: usize, what: &str) -> Result<(), String> {
        let region = self.prefixed32(what)?;
        if region.len() % entry != 0 {
            return Err(format!(
                "`{what}` holds {} bytes, not a whole number of {entry}-byte entries",
                region.len()
            ));
        }
        Ok(())
    }
}

fn record(opcode: u8, body: &[u8], limits: &Limits, in_chunk: bool) -> Result<(), String> {
    let mut f = Fields { body, at: 0 };
    match opcode {
        // Header: profile, library.
        0x01 => {
            f.prefixed32("profile")?;
            f.prefixed32("library")?;
        }
        // Footer: summary_start, summary_offset_start, summary_crc.
        0x02 => f.fixed(20, "footer")?,
        // Schema: id, name, encoding, data.
        0x03 => {
            f.fixed(2, "id")?;
            f.prefixed32("name")?;
            f.prefixed32("encoding")?;
            f.prefixed32("data")?;
        }
        // Channel: id, schema_id, topic, message_encoding, metadata.
        0x04 => {
            f.fixed(4, "id")?;
            f.prefixed32("topic")?;
            f.prefixed32("message_encoding")?;
            f.string_map("metadata")?;
        }
        // Message: channel_id, sequence, log_time, publish_time, then the data.
        0x05 => f.fixed(22, "message header")?,
        // Chunk: start, end, uncompressed_size, uncompressed_crc, compression, records.
        0x06 => {
            if in_chunk {
                return Err("a chunk inside a chunk".into());
            }
            f.fixed(16, "message times")?;
            let size = f.u64("uncompressed_size")?;
            f.fixed(4, "uncompressed_crc")?;
            let compression = f.prefixed32("compression")?;
            let data = f.prefixed64("records")?;
            if size > limits.max_bytes {
                return Err(format!(
                    "the chunk declares {size} uncompressed bytes, more than the limit of {}",
                    limits.max_bytes
                ));
            }
            let inner = decompress(compression, data, size as usize)?;
            records(&inner, 0, limits, true).map_err(|m| format!("in the chunk: {m}"))?;
        }
        // Message Index: channel_id, records (timestamp, offset).
        0x07 => {
            f.fixed(2, "channel_id")?;
            f.fixed_entries(16, "records")?;
        }
        // Chunk Index: times, chunk offset and length, message_index_offsets,
        // message_index_length, compression, compressed and uncompressed sizes.
        0x08 => {
            f.fixed(32, "chunk index header")?;
            f.fixed_entries(10, "message_index_offsets")?;
            f.fixed(8, "message_index_length")?;
            f.prefixed32("compression")?;
            f.fixed(16, "sizes")?;
        }
        // Attachment: log_time, create_time, name, media_type, data, crc.
        0x09 => {
            f.fixed(16, "times")?;
            f.prefixed32("name")?;
            f.prefixed32("media_type")?;
            f.prefixed64("data")?;
            f.fixed(4, "crc")?;
        }
        // Attachment Index: offset, length, log_time, create_time, data_size, name,
        // media_type.
        0x0a => {
            f.fixed(40, "attachment index header")?;
            f.prefixed32("name")?;
            f.prefixed32("media_type")?;
        }
        // Statistics: counts and times, channel_message_counts.
        0x0b => {
            f.fixed(42, "statistics")?;
            f.fixed_entries(10, "channel_message_counts")?;
        }
        // Metadata: name, metadata.
        0x0c => {
            f.prefixed32("name")?;
            f.string_map("metadata")?;
        }
        // Metadata Index: offset, length, name.
        0x0d => {
            f.fixed(16, "offset and length")?;
            f.prefixed32("name")?;
        }
        // Summary Offset: group_opcode, group_start, group_length.
        0x0e => f.fixed(17, "summary offset")?,
        // Data End: data_section_crc.
        0x0f => f.fixed(4, "data_section_crc")?,
        _ => {}
    }
    Ok(())
}

/// The records of a chunk, decompressed; they must come to exactly `size` bytes.
fn decompress(compression: &[u8], data: &[u8], size: usize) -> Result<Vec<u8>, String> {
    use std::io::Read as _;
    let mut out = Vec::with_capacity(size.min(1 << 20));
    let limit = size as u64 + 1;
    let read = match compression {
        b"" => {
            out.extend_from_slice(&data[..data.len().min(size + 1)]);
            Ok(out.len())
        }
        b"zstd" => {
            zstd::stream::read::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(&mut out))
        }
        b"lz4" => lz4::Decoder::new(data).and_then(|d| d.take(limit).read_to_end(&mut out)),
        other => {
            return Err(format!(
                "compression `{}`, expected zstd, lz4 or none",
                String::from_utf8_lossy(other)
            ))
        }
    };
    read.map_err(|e| format!("the chunk does not decompress: {e}"))?;
    if out.len() != size {
        return Err(format!(
            "the chunk declares {size} uncompressed bytes and holds {}",
            if out.len() > size {
                "more".to_string()
            } else {
                out.len().to_string()
            }
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(opcode: u8, body: &[u8]) -> Vec<u8> {
        let mut v = vec![opcode];
        v.extend((body.len() as u64).to_le_bytes());
        v.extend(body);
        v
    }

    fn file(records: &[Vec<u8>]) -> Vec<u8> {
        let mut v = MAGIC.to_vec();
        for r in records {
            v.extend(r);
        }
        v.extend(MAGIC);
        v
    }

    fn s(text: &str) -> Vec<u8> {
        let mut v = (text.len() as u32).to_le_bytes().to_vec();
        v.extend(text.as_bytes());
        v
    }

    #[test]
    fn a_channel_declaring_more_than_it_holds_is_refused_before_any_allocation() {
        let header = rec(0x01, &[s("gr1"), s("test")].concat());
        let mut channel = vec![1, 0, 0, 0];
        channel.extend(s("/cam"));
        channel.extend(s("json"));
        channel.extend(0u32.to_le_bytes());
        let good = file(&[header.clone(), rec(0x04, &channel)]);
        check(&good, &Limits::default()).unwrap();
        // The topic's length says 1.8 GB.
        let mut bad = channel.clone();
        bad[4..8].copy_from_slice(&1_852_702_735u32.to_le_bytes());
        let e = check(
            &file(&[header.clone(), rec(0x04, &bad)]),
            &Limits::default(),
        )
        .unwrap_err();
        assert!(e.contains("`topic` needs 1852702735 bytes"), "{e}");
        // A record longer than the file, and a file without its closing magic.
        let mut long = rec(0x04, &channel);
        long[1..9].copy_from_slice(&u64::MAX.to_le_bytes());
        let e = check(&file(&[header, long]), &Limits::default()).unwrap_err();
        assert!(e.contains("past the end of its file"), "{e}");
        assert!(check(&good[..good.len() - 3], &Limits::default()).is_err());
    }

    /// Every record the `mcap` crate writes passes: schemas, channels with metadata, chunked
    /// messages in each compression, message and chunk indexes, an attachment, metadata,
    /// statistics and the summary offsets.
    #[test]
    fn what_the_mcap_crate_writes_passes() {
        for compression in [
            None,
            Some(mcap::Compression::Zstd),
            Some(mcap::Compression::Lz4),
        ] {
            let mut out = std::io::Cursor::new(Vec::new());
            let mut w = mcap::WriteOptions::new()
                .compression(compression)
                .create(&mut out)
                .unwrap();
            let schema = w.add_schema("s", "jsonschema", b"{}").unwrap();
            let meta = [("k".to_string(), "v".to_string())].into();
            let ch = w.add_channel(schema, "/t", "json", &meta).unwrap();
            for i in 0..50u32 {
                let header = mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: i,
                    log_time: i as u64,
                    publish_time: i as u64,
                };
                w.write_to_known_channel(&header, b"{\"x\": 1}").unwrap();
            }
            w.attach(&mcap::Attachment {
                log_time: 1,
                create_time: 2,
                name: "a".into(),
                media_type: "text/plain".into(),
                data: std::borrow::Cow::Borrowed(b"hello"),
            })
            .unwrap();
            w.write_metadata(&mcap::records::Metadata {
                name: "m".into(),
                metadata: meta.clone(),
            })
            .unwrap();
            w.finish().unwrap();
            drop(w);
            let bytes = out.into_inner();
            check(&bytes, &Limits::default()).unwrap_or_else(|e| panic!("{compression:?}: {e}"));
        }
    }

    #[test]
    fn a_chunk_must_decompress_to_its_declared_size() {
        let inner = rec(0x05, &[0u8; 30]);
        let chunk = |size: u64, compression: &str, data: &[u8]| {
            let mut b = vec![0u8; 16];
            b.extend(size.to_le_bytes());
            b.extend(0u32.to_le_bytes());
            b.extend(s(compression));
            b.extend((data.len() as u64).to_le_bytes());
            b.extend(data);
            file(&[rec(0x06, &b)])
        };
        let z = zstd::encode_all(&inner[..], 3).unwrap();
        check(&chunk(inner.len() as u64, "zstd", &z), &Limits::default()).unwrap();
        check(&chunk(inner.len() as u64, "", &inner), &Limits::default()).unwrap();
        let e = check(&chunk(4 << 30, "zstd", &z), &Limits::default()).unwrap_err();
        assert!(e.contains("more than the limit"), "{e}");
        let e = check(&chunk(1000, "zstd", &z), &Limits::default()).unwrap_err();
        assert!(
            e.contains("declares 1000 uncompressed bytes and holds 39"),
            "{e}"
        );
        let e = check(&chunk(39, "brotli", &z), &Limits::default()).unwrap_err();
        assert!(e.contains("compression `brotli`"), "{e}");
    }
}
