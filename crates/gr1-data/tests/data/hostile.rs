//! Hostile and careless input against the readers: each test is named for a class of bad input
//! and checks that the reader refuses it with an error naming the file and the field, quickly,
//! without a panic, an abort or an allocation sized by a lie.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use gr1_data::calvin::CalvinSplit;
use gr1_data::calvin_writer::{npy_bytes, write_npz};
use gr1_data::ego4d::{clips_from_narrations, ClipDataset};
use gr1_data::loader::{spawn_epoch, LoaderConfig, SampleSource};
use gr1_data::mcap_log::RobotLogs;
use gr1_data::npy::{parse_npy, read_npz};
use gr1_data::{DataError, Sample};

/// A copy of the CALVIN training fixture to break.
fn calvin_copy(dir: &Path) -> PathBuf {
    let src = gr1_testkit::fixture("calvin/training");
    let dst = dir.join("training");
    copy_dir(&src, &dst);
    dst
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), to).unwrap();
        }
    }
}

fn err_text<T: std::fmt::Debug>(r: Result<T, DataError>) -> String {
    r.expect_err("expected an error").to_string()
}

/// An `auto_lang_ann.npy` whose pickle payload is `payload`.
fn write_annotations(split: &Path, payload: &[u8]) {
    let bytes = npy_bytes("|O", &[], payload);
    std::fs::write(split.join("lang_annotations/auto_lang_ann.npy"), bytes).unwrap();
}

#[test]
fn declared_sizes_are_checked_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    // An 8-byte table claiming 10^12 frames.
    let split = calvin_copy(dir.path());
    let ids: Vec<u8> = [0i64, 1_000_000_000_000]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(
        split.join("ep_start_end_ids.npy"),
        npy_bytes("<i8", &[1, 2], &ids),
    )
    .unwrap();
    let e = err_text(CalvinSplit::open(&split));
    assert!(
        e.contains("ep_start_end_ids.npy") && e.contains("not in the folder"),
        "{e}"
    );

    // A table over frames that exist but claims more frames than the folder's files.
    let split = dir.path().join("few");
    copy_dir(&gr1_testkit::fixture("calvin/training"), &split);
    for f in 1..39 {
        std::fs::remove_file(split.join(format!("episode_{f:07}.npz"))).unwrap();
    }
    let ids: Vec<u8> = [0i64, 39].iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(
        split.join("ep_start_end_ids.npy"),
        npy_bytes("<i8", &[1, 2], &ids),
    )
    .unwrap();
    let e = err_text(CalvinSplit::open(&split));
    assert!(e.contains("40 frames") && e.contains("only 2"), "{e}");

    // An annotation range of 10^12 frames.
    let split = dir.path().join("ann");
    copy_dir(&gr1_testkit::fixture("calvin/training"), &split);
    let mut p = vec![0x80, 2, b'}', b'(']; // {'info': {'indx': [(0, 10**12)]}, 'language': ...}
    let s = |p: &mut Vec<u8>, t: &str| {
        p.push(b'X');
        p.extend((t.len() as u32).to_le_bytes());
        p.extend(t.as_bytes());
    };
    s(&mut p, "info");
    p.extend([b'}', b'(']);
    s(&mut p, "indx");
    p.extend([b']', b'(', b'K', 0, 0x8a, 8]);
    p.extend(1_000_000_000_000i64.to_le_bytes());
    p.extend([0x86, b'e', b'u']);
    s(&mut p, "language");
    p.extend([b'}', b'(']);
    s(&mut p, "ann");
    p.extend([b']', b'(']);
    s(&mut p, "open the drawer");
    p.push(b'e');
    s(&mut p, "task");
    p.extend([b']', b'(']);
    s(&mut p, "open_drawer");
    p.extend([b'e', b'u', b'u', b'.']);
    write_annotations(&split, &p);
    let e = err_text(CalvinSplit::open(&split));
    assert!(
        e.contains("auto_lang_ann.npy") && e.contains("within one episode"),
        "{e}"
    );

    // A header shape whose element count overflows (it used to wrap to 0 and pass).
    let header = npy_bytes("|u1", &[1usize << 63, 2, 3], &[]);
    let e = err_text(parse_npy(&header, Path::new("x.npy"), "rgb_static"));
    assert!(e.contains("overflows"), "{e}");

    // An npz member declaring a terabyte: refused by its declared size, nothing allocated.
    let npz = dir.path().join("huge.npz");
    {
        let mut z = zip::ZipWriter::new(std::fs::File::create(&npz).unwrap());
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("robot_obs.npy", o).unwrap();
        z.write_all(&npy_bytes("<f4", &[1], &[0; 4])).unwrap();
        z.finish().unwrap();
    }
    // Patch the sizes in the central directory (uncompressed size at offset 24 of the record).
    let mut bytes = std::fs::read(&npz).unwrap();
    let cd = bytes.windows(4).rposition(|w| w == b"PK\x01\x02").unwrap();
    bytes[cd + 24..cd + 28].copy_from_slice(&u32::MAX.to_le_bytes());
    std::fs::write(&npz, &bytes).unwrap();
    let e = err_text(read_npz(&npz, &["robot_obs"]));
    assert!(
        e.contains("robot_obs") && (e.contains("limit") || e.contains("declared")),
        "{e}"
    );
}

#[test]
fn recursion_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let split = calvin_copy(dir.path());
    // 100k nested lists: used to overflow the stack.
    let mut p = vec![0x80, 3];
    p.extend(std::iter::repeat_n(b']', 100_000));
    p.extend(std::iter::repeat_n(b'a', 99_999));
    p.push(b'.');
    write_annotations(&split, &p);
    let e = err_text(CalvinSplit::open(&split));
    assert!(
        e.contains("auto_lang_ann.npy") && e.contains("nested"),
        "{e}"
    );
    // A 1.6 KB pickle reusing its memo 40 times over: exponential growth, refused.
    let mut p = vec![0x80, 3, b']', b'q', 0];
    for i in 0..40u8 {
        p.extend([b'(', b'h', i, b'h', i, b'l', b'q', i + 1]);
    }
    p.push(b'.');
    write_annotations(&split, &p);
    let e = err_text(CalvinSplit::open(&split));
    assert!(e.contains("objects"), "{e}");
}

#[test]
fn integrity_is_checked() {
    let dir = tempfile::tempdir().unwrap();
    let npz = dir.path().join("frame.npz");
    {
        let mut z = zip::ZipWriter::new(std::fs::File::create(&npz).unwrap());
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("robot_obs.npy", o).unwrap();
        let values: Vec<u8> = (0..15)
            .flat_map(|i| (i as f32 * 0.5).to_le_bytes())
            .collect();
        z.write_all(&npy_bytes("<f4", &[15], &values)).unwrap();
        z.finish().unwrap();
    }
    assert!(read_npz(&npz, &["robot_obs"]).is_ok());
    let mut bytes = std::fs::read(&npz).unwrap();
    let at = bytes
        .windows(4)
        .position(|w| w == 3.5f32.to_le_bytes())
        .unwrap();
    bytes[at] ^= 1; // one flipped bit in the stored array
    std::fs::write(&npz, &bytes).unwrap();
    let e = err_text(read_npz(&npz, &["robot_obs"]));
    assert!(e.contains("robot_obs") && e.contains("CRC"), "{e}");
}

#[test]
fn odd_small_files_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    // An MCAP whose footer puts the summary near 2^64: the mcap crate used to panic.
    let src = gr1_testkit::fixture("calvin/validation");
    let split = CalvinSplit::open(&src).unwrap();
    let logs = dir.path().join("logs");
    let files = gr1_data::mcap_log::convert_calvin(&split, &logs, |_, _| {}).unwrap();
    let mut bytes = std::fs::read(&files[0]).unwrap();
    let footer = bytes.len() - 8 - 29;
    assert_eq!(bytes[footer], 0x02, "the footer record");
    bytes[footer + 9..footer + 17].copy_from_slice(&(u64::MAX - 7).to_le_bytes());
    std::fs::write(&files[0], &bytes).unwrap();
    let e = err_text(RobotLogs::open(&files[0], 5_000_000));
    assert!(e.contains(".mcap") && e.contains("summary"), "{e}");

    // A CALVIN frame whose image has a zero side.
    let bad = dir.path().join("zero");
    copy_dir(&gr1_testkit::fixture("calvin/training"), &bad);
    let obs: Vec<u8> = (0..15).flat_map(|_| 0f64.to_le_bytes()).collect();
    let act: Vec<u8> = (0..7).flat_map(|_| 0f64.to_le_bytes()).collect();
    write_npz(
        &bad.join("episode_0000003.npz"),
        &[
            ("rgb_static", npy_bytes("|u1", &[0, 200, 3], &[])),
            (
                "rgb_gripper",
                npy_bytes("|u1", &[84, 84, 3], &[0; 84 * 84 * 3]),
            ),
            ("robot_obs", npy_bytes("<f8", &[15], &obs)),
            ("rel_actions", npy_bytes("<f8", &[7], &act)),
        ],
    )
    .unwrap();
    let s = CalvinSplit::open(&bad).unwrap();
    let e = err_text(s.read_frame(3));
    assert!(e.contains("rgb_static") && e.contains("a side of 0"), "{e}");

    // A PNG frame declaring 100000 x 100000 pixels: refused before its pixels are allocated.
    let png = dir.path().join("huge.png");
    let mut p = b"\x89PNG\r\n\x1a\n\x00\x00\x00\x0dIHDR".to_vec();
    p.extend(100_000u32.to_be_bytes());
    p.extend(100_000u32.to_be_bytes());
    p.extend([8, 2, 0, 0, 0]);
    let crc = {
        let mut h = 0xffff_ffffu32;
        for &b in &p[12..] {
            h ^= b as u32;
            for _ in 0..8 {
                h = if h & 1 != 0 {
                    (h >> 1) ^ 0xedb8_8320
                } else {
                    h >> 1
                };
            }
        }
        !h
    };
    p.extend(crc.to_be_bytes());
    std::fs::write(&png, &p).unwrap();
    let e = err_text(gr1_data::image_file::read(&png));
    assert!(e.contains("huge.png"), "{e}");
}

#[test]
fn paths_stay_inside_the_dataset() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("clips");
    copy_dir(&gr1_testkit::fixture("ego4d"), &root);
    let manifest = std::fs::read_to_string(root.join("manifest.jsonl")).unwrap();
    let first = manifest.lines().next().unwrap();
    let mut clip: serde_json::Value = serde_json::from_str(first).unwrap();
    for escape in ["../../outside", "/etc"] {
        clip["frames_dir"] = escape.into();
        std::fs::write(root.join("manifest.jsonl"), clip.to_string() + "\n").unwrap();
        let e = err_text(ClipDataset::open(&root, false));
        assert!(
            e.contains("frames_dir") && e.contains("leaves the dataset folder"),
            "{e}"
        );
    }
    // A video uid that would write outside --out.
    let narr = dir.path().join("narration.json");
    std::fs::write(
        &narr,
        r##"{"../../../x": {"narration_pass_1": {"narrations": [{"timestamp_sec": 1.0, "narration_text": "#C C opens the drawer"}]}}}"##,
    )
    .unwrap();
    let e = err_text(clips_from_narrations(&narr, 2.0, 3.0, None));
    assert!(e.contains("../../../x") && e.contains("plain name"), "{e}");
}

#[test]
fn integer_dtypes_are_read_as_their_types() {
    let cases: [(&str, Vec<u8>, Vec<f32>); 5] = [
        ("|i1", vec![0xff, 0x7f], vec![-1.0, 127.0]),
        (
            "<i2",
            [-2i16, 300].iter().flat_map(|v| v.to_le_bytes()).collect(),
            vec![-2.0, 300.0],
        ),
        (
            "<u2",
            [65535u16, 7].iter().flat_map(|v| v.to_le_bytes()).collect(),
            vec![65535.0, 7.0],
        ),
        (
            "<u8",
            [5u64, 1 << 40]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            vec![5.0, (1u64 << 40) as f32],
        ),
        ("|b1", vec![1, 0], vec![1.0, 0.0]),
    ];
    for (descr, data, want) in cases {
        let a = parse_npy(&npy_bytes(descr, &[2], &data), Path::new("x.npy"), "v").unwrap();
        assert_eq!(a.to_f32(), want, "{descr}");
        let ints: Vec<i64> = want.iter().map(|&v| v as i64).collect();
        assert_eq!(a.to_i64(), ints, "{descr}");
    }
}

struct Panicking;

impl SampleSource for Panicking {
    fn len(&self) -> usize {
        8
    }
    fn load(&self, i: usize, _: u64) -> gr1_data::Result<Sample> {
        if i == 5 {
            panic!("a bug in a loader");
        }
        Err(DataError::Dataset {
            path: PathBuf::from("unused"),
            message: "only the panic matters here".into(),
        })
    }
}

#[test]
fn a_loader_panic_is_an_error_not_the_end_of_the_epoch() {
    let cfg = LoaderConfig {
        batch_size: 8,
        prefetch: 1,
        seed: 0,
        shuffle: false,
        skip_bad: true,
    };
    let rx = spawn_epoch(Arc::new(Panicking), cfg, 3, 0);
    let got: Vec<_> = rx.iter().collect();
    let e = got
        .last()
        .expect("the loader reports")
        .as_ref()
        .expect_err("an error, not a silent end")
        .to_string();
    assert!(
        e.contains("batch 0 of epoch 3") && e.contains("a bug in a loader"),
        "{e}"
    );
}
