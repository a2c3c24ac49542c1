//! Where robot frames come from: a CALVIN split folder or a folder of MCAP robot logs. Both
//! give episodes, language-annotated segments and decoded frames through [`FrameSource`], so
//! windowing, batching and statistics are shared.

use std::path::Path;

use crate::calvin::{CalvinSplit, RawFrame};
use crate::error::Result;
use crate::lang_ann::Segment;

/// A source of robot episodes.
pub trait FrameSource: Sync + Send {
    /// The folder or file it reads, for messages.
    fn location(&self) -> &Path;
    /// `(start, end)` of every episode, inclusive global frame indices.
    fn episodes(&self) -> &[(u64, u64)];
    /// The language-annotated segments.
    fn segments(&self) -> &[Segment];
    /// Decodes frame `index`.
    fn read_frame(&self, index: u64) -> Result<RawFrame>;
    /// The file (and position) of frame `index`, for messages.
    fn frame_label(&self, index: u64) -> String;

    /// The episode holding frame `index`.
    fn episode_of(&self, index: u64) -> Option<(u64, u64)> {
        self.episodes()
            .iter()
            .copied()
            .find(|&(s, e)| s <= index && index <= e)
    }

    /// Frames in all episodes.
    fn num_frames(&self) -> u64 {
        self.episodes().iter().map(|(s, e)| e - s + 1).sum()
    }
}

impl FrameSource for CalvinSplit {
    fn location(&self) -> &Path {
        &self.dir
    }
    fn episodes(&self) -> &[(u64, u64)] {
        &self.episodes
    }
    fn segments(&self) -> &[Segment] {
        &self.segments
    }
    fn read_frame(&self, index: u64) -> Result<RawFrame> {
        CalvinSplit::read_frame(self, index)
    }
    fn frame_label(&self, index: u64) -> String {
        self.frame_path(index).display().to_string()
    }
}
