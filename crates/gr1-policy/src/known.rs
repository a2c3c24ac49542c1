//! Known instructions: a request in a phrasing the policy never trained on is read as the
//! training phrasing nearest to it, in the policy's own language-token space.
//!
//! With pre-trained CLIP, GR-1 reads a new phrasing of a known task near the known ones. A
//! small tower without pre-trained weights (the demo's and the CALVIN recipe's frozen bag of
//! words) places it near them too, but the policy has only learnt what the training phrasings'
//! exact features mean, and reads a new one at random in between (docs/CALVIN.md measures it).
//! [`KnownInstructions`] holds the training phrasings and their language tokens
//! (`embed_lang` of the text feature, what the trunk reads); [`KnownInstructions::nearest`]
//! returns the one whose token lies nearest (Euclidean) to the request's. The request is never
//! changed when it is itself a known phrasing. Nothing else is learnt or read: the choice uses
//! the model's own encoder and the training data's phrasings only.
//!
//! ```
//! use candle_core::Device;
//! use gr1_encoders::ClipTokenizer;
//! use gr1_model::{build_model, Gr1Config, Kernels, WeightStore};
//! use gr1_policy::known::KnownInstructions;
//!
//! let (model, _) = build_model(&Gr1Config::tiny(), &WeightStore::zeros(), &Device::Cpu, Kernels::FAST)?;
//! let tok = ClipTokenizer::embedded();
//! let known = KnownInstructions::new(&model, &tok, vec!["open the drawer".into()])?;
//! let snap = known.nearest(&model, &tok, "open the drawer")?;
//! assert_eq!(snap.text, "open the drawer");
//! assert!(snap.exact);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::Path;

use candle_core::{Device, Tensor};
use gr1_encoders::ClipTokenizer;
use gr1_model::Gr1;

use crate::policy::PolicyError;

/// The training phrasings a policy reads requests as, with their language tokens.
#[derive(Debug, Clone)]
pub struct KnownInstructions {
    texts: Vec<String>,
    /// `(n, hidden)` language tokens of `texts`.
    tokens: Tensor,
}

/// The known phrasing a request is read as.
#[derive(Debug, Clone, PartialEq)]
pub struct Snap {
    /// The known phrasing.
    pub text: String,
    /// Euclidean distance between the request's language token and the phrasing's.
    pub distance: f32,
    /// Whether the request was the phrasing itself.
    pub exact: bool,
}

fn language_tokens(
    model: &Gr1,
    tokenizer: &ClipTokenizer,
    texts: &[String],
) -> Result<Tensor, PolicyError> {
    let device: Device = model.core.transformer.wte().device().clone();
    let mut ids = Vec::with_capacity(texts.len() * 77);
    for t in texts {
        ids.extend(tokenizer.encode(t, false)?);
    }
    let ids = Tensor::from_vec(ids, (texts.len(), 77), &device)?;
    let feat = model.encoders.encode_language(&ids)?;
    Ok(model.core.embed_language(&feat)?.flatten_from(1)?)
}

impl KnownInstructions {
    /// The phrasings `texts` (duplicates removed), encoded by `model`, the model that
    /// [`Self::nearest`] and the policy are then given. Errors on an empty list or a phrasing
    /// that does not tokenize.
    pub fn new(
        model: &Gr1,
        tokenizer: &ClipTokenizer,
        texts: Vec<String>,
    ) -> Result<Self, PolicyError> {
        let mut unique: Vec<String> = Vec::with_capacity(texts.len());
        for t in texts {
            if !unique.contains(&t) {
                unique.push(t);
            }
        }
        if unique.is_empty() {
            return Err(PolicyError::KnownInstructions("the list is empty".into()));
        }
        let tokens = language_tokens(model, tokenizer, &unique)?;
        Ok(Self {
            texts: unique,
            tokens,
        })
    }

    /// The phrasings.
    pub fn texts(&self) -> &[String] {
        &self.texts
    }

    /// The known phrasing `instruction` is read as: itself when known, else the nearest.
    pub fn nearest(
        &self,
        model: &Gr1,
        tokenizer: &ClipTokenizer,
        instruction: &str,
    ) -> Result<Snap, PolicyError> {
        if self.texts.iter().any(|t| t == instruction) {
            return Ok(Snap {
                text: instruction.to_string(),
                distance: 0.0,
                exact: true,
            });
        }
        let q = language_tokens(model, tokenizer, &[instruction.to_string()])?;
        let d2: Vec<f32> = self.tokens.broadcast_sub(&q)?.sqr()?.sum(1)?.to_vec1()?;
        let (i, best) = d2
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("the list is not empty");
        Ok(Snap {
            text: self.texts[i].clone(),
            distance: best.max(0.0).sqrt(),
            exact: false,
        })
    }
}

/// Reads a known-instructions file: a JSON list of phrasings, or an object of task name to a
/// list of phrasings (what `gr1 finetune` writes to `instructions.json` in each checkpoint).
/// Errors name the file and what was expected.
pub fn read_known_instructions(path: &Path) -> Result<Vec<String>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{} is not JSON: {e}", path.display()))?;
    let bad = |what: &str| {
        format!(
            "{}: {what}; expected a list of phrasings or an object of task name to a list of \
             phrasings",
            path.display()
        )
    };
    let strings = |v: &serde_json::Value, at: &str| -> Result<Vec<String>, String> {
        v.as_array()
            .ok_or_else(|| bad(&format!("{at} is not a list")))?
            .iter()
            .enumerate()
            .map(|(i, s)| match s.as_str() {
                Some(s) if !s.trim().is_empty() => Ok(s.to_string()),
                _ => Err(bad(&format!("{at}[{i}] is not a non-empty string"))),
            })
            .collect()
    };
    let texts = match &value {
        serde_json::Value::Object(m) => {
            let mut all = Vec::new();
            for (task, v) in m {
                all.extend(strings(v, &format!("`{task}`"))?);
            }
            all
        }
        v => strings(v, "the file")?,
    };
    if texts.is_empty() {
        return Err(bad("no phrasing"));
    }
    Ok(texts)
}
