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
    /// A CALVIN dataset root or split folder, a folder of .mcap logs, a LeRobot dataset
    /// (`lerobot:DIR`, `hf:OWNER/NAME[@REVISION]`, or a folder with meta/info.json), or a clip
    /// folder.
    path: PathBuf,
    /// LeRobot data: set one part of the proposed feature mapping, `KEY=ROLE` (repeatable; see
    /// `gr1 finetune --map`).
    #[arg(long = "map", value_name = "KEY=ROLE")]
    map: Vec<String>,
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
    #[arg(long, required_unless_present = "mcap", conflicts_with = "mcap")]
    calvin: Option<PathBuf>,
    /// A folder of MCAP robot logs (with --to-lerobot).
    #[arg(long, requires = "to_lerobot")]
    mcap: Option<PathBuf>,
    /// Output folder for `episode_<start>.mcap` files.
    #[arg(
        long,
        required_unless_present = "to_lerobot",
        conflicts_with = "to_lerobot"
    )]
    out: Option<PathBuf>,
    /// Write a LeRobot v3.0 dataset here instead (one episode per annotated segment, AV1
    /// video; needs an ffmpeg with libsvtav1).
    #[arg(long)]
    to_lerobot: Option<PathBuf>,
    /// Frames per second of the LeRobot dataset (CALVIN records at 30).
    #[arg(long, default_value_t = 30)]
    fps: u32,
    /// info.json's `robot_type` (default: `panda` for CALVIN's Franka Panda, `unknown` for MCAP).
    #[arg(long)]
    robot_type: Option<String>,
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
    /// Also time this LeRobot dataset (e.g. the CALVIN folder written by `gr1 data convert
    /// --to-lerobot`), interleaved with the CALVIN reader, and print the ratio.
    #[arg(long)]
    lerobot: Option<PathBuf>,
    /// Timed rounds per reader (interleaved); the median is reported.
    #[arg(long, default_value_t = 3)]
    rounds: usize,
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
    let path = gr1_train::sources::resolve_data(&a.path, &super::hub_options())?;
    if let Some((mapping, why)) = gr1_train::sources::lerobot_mapping(&path, None, &a.map)? {
        let ds = gr1_data::lerobot::LeRobotDataset::open(&path, Some(mapping.clone()))?;
        let info = gr1_data::inspect::inspect(&ds, a.stats_frames)?;
        if a.json {
            let v = serde_json::json!({"inspection": info, "lerobot": {
                "codebase_version": ds.info.codebase_version, "fps": ds.info.fps,
                "robot_type": ds.info.robot_type, "features": ds.info.features,
                "mapping": mapping, "reasons": why, "normalization": ds.units.normalization}});
            println!("{v}");
        } else {
            println!(
                "{}: LeRobot {} dataset, {} fps, robot {}",
                path.display(),
                ds.info.codebase_version,
                ds.info.fps,
                ds.info.robot_type.as_deref().unwrap_or("unknown")
            );
            for (k, f) in &ds.info.features {
                println!("  {k:32} {:8} {:?} {}", f.dtype, f.shape, f.names.join(","));
            }
            println!("mapping (gr1 finetune --map KEY=ROLE changes it, --map-file F sets it all):");
            for w in &why {
                println!("  {w}");
            }
            println!("  as JSON: {}", serde_json::to_string(&mapping)?);
            print_inspection(&info);
        }
        if let Some(p) = a.sheet {
            gr1_data::inspect::sheet(&ds, 4, 10)?.save_png(&p)?;
            eprintln!("wrote {}", p.display());
        }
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
        print_inspection(&info);
    }
    if let Some(p) = a.sheet {
        gr1_data::inspect::sheet(source.as_ref(), 4, 10)?.save_png(&p)?;
        eprintln!("wrote {}", p.display());
    }
    Ok(ExitCode::SUCCESS)
}

fn print_inspection(info: &gr1_data::inspect::Inspection) {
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

fn convert(a: ConvertArgs) -> Result<ExitCode> {
    let bar = |len: usize, what: &str| {
        let bar = indicatif::ProgressBar::new(len as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(&format!(
                "{{bar:40}} {{pos}}/{{len}} {what} {{elapsed_precise}} (eta {{eta}})"
            ))
            .expect("template"),
        );
        bar
    };
    if let Some(out) = &a.to_lerobot {
        let source: Box<dyn FrameSource> = match (&a.calvin, &a.mcap) {
            (Some(c), _) => Box::new(CalvinSplit::open(&split_dir(c))?),
            (None, Some(m)) => Box::new(gr1_data::mcap_log::RobotLogs::open(m, 20_000_000)?),
            (None, None) => anyhow::bail!("give --calvin DIR or --mcap DIR"),
        };
        let robot_type = a.robot_type.clone().unwrap_or_else(|| {
            if a.calvin.is_some() {
                "panda"
            } else {
                "unknown"
            }
            .into()
        });
        let opts = gr1_data::lerobot::writer::WriteOptions {
            fps: a.fps,
            ..gr1_data::lerobot::writer::WriteOptions::new(
                robot_type,
                gr1_data::lerobot::video::ffmpeg()?,
            )
        };
        let b = bar(source.segments().len(), "episodes");
        let w = gr1_data::lerobot::writer::write_v30(source.as_ref(), out, &opts, |i, _| {
            b.set_position(i as u64)
        })?;
        b.finish();
        println!(
            "wrote a LeRobot v3.0 dataset to {}: {} episodes, {} frames, {} tasks",
            w.root.display(),
            w.episodes,
            w.frames,
            w.tasks
        );
        return Ok(ExitCode::SUCCESS);
    }
    let calvin = a.calvin.as_ref().context("--calvin is required")?;
    let out = a.out.as_ref().context("--out is required")?;
    let split = CalvinSplit::open(&split_dir(calvin))?;
    let b = bar(split.episodes.len(), "episodes");
    let files = gr1_data::mcap_log::convert_calvin(&split, out, |i, _| b.set_position(i as u64))?;
    b.finish();
    println!("wrote {} MCAP episodes to {}", files.len(), out.display());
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

fn bench(a: DataBenchArgs) -> Result<ExitCode> {
    use gr1_data::window::{windows, WindowConfig, WindowSource};
    let cfg = WindowConfig {
        augment: Some(Default::default()),
        ..WindowConfig::calvin()
    };
    let window_source = |src: Box<dyn FrameSource>| -> Arc<WindowSource> {
        let segs: Vec<usize> = (0..src.segments().len()).collect();
        let w = windows(src.as_ref(), &segs, &cfg);
        Arc::new(WindowSource {
            source: src,
            windows: w,
            cfg: cfg.clone(),
        })
    };
    let mut readers: Vec<(&str, Arc<WindowSource>)> = vec![(
        "CALVIN",
        window_source(Box::new(CalvinSplit::open(&split_dir(&a.calvin))?)),
    )];
    if let Some(l) = &a.lerobot {
        let path = gr1_train::sources::resolve_data(l, &super::hub_options())?;
        let ds = gr1_data::lerobot::LeRobotDataset::open(&path, None)?;
        readers.push(("LeRobot", window_source(Box::new(ds))));
    }
    let lc = gr1_data::loader::LoaderConfig {
        batch_size: a.batch_size,
        prefetch: 2,
        seed: 0,
        shuffle: true,
        skip_bad: false,
    };
    let rate = |source: &Arc<WindowSource>| -> Result<f64> {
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
        Ok(samples as f64 / start.elapsed().as_secs_f64())
    };
    let mut rates = vec![Vec::new(); readers.len()];
    for _ in 0..a.rounds.max(1) {
        for (r, (_, src)) in rates.iter_mut().zip(&readers) {
            r.push(rate(src)?);
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let medians: Vec<f64> = rates.iter_mut().map(median).collect();
    for ((name, _), m) in readers.iter().zip(&medians) {
        println!(
            "{name} windows (10 steps + 3 target frames, both cameras, 224 px, random shift): \
             {m:.1} samples/s (median of {} rounds of {} samples, batch {}, {} threads)",
            a.rounds.max(1),
            a.batches * a.batch_size,
            a.batch_size,
            rayon::current_num_threads()
        );
    }
    if medians.len() == 2 {
        println!(
            "LeRobot / CALVIN: {:.2} (goal: at least 0.80)",
            medians[1] / medians[0]
        );
    }
    Ok(ExitCode::SUCCESS)
}
