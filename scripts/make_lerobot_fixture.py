"""Tiny LeRobot datasets written by the real `lerobot` package, for gr1-data's tests.

It makes, under `tests/fixtures/lerobot/` (each folder removed and rewritten on every run):

* `v30/`        codebase v3.0 (lerobot 0.4.x): two AV1 video cameras, `observation.images.top`
                (48x64) and `observation.images.wrist` (32x32), state 7, action 7, 4 episodes
                (12, 15, 9, 14 frames) and 3 tasks, one task used by episodes 0 and 2. All episodes
                of a camera are concatenated into one mp4 (`videos/<key>/chunk-000/file-000.mp4`)
                and located by `videos/<key>/from_timestamp` / `to_timestamp` in meta/episodes.
* `v21/`        the same content written by lerobot 0.3.x (codebase v2.1: one parquet and one mp4
                per episode, meta/episodes.jsonl, tasks.jsonl, episodes_stats.jsonl).
* `v30_images/` codebase v3.0 with `dtype: "image"` cameras stored inside the parquet (as the
                LIBERO conversions do): `observation.images.image` and
                `observation.images.wrist_image`, 32x32 each, state 8, action 7, 2 episodes, 2 tasks.

Each folder has an `expected.json` (layout below) with what `LeRobotDataset(repo_id, root=DIR)[i]`
returns for a few global indices (the first frame of every episode, the middle frames of the
first and second episodes, the last frame), plus `.npy` files beside it: `expected_<i>_<key>.npy` is the
decoded camera frame as lerobot returns it (C,H,W float in [0,1]) turned into uint8 H,W,C by
round(x*255) (exact: lerobot divides uint8 by 255), and `input_<i>_<key>.npy` is the uint8 H,W,C
frame that was fed to `add_frame` (the ground truth before the lossy AV1 encode). `<key>` is the
feature name with "." replaced by "_".

The content is synthetic and deterministic (numpy seeded): smooth gradients plus a soft-edged
coloured square moving across each camera, so that the codec error stays small.

The script writes whatever the installed lerobot writes (auto-detected from its CODEBASE_VERSION;
`--only` limits it), so run it once per venv. Reruns with the same venvs are byte-identical (the
script re-executes itself once with PYTHONHASHSEED=0, since lerobot orders stats.json keys by set
iteration). The versions that wrote the committed fixtures (lerobot, torch, torchcodec, PyAV,
numpy) are in each expected.json's "generator". The venvs live outside the repo (plain PyPI
torch; the CPU-only index was not reachable):

    python3 -m venv /work/staging/lerobot-v30 && /work/staging/lerobot-v30/bin/pip install lerobot==0.4.4
    python3 -m venv /work/staging/lerobot-v21 && /work/staging/lerobot-v21/bin/pip install lerobot==0.3.3
    apt-get install ffmpeg    # shared FFmpeg libraries that torchcodec (lerobot's decoder) loads

    cd /work/main
    /work/staging/lerobot-v30/bin/python scripts/make_lerobot_fixture.py    # -> v30/, v30_images/
    /work/staging/lerobot-v21/bin/python scripts/make_lerobot_fixture.py    # -> v21/

Options: `--out-root DIR` (default: tests/fixtures/lerobot next to this script's repo),
`--only v30,v30_images` (a subset of what the installed lerobot can write).

Check mode, for a round trip of a v3.0 dataset written by the Rust project's own writer:

    /work/staging/lerobot-v30/bin/python scripts/make_lerobot_fixture.py \
        --check path/to/dataset --out /tmp/check/check.json [--indices 0,5,all] [--repo-id x/y]

opens DIR with `LeRobotDataset` and writes the same kind of per-frame values (default indices: first
frame of each episode, middle of the second, last; `--indices all` for every frame) with the camera
frames as `check_<i>_<key>.npy` beside FILE.json, plus the dataset length, episode count, features
and info.json. `--indices` takes a comma list of global indices and/or `last`, or `all`.

Nothing touches the network: HF_HUB_OFFLINE=1 and HF_DATASETS_OFFLINE=1 are set before lerobot is
imported, every dataset is opened with `root=` a local folder, and nothing is pushed.

expected.json layout:
    {"generator": {versions}, "dataset": {codebase_version, fps, robot_type, num_frames,
     num_episodes, features, camera_keys, video_keys, image_keys, tasks, episodes: [per-episode
     metadata as lerobot stores it], video_codec: {key: info.json's video.codec}},
     "frames": [{index, episode_index, frame_index, timestamp, task, task_index,
                 "observation.state": [...], "action": [...],
                 "images": {key: {expected, input, shape_hwc, max_abs_diff, mean_abs_diff,
                                  mean_abs_diff_vs_neighbours}}}],
     "codec_tolerance": {max |decoded - input| in uint8 levels over the chosen frames and over all
                         frames, per key; the largest per-frame mean},
     "diagnostics": {"ffmpeg_seek" (v30 only): the ffmpeg CLI's `-ss T -i file.mp4` frame vs
                     lerobot's, T = from_timestamp + frame_index / fps}}
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

# lerobot gathers stats keys in sets, so meta/stats.json's key order follows Python's string hash
# seed: pin it (re-exec once) so that reruns are byte-identical.
if os.environ.get("PYTHONHASHSEED") != "0":
    os.environ["PYTHONHASHSEED"] = "0"
    os.execv(sys.executable, [sys.executable] + sys.argv)

os.environ["HF_HUB_OFFLINE"] = "1"
os.environ["HF_DATASETS_OFFLINE"] = "1"
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
# Keep `datasets`' arrow cache out of ~/.cache so a rewritten fixture can never hit a stale cache.
_CACHE = tempfile.mkdtemp(prefix="lerobot_fixture_cache_")
os.environ["HF_DATASETS_CACHE"] = _CACHE

import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO_ROOT / "tests" / "fixtures" / "lerobot"
FPS = 10

STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
LIBERO_STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right"]

# The content of the two video datasets (v30 and v21 hold the same frames and values).
VIDEO_CONTENT = dict(
    seed=30,
    robot_type="gr1_tiny",
    cameras={"observation.images.top": (48, 64), "observation.images.wrist": (32, 32)},
    camera_dtype="video",
    state_dim=7,
    lengths=[12, 15, 9, 14],
    tasks=["open the drawer", "push the red block left", "open the drawer", "turn on the lightbulb"],
    libero=False,
)

# name -> (repo_id, codebase_version, spec)
SPECS = {
    "v30": dict(repo_id="gr1/tiny_v30", codebase="v3.0", **VIDEO_CONTENT),
    "v21": dict(repo_id="gr1/tiny_v21", codebase="v2.1", **VIDEO_CONTENT),  # same content as v30
    "v30_images": dict(
        repo_id="gr1/tiny_v30_images",
        codebase="v3.0",
        seed=31,
        robot_type="panda",
        cameras={"observation.images.image": (32, 32), "observation.images.wrist_image": (32, 32)},
        camera_dtype="image",
        state_dim=8,
        lengths=[8, 11],
        tasks=["put the bowl on the plate", "open the top drawer of the cabinet"],
        libero=True,
    ),
}


# --------------------------------------------------------------------------------------------
# Synthetic content
# --------------------------------------------------------------------------------------------
def _colours(seed, n):
    rng = np.random.default_rng(seed)
    return rng.integers(40, 216, size=(n, 3))


def camera_frame(spec, cam_idx, ep, t):
    """uint8 (H, W, 3): a smooth gradient and a soft-edged coloured square moving with t."""
    h, w = list(spec["cameras"].values())[cam_idx]
    n = spec["lengths"][ep]
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    phase = 0.35 * ep + 0.9 * cam_idx
    # Every frame also shifts green by +8 and blue by -5 levels and moves the red ripple, so that
    # neighbouring frames differ by clearly more than the codec error.
    r = 50 + 110 * x / (w - 1) + 20 * np.sin(2 * np.pi * (y / h) + phase + 0.4 * t)
    g = 30 + 80 * y / (h - 1) + 8 * ep + 8 * t
    b = 150 + 40 * np.cos(np.pi * (x + y) / (w + h) + phase) - 5 * t
    img = np.stack([r, g, b], -1)
    # The square: a core of side ~h/4 whose edges fade out over h/2 px (smoothstep), in a muted
    # colour at 60% opacity, moving left to right over the episode. Sharp, saturated edges cost
    # 50-100 uint8 levels of AV1 4:2:0 error at these sizes; this keeps the worst pixel near 20.
    col = _colours(spec["seed"] * 100 + cam_idx * 10 + ep, 1)[0].astype(np.float64)
    col = 128 + 0.5 * (col - 128)
    half, ramp = h / 8.0, h / 2.0
    frac = t / max(n - 1, 1)
    cx = half + 2 + frac * (w - 2 * half - 5)
    cy = h * (0.5 + 0.25 * np.sin(np.pi * frac + phase))
    d = np.maximum(np.abs(x - cx), np.abs(y - cy))
    a = np.clip((half + ramp / 2 - d) / ramp, 0.0, 1.0)
    alpha = 0.6 * (a * a * (3 - 2 * a))[..., None]
    img = img * (1 - alpha) + col * alpha
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def low_dim(spec, ep):
    """(state, action) float32 arrays of shape (n, state_dim) and (n, 7) for episode ep."""
    n = spec["lengths"][ep]
    rng = np.random.default_rng(spec["seed"] * 1000 + ep)
    t = np.arange(n + 1)
    pose = np.cumsum(rng.normal(scale=0.02, size=(n + 1, 6)), axis=0) + rng.normal(scale=0.3, size=6)
    delta = np.clip((pose[1:] - pose[:-1]) / 0.05, -1, 1)
    ph = rng.uniform(0, np.pi)
    if spec["libero"]:
        q = 0.02 * (1 + np.cos(np.pi * t[:n] / max(n - 1, 1) + ph))  # finger joints in [0, 0.04]
        state = np.concatenate([pose[:n], q[:, None], -q[:, None]], axis=1)
        grip = np.where(np.sin(np.pi * t[:n] / max(n - 1, 1) + ph) > 0.5, 1.0, -1.0)  # LIBERO: -1/+1
    else:
        width = 0.04 * (1 + np.cos(np.pi * t[:n] / max(n - 1, 1) + ph))  # gripper width in [0, 0.08]
        state = np.concatenate([pose[:n], width[:, None]], axis=1)
        grip = 0.5 * (1 + np.sin(np.pi * t[:n] / max(n - 1, 1) + ph))  # continuous in [0, 1]
    action = np.concatenate([delta, grip[:, None]], axis=1)
    return state.astype(np.float32), action.astype(np.float32)


def features_for(spec):
    feats = {}
    for key, (h, w) in spec["cameras"].items():
        feats[key] = {
            "dtype": spec["camera_dtype"],
            "shape": (h, w, 3),
            "names": ["height", "width", "channels"],
        }
    names = LIBERO_STATE_NAMES if spec["libero"] else STATE_NAMES
    feats["observation.state"] = {"dtype": "float32", "shape": (spec["state_dim"],), "names": names}
    feats["action"] = {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES}
    return feats


def global_to_local(spec):
    out = []
    for ep, n in enumerate(spec["lengths"]):
        out += [(ep, t) for t in range(n)]
    return out


def chosen_indices(lengths):
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)
    idx = set(int(s) for s in starts)
    if len(lengths) > 1:
        idx.add(int(starts[1] + lengths[1] // 2))  # middle of the second episode
        idx.add(int(lengths[0] // 2))  # and of the first
    else:
        idx.add(int(lengths[0] // 2))
    idx.add(int(sum(lengths) - 1))
    return sorted(idx)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def lerobot_info():
    import lerobot
    from lerobot.datasets import lerobot_dataset as lds

    try:
        from importlib.metadata import version

        ver = version("lerobot")
    except Exception:  # pragma: no cover
        ver = getattr(lerobot, "__version__", "unknown")
    return ver, lds.CODEBASE_VERSION, lds


def write_dataset(name, spec, out_root):
    import inspect

    _, _, lds = lerobot_info()
    root = out_root / name
    if root.exists():
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    ds = lds.LeRobotDataset.create(
        repo_id=spec["repo_id"],
        fps=FPS,
        features=features_for(spec),
        root=root,
        robot_type=spec["robot_type"],
        use_videos=spec["camera_dtype"] == "video",
        image_writer_processes=0,
        image_writer_threads=0,
    )
    task_in_frame = "task" not in inspect.signature(ds.add_frame).parameters
    save_kwargs = {}
    if "parallel_encoding" in inspect.signature(ds.save_episode).parameters:
        save_kwargs["parallel_encoding"] = False  # one process: the machine is shared
    for ep, n in enumerate(spec["lengths"]):
        state, action = low_dim(spec, ep)
        for t in range(n):
            frame = {
                key: camera_frame(spec, ci, ep, t) for ci, key in enumerate(spec["cameras"])
            }
            frame["observation.state"] = state[t]
            frame["action"] = action[t]
            if task_in_frame:
                frame["task"] = spec["tasks"][ep]
                ds.add_frame(frame)
            else:
                ds.add_frame(frame, task=spec["tasks"][ep])
        ds.save_episode(**save_kwargs)
    if hasattr(ds, "finalize"):
        ds.finalize()
    # Temporary PNGs of video frames are deleted by lerobot; make sure none are left behind.
    if (root / "images").exists():
        shutil.rmtree(root / "images")
    return root


# --------------------------------------------------------------------------------------------
# Reading back
# --------------------------------------------------------------------------------------------
def to_uint8_hwc(x):
    import torch

    assert x.dtype == torch.float32 and x.ndim == 3, (x.dtype, x.shape)
    return (x * 255).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()


def _json_val(v):
    import torch

    if isinstance(v, torch.Tensor):
        return v.tolist() if v.ndim else v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def dump_item(item, camera_keys):
    rec = {}
    for k in ["index", "episode_index", "frame_index", "timestamp", "task", "task_index"]:
        rec[k] = _json_val(item[k])
    for k, v in item.items():
        if k in camera_keys or k in rec:
            continue
        rec[k] = _json_val(v)
    return rec


def episodes_meta(meta):
    eps = meta.episodes
    out = []
    if eps is None:
        return out
    if isinstance(eps, dict):  # v2.1: {episode_index: {...}}
        for k in sorted(eps):
            e = dict(eps[k])
            e["video_paths"] = {
                vk: str(meta.get_video_file_path(k, vk)) for vk in meta.video_keys
            }
            e["data_path"] = str(meta.get_data_file_path(k))
            out.append(_json_val_deep(e))
        return out
    for i in range(len(eps)):  # v3.0: a datasets.Dataset, one row per episode
        row = eps[i]
        e = {k: v for k, v in row.items() if not k.startswith("stats/")}
        out.append(_json_val_deep(e))
    return out


def _json_val_deep(v):
    if isinstance(v, dict):
        return {k: _json_val_deep(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_val_deep(x) for x in v]
    return _json_val(v)


def dataset_facts(ds, meta):
    info = meta.info
    tasks = meta.tasks
    if hasattr(tasks, "iloc"):  # v3.0: DataFrame indexed by task string
        task_list = [{"task_index": int(tasks.iloc[i]["task_index"]), "task": tasks.index[i]} for i in range(len(tasks))]
    else:  # v2.1: {task_index: task}
        task_list = [{"task_index": int(k), "task": v} for k, v in sorted(tasks.items())]
    return {
        "repo_id": ds.repo_id,
        "codebase_version": info["codebase_version"],
        "fps": info["fps"],
        "robot_type": info.get("robot_type"),
        "num_frames": len(ds),
        "num_episodes": ds.num_episodes,
        "features": list(ds.features),
        "camera_keys": list(meta.camera_keys),
        "video_keys": list(meta.video_keys),
        "image_keys": list(meta.image_keys),
        "tasks": task_list,
        "episodes": episodes_meta(meta),
        "video_codec": {k: info["features"][k].get("info", {}).get("video.codec") for k in meta.video_keys},
        "video_path": info.get("video_path"),
        "data_path": info.get("data_path"),
    }


def generator_facts():
    import av
    import torch

    ver, codebase, _ = lerobot_info()
    facts = {
        "lerobot": ver,
        "codebase_version": codebase,
        "torch": torch.__version__,
        "av": av.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
    }
    try:
        import torchcodec

        facts["torchcodec"] = torchcodec.__version__
    except Exception as e:  # noqa: BLE001
        facts["torchcodec"] = f"unavailable: {e}"
    return facts


def ffmpeg_exe():
    try:
        import imageio_ffmpeg

        return imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # noqa: BLE001
        return shutil.which("ffmpeg")


def ffmpeg_frame(path, t, h, w):
    exe = ffmpeg_exe()
    cmd = [exe, "-v", "error", "-ss", f"{t:.6f}", "-i", str(path), "-frames:v", "1",
           "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    raw = subprocess.run(cmd, check=True, capture_output=True).stdout
    return np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 3), cmd


def make_expected(name, spec, root):
    _, _, lds = lerobot_info()
    ds = lds.LeRobotDataset(spec["repo_id"], root=root)
    meta = ds.meta
    cams = list(meta.camera_keys)
    loc = global_to_local(spec)
    assert len(ds) == len(loc), (len(ds), len(loc))

    frames = []
    per_key_chosen = {k: 0 for k in cams}
    for i in chosen_indices(spec["lengths"]):
        item = ds[i]
        ep, t = loc[i]
        rec = dump_item(item, cams)
        assert rec["episode_index"] == ep and rec["frame_index"] == t, (rec, ep, t)
        rec["images"] = {}
        for ci, k in enumerate(cams):
            dec = to_uint8_hwc(item[k])
            inp = camera_frame(spec, ci, ep, t)
            fk = k.replace(".", "_")
            np.save(root / f"expected_{i}_{fk}.npy", dec)
            np.save(root / f"input_{i}_{fk}.npy", inp)
            diff = np.abs(dec.astype(int) - inp.astype(int))
            per_key_chosen[k] = max(per_key_chosen[k], int(diff.max()))
            rec["images"][k] = {
                "expected": f"expected_{i}_{fk}.npy",
                "input": f"input_{i}_{fk}.npy",
                "shape_hwc": list(dec.shape),
                "max_abs_diff": int(diff.max()),
                "mean_abs_diff": round(float(diff.mean()), 4),
                # The same measure against the neighbouring input frames of the episode: a
                # decoder that returned the wrong frame would land near these, not near the above.
                "mean_abs_diff_vs_neighbours": [
                    round(float(np.abs(dec.astype(int) - camera_frame(spec, ci, ep, t2).astype(int)).mean()), 4)
                    for t2 in (t - 1, t + 1)
                    if 0 <= t2 < spec["lengths"][ep]
                ],
            }
        frames.append(rec)

    # Codec error over every frame of the dataset, not only the chosen ones.
    per_key_all = {k: 0 for k in cams}
    mean_all = {k: 0.0 for k in cams}
    for i in range(len(ds)):
        item = ds[i]
        ep, t = loc[i]
        for ci, k in enumerate(cams):
            d = np.abs(to_uint8_hwc(item[k]).astype(int) - camera_frame(spec, ci, ep, t).astype(int))
            per_key_all[k] = max(per_key_all[k], int(d.max()))
            mean_all[k] = max(mean_all[k], round(float(d.mean()), 4))

    diagnostics = {}
    if meta.video_keys and spec["codebase"] == "v3.0" and len(spec["lengths"]) > 1:
        diagnostics["ffmpeg_seek"] = ffmpeg_seek_check(ds, spec, root)

    doc = {
        "generator": generator_facts(),
        "dataset": dataset_facts(ds, meta),
        "chosen_indices": [f["index"] for f in frames],
        "frames": frames,
        "codec_tolerance": {
            "max_abs_diff_chosen": max(per_key_chosen.values()) if cams else 0,
            "max_abs_diff_all_frames": max(per_key_all.values()) if cams else 0,
            "per_key_chosen": per_key_chosen,
            "per_key_all_frames": per_key_all,
            "max_mean_abs_diff_all_frames": mean_all,
            "note": "uint8 levels, lerobot-decoded frame vs the frame fed to add_frame",
        },
        "diagnostics": diagnostics,
    }
    (root / "expected.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def ffmpeg_seek_check(ds, spec, root):
    """Decode frames with the ffmpeg CLI (-ss before -i: accurate seek) and compare with lerobot.

    Frames checked, for each video key: the middle of episode 1 (a non-keyframe inside the
    concatenated file) and the first frame of episode 2 (an episode boundary)."""
    loc = global_to_local(spec)
    starts = np.concatenate([[0], np.cumsum(spec["lengths"])[:-1]]).astype(int)
    out = []
    ver = subprocess.run([ffmpeg_exe(), "-version"], capture_output=True, text=True).stdout.split("\n")[0]
    for key in ds.meta.video_keys:
        ci = list(spec["cameras"]).index(key)
        h, w = spec["cameras"][key]
        for i in [int(starts[1] + spec["lengths"][1] // 2), int(starts[2])]:
            ep, t = loc[i]
            e = ds.meta.episodes[ep]
            from_ts = float(e[f"videos/{key}/from_timestamp"])
            ts = from_ts + t / FPS
            rel = ds.meta.get_video_file_path(ep, key)
            try:
                ff, cmd = ffmpeg_frame(root / rel, ts, h, w)
            except Exception as ex:  # noqa: BLE001
                out.append({"video_key": key, "global_index": i, "error": str(ex)})
                continue
            lr = to_uint8_hwc(ds[i][key])
            inp = camera_frame(spec, ci, ep, t)
            # Which input frame of the whole file is ffmpeg's closest to?
            dists = [np.abs(ff.astype(int) - camera_frame(spec, ci, e2, t2).astype(int)).mean() for e2, t2 in loc]
            out.append({
                "video_key": key,
                "file": str(rel),
                "global_index": i,
                "episode_index": ep,
                "frame_index": t,
                "from_timestamp": from_ts,
                "seek_timestamp": ts,
                "command": " ".join(["ffmpeg"] + [str(rel) if c == str(root / rel) else c for c in cmd[1:]]),
                "max_abs_diff_vs_lerobot": int(np.abs(ff.astype(int) - lr.astype(int)).max()),
                "identical_to_lerobot": bool((ff == lr).all()),
                "max_abs_diff_vs_input": int(np.abs(ff.astype(int) - inp.astype(int)).max()),
                "closest_input_global_index": int(np.argmin(dists)),
            })
    return {"ffmpeg_version": ver, "checks": out}


# --------------------------------------------------------------------------------------------
# --check
# --------------------------------------------------------------------------------------------
def check(dir_, out, indices, repo_id):
    _, _, lds = lerobot_info()
    dir_ = Path(dir_).resolve()
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    ds = lds.LeRobotDataset(repo_id, root=dir_)
    meta = ds.meta
    cams = list(meta.camera_keys)
    if indices in (None, ""):
        lengths = [int(x) for x in _episode_lengths(ds)]
        idx = chosen_indices(lengths)
    elif indices == "all":
        idx = list(range(len(ds)))
    else:
        idx = sorted({len(ds) - 1 if s == "last" else int(s) for s in indices.split(",")})
    frames = []
    for i in idx:
        item = ds[i]
        rec = dump_item(item, cams)
        rec["images"] = {}
        for k in cams:
            dec = to_uint8_hwc(item[k])
            fn = f"check_{i}_{k.replace('.', '_')}.npy"
            np.save(out.parent / fn, dec)
            rec["images"][k] = {"file": fn, "shape_hwc": list(dec.shape)}
        frames.append(rec)
    doc = {
        "generator": generator_facts(),
        "dataset": dataset_facts(ds, meta),
        "info": meta.info,
        "chosen_indices": idx,
        "frames": frames,
    }
    out.write_text(json.dumps(doc, indent=1, default=_json_val) + "\n")
    print(f"wrote {out}: {len(ds)} frames, {ds.num_episodes} episodes, {len(frames)} dumped")


def _episode_lengths(ds):
    eps = ds.meta.episodes
    if isinstance(eps, dict):
        return [eps[k]["length"] for k in sorted(eps)]
    return [eps[i]["length"] for i in range(len(eps))]


# --------------------------------------------------------------------------------------------
def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out-root", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--only", default=None, help="comma-separated subset of v30,v30_images,v21")
    ap.add_argument("--check", metavar="DIR", default=None)
    ap.add_argument("--out", metavar="FILE.json", default=None)
    ap.add_argument("--indices", default=None, help="with --check: e.g. 0,5,last or all")
    ap.add_argument("--repo-id", default="check/dataset", help="with --check")
    args = ap.parse_args()
    try:
        if args.check:
            if not args.out:
                ap.error("--check needs --out FILE.json")
            check(args.check, args.out, args.indices, args.repo_id)
            return
        ver, codebase, _ = lerobot_info()
        names = [n for n, s in SPECS.items() if s["codebase"] == codebase]
        if args.only:
            want = args.only.split(",")
            bad = [n for n in want if n not in names]
            if bad:
                sys.exit(f"lerobot {ver} writes {codebase}; cannot make {bad} (it can make {names})")
            names = want
        if not names:
            sys.exit(f"lerobot {ver} writes {codebase}: no fixture of that codebase version")
        for name in names:
            root = write_dataset(name, SPECS[name], args.out_root)
            doc = make_expected(name, SPECS[name], root)
            ct = doc["codec_tolerance"]
            print(f"{name}: lerobot {ver} ({codebase}) -> {root}; {doc['dataset']['num_frames']} frames, "
                  f"max |decoded-input| chosen {ct['max_abs_diff_chosen']}, all {ct['max_abs_diff_all_frames']}")
    finally:
        shutil.rmtree(_CACHE, ignore_errors=True)


if __name__ == "__main__":
    main()
