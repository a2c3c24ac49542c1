//! `gr1 demo --quick` itself, at its fixed seed: the fine-tuned policy completes at least 20% of
//! the first tasks of the evaluation chains, and at least 3 times as many as the policy that
//! outputs zero actions on the same chains. A few minutes on a 2-core machine (the test
//! profile is optimised).

use gr1_demo::config::DemoConfig;
use gr1_demo::pipeline::run_demo;
use gr1_demo::Quiet;

/// As in the `gr1` binary: candle allocates a buffer per op, and glibc's allocator spends much
/// of a training step in page faults.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[test]
fn the_quick_demo_completes_first_tasks_the_zero_policy_does_not() {
    let out = tempfile::tempdir().unwrap();
    let report = run_demo(&DemoConfig::quick(), out.path(), &mut Quiet).unwrap();
    let first = |name: &str| report.policies[name].success_in_a_row[0];
    let (gr1, zero) = (first("gr1"), first("zero"));
    eprintln!(
        "--quick: gr1 completes {:.0}% of the first tasks, the zero policy {:.0}%, in {:.0} s",
        100.0 * gr1,
        100.0 * zero,
        report.wall_s
    );
    assert!(gr1 >= 0.2, "gr1 completes {gr1} of the first tasks");
    assert!(gr1 >= 3.0 * zero, "gr1 {gr1} against zero {zero}");
}
