//! The fuzz harness as CI runs it: every seed reads, the harness catches each kind of
//! failure, every input that ever failed replays cleanly, and a bounded run of every target
//! finds nothing.

use std::path::{Path, PathBuf};
use std::process::Command;

fn gr1_fuzz(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gr1-fuzz"))
        .args(args)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

fn regressions() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions")
}

/// A seed the reader refuses would make every mutation of it a test of one error path: each
/// target's seeds must read.
#[test]
fn every_seed_reads() {
    for mut t in gr1_fuzz::targets::all() {
        let work = tempfile::tempdir().unwrap();
        t.setup(work.path()).unwrap();
        assert!(!t.seeds().is_empty(), "{} has no seed", t.name());
        for (i, seed) in t.seeds().iter().enumerate() {
            if let Err(e) = t.run(seed) {
                panic!("{} refuses its seed {i}: {e}", t.name());
            }
        }
    }
}

#[test]
fn the_harness_catches_saves_and_names_each_kind_of_failure() {
    let dir = tempfile::tempdir().unwrap();
    let failures = dir.path().join("failures");
    let (ok, text) = gr1_fuzz(&[
        "run",
        "canary",
        "--seconds",
        "60",
        "--max-execs",
        "60",
        "--alloc-cap-mb",
        "256",
        "--exec-timeout-ms",
        "500",
        "--max-failures",
        "40",
        "--failures",
        failures.to_str().unwrap(),
    ]);
    assert!(!ok, "{text}");
    let mut kinds: Vec<String> = std::fs::read_dir(failures.join("canary"))
        .unwrap()
        .map(|e| {
            let name = e.unwrap().file_name().into_string().unwrap();
            name.rsplit_once('-').unwrap().0.to_string()
        })
        .collect();
    kinds.sort();
    kinds.dedup();
    assert_eq!(
        kinds,
        ["alloc-over-cap", "panic", "stack-overflow", "timeout"],
        "{text}"
    );
    // Each saved input replays to the same death, and the clean input reads.
    for (byte, dies) in [(0u8, false), (1, true), (2, true)] {
        let f = dir.path().join(format!("input-{byte}"));
        std::fs::write(&f, [byte]).unwrap();
        let (ok, text) = gr1_fuzz(&[
            "replay",
            "canary",
            f.to_str().unwrap(),
            "--alloc-cap-mb",
            "256",
        ]);
        assert_eq!(ok, !dies, "{text}");
    }
}

#[test]
fn every_input_that_ever_failed_replays_cleanly() {
    let mut replayed = 0;
    for e in std::fs::read_dir(regressions()).unwrap() {
        let dir = e.unwrap().path();
        if !dir.is_dir() {
            continue;
        }
        let target = dir.file_name().unwrap().to_str().unwrap().to_string();
        let (ok, text) = gr1_fuzz(&["replay", &target, dir.to_str().unwrap()]);
        assert!(ok, "{target}: {text}");
        assert!(
            !text.contains(": ok ("),
            "a saved hostile input was accepted: {text}"
        );
        replayed += text.lines().filter(|l| l.contains(": refused:")).count();
    }
    assert!(replayed > 0, "no regression inputs");
    eprintln!("{replayed} regression inputs replayed, each refused with an error");
}

/// Every target for its first `GR1_FUZZ_EXECS` executions (default 1000), within
/// `GR1_FUZZ_SECONDS` (default 30) each. The executions follow a fixed sequence (each input
/// is drawn from its iteration's seed and the errors seen before it), so a run is the same on
/// every machine, or a prefix of it where the time runs out first: CI fails on a change to
/// the code, never on a faster machine reaching new inputs. The table is printed.
#[test]
fn a_bounded_run_of_every_target_finds_nothing() {
    let execs = std::env::var("GR1_FUZZ_EXECS").unwrap_or_else(|_| "1000".into());
    let seconds = std::env::var("GR1_FUZZ_SECONDS").unwrap_or_else(|_| "30".into());
    let failures = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fuzz-failures");
    let (ok, text) = gr1_fuzz(&[
        "run",
        "--max-execs",
        &execs,
        "--seconds",
        &seconds,
        "--failures",
        failures.to_str().unwrap(),
    ]);
    eprintln!("{text}");
    assert!(ok, "{text}");
    for t in [
        "npy",
        "npz",
        "lang_ann",
        "calvin",
        "pt",
        "safetensors",
        "mcap",
        "clips",
        "lerobot",
        "wire",
    ] {
        let line = text
            .lines()
            .find(|l| l.starts_with(t) && l.split_whitespace().count() == 7)
            .unwrap_or_else(|| panic!("no line for {t}: {text}"));
        let execs: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!(execs > 20, "{t} ran only {execs} executions: {text}");
    }
}
