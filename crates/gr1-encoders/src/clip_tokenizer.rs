//! OpenAI CLIP's `clip.tokenize`, on the `tokenizers` crate.
//!
//! openai/CLIP@d05afc4:clip/clip.py and simple_tokenizer.py: clean the text (ftfy, `html.unescape`
//! twice, strip, collapse whitespace, lowercase), byte-level BPE with `</w>` word ends, then
//! `[<|startoftext|> 49406] + ids + [<|endoftext|> 49407]`, zero-padded to 77. A text longer than
//! 77 tokens is an error, or with `truncate` is cut to 77 with the last id forced to 49407.
//!
//! The vocabulary is the hub repo's `tokenizer.json` (`openai/clip-vit-base-patch32`), whose
//! normaliser applies NFC, whitespace collapsing and lowercasing; the HTML unescaping is done
//! here. Not reproduced: ftfy's repair of mis-decoded text (mojibake); for clean UTF-8 input,
//! as robot instructions are, the ids equal OpenAI's (tested on the recorded cases).

use tokenizers::Tokenizer;

/// `<|startoftext|>`.
pub const SOT: u32 = 49406;
/// `<|endoftext|>`.
pub const EOT: u32 = 49407;
/// CLIP's context length.
pub const CONTEXT_LENGTH: usize = 77;

const EMBEDDED: &[u8] = include_bytes!("../assets/clip-tokenizer/tokenizer.json");

/// Errors of [`ClipTokenizer`].
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    /// The vocabulary file could not be read.
    #[error("{source_name}: not a tokenizers tokenizer.json: {message}")]
    Load {
        /// Where the vocabulary came from.
        source_name: String,
        /// What went wrong.
        message: String,
    },
    /// The vocabulary lacks CLIP's special tokens.
    #[error("{source_name}: `{token}` is not id {expected} (this is not CLIP's vocabulary)")]
    NotClip {
        /// Where the vocabulary came from.
        source_name: String,
        /// The special token.
        token: &'static str,
        /// Its CLIP id.
        expected: u32,
    },
    /// The instruction has more tokens than the context.
    #[error("instruction {text:?} has {tokens} tokens, more than the context length {max} (shorten it or truncate)")]
    TooLong {
        /// The instruction.
        text: String,
        /// Its token count including start and end.
        tokens: usize,
        /// The context length.
        max: usize,
    },
    /// Tokenisation failed.
    #[error("cannot tokenize {text:?}: {message}")]
    Encode {
        /// The instruction.
        text: String,
        /// What went wrong.
        message: String,
    },
}

/// CLIP's tokenizer with OpenAI's padding, length and cleaning rules.
pub struct ClipTokenizer {
    inner: Tokenizer,
    source: String,
}

impl std::fmt::Debug for ClipTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClipTokenizer")
            .field("source", &self.source)
            .finish()
    }
}

impl ClipTokenizer {
    /// The vocabulary compiled into gr1 (OpenAI CLIP's, in the hub's `tokenizer.json` layout).
    pub fn embedded() -> Self {
        Self::from_bytes(EMBEDDED, "<embedded CLIP tokenizer>")
            .expect("the embedded tokenizer is valid")
    }

    /// A `tokenizer.json`, e.g. from a hub snapshot; `source` names it in errors.
    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Self, TokenizerError> {
        let mut inner = Tokenizer::from_bytes(bytes).map_err(|e| TokenizerError::Load {
            source_name: source.to_string(),
            message: e.to_string(),
        })?;
        // Padding and truncation are applied here, OpenAI's way, whatever the file says.
        inner.with_padding(None);
        inner
            .with_truncation(None)
            .map_err(|e| TokenizerError::Load {
                source_name: source.to_string(),
                message: e.to_string(),
            })?;
        for (token, expected) in [("<|startoftext|>", SOT), ("<|endoftext|>", EOT)] {
            if inner.token_to_id(token) != Some(expected) {
                return Err(TokenizerError::NotClip {
                    source_name: source.to_string(),
                    token,
                    expected,
                });
            }
        }
        Ok(Self {
            inner,
            source: source.to_string(),
        })
    }

    /// Where the vocabulary came from.
    pub fn source(&self) -> &str {
        &self.source
    }

    /// `clip.tokenize(text, truncate=truncate)[0]`: 77 ids.
    pub fn encode(&self, text: &str, truncate: bool) -> Result<Vec<u32>, TokenizerError> {
        let cleaned = clean_text(text);
        let enc =
            self.inner
                .encode(cleaned.as_str(), true)
                .map_err(|e| TokenizerError::Encode {
                    text: text.to_string(),
                    message: e.to_string(),
                })?;
        let mut ids = enc.get_ids().to_vec();
        if ids.first() != Some(&SOT) || ids.last() != Some(&EOT) {
            return Err(TokenizerError::Encode {
                text: text.to_string(),
                message: "the tokenizer does not add <|startoftext|> and <|endoftext|>".into(),
            });
        }
        if ids.len() > CONTEXT_LENGTH {
            if !truncate {
                return Err(TokenizerError::TooLong {
                    text: text.to_string(),
                    tokens: ids.len(),
                    max: CONTEXT_LENGTH,
                });
            }
            ids.truncate(CONTEXT_LENGTH);
            ids[CONTEXT_LENGTH - 1] = EOT;
        }
        ids.resize(CONTEXT_LENGTH, 0);
        Ok(ids)
    }
}

/// OpenAI's `basic_clean` + `whitespace_clean` without ftfy: HTML entities unescaped twice,
/// whitespace runs collapsed to one space, ends stripped. (Lowercasing and NFC are done by the
/// tokenizer's normaliser.)
pub fn clean_text(text: &str) -> String {
    let text = html_unescape(&html_unescape(text));
    text.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Python's `html.unescape` for numeric references and the common named entities.
pub fn html_unescape(text: &str) -> String {
    const NAMED: &[(&str, char)] = &[
        ("amp", '&'),
        ("lt", '<'),
        ("gt", '>'),
        ("quot", '"'),
        ("apos", '\''),
        ("nbsp", '\u{a0}'),
        ("ndash", '\u{2013}'),
        ("mdash", '\u{2014}'),
        ("lsquo", '\u{2018}'),
        ("rsquo", '\u{2019}'),
        ("ldquo", '\u{201c}'),
        ("rdquo", '\u{201d}'),
        ("hellip", '\u{2026}'),
        ("deg", '\u{b0}'),
        ("times", '\u{d7}'),
    ];
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(pos) = rest.find('&') {
        out.push_str(&rest[..pos]);
        rest = &rest[pos..];
        let end = rest[1..].find(';').map(|i| i + 1).filter(|&i| i <= 32);
        let decoded = end.and_then(|end| {
            let name = &rest[1..end];
            let c = if let Some(num) = name.strip_prefix('#') {
                let (digits, radix) = match num.strip_prefix(['x', 'X']) {
                    Some(hex) => (hex, 16),
                    None => (num, 10),
                };
                u32::from_str_radix(digits, radix)
                    .ok()
                    .and_then(char::from_u32)
            } else {
                NAMED.iter().find(|(n, _)| *n == name).map(|(_, c)| *c)
            };
            c.map(|c| (c, end + 1))
        });
        match decoded {
            Some((c, len)) => {
                out.push(c);
                rest = &rest[len..];
            }
            None => {
                out.push('&');
                rest = &rest[1..];
            }
        }
    }
    out.push_str(rest);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleaning_follows_openai() {
        assert_eq!(clean_text("  open\tthe\n\ndrawer  "), "open the drawer");
        assert_eq!(
            html_unescape("a &amp;amp; b &#39;c&#x27; &bogus; &"),
            "a &amp; b 'c' &bogus; &"
        );
        assert_eq!(clean_text("a &amp;amp; b"), "a & b");
    }

    #[test]
    fn long_instructions_error_or_truncate() {
        let tok = ClipTokenizer::embedded();
        let long = "open the drawer ".repeat(30);
        let e = tok.encode(&long, false).unwrap_err();
        assert!(
            matches!(
                e,
                TokenizerError::TooLong {
                    tokens: 92,
                    max: 77,
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("more than the context length 77"));
        let ids = tok.encode(&long, true).unwrap();
        assert_eq!(ids.len(), 77);
        assert_eq!(ids[0], SOT);
        assert_eq!(ids[76], EOT);
        assert!(ids.iter().all(|&i| i != 0));
        // Exactly 77 tokens (75 words) fit.
        let fits = "drawer ".repeat(75);
        assert_eq!(tok.encode(&fits, false).unwrap()[76], EOT);
    }

    #[test]
    fn a_non_clip_vocabulary_is_rejected() {
        let e = ClipTokenizer::from_bytes(b"{}", "x.json")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("x.json: not a tokenizers tokenizer.json"),
            "{e}"
        );
    }
}
