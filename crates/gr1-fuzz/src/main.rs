//! `gr1-fuzz`: runs the fuzz targets under their caps (`run`), replays saved inputs
//! (`replay`), lists the targets (`list`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Parser, Subcommand};
use gr1_fuzz::engine::{self, Caps, Plan};
use gr1_fuzz::targets;
use gr1_kernels::alloc::Capped;

#[global_allocator]
static ALLOC: Capped = Capped::new();

#[derive(Parser)]
#[command(about = "Fuzz gr1's readers on stable Rust, under caps on memory and time")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args, Clone, Copy)]
struct CapArgs {
    /// Memory an execution may hold beyond the harness's own, MiB.
    #[arg(long, default_value_t = 1024)]
    alloc_cap_mb: usize,
    /// Wall time of one execution, ms.
    #[arg(long, default_value_t = 5000)]
    exec_timeout_ms: u64,
}

impl CapArgs {
    fn caps(self) -> Caps {
        Caps {
            alloc_bytes: self.alloc_cap_mb << 20,
            exec_time: Duration::from_millis(self.exec_timeout_ms),
        }
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// The targets and what each reads.
    List,
    /// Fuzzes the targets (all when none is named), each in child processes for --seconds.
    Run {
        /// Target names (see `list`).
        targets: Vec<String>,
        /// Wall time per target, seconds.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// At most this many executions per target.
        #[arg(long)]
        max_execs: Option<u64>,
        /// The run's seed (iteration i of a target with seed s is always the same input).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Where inputs that fail are saved, as `<target>/<kind>-<hash>.bin`.
        #[arg(long, default_value = "fuzz-failures")]
        failures: PathBuf,
        /// Stop a target after this many failures.
        #[arg(long, default_value_t = 20)]
        max_failures: usize,
        #[command(flatten)]
        caps: CapArgs,
    },
    /// Runs saved inputs (files, or folders of them) through a target, under the caps.
    Replay {
        /// The target.
        target: String,
        /// Input files or folders.
        inputs: Vec<PathBuf>,
        #[command(flatten)]
        caps: CapArgs,
    },
    /// One fuzzing child (run by `run`).
    #[command(hide = true)]
    Child {
        target: String,
        #[arg(long)]
        work: PathBuf,
        #[arg(long)]
        seed: u64,
        #[arg(long)]
        from: u64,
        #[arg(long)]
        seconds: f64,
        #[arg(long)]
        max_execs: Option<u64>,
        #[command(flatten)]
        caps: CapArgs,
    },
}

fn target(name: &str) -> Result<Box<dyn targets::Target>, String> {
    targets::by_name(name).ok_or_else(|| {
        let names: Vec<_> = targets::all().iter().map(|t| t.name()).collect();
        format!("no target `{name}`; the targets are {}", names.join(", "))
    })
}

/// Sets the target up in `work`, then caps this process's memory at what it holds now plus
/// the cap, and starts the watchdog.
fn prepare(
    name: &str,
    work: &std::path::Path,
    caps: Caps,
) -> Result<Box<dyn targets::Target>, String> {
    let mut t = target(name)?;
    std::fs::create_dir_all(work).map_err(|e| format!("{}: {e}", work.display()))?;
    t.setup(work)
        .map_err(|e| format!("setting up target {name}: {e}"))?;
    ALLOC.set_cap(ALLOC.live().saturating_add(caps.alloc_bytes));
    engine::start_watchdog(caps.exec_time);
    Ok(t)
}

fn main() -> ExitCode {
    match run(Cli::parse().cmd) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Cmd) -> Result<ExitCode, String> {
    match cmd {
        Cmd::List => {
            for t in targets::all() {
                println!("{:<12} {}", t.name(), t.about());
            }
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Child {
            target,
            work,
            seed,
            from,
            seconds,
            max_execs,
            caps,
        } => {
            let t = prepare(&target, &work, caps.caps())?;
            let deadline = Instant::now() + Duration::from_secs_f64(seconds.max(0.0));
            let tally = engine::fuzz(t.as_ref(), &work, seed, from, deadline, max_execs);
            println!("{}", tally.to_line());
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Run {
            targets: names,
            seconds,
            max_execs,
            seed,
            failures,
            max_failures,
            caps,
        } => {
            let names = if names.is_empty() {
                targets::all()
                    .iter()
                    .map(|t| t.name().to_string())
                    .collect()
            } else {
                for n in &names {
                    target(n)?;
                }
                names
            };
            let work = tempfile::tempdir().map_err(|e| e.to_string())?;
            let plan = Plan {
                exe: std::env::current_exe().map_err(|e| e.to_string())?,
                targets: names,
                seconds,
                max_execs,
                seed,
                failures,
                work: work.path().to_path_buf(),
                caps: caps.caps(),
                max_failures,
            };
            eprintln!(
                "fuzzing {} target(s), {seconds} s each, seed {seed}; caps: {} MiB and {} ms \
                 per execution",
                plan.targets.len(),
                caps.alloc_cap_mb,
                caps.exec_timeout_ms
            );
            let reports = engine::supervise(&plan, |r| {
                eprintln!(
                    "  {:<12} {:>8} execs in {:>5.1} s, {} failure(s)",
                    r.target,
                    r.tally.execs,
                    r.seconds,
                    r.failures.len()
                )
            });
            print!("{}", engine::table(&reports));
            let failed: Vec<_> = reports.iter().flat_map(|r| &r.failures).collect();
            if failed.is_empty() {
                return Ok(ExitCode::SUCCESS);
            }
            for f in &failed {
                println!(
                    "\nFAILURE {} ({}): {}\n{}\nreplay: gr1-fuzz replay {} {}",
                    f.target,
                    f.kind,
                    f.saved.display(),
                    f.stderr_tail,
                    f.target,
                    f.saved.display()
                );
            }
            println!(
                "\n{} failure(s). Once fixed, keep each input as a regression: copy it into \
                 crates/gr1-fuzz/regressions/<target>/.",
                failed.len()
            );
            Ok(ExitCode::FAILURE)
        }
        Cmd::Replay {
            target,
            inputs,
            caps,
        } => {
            let work = tempfile::tempdir().map_err(|e| e.to_string())?;
            let t = prepare(&target, work.path(), caps.caps())?;
            let mut files = Vec::new();
            for p in inputs {
                if p.is_dir() {
                    let mut inner: Vec<PathBuf> = std::fs::read_dir(&p)
                        .map_err(|e| format!("{}: {e}", p.display()))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.is_file())
                        .collect();
                    inner.sort();
                    files.extend(inner);
                } else {
                    files.push(p);
                }
            }
            for f in &files {
                let input = std::fs::read(f).map_err(|e| format!("{}: {e}", f.display()))?;
                let t0 = Instant::now();
                let outcome = match engine::exec(t.as_ref(), &input) {
                    Ok(()) => "ok".to_string(),
                    Err(e) => format!("refused: {}", e.lines().next().unwrap_or("")),
                };
                println!(
                    "{}: {outcome} ({:.1} ms)",
                    f.display(),
                    t0.elapsed().as_secs_f64() * 1e3
                );
            }
            println!("replayed {} input(s) through {target}", files.len());
            Ok(ExitCode::SUCCESS)
        }
    }
}
