//! `gr1 demo --study`: the paper's Table 4 question, does video pre-training help, asked over
//! several seeds with error bars.
//!
//! A *cell* is one setting and one seed: its data, its chains and its video pre-training are
//! made once, and each arm is one fine-tuning *run* from them. Every arm of every cell starts
//! from the same frozen image encoder of its seed (pre-trained MAE-style, [`image_encoder`])
//! and the same frozen bag-of-words text tower; GR-1 alone starts its trunk, resampler,
//! embeddings, \[OBS\] queries and decoder from video pre-training. Each run's row is written
//! atomically once the run is evaluated (`runs/<setting>/seed<S>/<arm>.json`), so a study that
//! is stopped and started again redoes no finished run.
//!
//! [`image_encoder`]: crate::pipeline::image_encoder

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use gr1_data::sheet::Canvas;
use gr1_sim::Scene;
use serde::{Deserialize, Serialize};

use crate::config::DemoConfig;
use crate::error::{io, DemoError, Result};
use crate::pipeline::{encoder_path, run_demo_with};
use crate::stats::{paired, summarize, Summary};
use crate::Ui;
use gr1_model::weights::write_atomic;

/// The arms, in Table 4's order.
pub const ARMS: [&str; 3] = ["gr1", "no_pretraining", "no_video_prediction"];

/// What Table 4 calls an arm.
pub fn arm_label(arm: &str) -> &'static str {
    match arm {
        "gr1" => "GR-1",
        "no_pretraining" => "w/o video pre-training",
        _ => "w/o video prediction & pre-training",
    }
}

/// A data setting of Table 4.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Setting {
    /// Robot data and evaluation on desk D (the paper's ABCD->D has all four desks' data; the
    /// world's D->D is the demo's default).
    DD,
    /// Robot data from desks A, B and C, evaluation on D; the clips show A, B and C only.
    AbcD,
    /// ABC->D with clips of all four desks (D's look leaks into pre-training).
    AbcDClipsD,
    /// D->D with a tenth of each task's annotated segments.
    TenPercent,
}

impl Setting {
    /// The default study's settings.
    pub const DEFAULT: [Setting; 3] = [Setting::DD, Setting::AbcD, Setting::TenPercent];

    /// The name in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Setting::DD => "d_d",
            Setting::AbcD => "abc_d",
            Setting::AbcDClipsD => "abc_d_clips_abcd",
            Setting::TenPercent => "ten_percent",
        }
    }

    /// The column header.
    pub fn label(self) -> &'static str {
        match self {
            Setting::DD => "D->D",
            Setting::AbcD => "ABC->D",
            Setting::AbcDClipsD => "ABC->D, clips of ABCD",
            Setting::TenPercent => "10% data",
        }
    }

    /// A setting from its name.
    pub fn parse(name: &str) -> Option<Self> {
        [
            Setting::DD,
            Setting::AbcD,
            Setting::AbcDClipsD,
            Setting::TenPercent,
        ]
        .into_iter()
        .find(|s| s.name() == name)
    }

    /// `base` in this setting.
    pub fn apply(self, base: &DemoConfig) -> DemoConfig {
        let mut cfg = base.clone();
        cfg.eval_scene = Scene::D;
        cfg.train_scenes = vec![Scene::D];
        cfg.clip_desks = Scene::ALL.to_vec();
        cfg.data_fraction = None;
        match self {
            Setting::DD => {}
            Setting::AbcD => {
                cfg.train_scenes = vec![Scene::A, Scene::B, Scene::C];
                cfg.clip_desks = vec![Scene::A, Scene::B, Scene::C];
            }
            Setting::AbcDClipsD => cfg.train_scenes = vec![Scene::A, Scene::B, Scene::C],
            Setting::TenPercent => cfg.data_fraction = Some(0.1),
        }
        cfg
    }

    /// The paper's Table 4 Avg. Len. for (GR-1, w/o video pre-training), where it has one.
    pub fn paper(self) -> Option<(f64, f64)> {
        match self {
            Setting::DD => None,
            Setting::AbcD | Setting::AbcDClipsD => Some((3.06, 2.65)),
            Setting::TenPercent => Some((2.00, 1.52)),
        }
    }
}

/// What a study runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyConfig {
    /// The sizes of every cell (steps, data, chains); seed, desks and fraction are the cell's.
    pub base: DemoConfig,
    /// Seeds (the same for every setting and arm).
    pub seeds: Vec<u64>,
    /// Settings.
    pub settings: Vec<Setting>,
    /// Arms (names of [`ARMS`]).
    pub arms: Vec<String>,
}

impl StudyConfig {
    /// The default study: 5 seeds x 3 settings x 3 arms, about 100 minutes on a 2-core machine
    /// ([`Self::estimated_seconds`]; the budget is 2 hours): the default demo's data (240
    /// training episodes, 500 clip videos), 1,000 encoder steps per seed, 400 video
    /// pre-training steps per cell, 2,500 fine-tuning steps per arm (video prediction in GR-1's
    /// and the first ablation's; at 1,500 the full-data settings are not trained enough, see
    /// docs/DEMO.md), 50 chains per run.
    pub fn default_study() -> Self {
        Self {
            base: DemoConfig {
                finetune_steps: 2500,
                chains: 50,
                ..DemoConfig::full()
            },
            seeds: (0..5).collect(),
            settings: Setting::DEFAULT.to_vec(),
            arms: ARMS.iter().map(|a| a.to_string()).collect(),
        }
    }

    /// The smoke test's study: one seed, one setting, a few steps (well under 3 minutes).
    pub fn quick() -> Self {
        Self {
            base: DemoConfig {
                episodes: 8,
                val_episodes: 1,
                videos: 12,
                encoder_steps: 20,
                encoder_worlds: 4,
                pretrain_steps: 10,
                finetune_steps: 30,
                finetune_video: true,
                batch_size: 8,
                chains: 4,
                max_steps: 20,
                ..DemoConfig::quick()
            },
            seeds: vec![0],
            settings: vec![Setting::AbcD],
            arms: ARMS.iter().map(|a| a.to_string()).collect(),
        }
    }

    /// The cells in the order they run: seed by seed, so that a study cut short has every
    /// setting at the same number of seeds.
    pub fn cells(&self) -> Vec<(Setting, u64)> {
        self.seeds
            .iter()
            .flat_map(|&seed| self.settings.iter().map(move |&s| (s, seed)))
            .collect()
    }

    /// The cell's demo configuration (all arms of the study).
    pub fn cell(&self, setting: Setting, seed: u64) -> DemoConfig {
        let mut cfg = setting.apply(&self.base);
        cfg.seed = seed;
        cfg.ablation = true;
        cfg.arms = ARMS
            .iter()
            .filter(|a| self.arms.iter().any(|b| b == *a))
            .map(|a| a.to_string())
            .collect();
        cfg
    }

    /// About how long the study takes on a 2-core machine, in seconds (each seed's image
    /// encoder is trained once).
    pub fn estimated_seconds(&self) -> f64 {
        let mut encoders = std::collections::BTreeSet::new();
        self.cells()
            .into_iter()
            .map(|(s, seed)| {
                let cached = !encoders.insert(seed);
                let stages = self.cell(s, seed).stage_estimates(cached);
                stages.iter().map(|s| s.1).sum::<f64>()
            })
            .sum()
    }

    /// Refuses arms and seeds that are not there.
    pub fn check(&self) -> Result<()> {
        if let Some(a) = self.arms.iter().find(|a| !ARMS.contains(&a.as_str())) {
            return Err(DemoError::Config(format!(
                "--arms: unknown arm `{a}` (expected {})",
                ARMS.join(", ")
            )));
        }
        if self.arms.is_empty() || self.seeds.is_empty() || self.settings.is_empty() {
            return Err(DemoError::Config(
                "a study needs at least one seed, one setting and one arm".into(),
            ));
        }
        Ok(())
    }
}

/// One run: one arm of one cell, evaluated.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRow {
    /// The setting's name.
    pub setting: String,
    /// The seed.
    pub seed: u64,
    /// The arm.
    pub arm: String,
    /// Average number of tasks done in a row.
    pub avg_len: f64,
    /// Share of chains whose first task was done.
    pub first_task: f64,
    /// Share of chains with at least k+1 tasks done in a row.
    pub success_in_a_row: Vec<f64>,
    /// Per task: successes / attempts.
    pub per_task: BTreeMap<String, f64>,
    /// Mean fine-tuning loss of the last 10 steps.
    pub last_loss: f64,
    /// Fine-tuning wall time, seconds.
    pub finetune_seconds: f64,
    /// The cell's configuration (arms left out): a study resumes only over rows of its own
    /// configuration.
    pub config: DemoConfig,
}

/// A metric of one arm in one setting, over seeds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellSummary {
    /// The setting's name.
    pub setting: String,
    /// The arm.
    pub arm: String,
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Avg. Len.: mean, standard deviation, 95% bootstrap interval.
    pub avg_len: Summary,
    /// First-task success.
    pub first_task: Summary,
}

/// GR-1 minus an ablation, seed by seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Difference {
    /// The setting's name.
    pub setting: String,
    /// The ablation.
    pub ablation: String,
    /// Seeds both have.
    pub seeds: Vec<u64>,
    /// Of Avg. Len.
    pub avg_len: Summary,
    /// Of first-task success.
    pub first_task: Summary,
}

/// `study.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StudyReport {
    /// What was asked.
    pub config: StudyConfig,
    /// Whether every run of the study is done.
    pub complete: bool,
    /// Every finished run.
    pub rows: Vec<RunRow>,
    /// Per setting and arm.
    pub cells: Vec<CellSummary>,
    /// GR-1 minus each ablation, per setting.
    pub differences: Vec<Difference>,
    /// What the arms share and what tells them apart.
    pub shares: Vec<String>,
    /// Wall time of this invocation, seconds.
    pub wall_s: f64,
}

/// The seed of every bootstrap in a report (the same rows, the same intervals).
const BOOTSTRAP_SEED: u64 = 0x007a_b1e4;

fn row_path(out: &Path, setting: Setting, seed: u64, arm: &str) -> PathBuf {
    out.join("runs")
        .join(setting.name())
        .join(format!("seed{seed}"))
        .join(format!("{arm}.json"))
}

fn read_row(path: &Path) -> Result<RunRow> {
    let text = std::fs::read_to_string(path).map_err(|e| io(path, e))?;
    serde_json::from_str(&text).map_err(|e| {
        DemoError::Config(format!(
            "{}: not a study run row ({e}); delete it to run it again",
            path.display()
        ))
    })
}

/// What the arms share, for the report.
pub fn shares() -> Vec<String> {
    vec![
        "Every arm of a cell fine-tunes on the same data and is evaluated on the same chains; the cells of one seed share the same image encoder.".into(),
        "Image encoder: pre-trained once per seed, MAE-style (75% of the patches masked, the rest reconstructed) on still frames of all four desks from the static camera, the gripper camera and the clips' free viewpoints; frozen for every arm, as the paper freezes MAE. Text tower: the same frozen bag-of-words initialisation for every arm, as the paper freezes CLIP.".into(),
        "GR-1: the trunk, the perceiver resampler, the embeddings, the [OBS] queries and the video decoder start from video pre-training on the cell's clips; the state encoder, [ACT] and the action head start fresh; fine-tuning predicts video.".into(),
        "w/o video pre-training: every trained part starts fresh; fine-tuning predicts video.".into(),
        "w/o video prediction & pre-training: every trained part starts fresh; fine-tuning predicts no video.".into(),
    ]
}

/// The summaries of `rows`.
pub fn summarise(cfg: &StudyConfig, rows: &[RunRow]) -> (Vec<CellSummary>, Vec<Difference>) {
    let mut cells = Vec::new();
    let mut differences = Vec::new();
    let of = |setting: Setting, arm: &str| -> BTreeMap<u64, &RunRow> {
        rows.iter()
            .filter(|r| r.setting == setting.name() && r.arm == arm)
            .map(|r| (r.seed, r))
            .collect()
    };
    for &setting in &cfg.settings {
        for arm in ARMS.iter().filter(|a| cfg.arms.iter().any(|b| b == *a)) {
            let runs = of(setting, arm);
            let values = |f: fn(&RunRow) -> f64| runs.values().map(|r| f(r)).collect::<Vec<_>>();
            if let (Some(avg_len), Some(first_task)) = (
                summarize(&values(|r| r.avg_len), BOOTSTRAP_SEED),
                summarize(&values(|r| r.first_task), BOOTSTRAP_SEED),
            ) {
                cells.push(CellSummary {
                    setting: setting.name().into(),
                    arm: arm.to_string(),
                    seeds: runs.keys().copied().collect(),
                    avg_len,
                    first_task,
                });
            }
        }
        let gr1 = of(setting, "gr1");
        for ablation in ["no_pretraining", "no_video_prediction"] {
            let other = of(setting, ablation);
            let seeds: Vec<u64> = gr1
                .keys()
                .filter(|s| other.contains_key(s))
                .copied()
                .collect();
            let pick = |m: &BTreeMap<u64, &RunRow>, f: fn(&RunRow) -> f64| -> Vec<f64> {
                seeds.iter().map(|s| f(m[s])).collect()
            };
            let avg = paired(
                &pick(&gr1, |r| r.avg_len),
                &pick(&other, |r| r.avg_len),
                BOOTSTRAP_SEED,
            );
            let first = paired(
                &pick(&gr1, |r| r.first_task),
                &pick(&other, |r| r.first_task),
                BOOTSTRAP_SEED,
            );
            if let (Some(avg_len), Some(first_task)) = (avg, first) {
                differences.push(Difference {
                    setting: setting.name().into(),
                    ablation: ablation.into(),
                    seeds,
                    avg_len,
                    first_task,
                });
            }
        }
    }
    (cells, differences)
}

/// Where a study's progress goes: one bar over the whole study, in estimated seconds of work.
struct StudyBar<'a> {
    ui: &'a mut dyn Ui,
    /// Estimated seconds of the cells before this one.
    done: f64,
    /// The current cell's stages and their estimates.
    stages: Vec<(String, f64)>,
    /// The current stage: (estimated seconds before it in the cell, its estimate, its units).
    current: Option<(f64, f64, u64, String)>,
    cell: String,
}

impl Ui for StudyBar<'_> {
    fn stage(&mut self, name: &str, total: u64) {
        let mut before = 0.0;
        self.current = None;
        for (label, secs) in &self.stages {
            if label == name {
                self.current = Some((before, *secs, total.max(1), name.to_string()));
                break;
            }
            before += secs;
        }
        self.progress(0, "");
    }
    fn progress(&mut self, done: u64, message: &str) {
        let Some((before, secs, total, name)) = &self.current else {
            return;
        };
        let at = self.done + before + secs * (done.min(*total) as f64 / *total as f64);
        self.ui.progress(
            (10.0 * at) as u64,
            &format!("{} | {name} {done}/{total} {message}", self.cell),
        );
    }
    fn note(&mut self, text: &str) {
        self.ui.note(&format!("{}: {text}", self.cell));
    }
}

/// Runs (or resumes) the study into `out` and writes `study.json`, `study.md` and
/// `study.png`. With `max_runs`, stops after that many new runs (the rest on the next call).
/// `ui` sees one stage, the whole study in tenths of estimated seconds.
pub fn run_study(
    cfg: &StudyConfig,
    out: &Path,
    max_runs: Option<usize>,
    ui: &mut dyn Ui,
) -> Result<StudyReport> {
    cfg.check()?;
    let t0 = Instant::now();
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let encoders = out.join("encoders");
    // The work still to do, at most `max_runs` runs, and its estimate.
    let mut plan = Vec::new();
    let mut finished = 0;
    let mut budget = max_runs.unwrap_or(usize::MAX);
    let mut encoder_planned = std::collections::BTreeSet::new();
    for (setting, seed) in cfg.cells() {
        let mut cell = cfg.cell(setting, seed);
        // What a row records of its cell: the cell without its list of arms and its device.
        let mut recorded = cell.clone();
        recorded.arms.clear();
        recorded.device = Default::default();
        let mut todo = Vec::new();
        for arm in &cell.arms {
            let path = row_path(out, setting, seed, arm);
            if path.exists() {
                if read_row(&path)?.config != recorded {
                    return Err(DemoError::Config(format!(
                        "{} was run with other settings than this study's; use another --out, \
                         or delete it to run it again",
                        path.display()
                    )));
                }
                finished += 1;
            } else if todo.len() < budget {
                todo.push(arm.clone());
            }
        }
        if todo.is_empty() {
            continue;
        }
        budget -= todo.len();
        cell.arms = todo;
        let cached = encoder_path(&cell, &encoders).exists() || !encoder_planned.insert(seed);
        let stages = cell.stage_estimates(cached);
        plan.push((setting, seed, cell, recorded, stages));
    }
    if finished > 0 {
        ui.note(&format!(
            "{finished} runs already done in {}: not run again",
            out.display()
        ));
    }
    let seconds = |stages: &[(String, f64)]| stages.iter().map(|s| s.1).sum::<f64>();
    let total: f64 = plan.iter().map(|p| seconds(&p.4)).sum();
    ui.stage("study", (10.0 * total) as u64);
    let mut done = 0.0;
    for (setting, seed, cell, recorded, stages) in plan {
        let secs = seconds(&stages);
        let work = out
            .join("work")
            .join(format!("{}-seed{seed}", setting.name()));
        let mut bar = StudyBar {
            ui: &mut *ui,
            done,
            stages,
            current: None,
            cell: format!("{} seed {seed}", setting.label()),
        };
        let mut on_arm = |arm: crate::pipeline::ArmResult| -> Result<()> {
            let row = RunRow {
                setting: setting.name().into(),
                seed,
                arm: arm.name.into(),
                avg_len: arm.eval.avg_len,
                first_task: arm.eval.success_in_a_row[0],
                success_in_a_row: arm.eval.success_in_a_row.to_vec(),
                per_task: arm.eval.per_task.clone(),
                last_loss: arm.training.last_loss,
                finetune_seconds: arm.training.seconds,
                config: recorded.clone(),
            };
            let path = row_path(out, setting, seed, arm.name);
            let dir = path.parent().expect("row in a folder");
            std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
            let json = serde_json::to_string_pretty(&row).expect("row serialises");
            Ok(write_atomic(&path, json.as_bytes())?)
        };
        run_demo_with(&cell, &work, &encoders, &mut bar, &mut on_arm)?;
        // The cell's data and checkpoints are not needed again; its report is kept.
        let report = work.join("report.json");
        let keep = row_path(out, setting, seed, "report");
        std::fs::copy(&report, &keep).map_err(|e| io(&keep, e))?;
        std::fs::remove_dir_all(&work).map_err(|e| io(&work, e))?;
        done += secs;
    }
    let _ = std::fs::remove_dir(out.join("work"));
    // Every row of the study, old and new.
    let mut rows = Vec::new();
    let mut complete = true;
    for (setting, seed) in cfg.cells() {
        for arm in &cfg.cell(setting, seed).arms {
            let path = row_path(out, setting, seed, arm);
            if path.exists() {
                rows.push(read_row(&path)?);
            } else {
                complete = false;
            }
        }
    }
    let (cells, differences) = summarise(cfg, &rows);
    let report = StudyReport {
        config: cfg.clone(),
        complete,
        rows,
        cells,
        differences,
        shares: shares(),
        wall_s: t0.elapsed().as_secs_f64(),
    };
    let json = serde_json::to_string_pretty(&report).expect("report serialises");
    write_atomic(&out.join("study.json"), json.as_bytes())?;
    write_atomic(&out.join("study.md"), markdown(&report).as_bytes())?;
    chart(&report).save_png(&out.join("study.png"))?;
    Ok(report)
}

fn interval(s: &Summary, digits: usize) -> String {
    format!("{:.d$} [{:.d$}, {:.d$}]", s.mean, s.lo, s.hi, d = digits)
}

/// `study.md`: Table 4's layout, mean and 95% interval over seeds, then the paired
/// differences.
pub fn markdown(r: &StudyReport) -> String {
    let cfg = &r.config;
    let mut md = String::new();
    let settings = &cfg.settings;
    let _ = writeln!(
        md,
        "# Does video pre-training help?\n\n{} seeds ({}), {} fine-tuning steps per arm, {} chains per run{}{}. Mean over seeds [95% bootstrap interval of the mean].\n",
        cfg.seeds.len(),
        cfg.seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", "),
        cfg.base.finetune_steps,
        cfg.base.chains,
        cfg.base
            .trunk
            .map_or(String::new(), |t| format!(", a {t} trunk (width x blocks)")),
        if r.complete { "" } else { "; **incomplete**: some runs are not done yet" }
    );
    let header = |md: &mut String, first: &str| {
        let _ = writeln!(
            md,
            "| {first} | {} |\n| --- |{}",
            settings
                .iter()
                .map(|s| s.label())
                .collect::<Vec<_>>()
                .join(" | "),
            " --- |".repeat(settings.len())
        );
    };
    for (title, pick, digits) in [
        (
            "Avg. Len.",
            (|c: &CellSummary| c.avg_len) as fn(&CellSummary) -> Summary,
            2,
        ),
        ("First-task success", |c: &CellSummary| c.first_task, 2),
    ] {
        let _ = writeln!(md, "## {title}\n");
        header(&mut md, "Method");
        for arm in ARMS.iter().filter(|a| cfg.arms.iter().any(|b| b == *a)) {
            let cols: Vec<String> = settings
                .iter()
                .map(|s| {
                    r.cells
                        .iter()
                        .find(|c| c.setting == s.name() && c.arm == *arm)
                        .map_or("-".into(), |c| interval(&pick(c), digits))
                })
                .collect();
            let _ = writeln!(md, "| {} | {} |", arm_label(arm), cols.join(" | "));
        }
        md.push('\n');
    }
    let _ = writeln!(md, "## GR-1 minus each ablation, paired by seed\n");
    header(&mut md, "Avg. Len. difference");
    for ablation in ["no_pretraining", "no_video_prediction"] {
        let cols: Vec<String> = settings
            .iter()
            .map(|s| {
                r.differences
                    .iter()
                    .find(|d| d.setting == s.name() && d.ablation == ablation)
                    .map_or("-".into(), |d| {
                        let mark = if d.avg_len.excludes_zero() { " *" } else { "" };
                        format!(
                            "{:+.2} [{:+.2}, {:+.2}]{mark}",
                            d.avg_len.mean, d.avg_len.lo, d.avg_len.hi
                        )
                    })
            })
            .collect();
        let _ = writeln!(
            md,
            "| GR-1 - {} | {} |",
            arm_label(ablation),
            cols.join(" | ")
        );
    }
    let _ = writeln!(
        md,
        "\n\\* the interval excludes 0.\n\nThe paper's Table 4 (CALVIN, Avg. Len., GR-1 against w/o video pre-training): ABCD->D 4.21 / 3.82, ABC->D 3.06 / 2.65, 10% data 2.00 / 1.52.\n\n## What the arms share\n"
    );
    for s in &r.shares {
        let _ = writeln!(md, "- {s}");
    }
    let _ = writeln!(md, "\n## Runs\n\n| setting | seed | arm | Avg. Len. | first task | last loss | fine-tuning s |\n| --- | --- | --- | --- | --- | --- | --- |");
    for row in &r.rows {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.2} | {:.0}% | {:.3} | {:.0} |",
            row.setting,
            row.seed,
            row.arm,
            row.avg_len,
            100.0 * row.first_task,
            row.last_loss,
            row.finetune_seconds
        );
    }
    md
}

/// `study.png`: Avg. Len. per setting and arm, bars at the mean, whiskers at the 95%
/// interval, the seeds' own values as dots.
pub fn chart(r: &StudyReport) -> Canvas {
    const COLOURS: [[u8; 3]; 3] = [[46, 110, 180], [230, 140, 40], [120, 120, 120]];
    let settings = &r.config.settings;
    let arms: Vec<&str> = ARMS
        .iter()
        .copied()
        .filter(|a| r.config.arms.iter().any(|b| b == a))
        .collect();
    let (left, top, plot_h, bar_w) = (60usize, 40usize, 300usize, 44usize);
    // Wide enough for the bars and for the setting's name under them.
    let group_w = settings
        .iter()
        .map(|s| 12 * s.label().len() + 24)
        .max()
        .unwrap_or(0)
        .max(20 + 3 * (bar_w + 8) + 20);
    let title = "AVG. LEN.: MEAN, 95% INTERVAL, SEEDS";
    let longest = arms.iter().map(|a| arm_label(a).len()).max().unwrap_or(0);
    let width = (left + group_w * settings.len() + 20)
        .max(left + 12 * title.len() + 10)
        .max(left + 22 + 12 * longest + 10);
    let height = top + plot_h + 110;
    let mut c = Canvas::new(width, height, [255, 255, 255]);
    let max = r
        .cells
        .iter()
        .map(|c| c.avg_len.hi)
        .chain(r.rows.iter().map(|r| r.avg_len))
        .fold(1.0f64, f64::max)
        .ceil();
    let y = |v: f64| top + plot_h - ((v / max).clamp(0.0, 1.0) * plot_h as f64) as usize;
    c.text(title, left, 12, 2, [0, 0, 0]);
    // Axis and grid, every half task where the scale is short.
    let tick = if max <= 2.0 { 0.5 } else { 1.0 };
    for k in 0..=((max / tick).round() as usize) {
        let v = k as f64 * tick;
        let yy = y(v);
        c.fill(left, yy, width - left - 10, 1, [220, 220, 220]);
        let label = if tick < 1.0 {
            format!("{v:.1}")
        } else {
            format!("{v:.0}")
        };
        c.text(&label, 8, yy.saturating_sub(7), 2, [0, 0, 0]);
    }
    c.fill(left, top, 1, plot_h, [0, 0, 0]);
    for (g, s) in settings.iter().enumerate() {
        let x0 = left + g * group_w + 20;
        for (a, arm) in arms.iter().enumerate() {
            let x = x0 + a * (bar_w + 8);
            let colour = COLOURS[a % 3];
            if let Some(cell) = r
                .cells
                .iter()
                .find(|c| c.setting == s.name() && c.arm == *arm)
            {
                let yy = y(cell.avg_len.mean);
                c.fill(x, yy, bar_w, top + plot_h - yy, colour);
                let (lo, hi) = (y(cell.avg_len.lo), y(cell.avg_len.hi));
                c.fill(x + bar_w / 2, hi, 2, lo - hi + 1, [0, 0, 0]);
                c.fill(x + bar_w / 2 - 8, hi, 18, 2, [0, 0, 0]);
                c.fill(x + bar_w / 2 - 8, lo, 18, 2, [0, 0, 0]);
            }
            for row in r
                .rows
                .iter()
                .filter(|w| w.setting == s.name() && w.arm == *arm)
            {
                let yy = y(row.avg_len);
                c.fill(x + bar_w / 2 - 10, yy.saturating_sub(2), 5, 5, [20, 20, 20]);
            }
        }
        c.text(s.label(), x0, top + plot_h + 10, 2, [0, 0, 0]);
    }
    for (a, arm) in arms.iter().enumerate() {
        let yy = top + plot_h + 40 + a * 22;
        c.fill(left, yy, 14, 14, COLOURS[a % 3]);
        c.text(arm_label(arm), left + 22, yy, 2, [0, 0, 0]);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_study_fits_two_hours_and_the_smoke_run_three_minutes() {
        let study = StudyConfig::default_study();
        assert_eq!(study.cells().len(), 15);
        let secs = study.estimated_seconds();
        assert!(secs < 7200.0 && secs > 3600.0, "{secs}");
        eprintln!("the default study: about {:.0} minutes", secs / 60.0);
        assert!(StudyConfig::quick().estimated_seconds() < 60.0);
        // Each seed's encoder is trained once, not once per setting.
        let one = StudyConfig {
            settings: vec![Setting::DD],
            ..study.clone()
        };
        let encoder = crate::config::SECONDS.encoder_step * study.base.encoder_steps as f64;
        assert!(secs < 3.0 * one.estimated_seconds() - 2.0 * 5.0 * encoder + 1.0);
    }

    #[test]
    fn settings_choose_desks_clips_and_data() {
        let base = DemoConfig::full();
        let abc = Setting::AbcD.apply(&base);
        assert_eq!(abc.train_scenes, [Scene::A, Scene::B, Scene::C]);
        assert_eq!(abc.eval_scene, Scene::D);
        assert!(!abc.clip_desks.contains(&Scene::D));
        assert!(Setting::AbcDClipsD
            .apply(&base)
            .clip_desks
            .contains(&Scene::D));
        assert_eq!(Setting::TenPercent.apply(&base).data_fraction, Some(0.1));
        assert_eq!(Setting::DD.apply(&abc), Setting::DD.apply(&base));
        for s in [
            Setting::DD,
            Setting::AbcD,
            Setting::AbcDClipsD,
            Setting::TenPercent,
        ] {
            assert_eq!(Setting::parse(s.name()), Some(s));
        }
        assert_eq!(Setting::parse("abcd_d"), None);
        let bad = StudyConfig {
            arms: vec!["gr2".into()],
            ..StudyConfig::quick()
        };
        assert!(bad
            .check()
            .unwrap_err()
            .to_string()
            .contains("unknown arm `gr2`"));
    }

    #[test]
    fn summaries_pair_the_arms_by_seed() {
        let cfg = StudyConfig {
            seeds: vec![0, 1, 2],
            settings: vec![Setting::TenPercent],
            ..StudyConfig::quick()
        };
        let row = |seed: u64, arm: &str, avg_len: f64| RunRow {
            setting: "ten_percent".into(),
            seed,
            arm: arm.into(),
            avg_len,
            first_task: avg_len / 5.0,
            success_in_a_row: vec![0.0; 5],
            per_task: BTreeMap::new(),
            last_loss: 0.0,
            finetune_seconds: 0.0,
            config: cfg.base.clone(),
        };
        // GR-1 is 0.5 ahead on every seed; seed 2 of the second ablation is missing.
        let rows = vec![
            row(0, "gr1", 2.0),
            row(1, "gr1", 1.0),
            row(2, "gr1", 3.0),
            row(0, "no_pretraining", 1.5),
            row(1, "no_pretraining", 0.5),
            row(2, "no_pretraining", 2.5),
            row(0, "no_video_prediction", 1.0),
            row(1, "no_video_prediction", 1.0),
        ];
        let (cells, diffs) = summarise(&cfg, &rows);
        assert_eq!(cells.len(), 3);
        assert!((cells[0].avg_len.mean - 2.0).abs() < 1e-12);
        assert_eq!(cells[2].seeds, [0, 1]);
        let d = &diffs[0];
        assert_eq!((d.ablation.as_str(), d.seeds.len()), ("no_pretraining", 3));
        assert!((d.avg_len.mean - 0.5).abs() < 1e-12 && d.avg_len.excludes_zero());
        assert_eq!(diffs[1].seeds, [0, 1]);
        let report = StudyReport {
            config: cfg.clone(),
            complete: false,
            rows,
            cells,
            differences: diffs,
            shares: shares(),
            wall_s: 0.0,
        };
        let md = markdown(&report);
        assert!(md.contains("| GR-1 | 2.00 ["), "{md}");
        assert!(md.contains("+0.50 [+0.50, +0.50] *"), "{md}");
        assert!(md.contains("incomplete"), "{md}");
        let png = chart(&report);
        assert!(png.image.width > 200);
    }
}
