//! The fuzzing loop and its supervisor.
//!
//! The loop ([`fuzz`]) runs in a child process: before each execution it writes the input to
//! `<work>/current` (the iteration number, then the bytes), so that when the child dies (a
//! panic, an abort of a failed allocation over the cap, a stack overflow, the watchdog's
//! exit after the time cap) the supervisor ([`supervise`]) still has the input. The
//! supervisor saves it as `<failures>/<target>/<kind>-<hash>.bin`, the form the regression
//! corpus takes, and starts a new child from the next iteration until the time is spent.
//!
//! There is no coverage instrumentation on stable Rust; the loop keeps, besides the seeds,
//! every input that gave an error it had not seen yet (digits removed), and mutates those too.

use std::collections::BTreeSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use crate::mutate::havoc;
use crate::rng::Rng;
use crate::targets::Target;

/// Bytes of mutated inputs the loop keeps for further mutation, besides the seeds.
const POOL_BYTES: usize = 128 << 20;

/// Exit code of a child whose execution ran over the time cap.
pub const TIMEOUT_EXIT: i32 = 70;
/// Exit code of a child whose mutator panicked: a bug of the harness, not of a reader.
pub const MUTATOR_EXIT: i32 = 71;

/// The caps an execution runs under.
#[derive(Debug, Clone, Copy)]
pub struct Caps {
    /// Bytes an execution may hold beyond what the harness holds.
    pub alloc_bytes: usize,
    /// Wall time of one execution.
    pub exec_time: Duration,
}

impl Default for Caps {
    fn default() -> Self {
        Self {
            alloc_bytes: 1 << 30,
            exec_time: Duration::from_secs(5),
        }
    }
}

/// What a fuzzing child did.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Tally {
    /// Executions.
    pub execs: u64,
    /// Of which the reader returned an error.
    pub errors: u64,
    /// Distinct error texts (digits removed).
    pub kinds: usize,
    /// Inputs kept for further mutation.
    pub kept: usize,
    /// The slowest execution, ms.
    pub slowest_ms: f64,
}

impl Tally {
    /// One line of `key=value`, as the child prints it last.
    pub fn to_line(&self) -> String {
        format!(
            "tally execs={} errors={} kinds={} kept={} slowest_ms={:.1}",
            self.execs, self.errors, self.kinds, self.kept, self.slowest_ms
        )
    }

    /// Reads [`Tally::to_line`]'s line from a child's output.
    pub fn from_output(out: &str) -> Option<Self> {
        let line = out.lines().rev().find(|l| l.starts_with("tally "))?;
        let get = |k: &str| -> Option<f64> {
            line.split_whitespace()
                .find_map(|kv| kv.strip_prefix(k)?.strip_prefix('='))?
                .parse()
                .ok()
        };
        Some(Self {
            execs: get("execs")? as u64,
            errors: get("errors")? as u64,
            kinds: get("kinds")? as usize,
            kept: get("kept")? as usize,
            slowest_ms: get("slowest_ms")?,
        })
    }
}

/// When the process started its first guarded execution.
static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
/// Milliseconds since [`EPOCH`] of the execution in progress (0: none).
static EXEC_STARTED_MS: AtomicU64 = AtomicU64::new(0);

fn since_epoch_ms() -> u64 {
    let epoch = *EPOCH.get_or_init(|| Instant::now() - Duration::from_millis(1));
    epoch.elapsed().as_millis() as u64
}

/// Starts the watchdog: the process ends with [`TIMEOUT_EXIT`] when one [`exec`] runs over
/// `cap`. It also makes a panic during an execution abort the process, on any thread, as
/// cargo-fuzz's `panic = "abort"` does: a reader that catches a panic of a crate it calls
/// (to turn it into an error) still has a bug worth a saved input.
pub fn start_watchdog(cap: Duration) {
    since_epoch_ms();
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        default_hook(info);
        if EXEC_STARTED_MS.load(Ordering::Relaxed) != 0 {
            std::process::abort();
        }
    }));
    std::thread::spawn(move || loop {
        std::thread::sleep(Duration::from_millis(50));
        let started = EXEC_STARTED_MS.load(Ordering::Relaxed);
        if started != 0 && since_epoch_ms().saturating_sub(started) > cap.as_millis() as u64 {
            eprintln!("gr1-fuzz: one execution ran over the cap of {cap:?}");
            std::process::exit(TIMEOUT_EXIT);
        }
    });
}

/// Runs `target` on `input` under the watchdog.
pub fn exec(target: &dyn Target, input: &[u8]) -> Result<(), String> {
    EXEC_STARTED_MS.store(since_epoch_ms(), Ordering::Relaxed);
    let r = target.run(input);
    EXEC_STARTED_MS.store(0, Ordering::Relaxed);
    r
}

/// An error text with its numbers removed, so that errors differing only in a size count once.
fn error_kind(e: &str) -> String {
    e.chars()
        .filter(|c| !c.is_ascii_digit())
        .take(160)
        .collect()
}

/// The fuzzing loop of one target, from iteration `from` until `deadline` or `max_execs`:
/// the body of a child process. `target` is set up already, and the watchdog started.
pub fn fuzz(
    target: &dyn Target,
    work: &Path,
    seed: u64,
    from: u64,
    deadline: Instant,
    max_execs: Option<u64>,
) -> Tally {
    let current = work.join("current");
    let mut pool: Vec<Vec<u8>> = target.seeds().to_vec();
    let mut pool_bytes = 0usize;
    let mut seen = BTreeSet::new();
    let mut tally = Tally::default();
    let max_len = pool.iter().map(Vec::len).max().unwrap_or(0) * 2 + 65_536;
    for iter in from.. {
        if Instant::now() >= deadline || max_execs.is_some_and(|m| tally.execs >= m) {
            break;
        }
        let mut rng = Rng::for_iteration(target.name(), seed, iter);
        let made = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            if rng.chance(0.6) || pool.len() == target.seeds().len() {
                target.mutate(&mut rng)
            } else {
                let mut v = rng.pick(&pool[target.seeds().len()..]).clone();
                havoc(&mut rng, &mut v, &pool, max_len);
                v
            }
        }));
        let Ok(input) = made else {
            eprintln!(
                "gr1-fuzz: the mutator of {} panicked at iteration {iter}",
                target.name()
            );
            std::process::exit(MUTATOR_EXIT);
        };
        let mut record = iter.to_le_bytes().to_vec();
        record.extend_from_slice(&input);
        if let Err(e) = std::fs::write(&current, &record) {
            eprintln!("gr1-fuzz: cannot write {}: {e}", current.display());
            std::process::exit(2);
        }
        let t = Instant::now();
        let result = exec(target, &input);
        tally.slowest_ms = tally.slowest_ms.max(t.elapsed().as_secs_f64() * 1e3);
        tally.execs += 1;
        if let Err(e) = result {
            tally.errors += 1;
            // The pool is the harness's own memory, under the same cap as the readers: at
            // most 256 inputs and 128 MiB (the weight files of `pt` and `safetensors` are
            // megabytes each, and 127 of them once crossed the 1 GiB cap).
            if seen.insert(error_kind(&e))
                && pool.len() < target.seeds().len() + 256
                && pool_bytes + input.len() <= POOL_BYTES
            {
                pool_bytes += input.len();
                pool.push(input);
            }
        }
    }
    tally.kinds = seen.len();
    tally.kept = pool.len() - target.seeds().len();
    tally
}

/// One input that broke a reader.
#[derive(Debug, Clone)]
pub struct Failure {
    /// The target.
    pub target: String,
    /// `panic`, `alloc-over-cap`, `stack-overflow`, `timeout`, `crash`, `error-exit`, or
    /// `mutator-bug` (the harness's own).
    pub kind: &'static str,
    /// Where the input was saved.
    pub saved: PathBuf,
    /// The last lines the child wrote to stderr.
    pub stderr_tail: String,
}

/// The kind of failure from a child's exit status and its stderr.
pub fn classify(status: &std::process::ExitStatus, stderr: &str) -> &'static str {
    use std::os::unix::process::ExitStatusExt as _;
    if status.code() == Some(TIMEOUT_EXIT) {
        "timeout"
    } else if status.code() == Some(MUTATOR_EXIT) {
        "mutator-bug"
    } else if stderr.contains("memory allocation of") {
        "alloc-over-cap"
    } else if stderr.contains("has overflowed its stack") {
        "stack-overflow"
    } else if stderr.contains("panicked at") {
        "panic"
    } else if status.signal().is_some() {
        "crash"
    } else {
        "error-exit"
    }
}

/// FNV-1a of `bytes`, to name a saved input.
pub fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    })
}

/// What the supervisor did for one target.
#[derive(Debug, Clone)]
pub struct TargetReport {
    /// The target.
    pub target: String,
    /// The children's tallies summed (executions of children that died counted to the input
    /// that killed them).
    pub tally: Tally,
    /// Wall time spent.
    pub seconds: f64,
    /// Inputs that broke the reader.
    pub failures: Vec<Failure>,
}

/// How [`supervise`] runs.
#[derive(Debug, Clone)]
pub struct Plan {
    /// The `gr1-fuzz` executable (children are this program with `child`).
    pub exe: PathBuf,
    /// Targets by name.
    pub targets: Vec<String>,
    /// Wall time per target.
    pub seconds: f64,
    /// At most this many executions per target.
    pub max_execs: Option<u64>,
    /// The run's seed.
    pub seed: u64,
    /// Where failing inputs are saved.
    pub failures: PathBuf,
    /// Scratch space.
    pub work: PathBuf,
    /// Caps per execution.
    pub caps: Caps,
    /// Stop a target after this many failures.
    pub max_failures: usize,
}

/// Runs each target in child processes for its share of time, restarting a child after each
/// failure from the next iteration.
pub fn supervise(plan: &Plan, mut progress: impl FnMut(&TargetReport)) -> Vec<TargetReport> {
    let mut reports = Vec::new();
    for name in &plan.targets {
        let work = plan.work.join(name);
        let _ = std::fs::create_dir_all(&work);
        let started = Instant::now();
        let deadline = started + Duration::from_secs_f64(plan.seconds);
        let mut report = TargetReport {
            target: name.clone(),
            tally: Tally::default(),
            seconds: 0.0,
            failures: Vec::new(),
        };
        let mut from = 0u64;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let execs_left = plan.max_execs.map(|m| m.saturating_sub(report.tally.execs));
            if left.is_zero() || execs_left == Some(0) {
                break;
            }
            let stderr_path = work.join("stderr");
            let _ = std::fs::remove_file(work.join("current"));
            let mut cmd = Command::new(&plan.exe);
            cmd.arg("child")
                .arg(name)
                .args(["--work", &work.display().to_string()])
                .args(["--seed", &plan.seed.to_string()])
                .args(["--from", &from.to_string()])
                .args(["--seconds", &format!("{:.3}", left.as_secs_f64())])
                .args(["--alloc-cap-mb", &(plan.caps.alloc_bytes >> 20).to_string()])
                .args([
                    "--exec-timeout-ms",
                    &plan.caps.exec_time.as_millis().to_string(),
                ])
                .env("RAYON_NUM_THREADS", "1")
                .env("RUST_BACKTRACE", "0")
                .stdout(Stdio::piped());
            if let Some(m) = execs_left {
                cmd.args(["--max-execs", &m.to_string()]);
            }
            match std::fs::File::create(&stderr_path) {
                Ok(f) => cmd.stderr(f),
                Err(_) => cmd.stderr(Stdio::null()),
            };
            let out = match cmd.output() {
                Ok(o) => o,
                Err(e) => {
                    eprintln!("gr1-fuzz: cannot start {}: {e}", plan.exe.display());
                    break;
                }
            };
            let stderr = std::fs::read_to_string(&stderr_path).unwrap_or_default();
            if out.status.success() {
                if let Some(t) = Tally::from_output(&String::from_utf8_lossy(&out.stdout)) {
                    add(&mut report.tally, &t);
                }
                break;
            }
            // The child died: the input it was running is in `current`.
            let record = std::fs::read(work.join("current")).unwrap_or_default();
            let kind = classify(&out.status, &stderr);
            let tail: String = {
                let lines: Vec<&str> = stderr.lines().collect();
                lines[lines.len().saturating_sub(8)..].join("\n")
            };
            if record.len() < 8 || kind == "mutator-bug" {
                let why = if kind == "mutator-bug" {
                    "(a bug of the harness: no reader ran)"
                } else {
                    "(no input recorded; the child died in setup)"
                };
                report.failures.push(Failure {
                    target: name.clone(),
                    kind,
                    saved: PathBuf::new(),
                    stderr_tail: format!("{why}\n{tail}"),
                });
                break;
            }
            let iter = u64::from_le_bytes(record[..8].try_into().unwrap());
            let input = &record[8..];
            let dir = plan.failures.join(name);
            let saved = dir.join(format!("{kind}-{:016x}.bin", fnv(input)));
            let _ = std::fs::create_dir_all(&dir).and_then(|_| std::fs::write(&saved, input));
            report.tally.execs += iter + 1 - from;
            report.failures.push(Failure {
                target: name.clone(),
                kind,
                saved,
                stderr_tail: tail,
            });
            if report.failures.len() >= plan.max_failures {
                break;
            }
            from = iter + 1;
        }
        report.seconds = started.elapsed().as_secs_f64();
        progress(&report);
        reports.push(report);
    }
    reports
}

fn add(a: &mut Tally, b: &Tally) {
    a.execs += b.execs;
    a.errors += b.errors;
    a.kinds = a.kinds.max(b.kinds);
    a.kept = a.kept.max(b.kept);
    a.slowest_ms = a.slowest_ms.max(b.slowest_ms);
}

/// The summary table of a run.
pub fn table(reports: &[TargetReport]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<12} {:>9} {:>8} {:>9} {:>7} {:>12} {:>9}",
        "target", "execs", "execs/s", "errors", "kinds", "slowest ms", "failures"
    );
    for r in reports {
        let _ = writeln!(
            s,
            "{:<12} {:>9} {:>8.0} {:>9} {:>7} {:>12.1} {:>9}",
            r.target,
            r.tally.execs,
            r.tally.execs as f64 / r.seconds.max(1e-9),
            r.tally.errors,
            r.tally.kinds,
            r.tally.slowest_ms,
            r.failures.len()
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tally_lines_round_trip_and_error_kinds_ignore_numbers() {
        let t = Tally {
            execs: 12,
            errors: 5,
            kinds: 3,
            kept: 2,
            slowest_ms: 4.5,
        };
        assert_eq!(
            Tally::from_output(&format!("noise\n{}\n", t.to_line())),
            Some(t)
        );
        assert_eq!(
            error_kind("shape (2, 3) of 17 bytes"),
            error_kind("shape (9, 1) of 4 bytes")
        );
    }
}
