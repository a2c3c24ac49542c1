//! Memory-mapped safetensors files: the one place gr1 maps a file.

use std::path::Path;

use candle_core::safetensors::MmapedSafetensors;
use candle_core::Result;

/// Maps the safetensors file at `path` (or several, read as one) into memory.
///
/// A mapping reads the file as it is on disk while it lives: were the file rewritten in place,
/// the tensors would change under it. gr1 never rewrites a safetensors file in place (model
/// folders, checkpoints and feature-cache shards are written to a temporary file and renamed
/// over the old one, which leaves a mapping of the old file intact), so the mapping is sound
/// for the files gr1 writes; a user who edits a mapped file in place while gr1 runs gets the
/// same undefined read as with any mmap.
pub fn safetensors(path: &Path) -> Result<MmapedSafetensors> {
    // SAFETY: see above; the file is not modified in place while it is mapped.
    unsafe { MmapedSafetensors::new(path) }
}
