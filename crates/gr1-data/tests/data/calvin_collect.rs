//! scripts/calvin_collect.py's writer on a recording made once in the real CALVIN simulator
//! (tests/fixtures/calvin_sim: scene D, calvin_env 797142c, three attempts of which CALVIN's
//! oracle accepted two). What it writes reads back through gr1-data's reader and through numpy,
//! frame for frame equal to the recording; the rejected attempt is counted and never written; a
//! second run goes on at the next episode id over a stray file; bad recordings are refused with
//! the file and the field named. Needs Python with numpy (required in CI).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use gr1_data::calvin::CalvinSplit;

fn recording() -> PathBuf {
    gr1_testkit::fixture("calvin_sim/recording_D.npz")
}

fn write(python: &str, recordings: &[&Path], out: &Path) -> Output {
    let script = gr1_testkit::repo_root().join("scripts/calvin_collect.py");
    let annotations = gr1_testkit::fixture("calvin_sim/new_playtable.yaml");
    Command::new(python)
        .arg(script)
        .arg("write")
        .args(recordings)
        .arg("--out")
        .arg(out)
        .arg("--annotations")
        .arg(annotations)
        .output()
        .unwrap()
}

fn ok(out: &Output) -> String {
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    text
}

fn python(python: &str, script: &str, args: &[&Path]) -> String {
    let out = Command::new(python)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    ok(&out)
}

/// numpy's view of the split against the recording: every written frame equals the
/// recording's step, in CALVIN's field names, shapes and dtypes; the annotation dict has
/// CALVIN's structure and CALVIN's training phrasings. Prints frame 30's robot_obs.
const NUMPY_CHECK: &str = r#"
import sys, json, numpy as np
rec, d, yaml_path, copies = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
r = np.load(rec)
meta = json.loads(str(r['meta']))
kept = [s for s in meta['segments'] if s['accepted']]
n = kept[-1]['end'] + 1
ids = np.load(d + '/ep_start_end_ids.npy')
assert ids.dtype == np.int64 and ids.tolist() == [[i * n, i * n + n - 1] for i in range(copies)], ids
ann = np.load(d + '/lang_annotations/auto_lang_ann.npy', allow_pickle=True).item()
assert sorted(ann) == ['info', 'language'] and ann['info']['episodes'] == []
want = [(i * n + s['start'], i * n + s['end']) for i in range(copies) for s in kept]
assert [tuple(map(int, x)) for x in ann['info']['indx']] == want, ann['info']
assert ann['language']['task'] == [s['task'] for _ in range(copies) for s in kept]
text = open(yaml_path).read()
for a, t in zip(ann['language']['ann'], ann['language']['task']):
    assert '"' + a + '"' in text, (a, t)
fields = {'actions': ((7,), 'float64'), 'rel_actions': ((7,), 'float64'), 'robot_obs': ((15,), 'float64'),
          'scene_obs': ((24,), 'float64'), 'rgb_static': ((200, 200, 3), 'uint8'), 'rgb_gripper': ((84, 84, 3), 'uint8'),
          'depth_static': ((200, 200), 'float32'), 'depth_gripper': ((84, 84), 'float32')}
for i in range(copies):
    for t in range(n):
        f = np.load(d + '/episode_%07d.npz' % (i * n + t))
        assert sorted(f.files) == sorted(fields), f.files
        for k, (shape, dtype) in fields.items():
            assert f[k].shape == shape and f[k].dtype == dtype, (k, f[k].shape, f[k].dtype)
            assert np.array_equal(f[k], r[k][t]), (k, t)
import os
assert not os.path.exists(d + '/episode_%07d.npz' % (copies * n)), 'a rejected frame was written'
assert not [p for p in os.listdir(d) if p.endswith('.tmp')]
print(json.dumps({'robot_obs_30': r['robot_obs'][30].tolist(), 'rel_actions_30': r['rel_actions'][30].tolist(),
                  'rgb_static_30': r['rgb_static'][30].reshape(-1)[:64].tolist(), 'frames': n}))
"#;

fn numpy_check(python_bin: &str, split: &Path, copies: usize) -> serde_json::Value {
    let yaml = gr1_testkit::fixture("calvin_sim/new_playtable.yaml");
    let copies = PathBuf::from(copies.to_string());
    let out = python(
        python_bin,
        NUMPY_CHECK,
        &[&recording(), split, &yaml, &copies],
    );
    serde_json::from_str(out.lines().last().unwrap()).unwrap()
}

#[test]
fn the_writer_turns_a_real_recording_into_a_split_that_both_readers_read() {
    let Some(py) = gr1_testkit::python_with(&["numpy"]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("training");
    let log = ok(&write(&py, &[&recording()], &split));
    assert!(
        log.contains("2 segments kept, 1 rejected by the oracle"),
        "{log}"
    );
    assert!(log.contains("turn_off_lightbulb"), "{log}");
    let expected = numpy_check(&py, &split, 1);
    let frames = expected["frames"].as_u64().unwrap();
    assert_eq!(frames, 62);

    let s = CalvinSplit::open(&split).unwrap();
    assert_eq!(s.episodes, [(0, 61)]);
    let segs: Vec<_> = s
        .segments
        .iter()
        .map(|g| (g.start, g.end, g.task.as_str()))
        .collect();
    assert_eq!(segs, [(0, 23, "turn_on_led"), (24, 61, "move_slider_left")]);
    let f = s.read_frame(30).unwrap();
    for (k, v) in expected["robot_obs_30"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        assert!((f.robot_obs[k] as f64 - v.as_f64().unwrap()).abs() < 1e-6);
    }
    for (k, v) in expected["rel_actions_30"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
    {
        assert!((f.rel_actions[k] as f64 - v.as_f64().unwrap()).abs() < 1e-6);
    }
    assert_eq!((f.rgb_static.width, f.rgb_static.height), (200, 200));
    assert_eq!((f.rgb_gripper.width, f.rgb_gripper.height), (84, 84));
    let px: Vec<u8> = expected["rgb_static_30"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u8)
        .collect();
    assert_eq!(f.rgb_static.pixels[..64], px[..]);
    assert!(
        s.read_frame(62).is_err(),
        "frame 62 belongs to the rejected attempt"
    );

    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(split.join("collect_state.json")).unwrap())
            .unwrap();
    assert_eq!(state["chains"], 1);
    assert_eq!(state["stats"]["turn_off_lightbulb"]["rejected"], 1);
    assert_eq!(state["stats"]["turn_on_led"]["kept"], 1);
}

#[test]
fn a_second_run_goes_on_at_the_next_episode_id_over_a_stray_file() {
    let Some(py) = gr1_testkit::python_with(&["numpy"]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let split = dir.path().join("training");
    ok(&write(&py, &[&recording()], &split));
    // An interrupted run can leave whole episode files past the index (each is renamed into
    // place whole); the next run overwrites them.
    std::fs::write(split.join("episode_0000062.npz"), b"not an episode").unwrap();
    let log = ok(&write(&py, &[&recording()], &split));
    assert!(log.contains("frames 62..123"), "{log}");
    numpy_check(&py, &split, 2);
    let s = CalvinSplit::open(&split).unwrap();
    assert_eq!(s.episodes, [(0, 61), (62, 123)]);
    assert_eq!(s.segments.len(), 4);
    assert_eq!(
        s.read_frame(62).unwrap().robot_obs,
        s.read_frame(0).unwrap().robot_obs
    );
}

#[test]
fn bad_recordings_are_refused_with_the_file_and_the_field() {
    let Some(py) = gr1_testkit::python_with(&["numpy"]) else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let make = r#"
import sys, json, numpy as np
d = sys.argv[1]
r = dict(np.load(sys.argv[2]))
bad = dict(r, robot_obs=r['robot_obs'][:, :14])
np.savez(d + '/short_robot_obs.npz', **bad)
m = json.loads(str(r['meta'])); m['segments'][0]['end'] = 500
np.savez(d + '/segment_past_end.npz', **dict(r, meta=np.array(json.dumps(m))))
np.savez(d + '/pickled.npz', **dict(r, actions=np.array([object()], dtype=object)))
nan = r['rel_actions'].copy(); nan[3, 2] = np.nan
np.savez(d + '/nan.npz', **dict(r, rel_actions=nan))
"#;
    python(&py, make, &[dir.path(), &recording()]);
    let cases = [
        (
            "short_robot_obs.npz",
            "field `robot_obs` is float64[76, 14]",
        ),
        ("segment_past_end.npz", "field `meta.segments[0]`"),
        ("pickled.npz", "field `actions`"),
        ("nan.npz", "field `rel_actions` holds NaN"),
    ];
    for (name, message) in cases {
        let out_dir = dir.path().join(format!("out-{name}"));
        let out = write(&py, &[&dir.path().join(name)], &out_dir);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert!(err.contains(name) && err.contains(message), "{name}: {err}");
        assert!(!out_dir.join("ep_start_end_ids.npy").exists());
    }
}

/// The expert's task conditions, as CALVIN's task conditions put them (calvin_agent's
/// multistep_sequences), and where a block is read from its contacts: no calvin_env needed.
const CONDITIONS_CHECK: &str = r#"
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import calvin_collect as cc
base = {'slider': 'right', 'drawer': 'closed', 'lightbulb': 0, 'led': 0,
        'red_block': 'table', 'blue_block': 'slider_left', 'pink_block': 'slider_right', 'grasped': 0}
def can(task, **change):
    return cc.can_do(task, dict(base, **change))
assert can('push_red_block_left') and can('rotate_red_block_right') and can('lift_red_block_table')
assert not can('push_blue_block_left') and not can('lift_blue_block_table')
# a block in the cabinet is lifted from the half the door leaves open
assert can('lift_blue_block_slider') and not can('lift_pink_block_slider')
assert can('lift_pink_block_slider', slider='left') and not can('lift_blue_block_slider', slider='left')
# holding a block: only putting it somewhere
held = dict(red_block='grasped', grasped=1)
assert can('place_in_slider', **held) and not can('place_in_drawer', **held)
assert can('place_in_drawer', drawer='open', **held)
assert not can('stack_block', **held) and can('stack_block', blue_block='table', **held)
for t in cc.ARTICULATED + ['push_blue_block_left', 'lift_blue_block_slider']:
    assert not can(t, **held) or t in ('place_in_slider',), t
assert can('open_drawer') and not can('close_drawer') and can('turn_on_led') and not can('turn_off_led')
assert cc.task_list('all') == cc.ARTICULATED + cc.BLOCKS and len(cc.BLOCKS) == 21
try:
    cc.task_list('open_drawer,unstack_block')
    raise SystemExit('unstack_block was taken')
except cc.CollectError as e:
    assert "['unstack_block']" in str(e), e
# where a block is, from PyBullet's contact tuples (c[2]: the other body, c[4]: its link)
table, robot, links = 5, 1, {'plank_link': 6, 'drawer_link': 3}
info = {'robot_info': {'uid': robot}}
def where(contacts, pos, others=()):
    objects = {'block_red': {'uid': 2, 'contacts': [], 'current_pos': pos}}
    for i, p in enumerate(others):
        objects[f'other{i}'] = {'uid': 3 + i, 'current_pos': p}
    o = {'uid': 2, 'contacts': [(0, 2, b, -1, l) for b, l in contacts]}
    return cc.block_state(o, np.array(pos), objects, info, table, links)
assert where([(table, -1)], [0.05, -0.12, 0.46]) == 'table'
assert where([(robot, 9), (robot, 11)], [0.05, -0.12, 0.56]) == 'grasped'
assert where([(robot, 9), (table, -1)], [0.05, -0.12, 0.46]) == 'table'
assert where([(table, 6)], [-0.24, 0.09, 0.46]) == 'slider_left'
assert where([(table, 6)], [0.07, 0.09, 0.46]) == 'slider_right'
assert where([(table, 3)], [0.2, -0.2, 0.36]) == 'drawer'
assert where([(3, -1)], [0.05, -0.12, 0.50], [[0.05, -0.12, 0.46]]) == 'stacked_top'
assert where([(3, -1), (table, -1)], [0.05, -0.12, 0.46], [[0.05, -0.12, 0.50]]) == 'stacked_bottom'
assert where([(table, -1), (3, -1)], [0.05, -0.12, 0.46], [[0.10, -0.12, 0.46]]) == 'table'
assert where([], [0.05, -0.12, 0.30]) == 'moving'
print('ok')
"#;

#[test]
fn the_block_task_conditions_follow_calvins_and_a_block_is_placed_by_its_contacts() {
    let Some(py) = gr1_testkit::python_with(&["numpy"]) else {
        return;
    };
    let scripts = gr1_testkit::repo_root().join("scripts");
    assert_eq!(python(&py, CONDITIONS_CHECK, &[&scripts]).trim(), "ok");
}
