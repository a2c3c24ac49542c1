//! The `gr1` command end to end on the tiny parity fixture: convert, predict, compare; and the
//! errors a user sees for bad files.

use std::process::Command;

use gr1_testkit::tiny as fixture;

fn gr1(args: &[&str]) -> (bool, String) {
    gr1_with(args, &[])
}

/// [`gr1`] with environment variables set.
fn gr1_with(args: &[&str], env: &[(&str, &str)]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gr1"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// `gr1 convert` of a fixture weights file with the fixture's configuration into `out`.
fn convert_fixture(weights: &str, out: &std::path::Path) -> (bool, String) {
    gr1(&[
        "convert",
        "--weights",
        fixture(weights).to_str().unwrap(),
        "--official-config",
        fixture("config.json").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

#[test]
fn convert_predict_compare_reproduces_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let (ok, text) = convert_fixture("model.safetensors", &model);
    assert!(ok, "{text}");
    assert!(text.contains("369511 trainable parameters"), "{text}");
    for f in ["config.json", "model.safetensors", "README.md"] {
        assert!(model.join(f).exists(), "{f}");
    }
    let card = std::fs::read_to_string(model.join("README.md")).unwrap();
    assert!(
        card.contains("sha256 `ef963739bc80786dac65995ef0462f9ed901b9247f5d221ad84d0b8ed5fcf7de`"),
        "{card}"
    );

    let out = dir.path().join("out.safetensors");
    let predict = |extra: &[&str]| {
        let inputs = fixture("inputs.safetensors");
        let mut args = vec!["predict", "--model", model.to_str().unwrap()];
        args.extend([
            "--inputs",
            inputs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        args.extend(extra);
        gr1(&args)
    };
    let (ok, text) = predict(&["--trace"]);
    assert!(ok, "{text}");
    let (ok, text) = gr1(&[
        "compare",
        out.to_str().unwrap(),
        fixture("outputs.safetensors").to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert_eq!(text.matches(" ok").count(), 17, "{text}");

    // Actions only: the evaluation layout.
    let (ok, text) = predict(&["--training-target", "act_pred"]);
    assert!(ok, "{text}");
    assert!(!text.contains("obs_preds"), "{text}");
}

#[test]
fn bad_files_give_clear_errors_and_no_panic() {
    let dir = tempfile::tempdir().unwrap();
    let cut = dir.path().join("cut.safetensors");
    let bytes = std::fs::read(fixture("model.safetensors")).unwrap();
    std::fs::write(&cut, &bytes[..1000]).unwrap();
    let (ok, text) = gr1(&[
        "convert",
        "--weights",
        cut.to_str().unwrap(),
        "--official-config",
        fixture("config.json").to_str().unwrap(),
        "--out",
        dir.path().join("m").to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        text.contains("cut.safetensors: not a readable safetensors file"),
        "{text}"
    );
    assert!(!text.contains("panicked"), "{text}");

    // A configuration that does not fit the weights lists the mismatches.
    let cfg = dir.path().join("calvin.json");
    std::fs::write(
        &cfg,
        r#"{"embed_dim": 384, "n_layer": 12, "n_head": 12, "activation_function": "relu",
        "dropout": 0.1, "resampler_depth": 3, "resampler_dim_head": 128, "resampler_heads": 4,
        "resampler_num_media_embeds": 1, "resampler_num_latents": 9, "seq_len": 10}"#,
    )
    .unwrap();
    let (ok, text) = gr1(&[
        "convert",
        "--weights",
        fixture("model.safetensors").to_str().unwrap(),
        "--official-config",
        cfg.to_str().unwrap(),
        "--out",
        dir.path().join("m").to_str().unwrap(),
    ]);
    assert!(!ok);
    assert!(
        text.contains("model.safetensors:") && text.contains("wrong shape"),
        "{text}"
    );
    assert!(
        !dir.path().join("m").exists(),
        "nothing is written on failure"
    );
}

fn gr1_env(args: &[&str], env: &[(&str, &std::path::Path)]) -> (bool, String) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gr1"));
    cmd.args(args)
        .env("HF_HUB_OFFLINE", "1")
        .env_remove("HF_HUB_CACHE")
        .env_remove("HUGGINGFACE_HUB_CACHE");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

fn fixture_tensors() -> std::collections::BTreeMap<String, candle_core::Tensor> {
    gr1_testkit::load_tensors(&fixture("model.safetensors"))
        .into_iter()
        .collect()
}

#[test]
fn the_pt_snapshot_with_encoders_from_the_hub_cache_reproduces_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let all = fixture_tensors();
    let part = |prefix: &str, keep: bool| -> std::collections::BTreeMap<_, _> {
        all.iter()
            .filter(|(k, _)| k.starts_with(prefix) == keep)
            .map(|(k, v)| {
                (
                    if keep {
                        k[prefix.len()..].to_string()
                    } else {
                        k.clone()
                    },
                    v.clone(),
                )
            })
            .collect()
    };
    // A snapshot without encoders, as a torch.save zip.
    let mut policy = part("model_clip.", false);
    policy.retain(|k, _| !k.starts_with("model_mae."));
    let snapshot = dir.path().join("snapshot_ABC.pt");
    gr1_model::torch::write_torch(&snapshot, Some("state_dict"), &policy).unwrap();
    // MAE as facebookresearch/mae ships it.
    let mae = dir.path().join("mae_pretrain_vit_base.pth");
    gr1_model::torch::write_torch(&mae, Some("model"), &part("model_mae.", true)).unwrap();
    // CLIP in a local hub cache under HF_HOME.
    let home = dir.path().join("hf");
    let clip_file = dir.path().join("clip.safetensors");
    gr1_model::weights::write_safetensors(&clip_file, &part("model_clip.", true), None).unwrap();
    gr1_model::hub::write_cache_entry(
        &home.join("hub"),
        "openai/clip-vit-base-patch32",
        "main",
        "abc123",
        "model.safetensors",
        &std::fs::read(&clip_file).unwrap(),
    )
    .unwrap();
    let model = dir.path().join("model");
    let args = |clip: &str| {
        vec![
            "convert".to_string(),
            "--weights".into(),
            snapshot.display().to_string(),
            "--official-config".into(),
            fixture("config.json").display().to_string(),
            "--clip".into(),
            clip.into(),
            "--mae".into(),
            mae.display().to_string(),
            "--out".into(),
            model.display().to_string(),
        ]
    };
    let run = |a: Vec<String>| {
        gr1_env(
            &a.iter().map(String::as_str).collect::<Vec<_>>(),
            &[("HF_HOME", &home)],
        )
    };
    let (ok, text) = run(args("hub"));
    assert!(ok, "{text}");
    assert!(
        text.contains("hf://openai/clip-vit-base-patch32@main:model.safetensors"),
        "{text}"
    );
    let card = std::fs::read_to_string(model.join("README.md")).unwrap();
    assert!(
        card.contains("mae_pretrain_vit_base.pth` (sha256"),
        "{card}"
    );

    let out = dir.path().join("out.safetensors");
    let (ok, text) = gr1(&[
        "predict",
        "--model",
        model.to_str().unwrap(),
        "--inputs",
        fixture("inputs.safetensors").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--instruction",
        "open the drawer",
        "--instruction",
        "lift the red block from the table",
    ]);
    assert!(ok, "{text}");
    let (ok, text) = gr1(&[
        "compare",
        out.to_str().unwrap(),
        fixture("outputs.safetensors").to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert_eq!(text.matches(" ok").count(), 6, "{text}");

    // Offline and not cached: the error names the repo, the revision and the file.
    let (ok, text) = run(args("hub:openai/clip-vit-base-patch32@refs/pr/15"));
    assert!(!ok);
    assert!(
        text.contains("openai/clip-vit-base-patch32@refs/pr/15:model.safetensors"),
        "{text}"
    );
    assert!(text.contains("HF_HUB_OFFLINE"), "{text}");
}

#[test]
fn tokenize_prints_the_openai_ids() {
    let (ok, text) = gr1(&["tokenize", "open the drawer"]);
    assert!(ok, "{text}");
    let ids: Vec<u32> = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(&ids[..6], &[49406, 1488, 518, 23219, 49407, 0]);
    assert_eq!(ids.len(), 77);
    let long = "push the block ".repeat(30);
    let (ok, text) = gr1(&["tokenize", &long]);
    assert!(
        !ok && text.contains("more than the context length 77"),
        "{text}"
    );
    let (ok, text) = gr1(&["tokenize", &long, "--truncate"]);
    assert!(ok, "{text}");
    let ids: Vec<u32> = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(ids[76], 49407);
}

#[test]
fn export_and_import_round_trip_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let (ok, text) = convert_fixture("model.pt", &model);
    assert!(ok, "{text}");
    let file = dir.path().join("gr1-tiny.safetensors");
    let (ok, text) = gr1(&[
        "export",
        "--model",
        model.to_str().unwrap(),
        "--out",
        file.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let back = dir.path().join("back");
    let (ok, text) = gr1(&[
        "import",
        file.to_str().unwrap(),
        "--out",
        back.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert_eq!(
        std::fs::read_to_string(model.join("config.json")).unwrap(),
        std::fs::read_to_string(back.join("config.json")).unwrap()
    );
    assert_eq!(
        std::fs::read(model.join("model.safetensors")).unwrap(),
        std::fs::read(back.join("model.safetensors")).unwrap(),
        "model.safetensors differs after export + import"
    );
    let again = dir.path().join("again.safetensors");
    let (ok, _) = gr1(&[
        "export",
        "--model",
        back.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]);
    assert!(ok);
    assert_eq!(
        std::fs::read(&file).unwrap(),
        std::fs::read(&again).unwrap()
    );
    let (ok, text) = gr1(&[
        "import",
        fixture("inputs.safetensors").to_str().unwrap(),
        "--out",
        back.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("not a file written by `gr1 export`"),
        "{text}"
    );
}

#[test]
fn data_inspect_prints_the_dataset_as_json() {
    let calvin = gr1_testkit::fixture("calvin");
    let dir = tempfile::tempdir().unwrap();
    let sheet = dir.path().join("sheet.png");
    let (ok, text) = gr1(&[
        "data",
        "inspect",
        calvin.to_str().unwrap(),
        "--json",
        "--sheet",
        sheet.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(v["episodes"], 3);
    assert_eq!(v["frames"], 40);
    assert_eq!(v["annotated_windows"], 44);
    assert_eq!(v["tasks"]["open_drawer"], 2);
    assert!(sheet.exists());
    // The MCAP route: convert, then inspect the logs.
    let logs = dir.path().join("logs");
    let (ok, text) = gr1(&[
        "data",
        "convert",
        "--calvin",
        calvin.join("validation").to_str().unwrap(),
        "--out",
        logs.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    let (ok, text) = gr1(&["data", "inspect", logs.to_str().unwrap(), "--json"]);
    assert!(ok, "{text}");
    let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert_eq!(v["frames"], 16);
    let (ok, text) = gr1(&["data", "inspect", "/nonexistent", "--json"]);
    assert!(!ok && text.contains("/nonexistent"), "{text}");
}

/// Two fine-tuning steps of `config` on `data` from the feature cache `cache`, into `out`.
fn finetune_from_cache(
    data: &str,
    config: &std::path::Path,
    cache: &std::path::Path,
    out: &std::path::Path,
    extra: &[&str],
) -> (bool, String) {
    let mut args = vec![
        "finetune",
        "--data",
        data,
        "--config",
        config.to_str().unwrap(),
        "--feature-cache",
        cache.to_str().unwrap(),
        "--max-steps",
        "2",
        "--batch-size",
        "2",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    gr1(&args)
}

#[test]
fn cache_features_then_finetune_from_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    let data = gr1_testkit::fixture("calvin/training");
    let tiny = gr1_testkit::repo_root().join("models/gr1-tiny.json");
    let cache = dir.path().join("cache");
    let (ok, text) = gr1(&[
        "cache-features",
        "--config",
        tiny.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("cached") && cache.join("cache.json").exists(),
        "{text}"
    );
    let finetune = |extra: &[&str], out: &str| {
        let out = dir.path().join(out);
        (
            finetune_from_cache(data.to_str().unwrap(), &tiny, &cache, &out, extra),
            out,
        )
    };
    // Augmentation (the fine-tuning default) is refused, with the way out named.
    let ((ok, text), _) = finetune(&[], "a");
    assert!(!ok && text.contains("augmentation is on"), "{text}");
    let ((ok, text), out) = finetune(&["--no-augment"], "b");
    assert!(ok, "{text}");
    assert!(text.contains("reading encoder features from"), "{text}");
    assert!(out.join("metrics.jsonl").exists());
    // Another seed means other encoder weights: refused.
    let ((ok, text), _) = finetune(&["--no-augment", "--seed", "3"], "c");
    assert!(!ok && text.contains("other encoder weights"), "{text}");
}

#[test]
fn bench_train_counts_the_products_of_each_pass() {
    let (ok, text) = gr1(&[
        "bench",
        "train",
        "--preset",
        "tiny",
        "--batch",
        "1",
        "--repeats",
        "1",
    ]);
    assert!(ok, "{text}");
    // GFLOP of products per pass, for each variant, then the encoders' share of the loop's.
    let gflop = |what: &str| -> f64 {
        let line = text
            .lines()
            .find(|l| l.contains(what) && l.contains("matrix products"))
            .unwrap_or_else(|| panic!("no product line for {what}: {text}"));
        let after = line.split("matrix products ").nth(1).unwrap();
        after.split(' ').next().unwrap().parse().unwrap()
    };
    let (loop_, cache) = (gflop("encoders in the loop"), gflop("feature cache"));
    assert!(cache > 0.0 && loop_ > cache, "{text}");
    let encoders: f64 = text
        .split("the frozen encoders add ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|g| g.parse().ok())
        .unwrap_or_else(|| panic!("no encoder line: {text}"));
    // Each figure is rounded to 0.1 GFLOP.
    assert!((encoders - (loop_ - cache)).abs() < 0.15, "{text}");
}

#[test]
fn predict_refuses_non_finite_inputs_unless_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let (ok, text) = convert_fixture("model.safetensors", &model);
    assert!(ok, "{text}");
    let mut tensors = gr1_testkit::load_tensors(&fixture("inputs.safetensors"));
    let arm = &tensors["state_arm"];
    let mut v = arm.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    v[4] = f32::NAN;
    let shape = arm.shape().clone();
    tensors.insert(
        "state_arm".into(),
        candle_core::Tensor::from_vec(v, shape, &candle_core::Device::Cpu).unwrap(),
    );
    let bad = dir.path().join("nan.safetensors");
    candle_core::safetensors::save(&tensors, &bad).unwrap();
    let out = dir.path().join("out.safetensors");
    let predict = |extra: &[&str]| {
        let mut args = vec![
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--inputs",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend(extra);
        gr1(&args)
    };
    let (ok, text) = predict(&[]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("nan.safetensors: `state_arm` has 1 non-finite values")
            && text.contains("flat index 4")
            && text.contains("--allow-nan"),
        "{text}"
    );
    assert!(!out.exists(), "nothing is written");
    let (ok, text) = predict(&["--allow-nan"]);
    assert!(ok && text.contains("warning:") && out.exists(), "{text}");
}

/// One fine-tuning step of the tiny model on the CALVIN fixture into `out`, with `env` set.
fn finetune_tiny_step(out: &str, env: &[(&str, &str)]) -> (bool, String) {
    let data = gr1_testkit::fixture("calvin/training");
    let tiny = gr1_testkit::repo_root().join("models/gr1-tiny.json");
    gr1_with(
        &[
            "finetune",
            "--data",
            data.to_str().unwrap(),
            "--config",
            tiny.to_str().unwrap(),
            "--max-steps",
            "1",
            "--batch-size",
            "2",
            "--no-augment",
            "--out",
            out,
        ],
        env,
    )
}

#[test]
fn a_checkpoint_lists_its_training_phrasings_for_serve_known_instructions() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let (ok, text) = finetune_tiny_step(run.to_str().unwrap(), &[]);
    assert!(ok, "{text}");
    let known = run.join("checkpoints/last/instructions.json");
    let listed: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&known).unwrap()).unwrap();
    assert_eq!(
        listed,
        serde_json::json!({
            "move_slider_left": ["push the sliding door to the left side"],
            "open_drawer": ["open the drawer"],
            "turn_on_led": ["turn on the led light"],
        })
    );
    let bad = dir.path().join("bad-known.json");
    std::fs::write(&bad, r#"{"open_drawer": [""]}"#).unwrap();
    let (ok, text) = gr1(&[
        "serve",
        "--model",
        run.join("checkpoints/last").to_str().unwrap(),
        "--port",
        "0",
        "--known-instructions",
        bad.to_str().unwrap(),
    ]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("bad-known.json")
            && text.contains("`open_drawer`[0] is not a non-empty string"),
        "{text}"
    );
}

#[test]
fn resume_needs_only_out_and_refuses_flags_it_would_ignore() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = gr1_testkit::repo_root().join("models/gr1-tiny.json");
    let run_dir = dir.path().join("run");
    let run = run_dir.to_str().unwrap();
    let (ok, text) = finetune_tiny_step(run, &[]);
    assert!(ok, "{text}");
    assert!(run_dir.join("run.json").exists());
    // --resume with --out alone: the data comes from run.json.
    let (ok, text) = gr1(&["finetune", "--resume", "--max-steps", "2", "--out", run]);
    assert!(ok, "{text}");
    let steps = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(steps, 2);
    // Flags the checkpoint overrides are refused, by name.
    let (ok, text) = gr1(&[
        "finetune", "--resume", "--lr", "1", "--seed", "4", "--out", run,
    ]);
    assert!(
        !ok && text.contains("--lr, --seed would be ignored"),
        "{text}"
    );
    // Other data is refused; a run folder with no checkpoint says so.
    let (ok, text) = gr1(&["finetune", "--resume", "--data", "/elsewhere", "--out", run]);
    assert!(!ok && text.contains("--data /elsewhere differs"), "{text}");
    let empty = dir.path().join("empty");
    let (ok, text) = gr1(&["finetune", "--resume", "--out", empty.to_str().unwrap()]);
    assert!(!ok && text.contains("run.json"), "{text}");
    // A new run needs --data.
    let (ok, text) = gr1(&["finetune", "--config", tiny.to_str().unwrap(), "--out", run]);
    assert!(!ok && text.contains("--data"), "{text}");
}

/// `--device` names what it needs: the `cuda` feature in a CPU build, the forms it takes.
#[cfg(not(feature = "cuda"))]
#[test]
fn a_device_this_build_cannot_open_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let (ok, text) = convert_fixture("model.safetensors", &model);
    assert!(ok, "{text}");
    let out = dir.path().join("out.safetensors");
    let inputs = fixture("inputs.safetensors");
    let predict = |device: &str| {
        gr1(&[
            "predict",
            "--model",
            model.to_str().unwrap(),
            "--inputs",
            inputs.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--device",
            device,
        ])
    };
    let (ok, text) = predict("cuda:7");
    assert!(
        !ok && text.contains("cuda:7") && text.contains("`cuda` feature"),
        "{text}"
    );
    let (ok, text) = predict("tpu");
    assert!(!ok && text.contains("`cpu`, `cuda` or `cuda:N`"), "{text}");
    assert!(!out.exists());
    let (ok, text) = predict("cpu");
    assert!(ok, "{text}");
    let (ok, text) = gr1(&["bench", "train", "--device", "cuda", "--batch", "1"]);
    assert!(!ok && text.contains("`cuda` feature"), "{text}");
    let (ok, text) = gr1(&["bench", "kernels", "--device", "cuda"]);
    assert!(!ok && text.contains("runs on the CPU only"), "{text}");
    // bf16 training is for CUDA devices; on the CPU it is refused before anything is written.
    let run = dir.path().join("bf16-run");
    let data = gr1_testkit::fixture("calvin/training");
    let tiny = gr1_testkit::repo_root().join("models/gr1-tiny.json");
    let (ok, text) = gr1(&[
        "finetune",
        "--data",
        data.to_str().unwrap(),
        "--config",
        tiny.to_str().unwrap(),
        "--precision",
        "bf16",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("--precision") && text.contains("--device cuda"),
        "{text}"
    );
    assert!(!run.exists());
    let (ok, text) = gr1(&["bench", "train", "--bf16", "--batch", "1"]);
    assert!(!ok && text.contains("--device cuda"), "{text}");
    // The feature cache's encoders take --device too; nothing is written on refusal.
    let cache = dir.path().join("cache");
    let calvin = gr1_testkit::fixture("calvin/training");
    let (ok, text) = gr1(&[
        "cache-features",
        "--config",
        tiny.to_str().unwrap(),
        "--data",
        calvin.to_str().unwrap(),
        "--out",
        cache.to_str().unwrap(),
        "--device",
        "cuda:7",
    ]);
    assert!(
        !ok && text.contains("cuda:7") && text.contains("`cuda` feature"),
        "{text}"
    );
    assert!(!cache.exists());
}

/// Under torchrun's variables a build without `nccl` runs one rank, and refuses more.
#[cfg(not(feature = "nccl"))]
#[test]
fn a_torchrun_launch_needs_the_nccl_build_beyond_one_rank() {
    let dir = tempfile::tempdir().unwrap();
    let finetune = |world: &str, run: &str| {
        let out = dir.path().join(run);
        finetune_tiny_step(
            out.to_str().unwrap(),
            &[("WORLD_SIZE", world), ("RANK", "0")],
        )
    };
    let (ok, text) = finetune("2", "two");
    assert!(
        !ok && text.contains("WORLD_SIZE=2") && text.contains("`nccl` feature"),
        "{text}"
    );
    let (ok, text) = finetune("1", "one");
    assert!(ok, "{text}");
    let (ok, text) = finetune("x", "bad");
    assert!(!ok && text.contains("WORLD_SIZE=x"), "{text}");
}

/// Whether ffmpeg is there for the LeRobot videos (CI sets GR1_REQUIRE_FFMPEG=1: then a
/// missing one fails the test).
fn have_ffmpeg() -> bool {
    match gr1_data::lerobot::video::ffmpeg() {
        Ok(_) => true,
        Err(e) => {
            assert!(std::env::var_os("GR1_REQUIRE_FFMPEG").is_none(), "{e}");
            eprintln!("skipped: {e}");
            false
        }
    }
}

/// The losses of a run's metrics.jsonl, in step order.
fn losses(run: &std::path::Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["loss"]["total"].as_f64())
        .collect()
}

#[test]
fn finetune_on_lerobot_learns_and_serve_answers_in_its_units() {
    if !have_ffmpeg() {
        return;
    }
    let data = format!("lerobot:{}", gr1_testkit::fixture("lerobot/v30").display());
    let cfg = gr1_testkit::repo_root().join("models/gr1-demo.json");
    let dir = tempfile::tempdir().unwrap();
    // Three seeds: the mean loss of the last 5 steps is below that of the first 5 in each.
    let mut drops = Vec::new();
    for seed in ["1", "2", "3"] {
        let out = dir.path().join(format!("run{seed}"));
        let (ok, text) = gr1(&[
            "finetune",
            "--data",
            &data,
            "--config",
            cfg.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--epochs",
            "3",
            "--batch-size",
            "8",
            "--seed",
            seed,
            "--train-image-encoder",
            "--train-text-encoder",
            "--map",
            "observation.state[0:5]=arm",
        ]);
        assert!(ok, "{text}");
        assert!(text.contains("state.arm_dim 6 -> 5"), "{text}");
        let l = losses(&out);
        let mean = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
        drops.push(mean(&l[..5]) - mean(&l[l.len() - 5..]));
    }
    eprintln!("loss drop, mean of the first 5 steps minus the last 5, seeds 1-3: {drops:?}");
    assert!(
        drops.iter().all(|&d| d > 0.1),
        "loss drops per seed: {drops:?}"
    );

    // The checkpoint answers in the dataset's units: 7 action values, the gripper at the
    // dataset's open or closed value, the arm un-normalised as the model folder says.
    let model = dir.path().join("run1/checkpoints/last");
    let units: gr1_data::lerobot::ActionUnits =
        serde_json::from_str(&std::fs::read_to_string(model.join("lerobot.json")).unwrap())
            .unwrap();
    /// Stops the server however the test ends.
    struct Killed(std::process::Child);
    impl Drop for Killed {
        fn drop(&mut self) {
            self.0.kill().ok();
            self.0.wait().ok();
        }
    }
    let mut server = Killed(
        Command::new(env!("CARGO_BIN_EXE_gr1"))
            .args(["serve", "--model", model.to_str().unwrap(), "--port", "0"])
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut err = std::io::BufReader::new(server.0.stderr.take().unwrap());
    let url = loop {
        let mut line = String::new();
        assert!(
            std::io::BufRead::read_line(&mut err, &mut line).unwrap() > 0,
            "serve ended"
        );
        if let Some(rest) = line.split("on ws://").nth(1) {
            break format!("ws://{}", rest.split_whitespace().next().unwrap());
        }
    };
    let ds = gr1_data::lerobot::LeRobotDataset::open(
        &gr1_testkit::fixture("lerobot/v30"),
        Some(units.mapping.clone()),
    )
    .unwrap();
    let step = {
        use gr1_data::source::FrameSource;
        ds.read_step(12).unwrap()
    };
    let state = ds.raw_state(12).unwrap().to_vec();
    let mut client = gr1_policy::PolicyClient::connect(&url).unwrap();
    assert_eq!(client.metadata()["action_dim"].as_u64(), Some(7));
    let obs = gr1_policy::client::observation(
        &step.rgb_static,
        step.rgb_gripper.as_ref(),
        &state,
        "open the drawer",
        true,
    );
    let got = gr1_policy::client::action_vector(&client.infer(&obs).unwrap()).unwrap();
    // The same step in process, through the model and the units.
    let (m, _) =
        gr1_model::load_model_dir(&model, &candle_core::Device::Cpu, Default::default()).unwrap();
    let tok = gr1_model::sources::load_tokenizer(&gr1_model::hub::HubOptions {
        cache_dir: dir.path().join("no-hub"),
        endpoint: None,
        offline: true,
        token: None,
        progress: false,
    });
    let mut policy = gr1_policy::Gr1Policy::new(
        std::sync::Arc::new(m),
        std::sync::Arc::new(tok),
        gr1_policy::InferenceMode::Cached,
    );
    policy.reset("open the drawer").unwrap();
    let (arm, gripper) = units.observe(&state).unwrap();
    let a = policy
        .step(&gr1_policy::Observation {
            rgb_static: step.rgb_static.clone(),
            rgb_gripper: step.rgb_gripper.clone(),
            arm,
            gripper,
        })
        .unwrap();
    let want = units.action(&a.arm, a.gripper, &state);
    assert_eq!(got.len(), 7);
    for (g, w) in got.iter().zip(&want) {
        assert!((*g as f64 - w).abs() < 1e-4, "{got:?} vs {want:?}");
    }
    let (open, closed) = units.gripper_open_closed.unwrap();
    assert!(got[6] as f64 == open as f32 as f64 || got[6] as f64 == closed as f32 as f64);
    // A state of the wrong width is refused, naming the field.
    let bad = gr1_policy::client::observation(
        &step.rgb_static,
        step.rgb_gripper.as_ref(),
        &state[..6],
        "open the drawer",
        false,
    );
    let e = client.infer(&bad).unwrap_err().to_string();
    assert!(
        e.contains("observation/state") && e.contains("has 7"),
        "{e}"
    );
}

#[test]
fn a_lerobot_dataset_loads_from_the_hub_cache_offline() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("hub");
    gr1_model::hub::write_dataset_cache_entry(
        &cache,
        "gr1/tiny_v30_images",
        "main",
        "0123456789abcdef0123456789abcdef01234567",
        &gr1_testkit::fixture("lerobot/v30_images"),
    )
    .unwrap();
    let env = [
        ("HF_HUB_CACHE", cache.to_str().unwrap()),
        ("HF_HUB_OFFLINE", "1"),
    ];
    let (ok, text) = gr1_with(
        &["data", "inspect", "hf:gr1/tiny_v30_images", "--json"],
        &env,
    );
    assert!(ok, "{text}");
    let v: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    assert_eq!(v["inspection"]["frames"], 19);
    assert_eq!(
        v["lerobot"]["mapping"]["static_camera"],
        "observation.images.image"
    );
    let (ok, text) = gr1_with(&["data", "inspect", "hf:gr1/not_there@v1", "--json"], &env);
    assert!(
        !ok && text.contains("HF_HUB_OFFLINE") && text.contains("gr1/not_there@v1"),
        "{text}"
    );
}

#[test]
fn a_lerobot_feature_cache_holds_the_cameras_of_its_mapping() {
    if !have_ffmpeg() {
        return;
    }
    let data = format!("lerobot:{}", gr1_testkit::fixture("lerobot/v30").display());
    let cfg = gr1_testkit::repo_root().join("models/gr1-demo.json");
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let swap = "observation.images.wrist=static";
    let (ok, text) = gr1(&[
        "cache-features",
        "--config",
        cfg.to_str().unwrap(),
        "--data",
        &data,
        "--map",
        swap,
        "--out",
        cache.to_str().unwrap(),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("--map observation.images.wrist=static"),
        "{text}"
    );
    let finetune = |extra: &[&str], out: &str| {
        let extra = [&["--no-augment"], extra].concat();
        finetune_from_cache(&data, &cfg, &cache, &dir.path().join(out), &extra)
    };
    // Fine-tuning with the proposed mapping would read features of the other camera.
    let (ok, text) = finetune(&[], "a");
    assert!(
        !ok && text.contains("the feature cache holds the cameras"),
        "{text}"
    );
    let (ok, text) = finetune(&["--map", swap], "b");
    assert!(ok, "{text}");
}

#[test]
fn demo_refuses_a_data_fraction_outside_0_to_1() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["0", "1.5", "-0.1"] {
        let (ok, text) = gr1(&[
            "demo",
            "--quick",
            "--out",
            dir.path().join("d").to_str().unwrap(),
            &format!("--data-fraction={f}"),
        ]);
        assert!(
            !ok && text.contains("expected a share in (0, 1]"),
            "{f}: {text}"
        );
    }
    assert!(!dir.path().join("d").exists());
}

#[test]
fn demo_refuses_a_malformed_trunk() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("d");
    for (flag, value, expected) in [
        (
            "--trunk",
            "128",
            "--trunk 128: expected WIDTHxLAYERS, e.g. 128x6",
        ),
        (
            "--trunk",
            "100x3",
            "--trunk 100x3: the width 100 must be a multiple of 16",
        ),
        (
            "--trunk",
            "128x0",
            "--trunk 128x0: 0 layers, expected 1 to 24",
        ),
        (
            "--videos",
            "0",
            "--videos 0: pre-training needs at least one video",
        ),
    ] {
        let (ok, text) = gr1(&[
            "demo",
            "--quick",
            "--out",
            out.to_str().unwrap(),
            flag,
            value,
        ]);
        assert!(!ok && text.contains(expected), "{flag} {value}: {text}");
    }
    assert!(!out.exists());
}

#[test]
fn demo_study_refuses_flags_that_its_settings_choose() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("s");
    for (extra, expected) in [
        (vec!["--scenes", "ABC"], "--scenes does not go with --study"),
        (
            vec!["--data-fraction", "0.1"],
            "--data-fraction does not go with --study",
        ),
        (vec!["--arms", "gr1,gr2"], "unknown arm `gr2`"),
        (vec!["--settings", "abcd_d"], "unknown setting `abcd_d`"),
        (vec!["--seeds", "0"], "expected at least 1"),
    ] {
        let mut args = vec!["demo", "--study", "--quick", "--out", out.to_str().unwrap()];
        args.extend(extra);
        let (ok, text) = gr1(&args);
        assert!(!ok && text.contains(expected), "{args:?}: {text}");
    }
    // The study's own flags need --study.
    let (ok, text) = gr1(&["demo", "--quick", "--seeds", "2"]);
    assert!(!ok && text.contains("--study"), "{text}");
    assert!(!out.exists());
}

#[test]
fn a_misspelled_key_or_bad_value_in_a_config_is_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = gr1_testkit::fixture("calvin/training");
    let models = gr1_testkit::repo_root().join("models");
    // The shipped CALVIN recipe with `max_steps` misspelled: without the check, the run would
    // silently train all 100 epochs.
    let train = std::fs::read_to_string(models.join("gr1-calvin-sim.train.json")).unwrap();
    assert!(train.contains("\"max_steps\""));
    let bad_train = dir.path().join("bad.train.json");
    std::fs::write(&bad_train, train.replace("\"max_steps\"", "\"max_step\"")).unwrap();
    let model = std::fs::read_to_string(models.join("gr1-tiny.json")).unwrap();
    let bad_model = dir.path().join("bad-model.json");
    std::fs::write(&bad_model, model.replacen("\"seq_len\"", "\"seq_lne\"", 1)).unwrap();
    // A key inside a part: the image encoder's.
    let bad_part = dir.path().join("bad-part.json");
    std::fs::write(
        &bad_part,
        model.replacen("\"img_size\"", "\"img_sise\": 1, \"img_size\"", 1),
    )
    .unwrap();
    // A value out of range: dropping every word would leave no instruction.
    let bad_value = dir.path().join("bad-value.train.json");
    std::fs::write(
        &bad_value,
        train.replacen(
            "\"augment\"",
            "\"language_augment\": {\"mix\": 0.5, \"word_dropout\": 1.0}, \"augment\"",
            1,
        ),
    )
    .unwrap();
    let good_train = models.join("gr1-calvin-sim.train.json");
    let unknown = |key: &str| format!("unknown field `{key}`");
    for (config, train_config, file, expected) in [
        (
            models.join("gr1-tiny.json"),
            &bad_train,
            "bad.train.json",
            unknown("max_step"),
        ),
        (bad_model, &good_train, "bad-model.json", unknown("seq_lne")),
        (bad_part, &good_train, "bad-part.json", unknown("img_sise")),
        (
            models.join("gr1-tiny.json"),
            &bad_value,
            "bad-value.train.json",
            "language_augment.word_dropout is 1, expected a probability in [0, 1)".into(),
        ),
    ] {
        let out = dir.path().join("run");
        let (ok, text) = gr1(&[
            "finetune",
            "--data",
            data.to_str().unwrap(),
            "--config",
            config.to_str().unwrap(),
            "--train-config",
            train_config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(!ok, "{text}");
        assert!(text.contains(file) && text.contains(&expected), "{text}");
        assert!(!out.join("checkpoints").exists(), "{text}");
    }
}
