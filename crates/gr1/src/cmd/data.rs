//! `gr1 data`: inspect datasets, convert CALVIN to MCAP, prepare Ego4D clips.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use gr1_data::calvin::CalvinSplit;
use gr1_data::source::FrameSource;

#[derive(Debug, clap::Subcommand)]
pub enum DataCommand {
    /// Episodes, frames, tasks, instructions, action/state statistics and a contact sheet.
    Inspect(InspectArgs),
    /// Convert a CALVIN split folder to MCAP robot logs (one file per episode).
    Convert(ConvertArgs),
    /// Build an Ego4D-style clip folder from Ego4D's narration.json and videos (needs ffmpeg).
    Ego4dPrepare(Ego4dArgs),
    /// Samples per second of the data pipeline at a batch size, for CALVIN-layout data.
    Bench(DataBenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// A CALVIN dataset root or split folder, a folder of .mcap logs, or a clip folder.
    path: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Write a PNG contact sheet of the first annotated windows here.
    #[arg(long)]
    sheet: Option<PathBuf>,
    /// Frames read for the statistics (evenly spaced).
    #[arg(long, default_value_t = 500)]
    stats_frames: usize,
}

#[derive(Debug, clap::Args)]
pub struct ConvertArgs {
    /// The CALVIN split folder (e.g. task_D_D/training).
    #[arg(long)]
    calvin: PathBuf,
    /// Output folder for `episode_<start>.mcap` files.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Debug, clap::Args)]
pub struct Ego4dArgs {
    /// Ego4D's annotations/narration.json.
    #[arg(long)]
    narrations: PathBuf,
    /// Folder of the source videos, `<video_uid>.mp4`.
    #[arg(long)]
    videos: PathBuf,
    /// Output clip folder (manifest.jsonl + frames/).
    #[arg(long)]
    out: PathBuf,
    /// Clip length in seconds, centred on the narration time.
    #[arg(long, default_value_t = 3.0)]
    clip_seconds: f64,
    /// Frames per second to extract (3 = 1/3 s apart, paper A.1).
    #[arg(long, default_value_t = 3.0)]
    fps: f64,
    /// At most this many clips.
    #[arg(long)]
    limit: Option<usize>,
    /// Short side of the extracted frames in pixels.
    #[arg(long, default_value_t = 224)]
    short_side: u32,
    /// Write the manifest only (no frame extraction).
    #[arg(long)]
    manifest_only: bool,
    /// Skip clips whose video is missing or fails to decode, and count them.
    #[arg(long)]
    skip_bad: bool,
}

#[derive(Debug, clap::Args)]
pub struct DataBenchArgs {
    /// A CALVIN split folder.
    #[arg(long, default_value = "tests/fixtures/calvin/training")]
    calvin: PathBuf,
    /// Samples per batch.
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    /// Batches to time.
    #[arg(long, default_value_t = 8)]
    batches: usize,
}

fn split_dir(path: &Path) -> PathBuf {
    if path.join("ep_start_end_ids.npy").exists() {
        path.to_path_buf()
    } else {
        path.join("training")
    }
}

pub fn run(cmd: DataCommand) -> Result<ExitCode> {
    match cmd {
        DataCommand::Inspect(a) => inspect(a),
        DataCommand::Convert(a) => convert(a),
        DataCommand::Ego4dPrepare(a) => ego4d(a),
        DataCommand::Bench(a) => bench(a),
    }
}

fn inspect(a: InspectArgs) -> Result<ExitCode> {
    if a.path.join(gr1_data::ego4d::MANIFEST).exists() {
        let (ds, _) = gr1_data::ego4d::ClipDataset::open(&a.path, false)?;
        let frames: usize = ds.clips.iter().map(|c| c.1.len()).sum();
        let v = serde_json::json!({"path": a.path, "clips": ds.clips.len(), "frames": frames,
            "narrations": ds.clips.iter().map(|c| &c.0.narration).collect::<std::collections::BTreeSet<_>>().len()});
        println!(
            "{}",
            if a.json {
                v.to_string()
            } else {
                serde_json::to_string_pretty(&v)?
            }
        );
        return Ok(ExitCode::SUCCESS);
    }
    let source: Box<dyn FrameSource> = if a.path.extension().is_some_and(|e| e == "mcap")
        || std::fs::read_dir(&a.path).is_ok_and(|mut d| {
            d.any(|e| e.is_ok_and(|e| e.path().extension().is_some_and(|x| x == "mcap")))
        }) {
        Box::new(gr1_data::mcap_log::RobotLogs::open(&a.path, 20_000_000)?)
    } else {
        Box::new(CalvinSplit::open(&split_dir(&a.path))?)
    };
    let info = gr1_data::inspect::inspect(source.as_ref(), a.stats_frames)?;
    if a.json {
        println!("{}", serde_json::to_string(&info)?);
    } else {
        println!("{}: {} episodes, {} frames, {} annotations ({} annotated windows), {} distinct instructions",
            info.path, info.episodes, info.frames, info.annotations, info.annotated_windows, info.instructions);
        for (task, n) in &info.tasks {
            println!("  {task:30} {n}");
        }
        let fmt = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:8.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
        println!(
            "arm state  mean {}\n           std  {}",
            fmt(&info.arm_state.mean),
            fmt(&info.arm_state.std)
        );
        println!(
            "arm action mean {}\n           std  {}",
            fmt(&info.arm_action.mean),
            fmt(&info.arm_action.std)
        );
        println!(
            "gripper open in {:.1}% of {} frames",
            100.0 * info.gripper_open_fraction,
            info.stats_frames
        );
    }
    if let Some(p) = a.sheet {
        gr1_data::inspect::sheet(source.as_ref(), 4, 10)?.save_png(&p)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn convert(a: ConvertArgs) -> Result<ExitCode> {
    let split = CalvinSplit::open(&split_dir(&a.calvin))?;
    let bar = indicatif::ProgressBar::new(split.episodes.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} episodes {elapsed_precise} (eta {eta})",
        )
        .expect("template"),
    );
    let files =
        gr1_data::mcap_log::convert_calvin(&split, &a.out, |i, _| bar.set_position(i as u64))?;
    bar.finish();
    println!("wrote {} MCAP episodes to {}", files.len(), a.out.display());
    Ok(ExitCode::SUCCESS)
}

fn ego4d(a: Ego4dArgs) -> Result<ExitCode> {
    use gr1_data::ego4d::{clips_from_narrations, extract_clip, find_ffmpeg, write_manifest};
    let clips = clips_from_narrations(&a.narrations, a.clip_seconds, a.fps, a.limit)?;
    if a.manifest_only {
        write_manifest(&a.out, &clips)?;
        println!(
            "wrote a manifest of {} clips to {}",
            clips.len(),
            a.out.display()
        );
        return Ok(ExitCode::SUCCESS);
    }
    let ffmpeg = find_ffmpeg(std::env::var_os("PATH").as_deref())?;
    let bar = indicatif::ProgressBar::new(clips.len() as u64);
    let mut kept = Vec::new();
    let mut skipped = 0;
    for clip in clips {
        let video = a.videos.join(format!("{}.mp4", clip.source));
        match extract_clip(&ffmpeg, &video, &clip, &a.out, a.short_side) {
            Ok(()) => kept.push(clip),
            Err(e) if a.skip_bad => {
                skipped += 1;
                bar.println(format!("skipped {}: {e}", clip.clip_id));
            }
            Err(e) => return Err(e).with_context(|| format!("clip {}", clip.clip_id)),
        }
        bar.inc(1);
    }
    bar.finish();
    write_manifest(&a.out, &kept)?;
    println!(
        "wrote {} clips ({skipped} skipped) to {}",
        kept.len(),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

struct Windows(
    CalvinSplit,
    Vec<gr1_data::window::WindowRef>,
    gr1_data::window::WindowConfig,
);

impl gr1_data::loader::SampleSource for Windows {
    fn len(&self) -> usize {
        self.1.len()
    }
    fn load(&self, i: usize, seed: u64) -> gr1_data::Result<gr1_data::Sample> {
        gr1_data::window::load_window(&self.0, self.1[i], &self.2, seed)
    }
}

fn bench(a: DataBenchArgs) -> Result<ExitCode> {
    let split = CalvinSplit::open(&split_dir(&a.calvin))?;
    let cfg = gr1_data::window::WindowConfig {
        augment: Some(Default::default()),
        ..gr1_data::window::WindowConfig::calvin()
    };
    let segs: Vec<usize> = (0..split.segments.len()).collect();
    let w = gr1_data::window::windows(&split, &segs, &cfg);
    let source = Arc::new(Windows(split, w, cfg));
    let lc = gr1_data::loader::LoaderConfig {
        batch_size: a.batch_size,
        prefetch: 2,
        seed: 0,
        shuffle: true,
        skip_bad: false,
    };
    let (mut samples, mut epoch, start) = (0usize, 0u64, Instant::now());
    'outer: loop {
        for b in gr1_data::loader::spawn_epoch(source.clone(), lc, epoch, 0) {
            let (s, _) = b?;
            gr1_data::Batch::collate(&s, &candle_core::Device::Cpu)?;
            samples += s.len();
            if samples >= a.batches * a.batch_size {
                break 'outer;
            }
        }
        epoch += 1;
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "CALVIN windows (10 steps + 3 target frames, both cameras, 224 px, random shift): {:.1} samples/s ({} samples, batch {}, {} threads)",
        samples as f64 / secs,
        samples,
        a.batch_size,
        rayon::current_num_threads()
    );
    Ok(ExitCode::SUCCESS)
}
