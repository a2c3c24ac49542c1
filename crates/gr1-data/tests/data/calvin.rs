//! CALVIN-layout reading, windowing, splits and bad input, on the fixture written with numpy
//! by scripts/make_calvin_fixture.py (tests/fixtures/calvin).

use std::path::{Path, PathBuf};

use gr1_data::calvin::CalvinSplit;
use gr1_data::calvin_writer::{npy_bytes as npy, write_npz};
use gr1_data::lang_ann::Segment;
use gr1_data::loader::{spawn_epoch, LoaderConfig};
use gr1_data::split::{paraphrase, per_task_subset, TEN_PERCENT_PER_TASK};
use gr1_data::window::{load_window, windows, WindowConfig, WindowRef, WindowSource};
use gr1_data::{Batch, DataError};

fn fixture(split: &str) -> PathBuf {
    gr1_testkit::fixture("calvin").join(split)
}

fn small_cfg() -> WindowConfig {
    WindowConfig {
        image_size: 32,
        ..WindowConfig::calvin()
    }
}

#[test]
fn the_split_tables_and_annotations_read_as_numpy_wrote_them() {
    let t = CalvinSplit::open(&fixture("training")).unwrap();
    assert_eq!(t.episodes, vec![(0, 13), (14, 22), (23, 39)]);
    assert_eq!(t.num_frames(), 40);
    assert_eq!(t.segments.len(), 5);
    assert_eq!(
        t.segments[0],
        Segment {
            start: 0,
            end: 8,
            instruction: "open the drawer".into(),
            task: "open_drawer".into()
        }
    );
    assert_eq!((t.segments[1].start, t.segments[1].end), (6, 13));
    let v = CalvinSplit::open(&fixture("validation")).unwrap();
    assert_eq!(v.episodes, vec![(1000, 1011), (1012, 1015)]);
    // np.savez_compressed frames and the plain np.savez episode both read.
    let compressed = v.read_frame(1000).unwrap();
    let plain = v.read_frame(1013).unwrap();
    assert_eq!(
        (compressed.rgb_static.height, compressed.rgb_static.width),
        (200, 200)
    );
    assert_eq!(
        (plain.rgb_gripper.height, plain.rgb_gripper.width),
        (84, 84)
    );
    assert!(plain.robot_obs[14] == 1.0 || plain.robot_obs[14] == -1.0);
}

#[test]
fn windows_pad_past_the_segment_and_mask_targets_past_the_episode() {
    let split = CalvinSplit::open(&fixture("training")).unwrap();
    let cfg = small_cfg();
    let all: Vec<usize> = (0..split.segments.len()).collect();
    let w = windows(&split, &all, &cfg);
    let per_segment: usize = split
        .segments
        .iter()
        .map(|s| (s.end - s.start + 1) as usize)
        .sum();
    assert_eq!(w.len(), per_segment, "one window per annotated start frame");
    // Segment 1 = frames 6..=13, episode 0 ends at 13. A window from frame 10: steps 0..=3 real.
    let s = load_window(
        &split,
        WindowRef {
            segment: 1,
            start: 10,
        },
        &cfg,
        0,
    )
    .unwrap();
    assert_eq!(s.attention_mask, vec![1, 1, 1, 1, 0, 0, 0, 0, 0, 0]);
    assert_eq!(s.frame_valid[..4], [1, 1, 1, 1]);
    assert!(
        s.frame_valid[4..].iter().all(|&v| v == 0),
        "frames past the episode do not exist"
    );
    // Targets 3 ahead: step 0 -> frame 13 exists; step 1 -> frame 14 is in the next episode.
    assert_eq!(s.target_mask(), vec![1, 0, 0, 0, 0, 0, 0, 0, 0, 0]);
    let robot = s.robot.as_ref().unwrap();
    // Padding state: zero arm, "closed" gripper one-hot.
    assert!(robot.arm_state[4 * 6..].iter().all(|&v| v == 0.0));
    assert_eq!(&robot.gripper_state[4 * 2..4 * 2 + 2], &[1.0, 0.0]);
    // Real steps carry robot_obs[0:6] and rel_actions.
    let raw = split.read_frame(10).unwrap();
    assert_eq!(&robot.arm_state[..6], &raw.robot_obs[..6]);
    assert_eq!(&robot.arm_action[..6], &raw.rel_actions[..6]);
    assert_eq!(
        robot.gripper_action[0],
        if raw.rel_actions[6] > 0.0 { 1.0 } else { 0.0 }
    );
    // A segment end inside the episode: padding steps still serve as targets of earlier steps.
    let s = load_window(
        &split,
        WindowRef {
            segment: 0,
            start: 5,
        },
        &cfg,
        0,
    )
    .unwrap();
    assert_eq!(s.attention_mask, vec![1, 1, 1, 1, 0, 0, 0, 0, 0, 0]); // segment 0 ends at 8
    assert_eq!(s.target_mask(), vec![1, 1, 1, 1, 0, 0, 0, 0, 0, 0]); // frames 8..=11 exist
                                                                     // The batch puts target frame t + 3 next to input frame t.
    let b = Batch::collate(&[s.clone(), s.clone()], &candle_core::Device::Cpu).unwrap();
    assert_eq!(b.rgb.dims(), &[2, 10, 3, 32, 32]);
    let frame = 3 * 32 * 32;
    let fut: Vec<f32> = b
        .future_rgb
        .get(0)
        .unwrap()
        .get(0)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(fut, s.static_frames[3 * frame..4 * frame].to_vec());
    assert_eq!(b.gripper_action.unwrap().dims(), &[2, 10]);
}

#[test]
fn augmentation_is_one_shift_per_window_and_reproducible() {
    let split = CalvinSplit::open(&fixture("training")).unwrap();
    let cfg = WindowConfig {
        augment: Some(Default::default()),
        ..small_cfg()
    };
    let w = WindowRef {
        segment: 0,
        start: 0,
    };
    let a = load_window(&split, w, &cfg, 7).unwrap();
    let b = load_window(&split, w, &cfg, 7).unwrap();
    assert_eq!(a, b, "same seed, same draw");
    let plain = load_window(&split, w, &small_cfg(), 7).unwrap();
    assert!((0..20)
        .any(|s| load_window(&split, w, &cfg, s).unwrap().static_frames != plain.static_frames));
}

fn seg(task: &str) -> Segment {
    Segment {
        start: 0,
        end: 1,
        instruction: task.replace('_', " "),
        task: task.into(),
    }
}

#[test]
fn a_fraction_per_task_takes_the_same_share_of_every_task() {
    use gr1_data::split::per_task_fraction;
    let segments: Vec<Segment> = [("a", 120), ("b", 55), ("c", 7)]
        .iter()
        .flat_map(|&(t, n)| (0..n).map(move |_| seg(t)))
        .collect();
    let a = per_task_fraction(&segments, 0.1, 3);
    let mut counts = std::collections::BTreeMap::new();
    for &i in &a.segments {
        *counts.entry(segments[i].task.as_str()).or_insert(0) += 1;
    }
    assert_eq!(
        counts,
        [("a", 12), ("b", 6), ("c", 1)].into_iter().collect()
    );
    assert_eq!(a.per_task, 12);
    assert_eq!(a, per_task_fraction(&segments, 0.1, 3));
    assert_ne!(a.segments, per_task_fraction(&segments, 0.1, 4).segments);
    // The whole of every task at 1.0; the subset draws with the same rule as the 66.
    assert_eq!(per_task_fraction(&segments, 1.0, 0).segments.len(), 182);
    assert_eq!(
        per_task_fraction(&segments, 0.5, 9).segments.len(),
        60 + 28 + 4
    );
}

#[test]
fn the_ten_percent_split_takes_66_per_task() {
    let segments: Vec<Segment> = (0..34)
        .flat_map(|t| (0..100 + t).map(move |_| seg(&format!("task_{t}"))))
        .collect();
    let a = per_task_subset(&segments, TEN_PERCENT_PER_TASK, 42);
    assert_eq!(a.segments.len(), 2244);
    let b = per_task_subset(&segments, TEN_PERCENT_PER_TASK, 42);
    assert_eq!(a, b);
    assert_ne!(per_task_subset(&segments, 66, 43).segments, a.segments);
    let mut counts = std::collections::BTreeMap::new();
    for &i in &a.segments {
        *counts.entry(&segments[i].task).or_insert(0) += 1;
    }
    assert!(counts.values().all(|&c| c == 66));
    // A task with fewer annotations keeps all of them.
    let few = vec![seg("rare"), seg("rare"), seg("common")];
    assert_eq!(per_task_subset(&few, 66, 0).segments, vec![0, 1, 2]);
    let mut segs = vec![seg("open_drawer"), seg("other")];
    let p: std::collections::BTreeMap<String, Vec<String>> = [(
        "open_drawer".to_string(),
        vec!["pull the drawer out".to_string()],
    )]
    .into();
    assert_eq!(paraphrase(&mut segs, &p, 0), 1);
    assert_eq!(segs[0].instruction, "pull the drawer out");
}

// ---- bad input ----

/// A copy of the training split with frame 3 replaced by `entries`.
fn broken_split(entries: &[(&str, Vec<u8>)]) -> (tempfile::TempDir, CalvinSplit) {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("training");
    let dst = dir.path().join("training");
    std::fs::create_dir_all(dst.join("lang_annotations")).unwrap();
    for f in ["ep_start_end_ids.npy", "lang_annotations/auto_lang_ann.npy"] {
        std::fs::copy(src.join(f), dst.join(f)).unwrap();
    }
    for i in 0..40 {
        let name = format!("episode_{i:07}.npz");
        if i != 3 {
            std::fs::copy(src.join(&name), dst.join(&name)).unwrap();
        }
    }
    // Frame 3 holds `entries` (none: an empty archive, a frame whose every array is missing).
    write_npz(&dst.join("episode_0000003.npz"), entries).unwrap();
    let split = CalvinSplit::open(&dst).unwrap();
    (dir, split)
}

fn good_entries() -> Vec<(&'static str, Vec<u8>)> {
    let f32s = |n: usize, v: f32| v.to_le_bytes().repeat(n);
    vec![
        (
            "rgb_static",
            npy("|u1", &[200, 200, 3], &vec![7u8; 120_000]),
        ),
        ("rgb_gripper", npy("|u1", &[84, 84, 3], &vec![9u8; 21_168])),
        (
            "robot_obs",
            npy("<f8", &[15], &0.5f64.to_le_bytes().repeat(15)),
        ),
        ("rel_actions", npy("<f4", &[7], &f32s(7, 0.25))),
    ]
}

fn frame_error(entries: Vec<(&'static str, Vec<u8>)>) -> String {
    let (_d, split) = broken_split(&entries);
    split.read_frame(3).unwrap_err().to_string()
}

#[test]
fn bad_frames_name_the_file_and_the_field() {
    // The hand-written valid frame reads (float64 robot_obs is fine: the dtype is branched on).
    let (_d, split) = broken_split(&good_entries());
    let f = split.read_frame(3).unwrap();
    assert_eq!(f.robot_obs[0], 0.5);

    let mut e = good_entries();
    e.retain(|(n, _)| *n != "robot_obs");
    let msg = frame_error(e);
    assert!(
        msg.contains("episode_0000003.npz: `robot_obs`: missing from the archive"),
        "{msg}"
    );

    let mut e = good_entries();
    e[0].1 = npy("|u1", &[200, 200], &vec![0u8; 40_000]);
    let msg = frame_error(e);
    assert!(
        msg.contains("`rgb_static`: expected a uint8 H x W x 3 image"),
        "{msg}"
    );

    let mut e = good_entries();
    e[1].1 = npy("<f4", &[84, 84, 3], &vec![0u8; 84 * 84 * 3 * 4]);
    assert!(frame_error(e).contains("`rgb_gripper`: expected a uint8 H x W x 3 image, found <f4"));

    let mut e = good_entries();
    let mut bad = 0.25f32.to_le_bytes().repeat(7);
    bad[8..12].copy_from_slice(&f32::NAN.to_le_bytes());
    e[3].1 = npy("<f4", &[7], &bad);
    let msg = frame_error(e);
    assert!(
        msg.contains("`rel_actions`: value 2 is NaN (not finite)"),
        "{msg}"
    );

    let mut e = good_entries();
    e[2].1.truncate(100);
    assert!(frame_error(e).contains("`robot_obs`: truncated"));

    // A truncated archive and a missing frame file.
    let (d, split) = broken_split(&good_entries());
    let p = split.frame_path(3);
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let msg = split.read_frame(3).unwrap_err().to_string();
    assert!(
        msg.contains("episode_0000003.npz") && msg.contains("not a readable .npz"),
        "{msg}"
    );
    std::fs::remove_file(&p).unwrap();
    let msg = split.read_frame(3).unwrap_err().to_string();
    assert!(
        msg.contains("episode_0000003.npz") && msg.contains("No such file"),
        "{msg}"
    );
    drop(d);
}

#[test]
fn bad_annotation_files_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("auto_lang_ann.npy");
    std::fs::write(&p, npy("<f4", &[2], &[0u8; 8])).unwrap();
    let msg = gr1_data::lang_ann::read_lang_annotations(&p)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("expected a 0-d object array"), "{msg}");
    std::fs::write(&p, b"garbage").unwrap();
    assert!(gr1_data::lang_ann::read_lang_annotations(&p)
        .unwrap_err()
        .to_string()
        .contains("no \\x93NUMPY magic"));
    let e = CalvinSplit::open(Path::new("/nonexistent/training")).unwrap_err();
    assert!(matches!(e, DataError::Dataset { .. }));
}

#[test]
fn the_loader_prefetches_and_skips_bad_samples_when_asked() {
    let (d, split) = broken_split(&[]); // frame 3 holds no arrays
    let cfg = small_cfg();
    let all: Vec<usize> = (0..split.segments.len()).collect();
    let w = windows(&split, &all, &cfg);
    let n = w.len();
    let source = std::sync::Arc::new(WindowSource {
        source: Box::new(split),
        windows: w,
        cfg,
    });
    let lc = LoaderConfig {
        batch_size: 8,
        prefetch: 2,
        seed: 1,
        shuffle: true,
        skip_bad: true,
    };
    let mut seen = 0;
    let mut skipped = 0;
    for b in spawn_epoch(source.clone(), lc, 0, 0) {
        let (samples, s) = b.unwrap();
        seen += samples.len();
        skipped = s;
    }
    // Windows starting at frames 0..=3 of segment 0 need frame 3.
    assert_eq!(skipped, 4);
    assert_eq!(seen + skipped, n);
    let strict = LoaderConfig {
        skip_bad: false,
        shuffle: false,
        ..lc
    };
    let first = spawn_epoch(source, strict, 0, 0).recv().unwrap();
    let msg = first.unwrap_err().to_string();
    assert!(msg.contains("episode_0000003.npz"), "{msg}");
    drop(d);
}
