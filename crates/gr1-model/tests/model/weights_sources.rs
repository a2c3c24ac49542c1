//! Official weight files: the GR-1 `.pt` snapshot and its variants, MAE and CLIP from separate
//! files and from a local Hugging Face cache, and the errors of bad files.

use std::collections::BTreeMap;

use crate::common::*;
use candle_core::{DType, Device, Tensor};
use gr1_model::hub::{write_cache_entry, HubOptions};
use gr1_model::sources::{
    assemble, load_snapshot, read_tensors, EncoderSource, CLIP_HUB_REPO, MAE_HUB_REPO,
};
use gr1_model::torch::write_torch;
use gr1_model::{build_model, Gr1Config, TrainingTargets, WeightStore};

fn offline(cache: &std::path::Path) -> HubOptions {
    HubOptions {
        cache_dir: cache.to_path_buf(),
        endpoint: None,
        offline: true,
        token: None,
        progress: false,
    }
}

/// Only the GR-1-owned keys of the fixture (no encoders).
fn policy_only() -> BTreeMap<String, Tensor> {
    fixture_map()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("model_clip.") && !k.starts_with("model_mae."))
        .collect()
}

fn save_safetensors(path: &std::path::Path, t: &BTreeMap<String, Tensor>) {
    gr1_model::weights::write_safetensors(path, t, None).unwrap();
}

/// The full model built from `tensors` reproduces the golden actions and frames.
fn assert_parity(tensors: BTreeMap<String, Tensor>) {
    let (model, _) = model_from(tensors.into_iter().collect());
    let golden =
        candle_core::safetensors::load(fixture("outputs.safetensors"), &Device::Cpu).unwrap();
    let out = model
        .forward(
            &fixture_inputs(),
            &Gr1Config::tiny().layout(TrainingTargets::ALL),
            None,
            None,
        )
        .unwrap();
    for (name, t) in out.named() {
        assert!(max_abs_diff(t, &golden[name]) <= 1e-4, "{name}");
    }
}

#[test]
fn the_official_pt_snapshot_reads_like_the_safetensors_file() {
    let (from_pt, _) = read_tensors(&fixture("model.pt"), &["state_dict"]).unwrap();
    let want = fixture_map();
    assert_eq!(from_pt.len(), want.len());
    assert_same_tensors(&from_pt, &want);
    let snap = load_snapshot(&fixture("model.pt")).unwrap();
    assert!(
        snap.notes.iter().any(|n| n.contains("entry `state_dict`")),
        "{:?}",
        snap.notes
    );
    assert!(
        snap.notes
            .iter()
            .any(|n| n.contains("carries the CLIP weights")),
        "{:?}",
        snap.notes
    );
    assert_parity(snap.tensors);
}

#[test]
fn torch_writer_round_trips_every_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let dev = Device::Cpu;
    let mut t = BTreeMap::new();
    t.insert(
        "a".to_string(),
        Tensor::arange(0f32, 24., &dev)
            .unwrap()
            .reshape((2, 3, 4))
            .unwrap(),
    );
    t.insert("b.scalar".to_string(), Tensor::new(-1e4f32, &dev).unwrap());
    t.insert("c".to_string(), Tensor::new(&[1u8, 0, 1], &dev).unwrap());
    t.insert(
        "d".to_string(),
        Tensor::new(&[0.5f32, 2.0], &dev)
            .unwrap()
            .to_dtype(DType::F16)
            .unwrap(),
    );
    t.insert("e".to_string(), Tensor::new(&[7i64, -3], &dev).unwrap());
    let p = dir.path().join("x.pt");
    write_torch(&p, Some("state_dict"), &t).unwrap();
    let (back, _) = read_tensors(&p, &["state_dict"]).unwrap();
    assert_same_tensors(&back, &t);
    assert_eq!(back.len(), t.len());
}

#[test]
fn snapshot_variants_are_accepted_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let mut t: BTreeMap<String, Tensor> = fixture_map()
        .into_iter()
        .map(|(k, v)| (format!("module.{k}"), v))
        .collect();
    let pos = t
        .remove("module.perceiver_resampler.media_pos_emb")
        .unwrap();
    t.insert("module.perceiver_resampler.time_pos_emb".into(), pos);
    let p = dir.path().join("snapshot_ABCD.pt");
    write_torch(&p, Some("state_dict"), &t).unwrap();
    let snap = load_snapshot(&p).unwrap();
    let notes = snap.notes.join("\n");
    assert!(notes.contains("`module.` prefix"), "{notes}");
    assert!(notes.contains("time_pos_emb"), "{notes}");
    assert_same_tensors(&snap.tensors, &fixture_map());
}

#[test]
fn half_precision_clip_in_the_snapshot_is_widened() {
    let mut t = fixture_map();
    for (k, v) in t.iter_mut() {
        if k.starts_with("model_clip.") {
            *v = v.to_dtype(DType::F16).unwrap();
        }
    }
    let store = WeightStore::from_tensors("snapshot", t.into_iter().collect());
    let (model, loaded) =
        build_model(&Gr1Config::tiny(), &store, &Device::Cpu, Kernels::FAST).unwrap();
    assert!(loaded
        .widened
        .iter()
        .any(|k| k == "model_clip.token_embedding.weight"));
    assert!(loaded.tensors.values().all(|t| t.dtype() == DType::F32));
    // fp16 weights move the language feature by fp16 rounding only.
    let golden =
        candle_core::safetensors::load(fixture("outputs.safetensors"), &Device::Cpu).unwrap();
    let out = model
        .forward(
            &fixture_inputs(),
            &Gr1Config::tiny().layout(TrainingTargets::ACT_ONLY),
            None,
            None,
        )
        .unwrap();
    let d = max_abs_diff(
        out.arm_action_preds.as_ref().unwrap(),
        &golden["arm_action_preds"],
    );
    assert!(d < 5e-2, "{d}");
}

#[test]
fn encoders_from_separate_files_give_the_same_model() {
    let dir = tempfile::tempdir().unwrap();
    let snapshot = dir.path().join("snapshot.pt");
    write_torch(&snapshot, Some("state_dict"), &policy_only()).unwrap();
    // MAE as facebookresearch/mae writes it: {'model': timm state dict}.
    let mae = dir.path().join("mae_pretrain_vit_base.pth");
    write_torch(&mae, Some("model"), &strip(&fixture_map(), "model_mae.")).unwrap();
    // CLIP in the HF layout, as the hub's safetensors.
    let clip = dir.path().join("clip.safetensors");
    save_safetensors(
        &clip,
        &clip_openai_to_hf(&strip(&fixture_map(), "model_clip.")),
    );

    let hub = offline(dir.path());
    let e = assemble(&snapshot, None, None, &hub)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("holds no `model_clip.*` weights") && e.contains("--clip"),
        "{e}"
    );
    let all = assemble(
        &snapshot,
        Some(&EncoderSource::File(clip)),
        Some(&EncoderSource::File(mae)),
        &hub,
    )
    .unwrap();
    let want: BTreeMap<String, Tensor> = fixture_map()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("model_clip.visual.") && k != "model_clip.logit_scale")
        .collect();
    assert_same_tensors(&all.tensors, &want);
    let notes = all.notes.join("\n");
    assert!(
        notes.contains("HF layout mapped to OpenAI names"),
        "{notes}"
    );
    assert!(
        notes.contains("MAE encoder from") && notes.contains("timm layout"),
        "{notes}"
    );
    assert_parity(all.tensors);
}

#[test]
fn encoders_from_a_local_hub_cache_equal_the_openai_and_timm_files() {
    let cache = tempfile::tempdir().unwrap();
    let hash = "0123456789abcdef0123456789abcdef01234567";
    let clip = clip_openai_to_hf(&strip(&fixture_map(), "model_clip."));
    let bytes = |t: &BTreeMap<String, Tensor>| {
        let f = tempfile::NamedTempFile::new().unwrap();
        save_safetensors(f.path(), t);
        std::fs::read(f.path()).unwrap()
    };
    write_cache_entry(
        cache.path(),
        CLIP_HUB_REPO,
        "main",
        hash,
        "model.safetensors",
        &bytes(&clip),
    )
    .unwrap();
    write_cache_entry(
        cache.path(),
        CLIP_HUB_REPO,
        "main",
        hash,
        "config.json",
        b"{}",
    )
    .unwrap();
    let tok = include_bytes!("../../../gr1-encoders/assets/clip-tokenizer/tokenizer.json");
    write_cache_entry(
        cache.path(),
        CLIP_HUB_REPO,
        "main",
        hash,
        "tokenizer.json",
        tok,
    )
    .unwrap();
    let mae = mae_timm_to_hf(&strip(&fixture_map(), "model_mae."));
    write_cache_entry(
        cache.path(),
        MAE_HUB_REPO,
        "main",
        hash,
        "model.safetensors",
        &bytes(&mae),
    )
    .unwrap();

    let dir = tempfile::tempdir().unwrap();
    let snapshot = dir.path().join("snapshot.safetensors");
    save_safetensors(&snapshot, &policy_only());
    let hub = offline(cache.path());
    let src = |repo: &str| EncoderSource::parse("hub", repo);
    let all = assemble(
        &snapshot,
        Some(&src(CLIP_HUB_REPO)),
        Some(&src(MAE_HUB_REPO)),
        &hub,
    )
    .unwrap();
    let notes = all.notes.join("\n");
    assert!(
        notes.contains("hf://openai/clip-vit-base-patch32@main:model.safetensors"),
        "{notes}"
    );
    assert!(
        notes.contains("HF ViT-MAE layout mapped to timm names; 1 decoder tensors skipped"),
        "{notes}"
    );
    let want: BTreeMap<String, Tensor> = fixture_map()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("model_clip.visual.") && k != "model_clip.logit_scale")
        .collect();
    assert_same_tensors(&all.tensors, &want);

    // The cached tokenizer is preferred over the embedded one.
    let tok = gr1_model::sources::load_tokenizer(&hub);
    assert!(
        tok.source()
            .contains("models--openai--clip-vit-base-patch32"),
        "{}",
        tok.source()
    );
    let empty = tempfile::tempdir().unwrap();
    assert!(gr1_model::sources::load_tokenizer(&offline(empty.path()))
        .source()
        .contains("embedded"));

    // A snapshot missing a file fails, offline, naming repo, revision and file.
    let e = assemble(
        &snapshot,
        Some(&EncoderSource::parse(
            "hub:openai/clip-vit-base-patch32@refs/pr/15",
            CLIP_HUB_REPO,
        )),
        None,
        &hub,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("openai/clip-vit-base-patch32@refs/pr/15:model.safetensors"),
        "{e}"
    );
    assert!(e.contains("HF_HUB_OFFLINE"), "{e}");
}

#[test]
fn bad_checkpoint_files_say_what_was_found_and_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let full = std::fs::read(fixture("model.pt")).unwrap();
    let cases = [
        (
            write("cut.pt", &full[..full.len() / 3]),
            "truncated or damaged zip archive",
        ),
        (
            write("legacy.pt", b"\x80\x02\x8a\x0alegacy-pickle"),
            "legacy (non-zip) PyTorch pickle",
        ),
        (
            write("random.pt", b"hello world, not a checkpoint"),
            "not a PyTorch checkpoint (expected a zip archive",
        ),
        (write("empty.pt", b""), "empty or truncated file"),
    ];
    for (path, want) in cases {
        let e = load_snapshot(&path).unwrap_err().to_string();
        assert!(
            e.contains(path.file_name().unwrap().to_str().unwrap()) && e.contains(want),
            "{e}"
        );
    }
    // The wrong entry: an MAE-style {'model': ...} file given as the GR-1 snapshot.
    let wrong = dir.path().join("wrong.pt");
    write_torch(&wrong, Some("model"), &policy_only()).unwrap();
    let e = load_snapshot(&wrong).unwrap_err().to_string();
    assert!(
        e.contains("found no tensors in an entry [state_dict]")
            && e.contains("top-level keys are [model]"),
        "{e}"
    );
    // A TorchScript archive (OpenAI's ViT-B-32.pt layout).
    let ts = dir.path().join("ViT-B-32.pt");
    {
        use std::io::Write as _;
        let mut z = zip::ZipWriter::new(std::fs::File::create(&ts).unwrap());
        let o = zip::write::SimpleFileOptions::default();
        z.start_file("ViT-B-32/constants.pkl", o).unwrap();
        z.write_all(b"\x80\x02).").unwrap();
        z.start_file("ViT-B-32/data.pkl", o).unwrap();
        z.write_all(b"\x80\x02).").unwrap();
        z.finish().unwrap();
    }
    let e = gr1_model::sources::load_clip(&EncoderSource::File(ts), &offline(dir.path()))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("TorchScript archive") && e.contains("--clip hub"),
        "{e}"
    );
}
