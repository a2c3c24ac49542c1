//! `gr1 bench`: timings on this machine, medians of repeated runs.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Result;
use gr1_model::bench::{median, model_workloads};
use gr1_model::{build_model, load_model_dir, Gr1, WeightStore};
use gr1_policy::{Gr1Policy, InferenceMode, PolicyServer, ServerConfig};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum What {
    /// The official evaluation step and its parts (encoders, trunk + heads).
    Model,
    /// Per-control-step latency of the policy, cached against uncached.
    Step,
    /// A loopback load test of `gr1 serve`.
    Serve,
    /// GELU, softmax, LayerNorm, attention, matmuls and the MAE encoder: gr1's kernels
    /// against candle's, on GR-1's shapes.
    Kernels,
    /// Training steps (forward + backward + AdamW) of a fresh model at `--batch` sizes, with
    /// the peak memory.
    Train,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// What to time.
    #[arg(value_enum, default_value = "model")]
    what: What,
    /// Time this model folder instead of a preset with zero weights.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Preset to time when no model folder is given: `calvin` (the official configuration) or `tiny`.
    #[arg(long, default_value = "calvin")]
    preset: String,
    /// Timed repeats per workload (after one warm-up run), or timed steps for `step`.
    #[arg(long, default_value_t = 7)]
    repeats: usize,
    /// Batch sizes of `train`, comma-separated.
    #[arg(long, default_value = "4,8", value_delimiter = ',')]
    batch: Vec<usize>,
    /// Clients of the `serve` load test.
    #[arg(long, default_value_t = 4)]
    clients: usize,
    #[command(flatten)]
    speed: super::SpeedArgs,
}

fn load(args: &Args, k: gr1_model::Kernels) -> Result<Gr1> {
    let dev = args.speed.device()?;
    Ok(match &args.model {
        Some(dir) => load_model_dir(dir, &dev, k)?.0,
        None => {
            let cfg = super::config::preset(&args.preset)?;
            build_model(&cfg, &WeightStore::zeros(), &dev, k)?.0
        }
    })
}

pub fn run(args: Args) -> Result<ExitCode> {
    let kernels = if args.what == What::Train {
        args.speed.training_kernels()?
    } else {
        args.speed.kernels()?
    };
    println!("{}", super::SpeedArgs::describe(kernels));
    if args.what == What::Kernels && !args.speed.on_cpu()? {
        anyhow::bail!(
            "--device: `gr1 bench kernels` compares gr1's CPU kernels with candle's and runs on \
             the CPU only; `bench model`, `step`, `serve` and `train` take --device cuda"
        );
    }
    if args.what == What::Kernels {
        println!(
            "{:55} {:>10} {:>10} {:>8}",
            "kernel", "candle ms", "gr1 ms", "speed-up"
        );
        gr1_model::bench::kernel_workloads(args.repeats, |t| {
            println!(
                "{:55} {:10.2} {:10.2} {:7.2}x",
                t.name,
                t.candle_ms,
                t.gr1_ms,
                t.candle_ms / t.gr1_ms
            );
        })?;
        return Ok(ExitCode::SUCCESS);
    }
    if args.what == What::Train {
        let cfg = match &args.model {
            Some(dir) => gr1_model::io::read_config(&dir.join("config.json"))?,
            None => super::config::preset(&args.preset)?,
        };
        let device = args.speed.device()?;
        println!(
            "gr1 bench train: fresh model, synthetic fine-tuning batches (both cameras, every loss), \
             encoders frozen, {:?} products, on {:?}, {} timed steps after a warm-up, medians",
            kernels.precision, device, args.repeats
        );
        let gib = |b: Option<u64>| {
            b.map_or("n/a".into(), |b| {
                format!("{:.2} GiB", b as f64 / (1u64 << 30) as f64)
            })
        };
        for &b in &args.batch {
            // The cached variant first, so that its peak memory is its own.
            let dir =
                std::env::temp_dir().join(format!("gr1-bench-cache-{}-{b}", std::process::id()));
            let cached = gr1_train::bench::time_training_with(
                &cfg,
                b,
                args.repeats,
                kernels,
                Some(&dir),
                &device,
            );
            let _ = std::fs::remove_dir_all(&dir);
            let cached = cached?;
            let t = gr1_train::bench::time_training_with(
                &cfg,
                b,
                args.repeats,
                kernels,
                None,
                &device,
            )?;
            for (what, t) in [("encoders in the loop", &t), ("feature cache", &cached)] {
                println!(
                    "batch {b:3}, {what:20}: step {:9.0} ms (forward+backward {:.0} ms, optimizer {:.0} ms), {:.3} samples/s, peak RSS so far {}",
                    t.step_ms(),
                    median(&t.forward_backward_ms),
                    median(&t.optimizer_ms),
                    t.samples_per_s(),
                    gib(t.peak_rss_bytes)
                );
                if let Some(g) = t.product_gflop() {
                    println!(
                        "batch {b:3}, {what:20}: matrix products {g:.1} GFLOP a forward+backward pass, {:.0} GFLOP/s over the pass",
                        g / (median(&t.forward_backward_ms) / 1e3)
                    );
                }
            }
            if let (Some(all), Some(trainable)) = (t.product_gflop(), cached.product_gflop()) {
                let ms = median(&t.forward_backward_ms) - median(&cached.forward_backward_ms);
                println!(
                    "batch {b:3}: the frozen encoders add {:.1} GFLOP of products and {:.0} ms to the pass, {:.0} GFLOP/s",
                    all - trainable,
                    ms,
                    (all - trainable) / (ms / 1e3)
                );
            }
            println!(
                "batch {b:3}: the feature cache is {:.2}x the speed of encoders in the loop",
                cached.samples_per_s() / t.samples_per_s()
            );
        }
        return Ok(ExitCode::SUCCESS);
    }
    let model = Arc::new(load(&args, kernels)?);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    println!(
        "gr1 bench {:?}: {} timesteps, batch 1, f32, {} ({threads} CPU threads available), {} repeats, medians",
        args.what,
        args.speed.device,
        model.config().seq_len,
        args.repeats
    );
    match args.what {
        What::Model => {
            model_workloads(&model, args.repeats, |t| {
                let (lo, hi) = t
                    .samples_ms
                    .iter()
                    .fold((f64::INFINITY, 0f64), |(lo, hi), &x| (lo.min(x), hi.max(x)));
                println!(
                    "{:55} {:9.1} ms   (min {:.1}, max {:.1})",
                    t.name,
                    t.median_ms(),
                    lo,
                    hi
                );
            })?;
        }
        What::Step => {
            let tok = Arc::new(gr1_model::sources::load_tokenizer(&super::hub_options()));
            let mut cached =
                Gr1Policy::new(Arc::clone(&model), Arc::clone(&tok), InferenceMode::Cached);
            let mut uncached = Gr1Policy::new(Arc::clone(&model), tok, InferenceMode::Uncached);
            // Interleave the two so that machine noise hits both alike.
            gr1_policy::bench::warm_up(&mut cached)?;
            gr1_policy::bench::warm_up(&mut uncached)?;
            let (mut c, mut u) = (Vec::new(), Vec::new());
            for s in 0..args.repeats.max(1) {
                c.push(gr1_policy::bench::timed_step(&mut cached, 100 + s)?);
                u.push(gr1_policy::bench::timed_step(&mut uncached, 100 + s)?);
            }
            let (mc, mu) = (median(&c), median(&u));
            println!(
                "{:55} {:9.1} ms",
                "policy step, cached (2 new images + trunk)", mc
            );
            println!(
                "{:55} {:9.1} ms",
                "policy step, uncached (official: 20 images + trunk)", mu
            );
            println!("{:55} {:9.2}x", "speed-up of caching", mu / mc);
        }
        What::Kernels | What::Train => unreachable!("handled above"),
        What::Serve => {
            let tok = Arc::new(gr1_model::sources::load_tokenizer(&super::hub_options()));
            let server = PolicyServer::new(Arc::clone(&model), tok, ServerConfig::default());
            let addr = server.spawn("127.0.0.1:0")?;
            let report = gr1_policy::bench::load_test(
                &format!("ws://{addr}"),
                args.clients,
                args.repeats,
                |c, s| {
                    let o = gr1_policy::bench::synthetic_observation(s + c);
                    let mut state = o.arm.to_vec();
                    state.push(o.gripper);
                    gr1_policy::client::observation(
                        &o.rgb_static,
                        o.rgb_gripper.as_ref(),
                        &state,
                        "open the drawer",
                        s == 0,
                    )
                },
            )?;
            println!("{report}");
            if report.failed > 0 {
                return Ok(ExitCode::FAILURE);
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
