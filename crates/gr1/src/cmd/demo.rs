//! `gr1 demo`: the whole of GR-1 in the embedded tabletop world, with progress bars.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use gr1_demo::config::DemoConfig;
use gr1_sim::lang::Phrasing;
use gr1_sim::{Scene, TaskSet};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Report folder (report.json, report.md, rollouts/, images/, model/, data/, runs/).
    #[arg(long, default_value = "gr1-demo")]
    out: PathBuf,
    /// The small run (about 2 minutes on 2 cores) instead of the default (about 5; 9 with
    /// --ablation).
    #[arg(long)]
    quick: bool,
    /// Also train and evaluate Table 4's ablations: no pre-training, no video prediction.
    #[arg(long)]
    ablation: bool,
    /// Seed of the data, the training and the chains.
    #[arg(long)]
    seed: Option<u64>,
    /// Where video pre-training and fine-tuning train: `cpu`, `cuda` or `cuda:N` (the `cuda`
    /// build); data, the image encoder's stage and the evaluation stay on the CPU.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Desks of the training data, e.g. `ABC` for CALVIN's ABC->D.
    #[arg(long)]
    scenes: Option<String>,
    /// Desk of the evaluation.
    #[arg(long)]
    eval_scene: Option<char>,
    /// Evaluation chains.
    #[arg(long)]
    chains: Option<usize>,
    /// Evaluate with the unseen-language paraphrases instead of the validation phrasings.
    #[arg(long)]
    unseen_language: bool,
    /// Fine-tuning steps.
    #[arg(long)]
    finetune_steps: Option<u64>,
    /// Whether fine-tuning also predicts video, as GR-1 does (`true` by default, `false` with
    /// --quick, where a step costs 3.4 times as much).
    #[arg(long)]
    finetune_video: Option<bool>,
    /// Pre-training steps.
    #[arg(long)]
    pretrain_steps: Option<u64>,
    /// Pre-training videos to render (each cut into several clips; 500 by default).
    #[arg(long)]
    videos: Option<usize>,
    /// Training episodes to generate.
    #[arg(long)]
    episodes: Option<usize>,
    /// Fine-tune on this share of every task's annotations, in (0, 1] (the paper's 10% data
    /// setting: 0.1).
    #[arg(long)]
    data_fraction: Option<f64>,
    /// Desks the pre-training clips show, e.g. `ABC` (default all four, `ABCD`).
    #[arg(long)]
    clip_desks: Option<String>,
    /// Tasks of the data and the chains: `all` (23, the default run's) or `articulated` (the 8
    /// of the door, drawer, button and switch, --quick's).
    #[arg(long)]
    tasks: Option<String>,
    /// Only evaluate this model folder (e.g. an earlier demo's `model/`) in the world.
    #[arg(long)]
    evaluate: Option<PathBuf>,
    /// With --evaluate: evaluate the model once more with each subtask's first camera frames
    /// held until the subtask ends (a probe of whether the policy uses what it sees).
    #[arg(long, requires = "evaluate")]
    frozen_cameras: bool,
    /// Evaluate with the training phrasings (a check of the policy without language transfer).
    #[arg(long, conflicts_with = "unseen_language")]
    train_language: bool,
    /// Step budget per subtask.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Peak learning rate of fine-tuning.
    #[arg(long)]
    finetune_lr: Option<f64>,
    /// Peak learning rate of pre-training.
    #[arg(long)]
    pretrain_lr: Option<f64>,
    /// Weight of the arm loss (the paper: 1).
    #[arg(long)]
    arm_loss_weight: Option<f64>,
    /// The pre-training study: Table 4's arms (GR-1, w/o video pre-training, w/o video
    /// prediction & pre-training) in D->D, ABC->D and 10% data over 5 seeds, with intervals
    /// (study.json, study.md, study.png in --out; about 100 minutes on 2 cores). A study stopped
    /// and started again skips its finished runs. With --quick: a 1-seed smoke run.
    #[arg(long)]
    study: bool,
    /// Study: how many seeds, from --seed on (default 5).
    #[arg(long, requires = "study")]
    seeds: Option<u64>,
    /// Study: settings, comma-separated, of d_d, abc_d, ten_percent and abc_d_clips_abcd
    /// (ABC->D with clips of all four desks).
    #[arg(long, requires = "study")]
    settings: Option<String>,
    /// Study: arms, comma-separated, of gr1, no_pretraining, no_video_prediction.
    #[arg(long, requires = "study")]
    arms: Option<String>,
    /// Study: stop after this many new runs (the next call goes on from there).
    #[arg(long, requires = "study")]
    max_runs: Option<usize>,
    /// Where the pre-training clips are filmed from: `free` (a person's hand, other
    /// viewpoints; the default) or `robot` (the robot from its static camera: a probe).
    #[arg(long)]
    clip_view: Option<String>,
    /// Steps of the image encoder's own (MAE-style) pre-training.
    #[arg(long)]
    encoder_steps: Option<u64>,
    /// The trunk's width and GPT-2 blocks, `WIDTHxLAYERS` (default 64x3; the paper's is
    /// 384x12): a probe of whether a wider trunk carries video prediction and actions both.
    #[arg(long)]
    trunk: Option<String>,
}

fn print_table(policies: &std::collections::BTreeMap<String, gr1_sim::rollout::EvalSummary>) {
    println!(
        "\n| policy | 1 | 2 | 3 | 4 | 5 | Avg. Len. |\n| --- | --- | --- | --- | --- | --- | --- |"
    );
    for (name, p) in policies {
        let row: Vec<String> = p
            .success_in_a_row
            .iter()
            .map(|v| format!("{:.1}%", 100.0 * v))
            .collect();
        println!("| {name} | {} | {:.2} |", row.join(" | "), p.avg_len);
    }
    println!("\nper-task success of gr1:");
    if let Some(p) = policies.get("gr1") {
        for (t, v) in &p.per_task {
            println!("  {t:28} {:5.1}%", 100.0 * v);
        }
    }
}

struct Bars {
    bar: Option<indicatif::ProgressBar>,
    start: Instant,
}

impl gr1_demo::Ui for Bars {
    fn stage(&mut self, name: &str, total: u64) {
        if let Some(b) = self.bar.take() {
            b.finish();
        }
        let bar = indicatif::ProgressBar::new(total);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:32} {bar:25} {pos}/{len} {elapsed_precise} (eta {eta}) {msg}",
            )
            .expect("template"),
        );
        bar.set_prefix(name.to_string());
        self.bar = Some(bar);
    }
    fn progress(&mut self, done: u64, message: &str) {
        if let Some(b) = &self.bar {
            b.set_position(done);
            b.set_message(message.to_string());
        }
    }
    fn note(&mut self, text: &str) {
        print_note(self.bar.as_ref(), self.start, text)
    }
}

/// A note above `bar`, stamped with the seconds since `start`. A bar that is not drawn (output
/// to a file) prints nothing, so there the note goes to stderr: the notes are the log.
fn print_note(bar: Option<&indicatif::ProgressBar>, start: Instant, text: &str) {
    let line = format!("[{:>5.0} s] {text}", start.elapsed().as_secs_f64());
    match bar {
        Some(b) if !b.is_hidden() => b.println(line),
        _ => eprintln!("{line}"),
    }
}

pub fn run(args: Args) -> Result<ExitCode> {
    if args.study {
        return study(args);
    }
    let mut cfg = if args.quick {
        DemoConfig::quick()
    } else {
        DemoConfig::full()
    };
    apply_sizes(&args, &mut cfg)?;
    cfg.ablation = args.ablation;
    if let Some(s) = &args.scenes {
        cfg.train_scenes = Scene::parse_set(s)?;
    }
    if let Some(c) = args.eval_scene {
        cfg.eval_scene = Scene::from_letter(c)
            .with_context(|| format!("--eval-scene {c}: expected A, B, C or D"))?;
    }
    if let Some(f) = args.data_fraction {
        anyhow::ensure!(
            f > 0.0 && f <= 1.0,
            "--data-fraction {f}: expected a share in (0, 1], e.g. 0.1"
        );
        cfg.data_fraction = Some(f);
    }
    if let Some(d) = &args.clip_desks {
        cfg.clip_desks = Scene::parse_set(d).with_context(|| format!("--clip-desks {d}"))?;
    }
    let mut ui = Bars {
        bar: None,
        start: Instant::now(),
    };
    if let Some(dir) = &args.evaluate {
        let policies = gr1_demo::pipeline::evaluate_model_dir(
            dir,
            &cfg,
            gr1_model::Kernels::FAST,
            args.frozen_cameras,
            &mut ui,
        )
        .with_context(|| format!("evaluating {}", dir.display()))?;
        if let Some(b) = ui.bar.take() {
            b.finish();
        }
        print_table(&policies);
        return Ok(ExitCode::SUCCESS);
    }
    let stages = if cfg.ablation {
        "3 trainings"
    } else {
        "1 training"
    };
    eprintln!(
        "gr1 demo{}: data, pre-training, {stages} of fine-tuning, {} chains; on a 2-core machine \
         about {:.0} minutes (each bar shows its own estimate)",
        if args.quick { " --quick" } else { "" },
        cfg.chains,
        (cfg.estimated_seconds() / 60.0).round().max(1.0),
    );
    let report = gr1_demo::pipeline::run_demo(&cfg, &args.out, &mut ui)
        .with_context(|| format!("gr1 demo into {}", args.out.display()))?;
    if let Some(b) = ui.bar.take() {
        b.finish();
    }
    print_table(&report.policies);
    println!(
        "\nwall time {:.0} s; report in {} (report.md, report.json), checkpoint in {}",
        report.wall_s,
        args.out.display(),
        report.model_dir.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// The overrides that apply to a demo and to every cell of a study.
fn apply_sizes(args: &Args, cfg: &mut DemoConfig) -> Result<()> {
    if let Some(v) = args.seed {
        cfg.seed = v
    }
    cfg.device = args.device.parse()?;
    // A device this build or machine cannot open is refused before anything is written.
    cfg.device.open()?;
    if let Some(v) = args.chains {
        cfg.chains = v
    }
    if args.unseen_language {
        cfg.phrasing = Phrasing::Unseen
    }
    if args.train_language {
        cfg.phrasing = Phrasing::Train
    }
    if let Some(v) = args.max_steps {
        cfg.max_steps = v
    }
    if let Some(v) = args.finetune_lr {
        cfg.finetune_lr = v
    }
    if let Some(v) = args.pretrain_lr {
        cfg.pretrain_lr = v
    }
    if let Some(v) = args.arm_loss_weight {
        cfg.arm_loss_weight = v
    }
    if let Some(v) = args.finetune_steps {
        cfg.finetune_steps = v
    }
    if let Some(v) = args.finetune_video {
        cfg.finetune_video = v
    }
    if let Some(v) = args.pretrain_steps {
        cfg.pretrain_steps = v
    }
    if let Some(v) = args.episodes {
        cfg.episodes = v
    }
    if let Some(v) = args.videos {
        anyhow::ensure!(v > 0, "--videos 0: pre-training needs at least one video");
        cfg.videos = v
    }
    if let Some(v) = args.encoder_steps {
        cfg.encoder_steps = v
    }
    if let Some(v) = &args.clip_view {
        cfg.clip_view = match v.as_str() {
            "free" => gr1_sim::clips::ClipView::Free,
            "robot" => gr1_sim::clips::ClipView::Robot,
            _ => anyhow::bail!("--clip-view {v}: expected `free` or `robot`"),
        };
    }
    if let Some(t) = &args.trunk {
        cfg.trunk = Some(t.parse().map_err(|e| anyhow::anyhow!("--trunk {e}"))?);
    }
    if let Some(t) = &args.tasks {
        cfg.tasks = TaskSet::from_name(t)
            .with_context(|| format!("--tasks {t}: expected `all` or `articulated`"))?;
    }
    Ok(())
}

fn study(args: Args) -> Result<ExitCode> {
    use gr1_demo::study::{Setting, StudyConfig, ARMS};
    for (given, flag) in [
        (args.scenes.is_some(), "--scenes"),
        (args.eval_scene.is_some(), "--eval-scene"),
        (args.data_fraction.is_some(), "--data-fraction"),
        (args.clip_desks.is_some(), "--clip-desks"),
        (args.evaluate.is_some(), "--evaluate"),
        (args.ablation, "--ablation"),
    ] {
        anyhow::ensure!(
            !given,
            "{flag} does not go with --study: the study's settings choose the desks and the data \
             (--settings), and every study runs the ablations (--arms)"
        );
    }
    let mut cfg = if args.quick {
        StudyConfig::quick()
    } else {
        StudyConfig::default_study()
    };
    apply_sizes(&args, &mut cfg.base)?;
    let first = cfg.base.seed;
    if let Some(n) = args.seeds {
        anyhow::ensure!(n > 0, "--seeds {n}: expected at least 1");
        cfg.seeds = (first..first + n).collect();
    } else if args.seed.is_some() {
        let n = cfg.seeds.len() as u64;
        cfg.seeds = (first..first + n).collect();
    }
    if let Some(list) = &args.settings {
        cfg.settings = list
            .split(',')
            .map(|s| {
                Setting::parse(s.trim()).with_context(|| {
                    format!(
                        "--settings: unknown setting `{s}` (expected d_d, abc_d, ten_percent or \
                         abc_d_clips_abcd)"
                    )
                })
            })
            .collect::<Result<_>>()?;
    }
    if let Some(list) = &args.arms {
        cfg.arms = list.split(',').map(|a| a.trim().to_string()).collect();
        if let Some(a) = cfg.arms.iter().find(|a| !ARMS.contains(&a.as_str())) {
            anyhow::bail!("--arms: unknown arm `{a}` (expected {})", ARMS.join(", "));
        }
    }
    eprintln!(
        "gr1 demo --study{}: {} seeds x {} settings x {} arms into {}; on a 2-core machine about \
         {:.0} minutes for the whole study",
        if args.quick { " --quick" } else { "" },
        cfg.seeds.len(),
        cfg.settings.len(),
        cfg.arms.len(),
        args.out.display(),
        (cfg.estimated_seconds() / 60.0).round().max(1.0)
    );
    let bar = indicatif::ProgressBar::new(1);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:30} {percent:>3}% {elapsed_precise} (eta {eta}) {wide_msg}",
        )
        .expect("template"),
    );
    let mut ui = StudyBar {
        bar,
        start: Instant::now(),
    };
    let report = gr1_demo::study::run_study(&cfg, &args.out, args.max_runs, &mut ui)
        .with_context(|| format!("gr1 demo --study into {}", args.out.display()))?;
    ui.bar.finish();
    println!("{}", gr1_demo::study::markdown(&report));
    println!(
        "{} in {:.0} s; study.json, study.md and study.png in {}",
        if report.complete {
            "study complete"
        } else {
            "study not complete yet (run the same command again to go on)"
        },
        report.wall_s,
        args.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// The study's one bar (its length is the study's estimated work).
struct StudyBar {
    bar: indicatif::ProgressBar,
    start: Instant,
}

impl gr1_demo::Ui for StudyBar {
    fn stage(&mut self, _: &str, total: u64) {
        self.bar.set_length(total.max(1));
        self.bar.reset_eta();
    }
    fn progress(&mut self, done: u64, message: &str) {
        self.bar.set_position(done);
        self.bar.set_message(message.to_string());
    }
    fn note(&mut self, text: &str) {
        print_note(Some(&self.bar), self.start, text)
    }
}
