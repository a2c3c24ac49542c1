//! The CALVIN writer: what it writes reads back through gr1-data's reader, and through numpy
//! (`np.load`, `allow_pickle=True`) where Python has numpy (required in CI).

use std::process::Command;

use gr1_data::calvin::CalvinSplit;
use gr1_data::calvin_writer::{CalvinFrame, CalvinWriter};

fn write_split(dir: &std::path::Path) {
    let mut w = CalvinWriter::create(dir, 100).unwrap();
    let img: Vec<u8> = (0..6 * 6 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let grip: Vec<u8> = (0..4 * 4 * 3).map(|i| (i * 3 % 256) as u8).collect();
    let robot: Vec<[f32; 15]> = (0..5)
        .map(|i| std::array::from_fn(|k| i as f32 + k as f32 * 0.1))
        .collect();
    let scene = [0.5f32; 24];
    let acts: Vec<[f32; 7]> = (0..5)
        .map(|i| std::array::from_fn(|k| (i * 7 + k) as f32 / 40.0))
        .collect();
    let frames: Vec<CalvinFrame> = (0..5)
        .map(|i| CalvinFrame {
            rgb_static: (&img, 6, 6),
            rgb_gripper: (&grip, 4, 4),
            robot_obs: &robot[i],
            scene_obs: &scene,
            actions: &acts[i],
            rel_actions: &acts[i],
        })
        .collect();
    let segs = vec![
        (
            0,
            2,
            "open the drawer".to_string(),
            "open_drawer".to_string(),
        ),
        (
            3,
            4,
            "lift the red block".to_string(),
            "lift_red_block_table".to_string(),
        ),
    ];
    w.episode(&frames, &segs).unwrap();
    w.episode(
        &frames[..3],
        &[(1, 2, "turn on the led".into(), "turn_on_led".into())],
    )
    .unwrap();
    assert!(w
        .episode(&frames[..2], &[(1, 5, "x".into(), "y".into())])
        .unwrap_err()
        .to_string()
        .contains("outside the episode"));
    w.finish().unwrap();
}

#[test]
fn written_split_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    write_split(dir.path());
    let split = CalvinSplit::open(dir.path()).unwrap();
    assert_eq!(split.episodes[..2], [(100, 104), (105, 107)]);
    let s: Vec<_> = split
        .segments
        .iter()
        .map(|s| (s.start, s.end, s.task.as_str()))
        .collect();
    assert_eq!(
        s[..2],
        [
            (100, 102, "open_drawer"),
            (103, 104, "lift_red_block_table")
        ]
    );
    assert_eq!(s[2], (106, 107, "turn_on_led"));
    let f = split.read_frame(103).unwrap();
    assert_eq!(f.rgb_static.pixels[5], 35);
    assert_eq!(f.rgb_gripper.width, 4);
    assert!((f.robot_obs[2] - 3.2).abs() < 1e-6);
    assert!((f.rel_actions[1] - 22.0 / 40.0).abs() < 1e-6);
    assert!(!dir.path().join("ep_start_end_ids.tmp").exists());
}

#[test]
fn numpy_reads_the_written_split() {
    let Some(python) = gr1_testkit::python_with(&["numpy"]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    write_split(dir.path());
    let script = r#"
import sys, numpy as np
d = sys.argv[1]
ids = np.load(d + '/ep_start_end_ids.npy')
assert ids.dtype == np.int64 and ids.tolist() == [[100, 104], [105, 107]], ids
ann = np.load(d + '/lang_annotations/auto_lang_ann.npy', allow_pickle=True).item()
assert ann['info']['indx'] == [(100, 102), (103, 104), (106, 107)], ann
assert ann['language']['task'] == ['open_drawer', 'lift_red_block_table', 'turn_on_led']
assert ann['language']['ann'][0] == 'open the drawer'
f = np.load(d + '/episode_0000103.npz')
assert f['rgb_static'].shape == (6, 6, 3) and f['rgb_static'].dtype == np.uint8
assert f['robot_obs'].shape == (15,) and f['robot_obs'].dtype == np.float64
assert abs(f['robot_obs'][2] - 3.2) < 1e-6
assert sorted(f.files) == ['actions', 'rel_actions', 'rgb_gripper', 'rgb_static', 'robot_obs', 'scene_obs']
print('ok')
"#;
    let out = Command::new(&python)
        .args(["-c", script, dir.path().to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}
