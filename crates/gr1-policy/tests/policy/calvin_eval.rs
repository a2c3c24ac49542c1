//! scripts/calvin_eval.py --merge: one report from evaluations that split CALVIN's chains with
//! --start and ran side by side. Needs Python with numpy, msgpack and websockets (the script's
//! imports; required in CI). The chains themselves need calvin_env, which CI cannot install.

use std::path::Path;
use std::process::{Command, Output};

use serde_json::{json, Value};

fn part(dir: &Path, start: usize, lengths: &[usize], server: &str) {
    let chain = [
        "open_drawer",
        "turn_on_led",
        "move_slider_left",
        "turn_on_lightbulb",
        "close_drawer",
    ];
    let (mut successes, mut attempts) = (serde_json::Map::new(), serde_json::Map::new());
    for &done in lengths {
        for (k, task) in chain.iter().enumerate().take((done + 1).min(5)) {
            let bump = |m: &mut serde_json::Map<String, Value>| {
                let n = m.get(*task).and_then(Value::as_u64).unwrap_or(0);
                m.insert(task.to_string(), json!(n + 1));
            };
            bump(&mut attempts);
            if k < done {
                bump(&mut successes);
            }
        }
    }
    let report = json!({
        "chains": "restricted to articulated", "start": start, "num_chains": lengths.len(),
        "chain_lengths": lengths, "successes": successes, "attempts": attempts,
        "steps": 1000 * lengths.len(), "env_step_ms": 70.0 + start as f64, "policy_step_ms": 6.0,
        "wall_s": 100.0 * lengths.len() as f64, "calvin_env_commit": "797142c",
        "server": {"model": server},
    });
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("results.json"), report.to_string()).unwrap();
}

fn merge(python: &str, parts: &[&Path], out: &Path) -> Output {
    Command::new(python)
        .arg(gr1_testkit::repo_root().join("scripts/calvin_eval.py"))
        .arg("--merge")
        .args(parts)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Asserts that the merge fails with `message` in its error.
fn refused(python: &str, parts: &[&Path], out: &Path, message: &str) {
    let run = merge(python, parts, out);
    assert!(!run.status.success(), "merged: {}", stderr(&run));
    assert!(stderr(&run).contains(message), "{}", stderr(&run));
}

#[test]
fn merged_parts_give_the_report_of_all_their_chains() {
    let Some(py) = gr1_testkit::python_with(&["numpy", "msgpack", "websockets"]) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, out) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("all"),
    );
    part(&a, 0, &[5, 3, 0], "gr1");
    part(&b, 3, &[1, 2], "gr1");
    // Part a was resumed: it timed 1,000 of its 3,000 steps itself.
    let path = a.join("results.json");
    let mut resumed: Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    resumed["timed_steps"] = json!(1000);
    std::fs::write(&path, resumed.to_string()).unwrap();
    // Given in either order, the parts are put in chain order.
    let run = merge(&py, &[&b, &a], &out);
    assert!(run.status.success(), "{}", stderr(&run));
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(report["chain_lengths"], json!([5, 3, 0, 1, 2]));
    assert_eq!(report["num_chains"], 5);
    assert!((report["avg_len"].as_f64().unwrap() - 11.0 / 5.0).abs() < 1e-12);
    assert_eq!(report["success_in_a_row"], json!([0.8, 0.6, 0.4, 0.2, 0.2]));
    assert_eq!(report["spans"], json!([[0, 2], [3, 4]]));
    // open_drawer: tried in all 5 chains, failed in the one that completed 0.
    assert_eq!(report["attempts"]["open_drawer"], 5);
    assert_eq!(report["successes"]["open_drawer"], 4);
    assert_eq!(report["per_task"]["open_drawer"], 0.8);
    // 95% intervals: Wilson's for 4 of 5 is [0.376, 0.964]; the bootstrap over the five chains
    // brackets their mean 2.2 inside the range of the lengths.
    let wilson = &report["per_task_ci95"]["open_drawer"];
    for (bound, want) in [(0, 0.3755), (1, 0.9638)] {
        let got = wilson[bound].as_f64().unwrap();
        assert!((got - want).abs() < 1e-3, "{wilson}");
    }
    let ci = &report["avg_len_ci95"];
    let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
    assert!(0.0 < lo && lo < 2.2 && 2.2 < hi && hi < 5.0, "{ci}");
    // Parts ran side by side: wall is the longest, process time the sum; step times are
    // weighted by the steps each part timed.
    assert_eq!(report["wall_s"], 300.0);
    assert_eq!(report["process_s"], 500.0);
    assert_eq!(report["steps"], 5000);
    assert_eq!(report["timed_steps"], 3000);
    let env_ms = (70.0 * 1000.0 + 73.0 * 2000.0) / 3000.0;
    assert!((report["env_step_ms"].as_f64().unwrap() - env_ms).abs() < 1e-9);
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("0..2, 3..4"), "{md}");
    assert!(
        md.contains("Instructions: new_playtable_validation.yaml's first"),
        "{md}"
    );
    assert!(!md.contains("Policy:"), "{md}");
    assert!(
        md.contains("| 5 | 80.0% | 60.0% | 40.0% | 20.0% | 20.0% | 2.20 |"),
        "{md}"
    );
    assert!(
        md.contains("| open_drawer | 80.0% (4/5) | 5 | 38-96% |"),
        "{md}"
    );
    assert!(
        md.contains(&format!("Avg. Len. 2.20, 95% interval [{lo:.2}, {hi:.2}]")),
        "{md}"
    );
}

#[test]
fn a_report_says_when_the_server_read_prompts_as_known_phrasings() {
    let Some(py) = gr1_testkit::python_with(&["numpy", "msgpack", "websockets"]) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, out) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("all"),
    );
    part(&a, 0, &[5, 3], "gr1");
    part(&b, 2, &[1], "gr1");
    for dir in [&a, &b] {
        let path = dir.join("results.json");
        let mut r: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        r["server"]["known_instructions"] = json!(97);
        std::fs::write(&path, r.to_string()).unwrap();
    }
    let run = merge(&py, &[&a, &b], &out);
    assert!(run.status.success(), "{}", stderr(&run));
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(
        md.contains("Policy: reads each prompt as the nearest of 97 known phrasings"),
        "{md}"
    );
}

#[test]
fn parts_of_different_evaluations_or_overlapping_chains_are_refused() {
    let Some(py) = gr1_testkit::python_with(&["numpy", "msgpack", "websockets"]) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    part(&a, 0, &[5, 3, 0], "gr1");
    part(&b, 2, &[1, 2], "gr1");
    part(&c, 3, &[1], "another model");
    let out = tmp.path().join("all");
    refused(
        &py,
        &[&a, &b],
        &out,
        "starts at chain 2, inside the previous part (up to chain 2)",
    );
    refused(&py, &[&a, &c], &out, "field `server`");
    // Another phrasing of the tasks is another evaluation (reports without the field are
    // CALVIN's validation phrasings).
    part(&c, 3, &[1], "gr1");
    let path = c.join("results.json");
    let mut other: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    other["instructions"] = json!({"open_drawer": "open the drawer"});
    std::fs::write(&path, other.to_string()).unwrap();
    refused(&py, &[&a, &c], &out, "field `instructions`");
    let missing = tmp.path().join("missing");
    refused(
        &py,
        &[&a, &missing],
        &out,
        "missing/results.json does not exist",
    );
    std::fs::write(c.join("results.json"), "{\"chains\": 1}").unwrap();
    refused(&py, &[&a, &c], &out, "lacks field(s) start, chain_lengths");
    assert!(
        !out.join("results.json").exists(),
        "a refused merge wrote a report"
    );
}

#[test]
fn a_bad_instructions_file_is_refused_naming_the_file_and_the_entry() {
    let Some(py) = gr1_testkit::python_with(&["numpy", "msgpack", "websockets"]) else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("phrasings.json");
    for (text, message) in [
        (
            "[\"open the drawer\"]",
            "holds list; expected a non-empty object",
        ),
        (
            "{\"open_drawer\": 3}",
            "field `open_drawer` is 3; expected a non-empty instruction",
        ),
        ("{\"open_drawer\": \" \"}", "field `open_drawer` is ' '"),
        ("{\"open_drawer\": ", "phrasings.json is not JSON"),
    ] {
        std::fs::write(&file, text).unwrap();
        // Checked before calvin_env is needed: no --calvin-root here.
        let run = Command::new(&py)
            .arg(gr1_testkit::repo_root().join("scripts/calvin_eval.py"))
            .arg("--instructions")
            .arg(&file)
            .env_remove("CALVIN_ROOT")
            .output()
            .unwrap();
        assert!(!run.status.success(), "{text}: {}", stderr(&run));
        assert!(stderr(&run).contains(message), "{text}: {}", stderr(&run));
    }
}
