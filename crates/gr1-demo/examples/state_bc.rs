//! Privileged-state behaviour cloning in `gr1-sim`: what the demo's data allows a policy that
//! needs no vision and no language understanding.
//!
//! The policy is a 3-layer MLP given the true state (the hand's pose over the last 4 steps, the
//! gripper, the door, drawer, lever and lights, every block's position and yaw relative to the
//! hand) and the task as a one-hot vector, trained on the scripted expert's recorded actions
//! (mean squared error on the 7-D `rel_actions`, AdamW with cosine decay, batches of 64). It is
//! then evaluated as the demo evaluates GR-1: the first task of each evaluation chain, in closed
//! loop, up to 90 steps, judged by the task oracle. GR-1 has to learn the same mapping from
//! pixels and words, so this is an upper bound for a policy trained on the same demonstrations.
//!
//! ```sh
//! cargo run --release -p gr1-demo --example state_bc -- --episodes 60 --tasks 4 --steps 20000
//! cargo run --release -p gr1-demo --example state_bc -- --episodes 2400 --tasks 1 --hidden 256
//! cargo run --release -p gr1-demo --example state_bc -- --training-starts   # fit, not transfer
//! ```
//!
//! Options: `--episodes N` (default 60, as `gr1 demo --quick`), `--tasks K` per episode
//! (4), `--steps S` (20000), `--hidden H` (512), `--chains C` (100), `--no-scene` (robot state
//! and task only), `--training-starts` (evaluate from the start states and first tasks of the
//! training episodes instead of the demo's evaluation chains), `--task-set all|articulated`
//! (all; `articulated` is `gr1 demo --quick`'s 8 tasks of the door, drawer, button and switch),
//! `--seed` (0).

use std::collections::BTreeMap;

use candle_core::{Device, Tensor, Var};
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use gr1_demo::config::DemoConfig;
use gr1_sim::chain::{draw_task, Chain};
use gr1_sim::episode::{record_episode, CameraSizes};
use gr1_sim::expert::ExpertConfig;
use gr1_sim::rng::SimRng;
use gr1_sim::task::{Task, TaskSet};
use gr1_sim::world::World;

/// candle allocates a buffer per op; glibc's allocator makes this loop spend half its time in
/// page faults (as the `gr1` binary measured), mimalloc keeps freed memory for reuse.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Steps of hand history the policy sees.
const HISTORY: usize = 4;

struct Options {
    episodes: u64,
    tasks: usize,
    steps: usize,
    hidden: usize,
    chains: usize,
    scene: bool,
    training_starts: bool,
    task_set: TaskSet,
    seed: u64,
}

fn options() -> anyhow::Result<Options> {
    let mut o = Options {
        episodes: 60,
        tasks: 4,
        steps: 20_000,
        hidden: 512,
        chains: 100,
        scene: true,
        training_starts: false,
        task_set: TaskSet::All,
        seed: 0,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = |name: &str| -> anyhow::Result<u64> {
            let v = args
                .next()
                .ok_or_else(|| anyhow::anyhow!("{name} needs a value"))?;
            v.parse()
                .map_err(|_| anyhow::anyhow!("{name}: expected a whole number, got {v:?}"))
        };
        match a.as_str() {
            "--episodes" => o.episodes = value(&a)?,
            "--tasks" => o.tasks = value(&a)? as usize,
            "--steps" => o.steps = value(&a)? as usize,
            "--hidden" => o.hidden = value(&a)? as usize,
            "--chains" => o.chains = value(&a)? as usize,
            "--seed" => o.seed = value(&a)?,
            "--no-scene" => o.scene = false,
            "--training-starts" => o.training_starts = true,
            "--task-set" => {
                let v = args.next().unwrap_or_default();
                o.task_set = TaskSet::from_name(&v).ok_or_else(|| {
                    anyhow::anyhow!("--task-set: expected `all` or `articulated`, got {v:?}")
                })?
            }
            other => anyhow::bail!("unknown option {other:?} (see the file's header)"),
        }
    }
    Ok(o)
}

/// The policy's input: hand pose and gripper over the last [`HISTORY`] steps (earlier poses
/// relative to the current one), optionally the articulated objects and the blocks relative to
/// the hand, and the task one-hot.
fn features(history: &[[f32; 15]], scene: &[f32; 24], task: usize, with_scene: bool) -> Vec<f32> {
    let now = history[history.len() - 1];
    let mut v = Vec::with_capacity(96);
    for k in 0..HISTORY {
        let back = HISTORY - 1 - k;
        let r = history[history.len().saturating_sub(1 + back)];
        let origin = if back == 0 { [0.0; 15] } else { now };
        for d in [0, 1, 2, 5] {
            v.push((r[d] - origin[d]) * 10.0);
        }
        v.push(r[6] * 10.0);
        v.push(r[14]);
    }
    if with_scene {
        v.extend(scene[..6].iter().map(|x| x * 5.0));
        for b in 0..3 {
            for d in 0..3 {
                v.push((scene[6 + 6 * b + d] - now[d]) * 10.0);
            }
            let yaw = scene[11 + 6 * b] - now[5];
            v.extend([yaw.sin(), yaw.cos()]);
        }
    }
    let mut one_hot = vec![0.0; Task::all().len()];
    one_hot[task] = 1.0;
    v.extend(one_hot);
    v
}

struct Mlp {
    layers: Vec<(Var, Var)>,
}

impl Mlp {
    /// He-initialised layers drawn from `rng` (so a seed gives the same run).
    fn new(dims: &[usize], rng: &mut SimRng) -> candle_core::Result<Self> {
        let layers = dims
            .windows(2)
            .map(|d| {
                let scale = (2.0 / d[0] as f32).sqrt();
                let w: Vec<f32> = (0..d[0] * d[1]).map(|_| rng.normal() * scale).collect();
                Ok((
                    Var::from_tensor(&Tensor::from_vec(w, (d[0], d[1]), &Device::Cpu)?)?,
                    Var::zeros(d[1], candle_core::DType::F32, &Device::Cpu)?,
                ))
            })
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { layers })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (i, (w, b)) in self.layers.iter().enumerate() {
            h = h.matmul(w.as_tensor())?.broadcast_add(b.as_tensor())?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }

    fn vars(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }
}

fn task_index(t: Task) -> usize {
    Task::all()
        .iter()
        .position(|x| *x == t)
        .expect("a task of Task::all")
}

fn main() -> anyhow::Result<()> {
    let o = options()?;
    let demo = DemoConfig {
        seed: o.seed,
        chains: o.chains,
        tasks: o.task_set,
        ..DemoConfig::quick()
    };
    let scene = demo.train_scenes[0];
    let tiny = CameraSizes {
        static_size: 8,
        gripper_size: 8,
    };
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for i in 0..o.episodes {
        let ep = record_episode(
            scene,
            o.task_set,
            o.seed,
            i,
            o.tasks,
            tiny,
            ExpertConfig::default(),
        );
        for s in &ep.segments {
            let frames = &ep.frames[s.start..=s.end];
            let history: Vec<[f32; 15]> = frames.iter().map(|f| f.robot_obs).collect();
            for (t, f) in frames.iter().enumerate() {
                xs.push(features(
                    &history[..=t],
                    &f.scene_obs,
                    task_index(s.task),
                    o.scene,
                ));
                ys.push(f.rel_actions.to_vec());
            }
        }
    }
    let (n, dim) = (xs.len(), xs[0].len());
    println!(
        "{} episodes of {} tasks: {n} labelled steps, {dim} inputs",
        o.episodes, o.tasks
    );
    let x = Tensor::from_vec(xs.concat(), (n, dim), &Device::Cpu)?;
    let y = Tensor::from_vec(ys.concat(), (n, 7), &Device::Cpu)?;

    let mut rng = SimRng::derive(o.seed, 0x5b_c0de);
    let mlp = Mlp::new(&[dim, o.hidden, o.hidden, 7], &mut rng)?;
    let lr = 1e-3;
    let mut opt = AdamW::new(
        mlp.vars(),
        ParamsAdamW {
            lr,
            weight_decay: 0.0,
            ..Default::default()
        },
    )?;
    let batch = 64;
    for step in 0..=o.steps {
        let ids: Vec<u32> = (0..batch).map(|_| rng.below(n) as u32).collect();
        let ids = Tensor::new(ids.as_slice(), &Device::Cpu)?;
        let pred = mlp.forward(&x.index_select(&ids, 0)?)?;
        let loss = (pred - y.index_select(&ids, 0)?)?.sqr()?.mean_all()?;
        if step % 2000 == 0 {
            println!("step {step:6}: loss {:.4}", loss.to_scalar::<f32>()?);
        }
        let progress = step as f64 / o.steps.max(1) as f64;
        opt.set_learning_rate(lr * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()));
        opt.backward_step(&loss)?;
    }

    let chains: Vec<Chain> = if o.training_starts {
        (0..o.chains as u64)
            .map(|i| {
                // record_episode's first draws: the start state, then the first task.
                let mut rng = SimRng::derive(o.seed, i);
                let start = World::random(scene, &mut rng);
                let first = draw_task(&start, o.task_set, &[], o.tasks == 1, &mut rng);
                Chain {
                    start,
                    tasks: first.into_iter().collect(),
                }
            })
            .filter(|c| !c.tasks.is_empty())
            .collect()
    } else {
        gr1_demo::pipeline::eval_chains(&demo)
    };
    let mut per_task: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for c in &chains {
        let task = c.tasks[0];
        let start = c.start.clone();
        let mut w = start.clone();
        let mut history = vec![w.robot_obs()];
        let mut done = false;
        for _ in 0..demo.max_steps {
            let f = features(&history, &w.scene_obs(), task_index(task), o.scene);
            let a = mlp
                .forward(&Tensor::from_vec(f, (1, dim), &Device::Cpu)?)?
                .squeeze(0)?
                .to_vec1::<f32>()?;
            let mut action: [f32; 7] = std::array::from_fn(|k| a[k].clamp(-1.0, 1.0));
            action[6] = if a[6] < 0.0 { -1.0 } else { 1.0 };
            w.step(&action);
            history.push(w.robot_obs());
            if task.succeeded(&start, &w) {
                done = true;
                break;
            }
        }
        let e = per_task.entry(task.name()).or_default();
        e.0 += done as usize;
        e.1 += 1;
    }
    let ok: usize = per_task.values().map(|e| e.0).sum();
    println!(
        "first-task success: {ok}/{} ({:.0}%) on {}",
        chains.len(),
        100.0 * ok as f64 / chains.len().max(1) as f64,
        if o.training_starts {
            "the training episodes' starts"
        } else {
            "the demo's evaluation chains"
        }
    );
    for (task, (k, m)) in per_task {
        println!("  {task:28} {k}/{m}");
    }
    Ok(())
}
