//! The LeRobot reader against datasets written by the real `lerobot` package
//! (scripts/make_lerobot_fixture.py): the values `LeRobotDataset[i]` returned are recorded in
//! each fixture's `expected.json`, the frames it decoded beside it.

use std::path::{Path, PathBuf};

use gr1_data::lerobot::{LeRobotDataset, Mapping};
use gr1_data::npy::read_npy;
use gr1_data::source::FrameSource;
use gr1_testkit::fixture;

/// Whether ffmpeg is there to decode the videos; CI sets GR1_REQUIRE_FFMPEG=1 so that a
/// missing one fails instead of skipping.
pub fn have_ffmpeg() -> bool {
    match gr1_data::lerobot::video::ffmpeg() {
        Ok(_) => true,
        Err(e) => {
            assert!(
                std::env::var_os("GR1_REQUIRE_FFMPEG").is_none(),
                "GR1_REQUIRE_FFMPEG is set and {e}"
            );
            eprintln!("skipped: {e}");
            false
        }
    }
}

fn expected(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap()
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// Checks every recorded frame of `dir`: index, episode, task, the raw state and action, and
/// each camera within `tolerance` uint8 levels of the frame LeRobot decoded.
fn check_against_lerobot(dir: &Path, tolerance: u8) -> LeRobotDataset {
    let ds = LeRobotDataset::open(dir, None).unwrap();
    let exp = expected(dir);
    assert_eq!(
        ds.num_frames(),
        exp["dataset"]["num_frames"].as_u64().unwrap()
    );
    assert_eq!(
        ds.episodes().len() as u64,
        exp["dataset"]["num_episodes"].as_u64().unwrap()
    );
    for f in exp["frames"].as_array().unwrap() {
        let i = f["index"].as_u64().unwrap();
        let e = f["episode_index"].as_u64().unwrap() as usize;
        let (start, _) = ds.episodes()[e];
        assert_eq!(i - start, f["frame_index"].as_u64().unwrap(), "frame {i}");
        assert_eq!(ds.task_of(i), f["task"].as_str(), "frame {i}");
        assert!((ds.timestamp(i).unwrap() - f["timestamp"].as_f64().unwrap()).abs() < 1e-6);
        assert_eq!(ds.raw_state(i).unwrap(), floats(&f["observation.state"]));
        assert_eq!(ds.raw_action_vector(i).unwrap(), floats(&f["action"]));
        for (key, img) in f["images"].as_object().unwrap() {
            let want = read_npy(&dir.join(img["expected"].as_str().unwrap())).unwrap();
            let got = &ds.camera_frames(key, i, 1).unwrap()[0];
            assert_eq!([got.height, got.width, 3], want.shape[..]);
            let worst = got
                .pixels
                .iter()
                .zip(&want.data)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            assert!(
                worst <= tolerance,
                "{}: frame {i} {key} differs from LeRobot's by {worst} levels",
                dir.display()
            );
        }
    }
    ds
}

/// How far gr1's frames may lie from LeRobot's: ffmpeg decodes the same AV1 stream LeRobot's
/// torchcodec does; with ffmpeg 9.0.2 (imageio-ffmpeg) and Debian's 5.1.9 the frames are
/// identical, and 2 levels leave room for another build's colour conversion rounding.
const CODEC_LEVELS: u8 = 2;

fn v30() -> PathBuf {
    fixture("lerobot/v30")
}

#[test]
fn v30_video_dataset_reads_as_lerobot_does() {
    if !have_ffmpeg() {
        return;
    }
    let ds = check_against_lerobot(&v30(), CODEC_LEVELS);
    // Several episodes share one mp4 per camera: episode 1 starts later in the same file.
    let (a, b) = (&ds.episode_table[0], &ds.episode_table[1]);
    let key = "observation.images.top";
    assert_eq!(a.videos[key].0, b.videos[key].0);
    assert!(b.videos[key].1 > 0.0);
}

#[test]
fn proposed_mapping_reads_names_and_shapes() {
    let (_, m, why) = gr1_data::lerobot::propose(&v30()).unwrap();
    assert_eq!(m.static_camera, "observation.images.top");
    assert_eq!(m.wrist_camera.as_deref(), Some("observation.images.wrist"));
    assert_eq!(
        (m.state_arm.clone(), m.state_gripper),
        ((0..6).collect(), Some(6))
    );
    assert_eq!(
        (m.action_arm.clone(), m.action_gripper),
        ((0..6).collect(), Some(6))
    );
    assert!(m.normalize);
    assert!(
        why.iter()
            .any(|w| w.contains("gripper = dim 6 (`gripper`)")),
        "{why:?}"
    );
}

#[test]
fn mapping_overrides_and_their_errors() {
    let (info, mut m, _) = gr1_data::lerobot::propose(&v30()).unwrap();
    m.apply(&info, "observation.images.wrist=none").unwrap();
    assert_eq!(m.wrist_camera, None);
    m.apply(&info, "observation.state[0:5]=arm").unwrap();
    assert_eq!(m.state_arm, vec![0, 1, 2, 3, 4]);
    m.apply(&info, "gripper=arm").unwrap();
    assert_eq!(m.action_arm_dim(), 7);
    m.apply(&info, "gripper.open=below").unwrap();
    let json = serde_json::to_string(&m).unwrap();
    assert_eq!(serde_json::from_str::<Mapping>(&json).unwrap(), m);
    for (spec, says) in [
        (
            "observation.images.nope=static",
            "no feature `observation.images.nope`",
        ),
        ("observation.state=static", "is not a camera"),
        ("observation.state[9]=gripper", "has 7 dims, no dim 9"),
        ("observation.state[3:1]=arm", "the range 3:1 is empty"),
        ("actions=minus_state", "pairs the arm dims"),
        ("frobnicate", "expected KEY=ROLE"),
    ] {
        let e = m.clone().apply(&info, spec).unwrap_err();
        assert!(e.contains(says), "{spec}: {e}");
    }
}

#[test]
fn steps_are_normalised_with_the_dataset_statistics() {
    if !have_ffmpeg() {
        return;
    }
    let ds = LeRobotDataset::open(&v30(), None).unwrap();
    let n = &ds.units.normalization;
    assert_eq!(n.source, "meta/stats.json");
    let raw = ds.raw_state(12).unwrap().to_vec();
    let act = ds.raw_action_vector(12).unwrap().to_vec();
    let s = ds.read_step(12).unwrap();
    for (j, r) in raw.iter().take(6).enumerate() {
        let want = (*r as f64 - n.state_mean[j]) / (n.state_std[j] + 1e-8);
        assert!((s.arm_state[j] as f64 - want).abs() < 1e-5);
    }
    let thr = ds.mapping.gripper.action_threshold;
    assert_eq!(
        s.gripper_action,
        if act[6] as f64 > thr { 1.0 } else { -1.0 }
    );
    // Back in the dataset's units.
    let units = &ds.units;
    let back = units.action(&s.arm_action, s.gripper_action, &raw);
    for j in 0..6 {
        assert!(
            (back[j] - act[j] as f64).abs() < 1e-5,
            "{j}: {} vs {}",
            back[j],
            act[j]
        );
    }
    // A window read in one pass equals frames read one by one.
    let run = ds.read_steps(12, 4).unwrap();
    for (k, step) in run.iter().enumerate() {
        assert_eq!(step, &ds.read_step(12 + k as u64).unwrap());
    }
}

#[test]
fn v21_per_episode_files_read_as_lerobot_does() {
    if !have_ffmpeg() {
        return;
    }
    let ds = check_against_lerobot(&fixture("lerobot/v21"), CODEC_LEVELS);
    // v2.1 has no stats.json: the per-episode statistics are pooled.
    assert_eq!(
        ds.units.normalization.source,
        "meta/episodes_stats.jsonl (pooled)"
    );
    let v30 = LeRobotDataset::open(&v30(), None).unwrap();
    for (a, b) in ds
        .units
        .normalization
        .state_mean
        .iter()
        .zip(&v30.units.normalization.state_mean)
    {
        assert!((a - b).abs() < 1e-6, "{a} vs {b}");
    }
    for (a, b) in ds
        .units
        .normalization
        .state_std
        .iter()
        .zip(&v30.units.normalization.state_std)
    {
        assert!((a - b).abs() < 1e-4 * b.max(1e-3), "{a} vs {b}");
    }
}

#[test]
fn parquet_images_read_as_lerobot_does() {
    let dir = fixture("lerobot/v30_images");
    let ds = check_against_lerobot(&dir, 0);
    assert_eq!(ds.mapping.static_camera, "observation.images.image");
    assert_eq!(
        ds.mapping.wrist_camera.as_deref(),
        Some("observation.images.wrist_image")
    );
    // LIBERO-style: two finger dims, the first is the gripper, the second is left out.
    assert_eq!(ds.mapping.state_gripper, Some(6));
    assert_eq!(ds.arm_dims(), (6, 6));
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.path().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}

fn open_err(dir: &Path) -> String {
    match LeRobotDataset::open(dir, None) {
        Ok(ds) => match ds.read_steps(0, 3) {
            Ok(_) => panic!("{} opened and read", dir.display()),
            Err(e) => e.to_string(),
        },
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_datasets_get_errors_naming_file_and_field() {
    let tmp = tempfile::tempdir().unwrap();
    let fresh = |name: &str| {
        let d = tmp.path().join(name);
        copy_dir(&v30(), &d);
        d
    };
    let edit_info = |d: &Path, from: &str, to: &str| {
        let p = d.join("meta/info.json");
        let s = std::fs::read_to_string(&p).unwrap();
        assert!(s.contains(from));
        std::fs::write(&p, s.replacen(from, to, 1)).unwrap();
    };

    let d = fresh("version");
    edit_info(&d, "\"v3.0\"", "\"v1.6\"");
    let e = open_err(&d);
    assert!(
        e.contains("info.json") && e.contains("codebase_version") && e.contains("v1.6"),
        "{e}"
    );

    let d = fresh("truncated");
    let p = d.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = open_err(&d);
    assert!(
        e.contains("file-000.parquet") && e.contains("<parquet>"),
        "{e}"
    );

    let d = fresh("bad_fps");
    edit_info(&d, "\"fps\": 10", "\"fps\": -3");
    let e = open_err(&d);
    assert!(e.contains("`fps`") && e.contains("positive"), "{e}");

    let d = fresh("huge_camera");
    edit_info(&d, "48,\n", "100000,\n");
    let e = open_err(&d);
    assert!(e.contains("features.observation.images.top.shape"), "{e}");

    if have_ffmpeg() {
        let d = fresh("no_video");
        std::fs::remove_file(d.join("videos/observation.images.top/chunk-000/file-000.mp4"))
            .unwrap();
        let e = open_err(&d);
        assert!(
            e.contains("file-000.mp4") && e.contains("no such video"),
            "{e}"
        );

        let d = fresh("wrong_size");
        edit_info(&d, "48,\n", "40,\n");
        let e = open_err(&d);
        assert!(e.contains("of another size than info.json says"), "{e}");
    }

    let d = fresh("no_info");
    std::fs::remove_file(d.join("meta/info.json")).unwrap();
    let e = open_err(&d);
    assert!(
        e.contains("not a LeRobot dataset (no meta/info.json)"),
        "{e}"
    );
}

/// The largest and the mean absolute difference of two frames, in uint8 levels.
fn frame_diff(a: &gr1_preprocess::Image, b: &gr1_preprocess::Image) -> (u8, f64) {
    assert_eq!((a.height, a.width), (b.height, b.width));
    let d: Vec<u8> = a
        .pixels
        .iter()
        .zip(&b.pixels)
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let mean = d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64;
    (*d.iter().max().unwrap(), mean)
}

#[test]
fn calvin_written_as_lerobot_reads_back() {
    if !have_ffmpeg() {
        return;
    }
    use gr1_data::lerobot::writer::{write_v30, WriteOptions};
    let split = gr1_data::calvin::CalvinSplit::open(&fixture("calvin/training")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("calvin_lerobot");
    let opts = WriteOptions::new("panda", gr1_data::lerobot::video::ffmpeg().unwrap());
    let w = write_v30(&split, &out, &opts, |_, _| {}).unwrap();
    assert_eq!(w.episodes, split.segments.len());
    assert!(!tmp.path().join("calvin_lerobot.tmp").exists());
    // Writing over a dataset is refused.
    let e = write_v30(&split, &out, &opts, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("exists already"), "{e}");

    let mut m = gr1_data::lerobot::propose(&out).unwrap().1;
    m.normalize = false;
    let ds = LeRobotDataset::open(&out, Some(m)).unwrap();
    assert_eq!(ds.segments().len(), split.segments.len());
    let (mut worst, mut mean) = (0u8, 0f64);
    let mut n = 0;
    for (e, seg) in split.segments.iter().enumerate() {
        let (start, end) = ds.episodes()[e];
        assert_eq!(end - start, seg.end - seg.start);
        assert_eq!(ds.segments()[e].instruction, seg.instruction);
        for k in [0, (end - start) / 2, end - start] {
            let want = split.read_step(seg.start + k).unwrap();
            let got = ds.read_step(start + k).unwrap();
            // Values are written as f32 and read back exactly; the gripper stays +-1.
            assert_eq!(got.arm_state, want.arm_state);
            assert_eq!(got.arm_action, want.arm_action);
            assert_eq!(
                (got.gripper_state, got.gripper_action),
                (want.gripper_state, want.gripper_action)
            );
            for (a, b) in [
                (&got.rgb_static, &want.rgb_static),
                (
                    got.rgb_gripper.as_ref().unwrap(),
                    want.rgb_gripper.as_ref().unwrap(),
                ),
            ] {
                let (w, m) = frame_diff(a, b);
                worst = worst.max(w);
                mean += m;
                n += 1;
            }
        }
    }
    // Each decoded frame is its own frame, not a neighbour: closer to frame k than to k + 1.
    let (start, _) = ds.episodes()[0];
    let seg = &split.segments[0];
    for k in 1..4 {
        let got = ds.read_step(start + k).unwrap().rgb_static;
        let own = frame_diff(&got, &split.read_step(seg.start + k).unwrap().rgb_static).1;
        let next = frame_diff(
            &got,
            &split.read_step(seg.start + k + 1).unwrap().rgb_static,
        )
        .1;
        assert!(
            own < next,
            "frame {k}: {own} to its own, {next} to the next"
        );
    }
    mean /= n as f64;
    eprintln!("AV1 (crf 30) round trip of the CALVIN fixture: max {worst} levels, mean {mean:.2}");
    assert!(mean < 4.0, "mean {mean}");

    // What is written now is what LeRobot read when the round trip was recorded
    // (`gr1_written`): the same features in info.json and the same values, frame by frame.
    let recorded = fixture("lerobot/gr1_written");
    let info = |d: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(d.join("meta/info.json")).unwrap()).unwrap()
    };
    assert_eq!(info(&out)["features"], info(&recorded)["features"]);
    let exp = expected(&recorded);
    let frames = exp["frames"].as_array().unwrap();
    assert_eq!(frames.len() as u64, ds.num_frames());
    for f in frames {
        let i = f["index"].as_u64().unwrap();
        assert_eq!(ds.raw_state(i).unwrap(), floats(&f["observation.state"]));
        assert_eq!(ds.raw_action_vector(i).unwrap(), floats(&f["action"]));
        assert_eq!(ds.task_of(i), f["task"].as_str());
    }
}

#[test]
fn a_dataset_gr1_wrote_reads_as_lerobot_read_it() {
    if !have_ffmpeg() {
        return;
    }
    // Written by `gr1 data convert --calvin ... --to-lerobot`, opened by lerobot 0.4.4's
    // LeRobotDataset (every frame's values recorded, the frames of three of them).
    let ds = check_against_lerobot(&fixture("lerobot/gr1_written"), CODEC_LEVELS);
    assert_eq!(ds.episodes().len(), 5);
}

#[test]
fn windows_decoded_together_are_the_frames_decoded_one_by_one() {
    if !have_ffmpeg() {
        return;
    }
    let ds = LeRobotDataset::open(&v30(), None).unwrap();
    // Runs in several episodes (episodes share one mp4 per camera), more than one ffmpeg
    // process holds, one of them across an episode boundary, one a single frame.
    let eps = ds.episodes().to_vec();
    let mut runs: Vec<(u64, u64)> = Vec::new();
    let per_process = gr1_data::lerobot::video::runs_per_process((48, 64));
    assert_eq!(per_process, gr1_data::lerobot::video::RUNS_PER_PROCESS);
    for k in 0..per_process + 3 {
        let (s, e) = eps[k % eps.len()];
        let first = s + (k as u64 * 3) % (e - s);
        runs.push((first, (e - first + 1).min(5)));
    }
    runs.push((eps[0].1 - 1, 4)); // spans episodes 0 and 1
    runs.push((eps[1].0, 1));
    let together = ds.read_windows(&runs);
    assert_eq!(together.len(), runs.len());
    for (&(first, count), got) in runs.iter().zip(together) {
        match ds.read_steps(first, count) {
            Ok(want) => {
                let got = got.unwrap();
                assert_eq!(got.len(), want.len());
                for (g, w) in got.iter().zip(&want) {
                    assert_eq!(g.index, w.index);
                    assert_eq!(
                        g.rgb_static.pixels, w.rgb_static.pixels,
                        "frame {}",
                        w.index
                    );
                    assert_eq!(
                        g.rgb_gripper.as_ref().unwrap().pixels,
                        w.rgb_gripper.as_ref().unwrap().pixels
                    );
                    assert_eq!(g.arm_state, w.arm_state);
                }
            }
            Err(e) => {
                let g = got.unwrap_err().to_string();
                assert_eq!(g, e.to_string());
                assert!(g.contains("span two episodes"), "{g}");
            }
        }
    }

    // A missing video: every run of the batch names the file, none decodes as zeros.
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("v30");
    copy_dir(&v30(), &copy);
    std::fs::remove_file(copy.join("videos/observation.images.wrist/chunk-000/file-000.mp4"))
        .unwrap();
    let ds = LeRobotDataset::open(&copy, None).unwrap();
    for r in ds.read_windows(&runs[..3]) {
        let e = r.unwrap_err().to_string();
        assert!(
            e.contains("observation.images.wrist") && e.contains("file-000.mp4"),
            "{e}"
        );
    }
}

#[test]
fn mcap_logs_written_as_lerobot_keep_their_values() {
    if !have_ffmpeg() {
        return;
    }
    use gr1_data::lerobot::writer::{write_v30, WriteOptions};
    // CALVIN -> MCAP robot logs -> LeRobot: the values of every frame survive both steps.
    let split = gr1_data::calvin::CalvinSplit::open(&fixture("calvin/training")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let logs_dir = tmp.path().join("logs");
    gr1_data::mcap_log::convert_calvin(&split, &logs_dir, |_, _| {}).unwrap();
    let logs = gr1_data::mcap_log::RobotLogs::open(&logs_dir, 20_000_000).unwrap();
    let out = tmp.path().join("from_mcap");
    let opts = WriteOptions::new("unknown", gr1_data::lerobot::video::ffmpeg().unwrap());
    let w = write_v30(&logs, &out, &opts, |_, _| {}).unwrap();
    assert_eq!(w.episodes, logs.segments().len());
    let mut m = gr1_data::lerobot::propose(&out).unwrap().1;
    m.normalize = false;
    let ds = LeRobotDataset::open(&out, Some(m)).unwrap();
    for (e, seg) in logs.segments().iter().enumerate() {
        let (start, end) = ds.episodes()[e];
        assert_eq!(end - start, seg.end - seg.start);
        assert_eq!(ds.segments()[e].instruction, seg.instruction);
        let got = ds.read_steps(start, end - start + 1).unwrap();
        let want = logs.read_steps(seg.start, seg.end - seg.start + 1).unwrap();
        for (g, w) in got.iter().zip(&want) {
            assert_eq!(g.arm_state, w.arm_state);
            assert_eq!(g.arm_action, w.arm_action);
            assert_eq!(
                (g.gripper_state, g.gripper_action),
                (w.gripper_state, w.gripper_action)
            );
            let (_, mean) = frame_diff(&g.rgb_static, &w.rgb_static);
            assert!(mean < 6.0, "frame {}: mean {mean}", w.index);
        }
    }
}
