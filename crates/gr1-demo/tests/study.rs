//! `gr1 demo --study --quick`, the smoke run of the pre-training study: the report has its
//! documented shape, a study stopped after its first run resumes without redoing it, the
//! resumed study's rows are those of a study run in one go (the same seed gives the same row),
//! and rows of other settings are refused rather than mixed in.

use gr1_demo::study::{run_study, StudyConfig, StudyReport};
use gr1_demo::Quiet;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The rows without their wall times.
fn outcomes(r: &StudyReport) -> Vec<serde_json::Value> {
    r.rows
        .iter()
        .map(|row| {
            let mut v = serde_json::to_value(row).unwrap();
            v.as_object_mut().unwrap().remove("finetune_seconds");
            v
        })
        .collect()
}

#[test]
fn an_interrupted_study_resumes_and_matches_one_run_in_one_go() {
    let cfg = StudyConfig::quick();
    let t0 = std::time::Instant::now();
    let a = tempfile::tempdir().unwrap();
    let first = run_study(&cfg, a.path(), Some(1), &mut Quiet).unwrap();
    assert!(!first.complete);
    assert_eq!(first.rows.len(), 1);
    assert_eq!(first.rows[0].arm, "gr1");
    let row = a.path().join("runs/abc_d/seed0/gr1.json");
    let (bytes, modified) = (
        std::fs::read(&row).unwrap(),
        std::fs::metadata(&row).unwrap().modified().unwrap(),
    );
    // Nothing half-written is left behind.
    assert!(!a.path().join("work").exists());

    let resumed = run_study(&cfg, a.path(), None, &mut Quiet).unwrap();
    assert!(resumed.complete);
    let arms: Vec<&str> = resumed.rows.iter().map(|r| r.arm.as_str()).collect();
    assert_eq!(arms, ["gr1", "no_pretraining", "no_video_prediction"]);
    assert_eq!(
        std::fs::read(&row).unwrap(),
        bytes,
        "the finished run was redone"
    );
    assert_eq!(
        std::fs::metadata(&row).unwrap().modified().unwrap(),
        modified
    );

    // study.json: rows, per-cell summaries with intervals, paired differences.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.path().join("study.json")).unwrap())
            .unwrap();
    assert_eq!(json["complete"], true);
    assert_eq!(json["rows"].as_array().unwrap().len(), 3);
    for row in json["rows"].as_array().unwrap() {
        for key in [
            "setting",
            "seed",
            "arm",
            "avg_len",
            "first_task",
            "per_task",
            "config",
        ] {
            assert!(!row[key].is_null(), "row without {key}: {row}");
        }
        assert_eq!(row["success_in_a_row"].as_array().unwrap().len(), 5);
    }
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 3);
    for c in cells {
        for metric in ["avg_len", "first_task"] {
            let s = &c[metric];
            for key in ["n", "mean", "std", "lo", "hi"] {
                assert!(s[key].is_number(), "{metric} without {key}: {c}");
            }
            assert!(s["lo"].as_f64() <= s["mean"].as_f64());
            assert!(s["mean"].as_f64() <= s["hi"].as_f64());
        }
    }
    let diffs = json["differences"].as_array().unwrap();
    let ablations: Vec<&str> = diffs
        .iter()
        .map(|d| d["ablation"].as_str().unwrap())
        .collect();
    assert_eq!(ablations, ["no_pretraining", "no_video_prediction"]);
    let gr1 = &resumed.rows[0];
    let d = &resumed.differences[0];
    assert!((d.avg_len.mean - (gr1.avg_len - resumed.rows[1].avg_len)).abs() < 1e-12);
    let md = std::fs::read_to_string(a.path().join("study.md")).unwrap();
    assert!(md.contains("| Method | ABC->D |"), "{md}");
    assert!(md.contains("| w/o video pre-training |"), "{md}");
    assert!(
        md.contains("GR-1 - w/o video prediction & pre-training"),
        "{md}"
    );
    let png = image::open(a.path().join("study.png")).unwrap();
    assert!(png.width() > 200 && png.height() > 200);
    // The clips of ABC->D do not show the evaluation desk.
    assert_eq!(
        gr1.config.clip_desks,
        [gr1_sim::Scene::A, gr1_sim::Scene::B, gr1_sim::Scene::C]
    );

    // The same study in one go, in another folder: the same rows.
    let b = tempfile::tempdir().unwrap();
    let whole = run_study(&cfg, b.path(), None, &mut Quiet).unwrap();
    assert_eq!(outcomes(&whole), outcomes(&resumed));
    assert_eq!(whole.cells, resumed.cells);

    // A study of other sizes does not take these rows as its own.
    let mut other = cfg.clone();
    other.base.finetune_steps += 1;
    let err = run_study(&other, a.path(), None, &mut Quiet)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("gr1.json") && err.contains("other settings"),
        "{err}"
    );
    eprintln!("study smoke runs took {:.0} s", t0.elapsed().as_secs_f64());
}
