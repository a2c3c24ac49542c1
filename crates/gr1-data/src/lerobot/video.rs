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

/// At most this many runs share one ffmpeg process: each is an input with its own decoder
/// (single-threaded) and a few frames of queue, so larger frames get fewer
/// ([`runs_per_process`]).
pub const RUNS_PER_PROCESS: usize = 32;

/// Runs per ffmpeg process for frames of `height` x `width`: [`RUNS_PER_PROCESS`] up to
/// 256 x 256, fewer above, so that a process holds about as many pixels (4 at 640 x 480).
pub fn runs_per_process((height, width): (usize, usize)) -> usize {
    (RUNS_PER_PROCESS * 256 * 256 / (height * width).max(1)).clamp(2, RUNS_PER_PROCESS)
}

/// A run of frames to decode: `count` frames of `file` from the frame at `time` seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct Run<'a> {
    /// The mp4.
    pub file: &'a Path,
    /// Seconds into it of the first frame.
    pub time: f64,
    /// Consecutive frames.
    pub count: usize,
}

/// The output of every decode: each decoded frame as it is (no frame dropped or repeated),
/// raw RGB to stdout.
const RAW_RGB_OUT: [&str; 7] = [
    "-fps_mode",
    "passthrough",
    "-f",
    "rawvideo",
    "-pix_fmt",
    "rgb24",
    "-",
];

/// Seek half a frame early: the first frame at or after that time is the one at `time`,
/// whatever rounding the container's time base adds.
fn seek_arg(time: f64, fps: f64) -> String {
    format!("{:.6}", (time - 0.5 / fps).max(0.0))
}

/// Decodes several runs of frames of one camera (all `width` x `height`), one result per run.
/// Up to [`runs_per_process`] runs go through one ffmpeg process, each its own input (seeking
/// to the keyframe before it) trimmed to its frames and concatenated into one raw stream: the
/// same frames [`decode_frames`] gives one run at a time (the tests compare the bytes), without
/// an ffmpeg start per run. Where a group fails, its runs are decoded one by one, so each error
/// names its own file and time.
pub fn decode_runs(
    ffmpeg: &Path,
    runs: &[Run<'_>],
    fps: f64,
    size: (usize, usize),
) -> Vec<Result<Vec<Image>>> {
    use rayon::prelude::*;
    let groups: Vec<&[Run<'_>]> = runs.chunks(runs_per_process(size)).collect();
    groups
        .par_iter()
        .flat_map_iter(|g| match decode_group(ffmpeg, g, fps, size) {
            Some(frames) => frames.into_iter().map(Ok).collect::<Vec<_>>(),
            None => g
                .iter()
                .map(|r| decode_frames(ffmpeg, r.file, r.time, r.count, fps, size))
                .collect(),
        })
        .collect()
}

/// One ffmpeg process for `runs`, or `None` where it fails or gives other than the frames
/// asked for (the caller then decodes them one by one for the message).
fn decode_group(
    ffmpeg: &Path,
    runs: &[Run<'_>],
    fps: f64,
    (height, width): (usize, usize),
) -> Option<Vec<Vec<Image>>> {
    if runs.len() < 2 || runs.iter().any(|r| !r.file.is_file() || r.count == 0) {
        return None;
    }
    let mut cmd = Command::new(ffmpeg);
    // One filter thread: the graph only trims and concatenates, and threads cost more to
    // start than they save (14% of the process's time on 32 runs of 200 x 200).
    cmd.args([
        "-loglevel",
        "error",
        "-nostdin",
        "-filter_complex_threads",
        "1",
    ]);
    let mut graph = String::new();
    for (k, r) in runs.iter().enumerate() {
        cmd.args(["-threads", "1", "-ss"])
            .arg(seek_arg(r.time, fps))
            .arg("-i")
            .arg(r.file);
        graph += &format!(
            "[{k}:v:0]trim=end_frame={},setpts=PTS-STARTPTS[v{k}];",
            r.count
        );
    }
    for k in 0..runs.len() {
        graph += &format!("[v{k}]");
    }
    graph += &format!("concat=n={}:v=1:a=0[out]", runs.len());
    cmd.args(["-filter_complex", &graph, "-map", "[out]"])
        .args(RAW_RGB_OUT)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null());
    let mut child = cmd.spawn().ok()?;
    let mut stdout = child.stdout.take()?;
    // Each frame is read straight into its own image: no growing buffer, no copy.
    let frames = read_frames(&mut stdout, runs, height, width);
    let extra = std::io::Read::read(&mut stdout, &mut [0u8; 1]).unwrap_or(0);
    // Closing the pipe ends a process that has more to write; it is reaped either way, and
    // the runs of a group that failed are decoded again one by one, with ffmpeg's message.
    drop(stdout);
    let ok = child.wait().ok()?.success();
    frames.filter(|_| ok && extra == 0)
}

fn read_frames(
    out: &mut impl std::io::Read,
    runs: &[Run<'_>],
    height: usize,
    width: usize,
) -> Option<Vec<Vec<Image>>> {
    runs.iter()
        .map(|r| {
            (0..r.count)
                .map(|_| {
                    let mut pixels = vec![0u8; height * width * 3];
                    out.read_exact(&mut pixels).ok()?;
                    Some(Image {
                        height,
                        width,
                        pixels,
                    })
                })
                .collect()
        })
        .collect()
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
    let out = Command::new(ffmpeg)
        .args(["-loglevel", "error", "-nostdin", "-ss"])
        .arg(seek_arg(time, fps))
        .arg("-i")
        .arg(file)
        .args(["-map", "0:v:0", "-frames:v"])
        .arg(count.to_string())
        .args(RAW_RGB_OUT)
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
