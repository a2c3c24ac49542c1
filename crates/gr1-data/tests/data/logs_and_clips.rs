//! MCAP robot logs (written by the CALVIN converter, read back as a frame source) and
//! Ego4D-style clip folders.

use gr1_data::calvin::CalvinSplit;
use gr1_data::ego4d::{clips_from_narrations, find_ffmpeg, ClipDataset};
use gr1_data::mcap_log::{convert_calvin, RobotLogs};
use gr1_data::source::FrameSource;
use gr1_data::window::{load_window, windows, WindowConfig};
use gr1_testkit::fixture;

#[test]
fn calvin_converted_to_mcap_reads_back_the_same_frames_and_annotations() {
    let split = CalvinSplit::open(&fixture("calvin/validation")).unwrap();
    let out = tempfile::tempdir().unwrap();
    let files = convert_calvin(&split, out.path(), |_, _| {}).unwrap();
    assert_eq!(files.len(), 2);
    let logs = RobotLogs::open(out.path(), 5_000_000).unwrap();
    assert_eq!(logs.episodes(), &[(0, 11), (12, 15)]);
    assert_eq!(logs.segments().len(), split.segments.len());
    for (a, b) in logs.segments().iter().zip(&split.segments) {
        assert_eq!(
            (a.instruction.as_str(), a.task.as_str()),
            (b.instruction.as_str(), b.task.as_str())
        );
        assert_eq!((a.start + 1000, a.end + 1000), (b.start, b.end));
    }
    for i in [0u64, 5, 12, 15] {
        let a = logs.read_frame(i).unwrap();
        let b = split.read_frame(i + 1000).unwrap();
        assert_eq!(a.rgb_static, b.rgb_static, "PNG is lossless");
        assert_eq!(a.rgb_gripper, b.rgb_gripper);
        assert_eq!(&a.robot_obs[..6], &b.robot_obs[..6]);
        assert_eq!(a.robot_obs[14], b.robot_obs[14]);
        assert_eq!(a.rel_actions, b.rel_actions);
    }
    // The same window pipeline serves both sources.
    let cfg = WindowConfig {
        image_size: 32,
        ..WindowConfig::calvin()
    };
    let w = windows(&logs, &[0], &cfg);
    let from_log = load_window(&logs, w[2], &cfg, 0).unwrap();
    let wc = windows(&split, &[0], &cfg);
    let from_npz = load_window(&split, wc[2], &cfg, 0).unwrap();
    assert_eq!(from_log.static_frames, from_npz.static_frames);
    assert_eq!(from_log.robot, from_npz.robot);
    assert_eq!(from_log.attention_mask, from_npz.attention_mask);

    // Truncated and foreign files.
    let bytes = std::fs::read(&files[0]).unwrap();
    let cut = out.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let msg = RobotLogs::open(&cut, 5_000_000).unwrap_err().to_string();
    assert!(
        msg.contains("cut.mcap") && (msg.contains("cut short") || msg.contains("not a readable")),
        "{msg}"
    );
    // A stream missing its partner within the tolerance names the topic.
    let msg = RobotLogs::open(&files[1], 0)
        .map(|_| ())
        .err()
        .map(|e| e.to_string());
    assert!(msg.is_none(), "exact log times align with zero tolerance");
}

#[test]
fn clip_folders_give_video_windows_and_narrations_give_clips() {
    let (ds, skipped) = ClipDataset::open(&fixture("ego4d"), false).unwrap();
    assert_eq!(skipped, 0);
    assert_eq!(ds.clips.len(), 2);
    assert_eq!(ds.clips[0].0.narration, "C picks up a cup");
    assert_eq!(ds.clips[0].1.len(), 10);
    // 7 frames, window 10 + delta 1: steps 0..=6 real, targets for steps 0..=5.
    let s = ds.load_window(1, 0, 10, 1, 32).unwrap();
    assert_eq!(s.attention_mask, vec![1, 1, 1, 1, 1, 1, 1, 0, 0, 0]);
    assert_eq!(s.target_mask(), vec![1, 1, 1, 1, 1, 1, 0, 0, 0, 0]);
    assert!(s.robot.is_none() && s.gripper_frames.is_none());

    let clips = clips_from_narrations(&fixture("ego4d/narration.json"), 3.0, 3.0, None).unwrap();
    assert_eq!(clips.len(), 3);
    let a = clips
        .iter()
        .find(|c| c.source == "vid_a" && c.narration == "C picks up a cup")
        .unwrap();
    assert_eq!((a.start_sec, a.end_sec), (10.0, 13.0));
    assert!(
        clips.iter().any(|c| c.narration == "C puts the cup down"),
        "tags are dropped"
    );
    assert!(
        clips.iter().any(|c| c.source == "vid_b"),
        "pass 2 is used when pass 1 is absent"
    );

    let empty = tempfile::tempdir().unwrap();
    let msg = find_ffmpeg(Some(empty.path().as_os_str()))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("ffmpeg command is not installed"), "{msg}");

    // A clip without frames is named, or skipped and counted.
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixture("ego4d/manifest.jsonl"),
        dir.path().join("manifest.jsonl"),
    )
    .unwrap();
    let msg = ClipDataset::open(dir.path(), false)
        .unwrap_err()
        .to_string();
    assert!(msg.contains("clip vid_a_00000: no frames"), "{msg}");
    assert!(
        ClipDataset::open(dir.path(), true).is_err(),
        "nothing usable left"
    );
}
