//! Instruction augmentation: new phrasings of the training instructions, drawn per sample.
//!
//! GR-1 asks for tasks in phrasings it never trained on (CALVIN evaluates with
//! `new_playtable_validation.yaml`, whose sentences appear in no training annotation). Pre-trained
//! CLIP carries a known task over to its new phrasing; a small frozen tower
//! ([`crate::TextEncoderInit::BagOfWords`]) maps a sentence to a fixed function of its bag of
//! words, and the policy learns its map from those features to tasks on the few training
//! phrasings alone. A new phrasing (a word dropped, one added, two phrasings blended) then lands
//! where the policy has never been taught anything. [`LanguageAugment`] teaches it there: each
//! training sample's instruction is, with probability `mix`, blended with another phrasing of the
//! same task (the words of both), then each word is dropped with probability `word_dropout`
//! (at least one word stays). Validation samples keep their instruction.
//!
//! Not in the paper, whose CLIP needs none of this; the draw is seeded per sample, so a run is
//! reproducible and resumes with the same instructions.
//!
//! ```
//! use gr1_train::language::{augment_instruction, LanguageAugment, Phrasings};
//! use gr1_data::rng::Rng;
//!
//! let phrasings = Phrasings::new([
//!     ("open_drawer", "open the drawer"),
//!     ("open_drawer", "pull the handle of the drawer"),
//! ]);
//! let aug = LanguageAugment { mix: 1.0, word_dropout: 0.25 };
//! let tok = gr1_encoders::ClipTokenizer::embedded();
//! let mut rng = Rng::new(7);
//! let task = Some("open_drawer");
//! let s = augment_instruction("open the drawer", task, &phrasings, &aug, &tok, &mut rng);
//! // Every word comes from the task's phrasings.
//! assert!(s.split_whitespace().all(|w| "open the drawer pull handle of".contains(w)), "{s}");
//! assert!(!s.is_empty());
//! ```

use std::collections::BTreeMap;
use std::sync::Arc;

use gr1_data::loader::SampleSource;
use gr1_data::rng::Rng;
use gr1_data::Sample;
use gr1_encoders::ClipTokenizer;
use serde::{Deserialize, Serialize};

/// How training instructions are re-phrased (the module docs say why).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LanguageAugment {
    /// Probability, in [0, 1], that an instruction is blended with another phrasing of its task.
    pub mix: f64,
    /// Probability, in [0, 1), that each word of the instruction is dropped.
    pub word_dropout: f64,
}

impl LanguageAugment {
    /// `Err` names the field that is out of range.
    pub fn check(&self) -> Result<(), String> {
        if !(0.0..=1.0).contains(&self.mix) {
            return Err(format!(
                "language_augment.mix is {}, expected a probability in [0, 1]",
                self.mix
            ));
        }
        if !(0.0..1.0).contains(&self.word_dropout) {
            return Err(format!(
                "language_augment.word_dropout is {}, expected a probability in [0, 1)",
                self.word_dropout
            ));
        }
        Ok(())
    }
}

/// The distinct phrasings of each task in the training data; serialised as an object of task
/// name to phrasings (`instructions.json` of a fine-tuning checkpoint).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct Phrasings {
    by_task: BTreeMap<String, Vec<String>>,
}

impl Phrasings {
    /// From `(task, instruction)` pairs, duplicates removed, in first-seen order.
    pub fn new<'a>(pairs: impl IntoIterator<Item = (&'a str, &'a str)>) -> Self {
        let mut by_task: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for (task, text) in pairs {
            let list = by_task.entry(task.to_string()).or_default();
            if !list.iter().any(|t| t == text) {
                list.push(text.to_string());
            }
        }
        Self { by_task }
    }

    /// Whether no task has a phrasing.
    pub fn is_empty(&self) -> bool {
        self.by_task.is_empty()
    }

    /// The phrasings of `task` (empty when unknown).
    pub fn of(&self, task: &str) -> &[String] {
        self.by_task.get(task).map_or(&[], Vec::as_slice)
    }
}

/// `instruction` re-phrased per `aug` with draws from `rng`: blended with a phrasing of `task`
/// drawn from `phrasings` (with probability `aug.mix`; never when the blend would exceed CLIP's
/// 77 tokens), then words dropped. Never empty when `instruction` has a word.
pub fn augment_instruction(
    instruction: &str,
    task: Option<&str>,
    phrasings: &Phrasings,
    aug: &LanguageAugment,
    tokenizer: &ClipTokenizer,
    rng: &mut Rng,
) -> String {
    let mut words: Vec<&str> = instruction.split_whitespace().collect();
    let others = task.map_or(&[][..], |t| phrasings.of(t));
    if !others.is_empty() && rng.unit() < aug.mix {
        let other = &others[rng.below(others.len() as u64) as usize];
        let blend = format!("{instruction} {other}");
        if tokenizer.encode(&blend, false).is_ok() {
            words.extend(other.split_whitespace());
        }
    }
    let kept: Vec<&str> = words
        .iter()
        .copied()
        .filter(|_| rng.unit() >= aug.word_dropout)
        .collect();
    if kept.is_empty() {
        return match words.len() {
            0 => instruction.to_string(),
            n => words[rng.below(n as u64) as usize].to_string(),
        };
    }
    kept.join(" ")
}

/// A training source whose samples' instructions are re-phrased per [`LanguageAugment`], each
/// from its own seeded draw.
pub struct AugmentLanguage {
    inner: Arc<dyn SampleSource>,
    aug: LanguageAugment,
    phrasings: Phrasings,
    tokenizer: ClipTokenizer,
}

impl AugmentLanguage {
    /// Wraps `inner`; `phrasings` are the training data's (those a blend draws from).
    pub fn new(inner: Arc<dyn SampleSource>, aug: LanguageAugment, phrasings: Phrasings) -> Self {
        Self {
            inner,
            aug,
            phrasings,
            tokenizer: ClipTokenizer::embedded(),
        }
    }

    fn apply(&self, mut s: Sample, i: usize, seed: u64) -> Sample {
        // Its own stream: the image draws of the sample stay what they were without it.
        let mut rng = Rng::for_item(seed ^ 0x6c61_6e67_7561_6765, i as u64);
        s.instruction = augment_instruction(
            &s.instruction,
            s.task.as_deref(),
            &self.phrasings,
            &self.aug,
            &self.tokenizer,
            &mut rng,
        );
        s
    }
}

impl SampleSource for AugmentLanguage {
    fn len(&self) -> usize {
        self.inner.len()
    }
    fn load(&self, i: usize, seed: u64) -> gr1_data::Result<Sample> {
        Ok(self.apply(self.inner.load(i, seed)?, i, seed))
    }
    fn load_batch(&self, items: &[(usize, u64)]) -> Vec<gr1_data::Result<Sample>> {
        self.inner
            .load_batch(items)
            .into_iter()
            .zip(items)
            .map(|(r, &(i, seed))| r.map(|s| self.apply(s, i, seed)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tok() -> ClipTokenizer {
        ClipTokenizer::embedded()
    }

    #[test]
    fn no_mix_and_no_dropout_keeps_the_instruction() {
        let p = Phrasings::new([("t", "open the drawer"), ("t", "pull the drawer")]);
        let aug = LanguageAugment {
            mix: 0.0,
            word_dropout: 0.0,
        };
        let tok = tok();
        for seed in 0..20 {
            let s = augment_instruction(
                "open the drawer",
                Some("t"),
                &p,
                &aug,
                &tok,
                &mut Rng::new(seed),
            );
            assert_eq!(s, "open the drawer");
        }
    }

    #[test]
    fn blends_draw_only_from_the_same_task_and_dropout_thins_the_words() {
        let p = Phrasings::new([
            ("open", "open the drawer"),
            ("open", "pull the handle"),
            ("close", "shut cabinet"),
        ]);
        let aug = LanguageAugment {
            mix: 1.0,
            word_dropout: 0.5,
        };
        let mut lengths = Vec::new();
        let tok = tok();
        for seed in 0..400 {
            let s = augment_instruction(
                "open the drawer",
                Some("open"),
                &p,
                &aug,
                &tok,
                &mut Rng::new(seed),
            );
            assert!(!s.is_empty());
            for w in s.split_whitespace() {
                assert!(
                    ["open", "the", "drawer", "pull", "handle"].contains(&w),
                    "{w} in {s}"
                );
            }
            lengths.push(s.split_whitespace().count());
        }
        // 6 words on average before dropout, half of them kept.
        let mean = lengths.iter().sum::<usize>() as f64 / lengths.len() as f64;
        assert!((2.5..3.5).contains(&mean), "mean {mean} words");
        assert!(lengths.iter().any(|&n| n > 3), "no blend kept over 3 words");
    }

    #[test]
    fn a_blend_that_would_pass_77_tokens_is_not_made() {
        let long = vec!["drawer"; 60].join(" ");
        let p = Phrasings::new([("t", long.as_str())]);
        let aug = LanguageAugment {
            mix: 1.0,
            word_dropout: 0.0,
        };
        let s = augment_instruction(&long, Some("t"), &p, &aug, &tok(), &mut Rng::new(1));
        assert_eq!(s, long);
    }

    #[test]
    fn out_of_range_probabilities_are_named() {
        let bad = LanguageAugment {
            mix: 1.5,
            word_dropout: 0.0,
        };
        assert!(bad.check().unwrap_err().contains("language_augment.mix"));
        let bad = LanguageAugment {
            mix: 0.5,
            word_dropout: 1.0,
        };
        assert!(bad.check().unwrap_err().contains("word_dropout"));
    }
}
