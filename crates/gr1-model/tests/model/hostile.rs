//! Hostile and careless input against the model's readers, one test per class of bad input:
//! each gets an error naming the file and the field, never a panic, an abort or an allocation
//! sized by a lie.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::common::*;
use gr1_model::io::inputs_from_tensors;
use gr1_model::torch::read_torch;
use gr1_model::Gr1Config;

fn text(s: &str) -> Vec<u8> {
    let mut p = vec![b'X'];
    p.extend((s.len() as u32).to_le_bytes());
    p.extend(s.as_bytes());
    p
}

/// A pickle int (`J`, as torch writes sizes up to 2^31; candle's reader takes no other).
fn int(v: u64) -> Vec<u8> {
    let mut p = vec![b'J'];
    p.extend((v as u32).to_le_bytes());
    p
}

/// The pickle `torch.save({'w': tensor})` writes for a float tensor of `shape` (C strides) over
/// a storage of `numel` floats.
fn state_dict_pickle(shape: &[u64], numel: u64) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}', b'('];
    p.extend(text("w"));
    p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    p.push(b'(');
    p.extend(text("storage"));
    p.extend(b"ctorch\nFloatStorage\n");
    p.extend(text("0"));
    p.extend(text("cpu"));
    p.extend(int(numel));
    p.extend([b't', b'Q']);
    p.extend(int(0));
    p.push(b'(');
    for &d in shape {
        p.extend(int(d));
    }
    p.push(b't');
    p.push(b'(');
    let mut stride = 1u64;
    let mut strides = Vec::new();
    for &d in shape.iter().rev() {
        strides.push(stride);
        stride = stride.wrapping_mul(d);
    }
    for s in strides.iter().rev() {
        p.extend(int(*s));
    }
    p.push(b't');
    p.push(0x89);
    p.extend(b"ccollections\nOrderedDict\n)R");
    p.extend([b't', b'R', b'u', b'.']);
    p
}

/// A `.pt` zip holding `pickle` as its data.pkl and `storage` as storage `0`, both stored.
fn write_pt(path: &Path, pickle: &[u8], storage: &[u8]) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let o =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", o).unwrap();
    z.write_all(pickle).unwrap();
    z.start_file("archive/data/0", o).unwrap();
    z.write_all(storage).unwrap();
    z.finish().unwrap();
}

fn floats(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn pt_error(dir: &Path, name: &str, pickle: &[u8], storage: &[u8]) -> String {
    let p: PathBuf = dir.join(name);
    write_pt(&p, pickle, storage);
    let e = read_torch(&p, &[]).unwrap_err().to_string();
    assert!(e.contains(name), "the error names the file: {e}");
    e
}

#[test]
fn a_well_formed_handwritten_checkpoint_reads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ok.pt");
    write_pt(
        &p,
        &state_dict_pickle(&[2, 2], 4),
        &floats(&[1.0, 2.0, 3.0, 4.0]),
    );
    let e = read_torch(&p, &[]).unwrap();
    let w = &e.tensors["w"];
    assert_eq!(w.dims(), &[2, 2]);
    assert_eq!(gr1_testkit::values(w), vec![1.0, 2.0, 3.0, 4.0]);
}

#[test]
fn declared_sizes_are_checked_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    // A petabyte tensor over a 16-byte storage: used to allocate before the length check.
    let e = pt_error(
        dir.path(),
        "huge.pt",
        &state_dict_pickle(&[1 << 30, 1 << 20], 4),
        &floats(&[0.0; 4]),
    );
    assert!(e.contains("holds 16 bytes") && e.contains("`w`"), "{e}");
    // A shape whose element count overflows usize (its strides cannot be written contiguously
    // in pickle ints either): refused, whichever check sees it first.
    let e = pt_error(
        dir.path(),
        "overflow.pt",
        &state_dict_pickle(&[(1 << 31) - 1, (1 << 31) - 1, (1 << 31) - 1], 4),
        &floats(&[0.0; 4]),
    );
    assert!(e.contains("`w`"), "{e}");
}

#[test]
fn recursion_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    // A million nested lists in data.pkl: used to overflow the stack in candle's pickle VM.
    let mut p = vec![0x80, 2];
    p.extend(std::iter::repeat_n(b']', 1_000_000));
    p.extend(std::iter::repeat_n(b'a', 999_999));
    p.push(b'.');
    let e = pt_error(dir.path(), "deep.pt", &p, &[]);
    assert!(e.contains("data.pkl") && e.contains("nested"), "{e}");
    // Memo reuse that copies exponentially.
    let mut p = vec![0x80, 2, b']', b'q', 0];
    for i in 0..40u8 {
        p.extend([b'(', b'h', i, b'h', i, b'l', b'q', i + 1]);
    }
    p.push(b'.');
    let e = pt_error(dir.path(), "memo.pt", &p, &[]);
    assert!(e.contains("objects"), "{e}");
}

#[test]
fn integrity_is_checked() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("flipped.pt");
    let values = [0.5f32, 1.5, 2.5, 3.5];
    write_pt(&p, &state_dict_pickle(&[4], 4), &floats(&values));
    let mut bytes = std::fs::read(&p).unwrap();
    let at = bytes
        .windows(4)
        .position(|w| w == 2.5f32.to_le_bytes())
        .unwrap();
    bytes[at + 1] ^= 0x04; // one flipped bit in the tensor: used to convert silently
    std::fs::write(&p, &bytes).unwrap();
    let e = read_torch(&p, &[]).unwrap_err().to_string();
    assert!(e.contains("flipped.pt") && e.contains("CRC"), "{e}");
}

#[test]
fn odd_but_small_configs_and_batches_are_errors() {
    let mut cfg = Gr1Config::tiny();
    cfg.mae.img_size = 0;
    cfg.mae.patch_size = 0;
    cfg.decoder.image_size = 0;
    let e = cfg.validate("cfg.json").unwrap_err().to_string();
    assert!(e.contains("cfg.json") && e.contains("mae.img_size"), "{e}");
    let mut cfg = Gr1Config::tiny();
    cfg.hidden_size = 1 << 40;
    let e = cfg.validate("cfg.json").unwrap_err().to_string();
    assert!(e.contains("hidden_size"), "{e}");

    // A batch of size 0.
    let mut t = gr1_testkit::load_tensors(&fixture("inputs.safetensors"))
        .into_iter()
        .collect::<std::collections::BTreeMap<_, _>>();
    for v in t.values_mut() {
        *v = v.narrow(0, 0, 0).unwrap();
    }
    let e = inputs_from_tensors("inputs.safetensors", t, &Gr1Config::tiny())
        .unwrap_err()
        .to_string();
    assert!(e.contains("empty batch"), "{e}");
}
