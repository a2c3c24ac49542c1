//! Frames of an mp4 (AV1, H.264 or HEVC) decoded by the `ffmpeg` program: a run of consecutive
//! frames from a timestamp, seeking to the keyframe before it rather than decoding the file
//! from its start.

use std::path::{Path, PathBuf};
use std::process::Command;

use gr1_preprocess::Image;

use crate::error::{DataError, Result};

/// The ffmpeg gr1 runs: `$GR1_FFMPEG`, else `ffmpeg` on `PATH`.
pub fn ffmpeg() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os("GR1_FFMPEG") {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(DataError::Dataset {
                path: p,
                message: "GR1_FFMPEG names no file".into(),
            })
        };
    }
    crate::ego4d::find_ffmpeg(std::env::var_os("PATH").as_deref()).map_err(|_| DataError::Dataset {
        path: PathBuf::from("ffmpeg"),
        message: "the ffmpeg command decodes LeRobot videos and is not installed: \
                  `apt-get install ffmpeg`, or `pip install imageio-ffmpeg` and set GR1_FFMPEG \
                  to `python -c 'import imageio_ffmpeg; print(imageio_ffmpeg.get_ffmpeg_exe())'`"
            .into(),
    })
}

/// Decodes `count` frames of `file` (each `width` x `height`) from the frame at `time` seconds,
/// at `fps`.
pub fn decode_frames(
    ffmpeg: &Path,
    file: &Path,
    time: f64,
    count: usize,
    fps: f64,
    (height, width): (usize, usize),
) -> Result<Vec<Image>> {
    if !file.is_file() {
        return Err(DataError::io(
            file,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such video file"),
        ));
    }
    // Seek half a frame early: the first frame at or after that time is the one at `time`,
    // whatever rounding the container's time base adds.
    let seek = (time - 0.5 / fps).max(0.0);
    let out = Command::new(ffmpeg)
        .args(["-loglevel", "error", "-nostdin", "-ss"])
        .arg(format!("{seek:.6}"))
        .arg("-i")
        .arg(file)
        .args(["-map", "0:v:0", "-frames:v"])
        .arg(count.to_string())
        .args([
            "-fps_mode",
            "passthrough",
            "-f",
            "rawvideo",
            "-pix_fmt",
            "rgb24",
            "-",
        ])
        .output()
        .map_err(|e| DataError::io(ffmpeg, e))?;
    if !out.status.success() {
        return Err(DataError::field(
            file,
            "<ffmpeg>",
            String::from_utf8_lossy(&out.stderr).trim().to_string(),
        ));
    }
    let frame = height * width * 3;
    if out.stdout.len() != frame * count {
        return Err(DataError::field(
            file,
            "<video>",
            format!(
                "expected {count} frames of {width} x {height} from {time:.3} s, ffmpeg gave {} \
                 bytes ({} frames): the video is shorter or of another size than info.json says",
                out.stdout.len(),
                out.stdout.len() as f64 / frame as f64
            ),
        ));
    }
    Ok(out
        .stdout
        .chunks_exact(frame)
        .map(|c| Image {
            height,
            width,
            pixels: c.to_vec(),
        })
        .collect())
}
