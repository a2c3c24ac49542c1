//! The `gr1` command end to end on the tiny parity fixture: convert, predict, compare; and the
//! errors a user sees for bad files.

use std::path::PathBuf;
use std::process::Command;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/fixtures/gr1-tiny")
        .join(name)
}

fn gr1(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_gr1"))
        .args(args)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[test]
fn convert_predict_compare_reproduces_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("model");
    let (ok, text) = gr1(&[
        "convert",
        "--weights",
        fixture("model.safetensors").to_str().unwrap(),
        "--official-config",
        fixture("config.json").to_str().unwrap(),
        "--out",
        model.to_str().unwrap(),
    ]);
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
