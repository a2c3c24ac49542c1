//! A pickle stream checked before a decoder builds it.
//!
//! The decoders gr1 uses (serde-pickle for CALVIN's annotations, candle's pickle VM for `.pt`
//! files) build values recursively and copy what a memo reference points at, so a small
//! hostile file can overflow the stack (100k nested lists) or grow exponentially (a list that
//! holds its own memo entry twice, 40 times over). [`check`] runs the pickle machine over the
//! opcodes without building anything: each stack item is only its nesting depth and the number
//! of objects it stands for (a memo reference copies that number, as the decoders copy the
//! value; a string or bytes counts one object per 64 bytes besides itself). It refuses a stream nested deeper than [`Limits::max_depth`], one that would build
//! more than [`Limits::max_objects`] objects, a declared length past the end of the stream, an
//! unknown opcode, a memo reference to nothing, and a stream that does not end with STOP.

use std::collections::HashMap;

use crate::Limits;

/// Why a pickle stream was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickleError {
    /// Byte offset of the opcode.
    pub offset: usize,
    /// What is wrong.
    pub message: String,
}

impl std::fmt::Display for PickleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "pickle byte {}: {}", self.offset, self.message)
    }
}

impl std::error::Error for PickleError {}

/// What a checked stream builds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PickleStats {
    /// The deepest nesting of containers.
    pub depth: usize,
    /// Objects built, memo copies included.
    pub objects: u64,
}

#[derive(Debug, Clone, Copy)]
enum Item {
    Mark,
    Value { depth: usize, objects: u64 },
}

const SCALAR: Item = Item::Value {
    depth: 0,
    objects: 1,
};

/// A string or bytes of `n` bytes: one object, and one more for every 64 bytes it holds, so
/// that memo copies of a large string count by its size.
fn sized(n: usize) -> Item {
    Item::Value {
        depth: 0,
        objects: 1 + n as u64 / 64,
    }
}

struct Machine<'a> {
    bytes: &'a [u8],
    at: usize,
    op_at: usize,
    stack: Vec<Item>,
    /// Marks on the stack: a decoder keeps a stack per open mark (serde-pickle allocates
    /// each with room for 128 values), so they are bounded like nesting.
    open_marks: usize,
    memo: HashMap<u64, (usize, u64)>,
    limits: Limits,
    stats: PickleStats,
}

impl<'a> Machine<'a> {
    fn fail<T>(&self, message: impl Into<String>) -> Result<T, PickleError> {
        Err(PickleError {
            offset: self.op_at,
            message: message.into(),
        })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        match self.at.checked_add(n).filter(|&e| e <= self.bytes.len()) {
            Some(end) => {
                let s = &self.bytes[self.at..end];
                self.at = end;
                Ok(s)
            }
            None => self.fail(format!(
                "declares {n} bytes, {} remain in the stream",
                self.bytes.len() - self.at
            )),
        }
    }

    fn uint(&mut self, n: usize) -> Result<u64, PickleError> {
        let b = self.take(n)?;
        Ok(b.iter().rev().fold(0u64, |v, &x| (v << 8) | x as u64))
    }

    fn line(&mut self) -> Result<&'a [u8], PickleError> {
        match self.bytes[self.at..].iter().position(|&b| b == b'\n') {
            Some(i) => {
                let s = &self.bytes[self.at..self.at + i];
                self.at += i + 1;
                Ok(s)
            }
            None => self.fail("a text argument without its newline"),
        }
    }

    /// The decimal number on a text argument's line (the memo keys of PUT and GET).
    fn decimal_line(&mut self, op: &str) -> Result<u64, PickleError> {
        let line = self.line()?;
        parse_decimal(line).ok_or_else(|| PickleError {
            offset: self.op_at,
            message: format!("a {op} without a number"),
        })
    }

    fn push(&mut self, item: Item) -> Result<(), PickleError> {
        if let Item::Value { depth, objects } = item {
            self.stats.depth = self.stats.depth.max(depth);
            self.stats.objects = self.stats.objects.max(objects);
            if depth > self.limits.max_depth {
                return self.fail(format!(
                    "containers nested {depth} deep, more than the limit of {}",
                    self.limits.max_depth
                ));
            }
            if objects > self.limits.max_objects {
                return self.fail(format!(
                    "builds {objects} objects (memo references copy what they point at), more \
                     than the limit of {}",
                    self.limits.max_objects
                ));
            }
        }
        self.stack.push(item);
        Ok(())
    }

    fn pop(&mut self) -> Result<(usize, u64), PickleError> {
        match self.stack.pop() {
            Some(Item::Value { depth, objects }) => Ok((depth, objects)),
            Some(Item::Mark) => self.fail("an operand where a mark is"),
            None => self.fail("pops an empty stack"),
        }
    }

    /// The items above the topmost mark, and the mark, popped: (deepest, objects).
    fn pop_mark(&mut self) -> Result<(usize, u64), PickleError> {
        let (mut depth, mut objects) = (0usize, 0u64);
        loop {
            match self.stack.pop() {
                Some(Item::Mark) => {
                    self.open_marks -= 1;
                    return Ok((depth, objects));
                }
                Some(Item::Value {
                    depth: d,
                    objects: o,
                }) => {
                    depth = depth.max(d);
                    objects = objects.saturating_add(o);
                }
                None => return self.fail("no mark on the stack"),
            }
        }
    }

    /// A new container holding items of `depth` and `objects`.
    fn container(&mut self, depth: usize, objects: u64) -> Result<(), PickleError> {
        self.push(Item::Value {
            depth: depth + 1,
            objects: objects.saturating_add(1),
        })
    }

    /// Items of `depth` and `objects` added into the container on top of the stack.
    fn add_to_top(&mut self, depth: usize, objects: u64) -> Result<(), PickleError> {
        let (d, o) = self.pop()?;
        self.push(Item::Value {
            depth: d.max(depth + 1),
            objects: o.saturating_add(objects),
        })
    }

    fn memo_put(&mut self, key: u64) -> Result<(), PickleError> {
        match self.stack.last() {
            Some(Item::Value { depth, objects }) => {
                self.memo.insert(key, (*depth, *objects));
                Ok(())
            }
            _ => self.fail("memoizes nothing"),
        }
    }

    fn memo_get(&mut self, key: u64) -> Result<(), PickleError> {
        match self.memo.get(&key).copied() {
            Some((depth, objects)) => self.push(Item::Value { depth, objects }),
            None => self.fail(format!("refers to memo entry {key}, which does not exist")),
        }
    }

    fn run(mut self) -> Result<PickleStats, PickleError> {
        while self.at < self.bytes.len() {
            self.op_at = self.at;
            let op = self.bytes[self.at];
            self.at += 1;
            match op {
                b'.' => return Ok(self.stats),
                b'(' => {
                    self.open_marks += 1;
                    if self.open_marks > self.limits.max_depth {
                        return self.fail(format!(
                            "opens more than {} marks at once (the limit on nesting)",
                            self.limits.max_depth
                        ));
                    }
                    self.stack.push(Item::Mark)
                }
                0x80 => {
                    self.take(1)?;
                }
                0x95 => {
                    self.take(8)?;
                }
                // Scalars with fixed-size arguments.
                b'N' | 0x88 | 0x89 => self.push(SCALAR)?,
                b'K' => {
                    self.take(1)?;
                    self.push(SCALAR)?
                }
                b'M' => {
                    self.take(2)?;
                    self.push(SCALAR)?
                }
                b'J' => {
                    self.take(4)?;
                    self.push(SCALAR)?
                }
                b'G' => {
                    self.take(8)?;
                    self.push(SCALAR)?
                }
                0x82 => {
                    self.take(1)?;
                    self.push(SCALAR)?
                }
                0x83 => {
                    self.take(2)?;
                    self.push(SCALAR)?
                }
                0x84 => {
                    self.take(4)?;
                    self.push(SCALAR)?
                }
                // Scalars with a declared length.
                0x8a | b'U' | b'C' | 0x8c => {
                    let n = self.uint(1)? as usize;
                    self.take(n)?;
                    self.push(sized(n))?
                }
                0x8b | b'T' | b'X' | b'B' => {
                    let n = self.uint(4)? as usize;
                    self.take(n)?;
                    self.push(sized(n))?
                }
                0x8d | 0x8e | 0x96 => {
                    let n = self.uint(8)?;
                    let n = usize::try_from(n).unwrap_or(usize::MAX);
                    self.take(n)?;
                    self.push(sized(n))?
                }
                // Scalars with a text argument.
                b'F' | b'I' | b'L' | b'S' | b'V' | b'P' => {
                    self.line()?;
                    self.push(SCALAR)?
                }
                b'c' => {
                    self.line()?;
                    self.line()?;
                    self.push(SCALAR)?
                }
                0x97 => self.push(SCALAR)?,
                0x98 => {
                    self.pop()?;
                    self.push(SCALAR)?
                }
                // Empty containers.
                b']' | b'}' | b')' | 0x8f => self.push(Item::Value {
                    depth: 1,
                    objects: 1,
                })?,
                // Containers from the items above a mark.
                b'l' | b'd' | b't' | 0x91 => {
                    let (d, o) = self.pop_mark()?;
                    self.container(d, o)?
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let (mut d, mut o) = (0, 0u64);
                    for _ in 0..n {
                        let (di, oi) = self.pop()?;
                        d = d.max(di);
                        o = o.saturating_add(oi);
                    }
                    self.container(d, o)?
                }
                // Items added into the container below them.
                b'a' => {
                    let (d, o) = self.pop()?;
                    self.add_to_top(d, o)?
                }
                b's' => {
                    let (dv, ov) = self.pop()?;
                    let (dk, ok) = self.pop()?;
                    self.add_to_top(dv.max(dk), ov.saturating_add(ok))?
                }
                b'e' | b'u' | 0x90 => {
                    let (d, o) = self.pop_mark()?;
                    self.add_to_top(d, o)?
                }
                b'b' => {
                    let (d, o) = self.pop()?;
                    self.add_to_top(d, o)?
                }
                // Calls: a callable and its arguments make one object.
                b'R' | 0x81 | 0x93 => {
                    let (d1, o1) = self.pop()?;
                    let (d2, o2) = self.pop()?;
                    self.container(d1.max(d2), o1.saturating_add(o2))?
                }
                0x92 => {
                    let (mut d, mut o) = (0, 0u64);
                    for _ in 0..3 {
                        let (di, oi) = self.pop()?;
                        d = d.max(di);
                        o = o.saturating_add(oi);
                    }
                    self.container(d, o)?
                }
                b'Q' => {
                    let (d, o) = self.pop()?;
                    self.container(d, o)?
                }
                b'o' => {
                    let (d, o) = self.pop_mark()?;
                    self.container(d, o)?
                }
                b'i' => {
                    self.line()?;
                    self.line()?;
                    let (d, o) = self.pop_mark()?;
                    self.container(d, o)?
                }
                // Stack manipulation.
                b'0' => {
                    if let Some(Item::Mark) = self.stack.pop() {
                        self.open_marks -= 1;
                    }
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => match self.stack.last().copied() {
                    Some(item @ Item::Value { .. }) => self.push(item)?,
                    _ => return self.fail("duplicates nothing"),
                },
                // The memo.
                b'p' => {
                    let key = self.decimal_line("PUT")?;
                    self.memo_put(key)?
                }
                b'q' => {
                    let key = self.uint(1)?;
                    self.memo_put(key)?
                }
                b'r' => {
                    let key = self.uint(4)?;
                    self.memo_put(key)?
                }
                0x94 => {
                    let key = self.memo.len() as u64;
                    self.memo_put(key)?
                }
                b'g' => {
                    let key = self.decimal_line("GET")?;
                    self.memo_get(key)?
                }
                b'h' => {
                    let key = self.uint(1)?;
                    self.memo_get(key)?
                }
                b'j' => {
                    let key = self.uint(4)?;
                    self.memo_get(key)?
                }
                other => return self.fail(format!("unknown opcode 0x{other:02x}")),
            }
        }
        self.op_at = self.at;
        self.fail("the stream ends without STOP")
    }
}

fn parse_decimal(line: &[u8]) -> Option<u64> {
    std::str::from_utf8(line).ok()?.trim().parse().ok()
}

/// Checks the pickle stream `bytes` against `limits` without building it.
pub fn check(bytes: &[u8], limits: &Limits) -> Result<PickleStats, PickleError> {
    Machine {
        bytes,
        at: 0,
        op_at: 0,
        stack: Vec::new(),
        open_marks: 0,
        memo: HashMap::new(),
        limits: *limits,
        stats: PickleStats {
            depth: 0,
            objects: 0,
        },
    }
    .run()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> Limits {
        Limits::default()
    }

    /// `{'a': [1, (2, 3)], 'b': 'x'}` as protocol 2 writes it, with memo puts.
    const SMALL: &[u8] = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01K\x02K\x03\x86q\x03eX\x01\x00\x00\x00bq\x04X\x01\x00\x00\x00xq\x05u.";

    #[test]
    fn a_small_dict_passes_with_its_depth() {
        let stats = check(SMALL, &limits()).unwrap();
        assert_eq!(stats.depth, 3, "dict > list > tuple");
        assert!(stats.objects >= 7, "{stats:?}");
    }

    #[test]
    fn deep_nesting_is_refused() {
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b']', 300));
        p.extend(std::iter::repeat_n(b'a', 299));
        p.push(b'.');
        let err = check(&p, &limits()).unwrap_err();
        assert!(err.message.contains("nested 201 deep"), "{err}");
        // Within the limit it passes.
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b']', 150));
        p.extend(std::iter::repeat_n(b'a', 149));
        p.push(b'.');
        assert_eq!(check(&p, &limits()).unwrap().depth, 150);
    }

    /// serde-pickle keeps a stack with room for 128 values per open mark: two million marks
    /// in a 2 MB file took 3 GB. Open marks are bounded like nesting.
    #[test]
    fn marks_left_open_are_bounded_like_nesting() {
        let mut p = vec![0x80, 2];
        p.extend(std::iter::repeat_n(b'(', 100_000));
        p.push(b'N');
        p.push(b'.');
        let err = check(&p, &limits()).unwrap_err();
        assert!(err.message.contains("more than 200 marks"), "{err}");
        // Marks that close as they go are fine, however many.
        let mut p = vec![0x80, 2, b']'];
        for _ in 0..10_000 {
            p.extend(b"(K\x01e");
        }
        p.push(b'.');
        check(&p, &limits()).unwrap();
    }

    /// A string's memo copies count by its size: 5000 copies of a 60 kB string (300 MB
    /// decoded) are refused, 2000 pass.
    #[test]
    fn memo_copies_of_a_large_string_count_by_its_size() {
        let copies = |n: usize| {
            let mut p = vec![0x80, 2, b']', b'X'];
            p.extend(60_000u32.to_le_bytes());
            p.extend(std::iter::repeat_n(b'a', 60_000));
            p.extend(b"q\x00(");
            p.extend(std::iter::repeat_n(&b"h\x00"[..], n).flatten());
            p.extend(b"e0.");
            check(&p, &limits())
        };
        let stats = copies(2000).unwrap();
        assert!(stats.objects > 2000 * 900, "{stats:?}");
        let err = copies(5000).unwrap_err();
        assert!(err.message.contains("more than the limit"), "{err}");
    }

    #[test]
    fn memo_reuse_that_grows_exponentially_is_refused() {
        // x = []; 40 times: x = [x, x] through the memo.
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for i in 0..40u8 {
            p.extend([b'(', b'h', i, b'h', i, b'l', b'q', i + 1]);
        }
        p.push(b'.');
        let err = check(&p, &limits()).unwrap_err();
        assert!(err.message.contains("objects"), "{err}");
    }

    #[test]
    fn declared_lengths_past_the_end_and_bad_streams_are_refused() {
        let huge = [
            0x80, 4, 0x8e, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x7f, b'.',
        ];
        assert!(check(&huge, &limits())
            .unwrap_err()
            .message
            .contains("remain in the stream"));
        assert!(check(b"\x80\x02]", &limits())
            .unwrap_err()
            .message
            .contains("without STOP"));
        assert!(check(b"\x80\x02h\x07.", &limits())
            .unwrap_err()
            .message
            .contains("memo entry 7"));
        assert!(check(b"\x80\x02\xff.", &limits())
            .unwrap_err()
            .message
            .contains("unknown opcode"));
        assert!(
            check(b"\x80\x02a.", &limits()).is_err(),
            "APPEND on an empty stack"
        );
    }
}
