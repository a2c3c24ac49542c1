//! The demo end to end on a tiny setting: the report has its documented shape, the checkpoint
//! loads, and the same seed gives the same data, losses and evaluation.

use gr1_demo::config::DemoConfig;
use gr1_demo::pipeline::run_demo;
use gr1_demo::Quiet;

fn tiny() -> DemoConfig {
    DemoConfig {
        episodes: 3,
        val_episodes: 1,
        videos: 6,
        encoder_steps: 3,
        encoder_worlds: 2,
        pretrain_steps: 2,
        finetune_steps: 3,
        batch_size: 4,
        chains: 3,
        max_steps: 8,
        // The default run's fine-tuning, with video prediction (--quick's has none).
        finetune_video: true,
        ..DemoConfig::quick()
    }
}

fn file_digest(dir: &std::path::Path) -> u64 {
    let mut paths: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "npz"))
        .collect();
    paths.sort();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for p in paths {
        for b in std::fs::read(p).unwrap() {
            h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
    h
}

#[test]
fn the_same_seed_gives_the_same_data_losses_and_evaluation() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let ra = run_demo(&tiny(), a.path(), &mut Quiet).unwrap();
    let rb = run_demo(&tiny(), b.path(), &mut Quiet).unwrap();
    assert_eq!(ra.policies, rb.policies);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.path().join("report.json")).unwrap())
            .unwrap();
    for name in ["gr1", "zero"] {
        let p = &json["policies"][name];
        assert_eq!(p["success_in_a_row"].as_array().unwrap().len(), 5, "{name}");
        assert!(
            p["avg_len"].is_number() && p["per_task"].is_object(),
            "{name}"
        );
    }
    assert!(json["wall_s"].as_f64().unwrap() > 0.0);
    for f in [
        "report.md",
        "chains_gr1.json",
        "rollouts/chain_00.png",
        "model/config.json",
    ] {
        assert!(a.path().join(f).exists(), "{f} missing");
    }
    assert!(a.path().join("images/step_00000003_static.png").exists());
    let (dir, cpu) = (a.path().join("model"), candle_core::Device::Cpu);
    gr1_model::io::load_model_dir(&dir, &cpu, gr1_model::Kernels::FAST).unwrap();
    assert_eq!(ra.data.train_frames, rb.data.train_frames);
    for k in ["encoder", "pretrain", "finetune"] {
        assert_eq!(ra.training[k].first_loss, rb.training[k].first_loss, "{k}");
        assert_eq!(ra.training[k].last_loss, rb.training[k].last_loss, "{k}");
    }
    let split = |d: &std::path::Path| d.join("data/calvin/training");
    assert_eq!(file_digest(&split(a.path())), file_digest(&split(b.path())));
    // The image encoder is kept by seed and recipe: a second run in the same folder reads it.
    let again = run_demo(&tiny(), a.path(), &mut Quiet).unwrap();
    assert_eq!(again.policies, ra.policies);
    let (e1, e2) = (&again.training["encoder"], &ra.training["encoder"]);
    assert_eq!((e1.steps, e1.last_loss), (e2.steps, e2.last_loss));
    assert!(again.stage_seconds["encoder"] < ra.stage_seconds["encoder"]);
    let encoders: Vec<_> = std::fs::read_dir(a.path().join("encoder"))
        .unwrap()
        .collect();
    assert_eq!(encoders.len(), 2, "one encoder and its summary");
    // A different seed gives different data.
    let c = tempfile::tempdir().unwrap();
    let with_ablation = DemoConfig {
        seed: 1,
        ablation: true,
        ..tiny()
    };
    let rc = run_demo(&with_ablation, c.path(), &mut Quiet).unwrap();
    let names: Vec<&str> = rc.policies.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        ["gr1", "no_pretraining", "no_video_prediction", "zero"]
    );
    assert_ne!(file_digest(&split(a.path())), file_digest(&split(c.path())));
    assert_ne!(
        ra.training["finetune"].first_loss,
        rc.training["finetune"].first_loss
    );
}

#[test]
fn a_data_fraction_fine_tunes_on_part_of_each_task() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let all = run_demo(&tiny(), a.path(), &mut Quiet).unwrap();
    let part_cfg = DemoConfig {
        data_fraction: Some(0.5),
        ..tiny()
    };
    let part = run_demo(&part_cfg, b.path(), &mut Quiet).unwrap();
    // The same data is generated; fine-tuning draws other windows from half of it.
    assert_eq!(all.data.train_segments, part.data.train_segments);
    assert_eq!(
        all.training["pretrain"].first_loss,
        part.training["pretrain"].first_loss
    );
    assert_ne!(
        all.training["finetune"].first_loss,
        part.training["finetune"].first_loss
    );
    assert!(
        part.notes.iter().any(|n| n.contains("50% of each task")),
        "{:?}",
        part.notes
    );
    assert_eq!(part.config.data_fraction, Some(0.5));
}
