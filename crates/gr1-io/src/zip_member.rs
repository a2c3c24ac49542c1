//! One member of a zip archive (a `.pt` checkpoint, an `.npz` array file), read whole with its
//! declared size checked against a limit before anything is allocated and its CRC-32 verified.

use std::io::Read as _;

/// Why a member could not be read.
#[derive(Debug)]
pub enum MemberError {
    /// The archive has no member of that name.
    Missing,
    /// The member declares more bytes than the limit.
    TooLarge {
        /// Its declared uncompressed size.
        declared: u64,
        /// The limit.
        limit: u64,
    },
    /// Decompression failed, or the member holds other than the declared bytes.
    Damaged(String),
    /// The bytes do not match the member's CRC-32.
    Checksum {
        /// The CRC the archive records.
        expected: u32,
        /// The CRC of the bytes read.
        found: u32,
    },
}

impl std::fmt::Display for MemberError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Missing => write!(f, "missing from the archive"),
            Self::TooLarge { declared, limit } => write!(
                f,
                "declares {declared} bytes, more than the limit of {limit} bytes"
            ),
            Self::Damaged(m) => write!(f, "cannot be read: {m}"),
            Self::Checksum { expected, found } => write!(
                f,
                "fails its CRC-32 check (recorded {expected:08x}, read {found:08x}): the file is \
                 damaged"
            ),
        }
    }
}

impl std::error::Error for MemberError {}

/// The bytes of member `name` of `archive`: refused when it declares more than `limit` bytes,
/// when it decompresses to other than its declared size, and when its CRC-32 does not match.
pub fn read_member<R: std::io::Read + std::io::Seek>(
    archive: &mut zip::ZipArchive<R>,
    name: &str,
    limit: u64,
) -> Result<Vec<u8>, MemberError> {
    let mut entry = archive.by_name(name).map_err(|e| match e {
        zip::result::ZipError::FileNotFound => MemberError::Missing,
        other => MemberError::Damaged(other.to_string()),
    })?;
    let declared = entry.size();
    if declared > limit {
        return Err(MemberError::TooLarge { declared, limit });
    }
    let expected = entry.crc32();
    // The buffer grows with the bytes that really come out (at most one more than declared),
    // so a member that declares a gigabyte over a few compressed bytes costs a few bytes.
    let mut bytes = Vec::with_capacity((declared as usize).min(1 << 20));
    (&mut entry)
        .take(declared.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| {
            // The zip crate checks the CRC itself when the member ends: say which bytes failed.
            let found = crc32fast::hash(&bytes);
            if bytes.len() as u64 == declared && found != expected {
                MemberError::Checksum { expected, found }
            } else {
                MemberError::Damaged(e.to_string())
            }
        })?;
    match (bytes.len() as u64).cmp(&declared) {
        std::cmp::Ordering::Less => {
            return Err(MemberError::Damaged(format!(
                "{} bytes, fewer than the {declared} declared",
                bytes.len()
            )))
        }
        std::cmp::Ordering::Greater => {
            return Err(MemberError::Damaged(format!(
                "more bytes than the {declared} declared"
            )))
        }
        std::cmp::Ordering::Equal => {}
    }
    let found = crc32fast::hash(&bytes);
    if found != expected {
        return Err(MemberError::Checksum { expected, found });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write as _;

    fn archive(stored: bool, payload: &[u8]) -> Vec<u8> {
        let mut buf = std::io::Cursor::new(Vec::new());
        {
            let mut w = zip::ZipWriter::new(&mut buf);
            let method = if stored {
                zip::CompressionMethod::Stored
            } else {
                zip::CompressionMethod::Deflated
            };
            let opts = zip::write::SimpleFileOptions::default().compression_method(method);
            w.start_file("a/data/0", opts).unwrap();
            w.write_all(payload).unwrap();
            w.finish().unwrap();
        }
        buf.into_inner()
    }

    fn open(bytes: Vec<u8>) -> zip::ZipArchive<std::io::Cursor<Vec<u8>>> {
        zip::ZipArchive::new(std::io::Cursor::new(bytes)).unwrap()
    }

    #[test]
    fn reads_members_and_refuses_flipped_bits_missing_and_oversized_ones() {
        let payload: Vec<u8> = (0..4000u32).map(|i| (i * 7 % 251) as u8).collect();
        for stored in [true, false] {
            let bytes = archive(stored, &payload);
            assert_eq!(
                read_member(&mut open(bytes.clone()), "a/data/0", 1 << 20).unwrap(),
                payload
            );
            assert!(matches!(
                read_member(&mut open(bytes.clone()), "a/data/1", 1 << 20),
                Err(MemberError::Missing)
            ));
            assert!(matches!(
                read_member(&mut open(bytes.clone()), "a/data/0", 100),
                Err(MemberError::TooLarge {
                    declared: 4000,
                    limit: 100
                })
            ));
            if stored {
                // One flipped bit in the stored payload: the CRC says so.
                let at = bytes
                    .windows(4)
                    .position(|w| w == &payload[100..104])
                    .unwrap();
                let mut bad = bytes.clone();
                bad[at] ^= 0x10;
                let err = read_member(&mut open(bad), "a/data/0", 1 << 20).unwrap_err();
                assert!(matches!(err, MemberError::Checksum { .. }), "{err}");
                assert!(
                    err.to_string().contains("CRC") || err.to_string().contains("checksum"),
                    "{err}"
                );
            }
        }
    }
}
