//! Encoded camera frames (PNG, JPEG) decoded within stated limits: a small file that declares
//! huge dimensions is refused before its pixels are allocated, and so is an empty image.

use std::io::Cursor;
use std::path::Path;

use gr1_preprocess::Image;

use crate::error::{DataError, Result};

/// The largest side of a frame gr1 decodes (a 4K camera is 3840 x 2160).
pub const MAX_SIDE: u32 = 8192;
/// The most bytes a decoded frame may take.
pub const MAX_BYTES: u64 = 256 << 20;

fn limits() -> image::Limits {
    let mut l = image::Limits::default();
    l.max_image_width = Some(MAX_SIDE);
    l.max_image_height = Some(MAX_SIDE);
    l.max_alloc = Some(MAX_BYTES);
    l
}

/// Decodes an encoded frame held in `bytes` (`path` and `field` name it in errors) to RGB.
pub fn decode(bytes: &[u8], path: &Path, field: &str) -> Result<Image> {
    let mut reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DataError::field(path, field, format!("cannot read the image: {e}")))?;
    reader.limits(limits());
    let img = reader
        .decode()
        .map_err(|e| DataError::field(path, field, format!("cannot decode the image: {e}")))?
        .to_rgb8();
    if img.width() == 0 || img.height() == 0 {
        return Err(DataError::field(
            path,
            field,
            format!("an empty image ({} x {})", img.width(), img.height()),
        ));
    }
    Ok(Image {
        height: img.height() as usize,
        width: img.width() as usize,
        pixels: img.into_raw(),
    })
}

/// Decodes the frame file at `path`.
pub fn read(path: &Path) -> Result<Image> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    decode(&bytes, path, "<image>")
}
