//! Writing the world's data in the real formats: CALVIN split folders (`training/`,
//! `validation/`), the validation split converted to MCAP robot logs, and an Ego4D-style clip
//! folder (manifest + PNG frames) for pre-training. The demo then reads everything back through
//! gr1-data, like a user's own data.

use std::path::{Path, PathBuf};

use gr1_data::calvin_writer::{CalvinFrame, CalvinWriter};
use gr1_sim::clips::record_video_from;
use gr1_sim::episode::{record_episode, CameraSizes, Episode};
use gr1_sim::expert::ExpertConfig;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::DemoConfig;
use crate::error::{io, Result};
use crate::Ui;

/// Where the generated data lives and how much there is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataSummary {
    /// CALVIN training split.
    pub calvin_training: PathBuf,
    /// CALVIN validation split.
    pub calvin_validation: PathBuf,
    /// MCAP logs of the validation split.
    pub mcap_validation: PathBuf,
    /// Clip folder.
    pub clips: PathBuf,
    /// Training frames.
    pub train_frames: usize,
    /// Annotated training segments.
    pub train_segments: usize,
    /// Validation frames.
    pub val_frames: usize,
    /// Pre-training clips.
    pub clip_count: usize,
}

/// Writes `count` episodes of `cfg`'s world, from episode index `first` on, as a CALVIN split
/// folder `dir` at camera `sizes`; returns the frames and annotated segments written.
pub fn write_split(
    dir: &Path,
    cfg: &DemoConfig,
    first: u64,
    count: usize,
    sizes: CameraSizes,
    ui: &mut dyn Ui,
    label: &str,
) -> Result<(usize, usize)> {
    let mut writer = CalvinWriter::create(dir, 0)?;
    let (mut frames, mut segments) = (0, 0);
    ui.stage(label, count as u64);
    // Episodes are recorded in parallel in chunks, written in order.
    for chunk_start in (0..count).step_by(16) {
        let chunk: Vec<Episode> = (chunk_start..(chunk_start + 16).min(count))
            .into_par_iter()
            .map(|i| {
                let scene = cfg.train_scenes[i % cfg.train_scenes.len()];
                record_episode(
                    scene,
                    cfg.tasks,
                    cfg.seed,
                    first + i as u64,
                    cfg.tasks_per_episode,
                    sizes,
                    ExpertConfig::default(),
                )
            })
            .collect();
        for (k, ep) in chunk.iter().enumerate() {
            let arrays: Vec<CalvinFrame> = ep
                .frames
                .iter()
                .map(|f| CalvinFrame {
                    rgb_static: (
                        &f.rgb_static.pixels,
                        f.rgb_static.height,
                        f.rgb_static.width,
                    ),
                    rgb_gripper: (
                        &f.rgb_gripper.pixels,
                        f.rgb_gripper.height,
                        f.rgb_gripper.width,
                    ),
                    robot_obs: &f.robot_obs,
                    scene_obs: &f.scene_obs,
                    actions: &f.actions,
                    rel_actions: &f.rel_actions,
                })
                .collect();
            let segs: Vec<_> = ep
                .segments
                .iter()
                .map(|s| (s.start, s.end, s.instruction.clone(), s.task.name()))
                .collect();
            writer.episode(&arrays, &segs)?;
            frames += arrays.len();
            segments += segs.len();
            ui.progress((chunk_start + k + 1) as u64, &format!("{frames} frames"));
        }
    }
    writer.finish()?;
    Ok((frames, segments))
}

/// Generates everything under `root` (deterministic in `cfg.seed`).
pub fn generate(cfg: &DemoConfig, root: &Path, ui: &mut dyn Ui) -> Result<DataSummary> {
    let size = DemoConfig::model().mae.img_size;
    let sizes = CameraSizes {
        static_size: size,
        gripper_size: size,
    };
    let training = root.join("calvin").join("training");
    let validation = root.join("calvin").join("validation");
    let (train_frames, train_segments) = write_split(
        &training,
        cfg,
        0,
        cfg.episodes,
        sizes,
        ui,
        "writing the CALVIN training split",
    )?;
    let (val_frames, _) = write_split(
        &validation,
        cfg,
        1_000_000,
        cfg.val_episodes,
        sizes,
        ui,
        "writing the CALVIN validation split",
    )?;
    let mcap = root.join("mcap").join("validation");
    let split = gr1_data::calvin::CalvinSplit::open(&validation)?;
    ui.stage("converting validation to MCAP", split.episodes.len() as u64);
    gr1_data::mcap_log::convert_calvin(&split, &mcap, |i, _| ui.progress(i as u64, ""))?;

    let clips_dir = root.join("clips");
    let frames_per_clip = DemoConfig::model().seq_len + 1;
    ui.stage("rendering pre-training clips", cfg.videos as u64);
    let mut manifest = Vec::new();
    for chunk_start in (0..cfg.videos).step_by(32) {
        let videos: Vec<_> = (chunk_start..(chunk_start + 32).min(cfg.videos))
            .into_par_iter()
            .map(|v| {
                (
                    v,
                    record_video_from(
                        cfg.seed,
                        v as u64,
                        frames_per_clip,
                        size,
                        &cfg.clip_desks,
                        cfg.clip_view,
                    ),
                )
            })
            .collect();
        for (v, clips) in videos {
            for (c, clip) in clips.iter().enumerate() {
                let id = format!("sim{v:05}_{c:02}");
                let dir = clips_dir.join("frames").join(&id);
                std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
                for (k, f) in clip.frames.iter().enumerate() {
                    let p = dir.join(format!("{k:06}.png"));
                    image::RgbImage::from_raw(f.width as u32, f.height as u32, f.pixels.clone())
                        .expect("frame size")
                        .save(&p)
                        .map_err(|e| io(&p, std::io::Error::other(e)))?;
                }
                let start = c as f64 * (frames_per_clip / 2).max(1) as f64 / 3.0;
                manifest.push(gr1_data::ego4d::Clip {
                    clip_id: id.clone(),
                    source: format!("gr1-sim-video-{v:05}-scene-{}", clip.scene.letter()),
                    start_sec: start,
                    end_sec: start + frames_per_clip as f64 / 3.0,
                    narration: gr1_data::ego4d::clean_narration(&clip.narration),
                    frames_dir: format!("frames/{id}"),
                    fps: 3.0,
                });
            }
            ui.progress((v + 1) as u64, &format!("{} clips", manifest.len()));
        }
    }
    gr1_data::ego4d::write_manifest(&clips_dir, &manifest)?;
    Ok(DataSummary {
        calvin_training: training,
        calvin_validation: validation,
        mcap_validation: mcap,
        clips: clips_dir,
        train_frames,
        train_segments,
        val_frames,
        clip_count: manifest.len(),
    })
}
