#!/usr/bin/env python3
"""Scripted demonstrations in the real CALVIN simulator, written as a CALVIN split folder.

Two halves, so the writer can be tested where calvin_env cannot be installed:

* the recorder talks to mees/calvin_env (PyBullet): a scripted expert plays chains of tasks
  from CALVIN-style initial conditions, and CALVIN's own `Tasks` oracle
  (`conf/tasks/new_playtable_tasks.yaml`) judges every segment;
* the writer (numpy only) turns a recording into the dataset's own layout:
  `episode_%07d.npz` (`actions`, `rel_actions`, `robot_obs`, `scene_obs`, `rgb_static` 200x200,
  `rgb_gripper` 84x84, `depth_static`, `depth_gripper`, written with `np.savez_compressed`),
  `ep_start_end_ids.npy` (inclusive ends) and `lang_annotations/auto_lang_ann.npy` (the
  `np.save`d dict with `language.ann`, `language.task`, `info.indx`, `info.episodes`).
  The instructions are CALVIN's training phrasings (`new_playtable.yaml` of calvin_models).
  CALVIN's MiniLM `language.emb` is left out: GR-1 embeds the text with CLIP itself.

The expert drives the TCP with relative actions (CALVIN's `rel_actions`: position steps of
up to 2 cm, orientation steps of up to 0.05 rad, gripper +-1) through way-points placed on the
scene's own link and block positions as PyBullet reports them (the drawer handle, the slider
handle, the button, the switch lever, each block's position and yaw), with Gaussian noise on
the way-points and the steps. It does the 8 articulated tasks (`--tasks articulated`, the
default) and, with `--tasks all`, 21 block tasks: pushing a block 10 cm or more left or right,
rotating it more than 60 degrees (grasped, turned, let go), lifting it from the table or from
the open half of the slider cabinet (tilted forward, in from the front), and putting a lifted
block in the cabinet, in the open drawer or on another block. A task is drawn only where its
condition holds in the reached state, as CALVIN's task conditions put them; where each block
is comes from its contacts (`block_state`). Play is
chained, as CALVIN's data is: each chain starts from a random initial condition of CALVIN's
evaluation space and runs several tasks one after another from the reached state. A segment
is kept only if the oracle reports its task (and no other) between its first and last frame;
a rejected segment is counted, never written, and ends its chain. The recording keeps every
attempt with the oracle's verdict; the writer drops the rejected ones.

    # collect (resumable: a second call goes on at the next episode id)
    python3 scripts/calvin_collect.py collect --calvin-root ~/calvin --scene D --chains 300 \\
        --workers 2 --out data/calvin_sim/training
    # record one chain to a file (the CI fixture), and write recordings as a split folder
    python3 scripts/calvin_collect.py record --calvin-root ~/calvin --seed 12 --out rec.npz
    python3 scripts/calvin_collect.py write rec.npz --out data/split \\
        --annotations ~/calvin/calvin_models/conf/annotations/new_playtable.yaml
"""
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# The trained tasks: CALVIN's articulated tasks (its Table 7 names).
ARTICULATED = [
    "move_slider_left",
    "move_slider_right",
    "open_drawer",
    "close_drawer",
    "turn_on_led",
    "turn_off_led",
    "turn_on_lightbulb",
    "turn_off_lightbulb",
]
# The block tasks the expert also does (CALVIN's names): pushing and rotating a block on the
# table, lifting it from the table or from the slider cabinet, and putting a lifted block in
# the cabinet, in the drawer or on another block.
COLORS = ["red", "blue", "pink"]
BLOCKS = (
    [f"{verb}_{c}_block_{side}" for verb in ("push", "rotate") for c in COLORS for side in ("right", "left")]
    + [f"lift_{c}_block_{where}" for where in ("table", "slider") for c in COLORS]
    + ["place_in_slider", "place_in_drawer", "stack_block"]
)
FRAME_KEYS = {
    "actions": ((7,), np.float64),
    "rel_actions": ((7,), np.float64),
    "robot_obs": ((15,), np.float64),
    "scene_obs": ((24,), np.float64),
    "rgb_static": ((200, 200, 3), np.uint8),
    "rgb_gripper": ((84, 84, 3), np.uint8),
    "depth_static": ((200, 200), np.float32),
    "depth_gripper": ((84, 84), np.float32),
}
RECORDING_VERSION = 1


# ----------------------------------------------------------------------------------------
# The writer: numpy only.
# ----------------------------------------------------------------------------------------


class CollectError(Exception):
    """Bad input: the message names the file, the field and what was expected."""


def atomic_write(path, write):
    """Call `write(file)` on a temporary file beside `path`, then rename it over `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_recording(path, frames, segments, meta):
    """One chain: per-step arrays stacked over time, and its oracle-checked segments. An .npz
    (np.load reads it) with LZMA members, a fifth of what deflate makes of depth images."""
    import io
    import zipfile

    arrays = {k: np.stack([f[k] for f in frames]).astype(FRAME_KEYS[k][1]) for k in FRAME_KEYS}
    meta = dict(meta, version=RECORDING_VERSION, segments=segments)
    arrays["meta"] = np.array(json.dumps(meta))

    def write(f):
        with zipfile.ZipFile(f, "w", compression=zipfile.ZIP_LZMA) as zf:
            for key, value in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, value, allow_pickle=False)
                zf.writestr(key + ".npy", buf.getvalue())

    atomic_write(path, write)


def load_recording(path):
    """The frames (dict of stacked arrays) and the metadata of a recording, checked."""
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:
        raise CollectError(f"{path}: not a recording (.npz): {e}") from None
    with z:
        if "meta" not in z.files:
            raise CollectError(f"{path}: field `meta` missing: expected the recording's JSON metadata")
        try:
            meta = json.loads(str(z["meta"]))
        except (ValueError, json.JSONDecodeError) as e:
            raise CollectError(f"{path}: field `meta`: expected a JSON string ({e})") from None
        if not isinstance(meta, dict) or meta.get("version") != RECORDING_VERSION:
            raise CollectError(f"{path}: field `meta.version` is {meta.get('version') if isinstance(meta, dict) else meta!r}: expected {RECORDING_VERSION}")
        arrays = {}
        steps = None
        for key, (shape, dtype) in FRAME_KEYS.items():
            if key not in z.files:
                raise CollectError(f"{path}: field `{key}` missing")
            try:
                a = z[key]
            except ValueError as e:  # an object (pickled) array: never unpickled
                raise CollectError(f"{path}: field `{key}`: expected a plain {np.dtype(dtype)} array ({e})") from None
            if a.shape[1:] != shape or a.dtype != dtype:
                raise CollectError(f"{path}: field `{key}` is {a.dtype}{list(a.shape)}: expected {np.dtype(dtype)}[T, {', '.join(map(str, shape))}]")
            if steps is None:
                steps = a.shape[0]
            elif a.shape[0] != steps:
                raise CollectError(f"{path}: field `{key}` has {a.shape[0]} steps: expected {steps} as the other fields")
            if a.dtype.kind == "f" and not np.isfinite(a).all():
                raise CollectError(f"{path}: field `{key}` holds NaN or infinity")
            arrays[key] = a
    for i, s in enumerate(meta.get("segments", [])):
        if not (isinstance(s.get("task"), str) and isinstance(s.get("accepted"), bool) and 0 <= s.get("start", -1) <= s.get("end", -1) < steps):
            raise CollectError(f"{path}: field `meta.segments[{i}]` is {s}: expected a task, `accepted` and 0 <= start <= end < {steps}")
    return arrays, meta


def load_phrasings(path):
    """CALVIN's annotation YAML, `task: ["phrasing", ...]` with the list over several lines,
    read with PyYAML where it is installed and without it otherwise (its lists are JSON)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise CollectError(f"{path}: cannot read the annotation file: {e}") from None
    try:
        import yaml

        data = yaml.safe_load(text)
    except ImportError:
        data, key, buf = {}, None, ""
        for line in text.splitlines():
            if line.lstrip().startswith("#") or not line.strip():
                continue
            if key is None:
                if ":" not in line:
                    raise CollectError(f"{path}: line `{line.strip()}`: expected `task: [phrasings]`")
                key, buf = (part.strip() for part in line.split(":", 1))
            else:
                buf += " " + line.strip()
            if buf.count("[") == buf.count("]"):
                try:
                    data[key] = json.loads(buf)
                except json.JSONDecodeError as e:
                    raise CollectError(f"{path}: field `{key}`: expected a list of quoted phrasings ({e})") from None
                key, buf = None, ""
    if not isinstance(data, dict) or not all(isinstance(v, list) and v for v in data.values()):
        raise CollectError(f"{path}: expected a mapping of task names to lists of phrasings")
    return {str(k): [str(v) for v in vs] for k, vs in data.items()}


class SplitWriter:
    """Appends chains to a CALVIN split folder. The index files are rewritten (atomically)
    after every chain, so the folder is a valid split after each one, and an interrupted
    collection goes on at the next episode id: episode files past the index are overwritten."""

    def __init__(self, out, phrasings, seed=0):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.phrasings = phrasings
        self.rng = np.random.default_rng(seed)
        self.ids = self.out / "ep_start_end_ids.npy"
        self.ann = self.out / "lang_annotations" / "auto_lang_ann.npy"
        self.state_path = self.out / "collect_state.json"
        self.episodes = np.load(self.ids).tolist() if self.ids.exists() else []
        self.language = {"ann": [], "task": []}
        self.indx = []
        if self.ann.exists():
            d = np.load(self.ann, allow_pickle=True).item()
            self.language = {"ann": list(d["language"]["ann"]), "task": list(d["language"]["task"])}
            self.indx = [tuple(int(v) for v in se) for se in d["info"]["indx"]]
        self.state = json.loads(self.state_path.read_text()) if self.state_path.exists() else {"chains": 0, "stats": {}}

    @property
    def next_id(self):
        return int(self.episodes[-1][1]) + 1 if self.episodes else 0

    def append(self, frames, segments):
        """Writes one chain (dict of stacked arrays) as one episode; returns its id range and
        the segments kept. A segment the oracle rejected (`accepted` false) is counted and
        dropped with its frames and everything after it: the scene's state after it is not
        what any instruction describes."""
        cut = next((s["start"] for s in segments if not s["accepted"]), len(frames["actions"]))
        kept = [s for s in segments if s["accepted"] and s["end"] < cut]
        for s in segments:
            counts = self.state["stats"].setdefault(s["task"], {"kept": 0, "rejected": 0})
            counts["kept" if s in kept else "rejected"] += 1
        first = self.next_id
        for t in range(cut):
            frame = {k: frames[k][t] for k in FRAME_KEYS}
            atomic_write(self.out / f"episode_{first + t:07d}.npz", lambda f, frame=frame: np.savez_compressed(f, **frame))
        if cut:
            self.episodes.append([first, first + cut - 1])
        for s in kept:
            options = self.phrasings.get(s["task"])
            if not options:
                raise CollectError(f"the annotation file has no phrasing for task `{s['task']}`")
            self.language["ann"].append(str(options[self.rng.integers(len(options))]))
            self.language["task"].append(s["task"])
            self.indx.append((first + s["start"], first + s["end"]))
        self.state["chains"] += 1
        self._write_index()
        return first, first + cut - 1, kept

    def _write_index(self):
        ids = np.array(self.episodes, dtype=np.int64).reshape(-1, 2)
        atomic_write(self.ids, lambda f: np.save(f, ids))
        indx = [(np.int64(s), np.int64(e)) for s, e in self.indx]
        ann = {"language": {"ann": self.language["ann"], "task": self.language["task"]}, "info": {"episodes": [], "indx": indx}}
        atomic_write(self.ann, lambda f: np.save(f, ann, allow_pickle=True))
        atomic_write(self.state_path, lambda f: f.write(json.dumps(self.state, indent=1).encode()))


def cmd_write(args):
    writer = SplitWriter(args.out, load_phrasings(args.annotations), seed=args.seed)
    for rec in args.recordings:
        frames, meta = load_recording(rec)
        first, last, kept = writer.append(frames, meta["segments"])
        dropped = len(meta["segments"]) - len(kept)
        print(f"{rec}: frames {first}..{last}, {len(kept)} segments kept, {dropped} rejected by the oracle", file=sys.stderr)
    print_stats(writer.state["stats"])


# ----------------------------------------------------------------------------------------
# The recorder: needs calvin_env.
# ----------------------------------------------------------------------------------------

MAX_POS, MAX_ORN = 0.02, 0.05  # calvin_env's Robot.max_rel_pos / max_rel_orn
OPEN, CLOSED = 1.0, -1.0


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


class Expert:
    """Way-points on the scene's links; relative TCP actions towards them."""

    def __init__(self, env, rng, noise=0.004):
        import pybullet as p

        self.p = p
        self.env = env
        self.rng = rng
        self.noise = noise
        table = next(o for o in env.scene.fixed_objects if o.name == "table")
        self.table = table.uid
        self.links = {}
        for j in range(p.getNumJoints(self.table, physicsClientId=env.cid)):
            info = p.getJointInfo(self.table, j, physicsClientId=env.cid)
            self.links[info[12].decode()] = j
        self.home_orn = np.array([3.09, -0.029, 1.5])

    def link(self, name):
        """World position of a table link's frame (centre of mass) now."""
        ls = self.p.getLinkState(self.table, self.links[name], computeForwardKinematics=1, physicsClientId=self.env.cid)
        return np.array(ls[0])

    def front(self, name, step=0.005):
        """The front-most part of a table link (its handle), as PyBullet's ray tests see it from
        the robot's side: the centre of the hits within 1.5 cm of the nearest one."""
        p, cid = self.p, self.env.cid
        lo, hi = p.getAABB(self.table, self.links[name], physicsClientId=cid)
        xs = np.arange(lo[0], hi[0] + step, step)
        zs = np.arange(lo[2], hi[2] + step, step)
        starts = [[x, lo[1] - 0.2, z] for x in xs for z in zs]
        ends = [[x, hi[1] + 0.01, z] for x in xs for z in zs]
        hits = []
        for i in range(0, len(starts), 4096):
            for f, r in zip(starts[i : i + 4096], p.rayTestBatch(starts[i : i + 4096], ends[i : i + 4096], physicsClientId=cid)):
                if r[0] == self.table and r[1] == self.links[name]:
                    hits.append((f[0], r[3][1], f[2]))
        if not hits:
            raise CollectError(f"no ray hits the front of the table's `{name}`")
        hits = np.array(hits)
        near = hits[hits[:, 1] < hits[:, 1].min() + 0.015]
        return np.array([near[:, 0].mean(), hits[:, 1].min(), near[:, 2].mean()])

    def blocks(self):
        """Every block's position, yaw and logical state now (see `block_state`)."""
        info = self.env.get_info()
        objects = info["scene_info"]["movable_objects"]
        out = {}
        for name, o in objects.items():
            pos = np.array(o["current_pos"])
            yaw = self.p.getEulerFromQuaternion(o["current_orn"])[2]
            out[name] = (pos, yaw, block_state(o, pos, objects, info, self.table, self.links))
        return out

    def grasp_orn(self, yaw):
        """The TCP orientation that closes the fingers across a block of this yaw: the one of
        its four equivalent yaws nearest the start orientation."""
        best = min((yaw + k * np.pi / 2 for k in range(-4, 5)), key=lambda y: abs(wrap(y - self.home_orn[2])))
        return np.array([self.home_orn[0], self.home_orn[1], best])

    def plan(self, task, start_tcp):
        """Way-points (position or None to stay, gripper, tolerance, max steps, orientation or
        None for the start orientation) for one task from the TCP at `start_tcp`: back off
        towards the robot, travel in front of the furniture, then the task's own approach,
        contact and retreat."""
        moves = [m if len(m) == 5 else (*m, None) for m in self.task_plan(task)]
        start = np.asarray(start_tcp, dtype=np.float64)
        if np.linalg.norm(moves[0][0] - start) > 0.08:
            back = start + np.array([0, -0.06, 0.02])
            travel = np.array([start[0], min(start[1], -0.17), 0.56])
            grip = OPEN if moves[0][1] == OPEN else CLOSED
            moves = [(back, CLOSED, 0.03, 20, None), (travel, grip, 0.04, 40, None)] + moves
        return moves

    def block_plan(self, task):
        j = lambda v: v + self.rng.normal(0, self.noise, 3)  # noqa: E731
        blocks = self.blocks()
        up = np.array([0, 0, 1.0])
        if task.startswith(("push_", "rotate_", "lift_")):
            pos, yaw, _ = blocks["block_" + task.split("_")[1]]
        if task.startswith("push_"):
            side = -1.0 if task.endswith("_right") else 1.0  # start on the far side of the push
            # a block near the button is pushed left on a slant that passes behind it
            slant = 0.5 if side > 0 and pos[0] < BUTTON_CLEAR_X else 0.0
            way = np.array([-side, slant, 0]) / np.hypot(1, slant)
            at = pos - 0.05 * way
            return [
                (j(at + 0.08 * up), CLOSED, 0.01, 60),
                (j(at), CLOSED, 0.008, 40),
                (at + 0.15 * way / abs(way[0]), CLOSED, 0.01, 50),  # the block goes 13 cm or more in x
                (at + 0.15 * way / abs(way[0]) + 0.08 * up, CLOSED, 0.02, 30),
            ]
        if task.startswith(("rotate_", "lift_")) and not task.endswith("_slider"):
            # grasped from above, the fingers across the block's narrow side
            orn = self.grasp_orn(yaw)
            grasp = [(j(pos + 0.10 * up), OPEN, 0.01, 60, orn), (pos + 0.005 * up, OPEN, 0.008, 40, orn), (None, CLOSED, 0, 8, orn)]
        if task.startswith("rotate_"):
            turned = orn + np.array([0, 0, 1.4 if task.endswith("_left") else -1.4])
            return grasp + [
                (pos + 0.015 * up, CLOSED, 0.02, 60, turned),
                (None, OPEN, 0, 8, turned),
                (pos + 0.10 * up, OPEN, 0.02, 30, turned),
            ]
        if task.startswith("lift_") and task.endswith("_table"):
            return grasp + [(pos + 0.12 * up, CLOSED, 0.01, 40, orn)]
        if task.startswith("lift_"):  # from the slider cabinet: in from the front, tilted forward
            orn = self.grasp_orn(yaw) + np.array([0, SLIDER_PITCH, 0])
            front = pos + np.array([0, -0.11, 0.01])
            return [
                (np.array([front[0], front[1] - 0.03, 0.58]), OPEN, 0.02, 60, orn),  # over the button
                (j(front + 0.02 * up), OPEN, 0.01, 60, orn),
                (pos + 0.01 * up, OPEN, 0.008, 40, orn),
                (None, CLOSED, 0, 8, orn),
                (pos + 0.05 * up, CLOSED, 0.01, 30, orn),
                (front + 0.06 * up, CLOSED, 0.015, 40, orn),
            ]
        held = next(b for b in blocks.values() if b[2] == "grasped")
        orn = self.grasp_orn(held[1])
        if task == "place_in_slider":
            state = logical_state(self.env.get_info())
            x = SLIDER_LEFT_X if state["slider"] == "right" else SLIDER_RIGHT_X
            inside = np.array([x, 0.09, 0.49])
            orn = orn + np.array([0, SLIDER_PITCH, 0])
            return [
                (np.array([x, -0.07, 0.58]), CLOSED, 0.02, 60, orn),
                (j(inside + np.array([0, -0.13, 0.01])), CLOSED, 0.015, 60, orn),
                (inside, CLOSED, 0.01, 40, orn),
                (None, OPEN, 0, 8, orn),
                (inside + np.array([0, -0.13, 0.01]), OPEN, 0.02, 40, orn),
            ]
        if task == "place_in_drawer":
            lo, hi = self.p.getAABB(self.table, self.links["drawer_link"], physicsClientId=self.env.cid)
            over = np.array([(lo[0] + hi[0]) / 2, lo[1] + 0.10, hi[2] + 0.08])
            return [
                (j(over + 0.04 * up), CLOSED, 0.015, 60, orn),
                (over, CLOSED, 0.01, 30, orn),
                (None, OPEN, 0, 8, orn),
                (over + 0.08 * up, OPEN, 0.02, 30, orn),
            ]
        if task == "stack_block":
            pos, yaw, _ = next(b for b in blocks.values() if b[2] == "table")
            orn = self.grasp_orn(yaw)
            return [
                (j(pos + 0.12 * up), CLOSED, 0.01, 60, orn),
                (pos + 0.055 * up, CLOSED, 0.008, 30, orn),
                (None, OPEN, 0, 8, orn),
                (pos + 0.14 * up, OPEN, 0.02, 30, orn),
            ]
        raise CollectError(f"the expert has no plan for task `{task}`")

    def task_plan(self, task):
        j = lambda v: v + self.rng.normal(0, self.noise, 3)  # noqa: E731
        up = np.array([0, 0, 1.0])
        if task in ("open_drawer", "close_drawer"):
            handle = self.front("drawer_link")
            if task == "open_drawer":
                behind = handle + np.array([0, 0.035, 0.0])
                return [
                    (j(behind + 0.10 * up), CLOSED, 0.02, 60),
                    (j(behind), CLOSED, 0.012, 40),
                    (behind + np.array([0, -0.17, 0]), CLOSED, 0.015, 60),
                    (behind + np.array([0, -0.17, 0.12]), CLOSED, 0.03, 30),
                ]
            front = handle + np.array([0, -0.03, 0.0])
            return [
                (j(front + 0.08 * up), CLOSED, 0.02, 60),
                (j(front), CLOSED, 0.012, 40),
                (front + np.array([0, 0.17, 0]), CLOSED, 0.015, 60),
                (front + np.array([0, 0.12, 0.10]), CLOSED, 0.03, 30),
            ]
        if task in ("move_slider_left", "move_slider_right"):
            handle = self.front("slide_link") + np.array([0, 0.005, -0.01])
            side = 1.0 if task == "move_slider_left" else -1.0
            beside = handle + np.array([0.035 * side, -0.01, 0])
            push = beside + np.array([-0.30 * side, 0, 0])
            return [
                (j(beside + np.array([0, -0.08, 0.03])), CLOSED, 0.02, 60),
                (j(beside), CLOSED, 0.012, 40),
                (push, CLOSED, 0.015, 70),
                (push + np.array([0, -0.08, 0.03]), CLOSED, 0.03, 30),
            ]
        if task in ("turn_on_led", "turn_off_led"):
            top = self.link("button_link") + np.array([0, 0, 0.015])
            return [
                (j(top + 0.06 * up), CLOSED, 0.015, 60),
                (top - np.array([0, 0, 0.03]), CLOSED, 0.02, 25),
                (top + 0.08 * up, CLOSED, 0.03, 30),
            ]
        if task in ("turn_on_lightbulb", "turn_off_lightbulb"):
            lever = self.link("switch_link")
            if task == "turn_on_lightbulb":
                below = lever + np.array([0, -0.045, -0.05])
                return [
                    (j(below + np.array([0, -0.06, 0])), CLOSED, 0.02, 60),
                    (j(below), CLOSED, 0.012, 40),
                    (below + np.array([0, 0.04, 0.10]), CLOSED, 0.02, 40),
                    (below + np.array([0, -0.08, 0.10]), CLOSED, 0.03, 30),
                ]
            above = lever + np.array([-0.06, 0.0, 0.025])  # the near end of the bar: in reach
            return [
                (j(above + np.array([0, -0.07, 0.0])), CLOSED, 0.02, 60),
                (j(above), CLOSED, 0.012, 40),
                (above + np.array([0, -0.05, -0.10]), CLOSED, 0.02, 40),
                (above + np.array([0, -0.13, -0.10]), CLOSED, 0.02, 30),
                (above + np.array([0, -0.13, 0.0]), CLOSED, 0.03, 30),
            ]
        return self.block_plan(task)

    def action(self, tcp, orn, target, gripper, target_orn=None):
        """A relative action towards `target` (None: stay) and `target_orn` (None: the start
        orientation), with noise on the position step."""
        step = np.zeros(3) if target is None else np.clip((target - tcp) / MAX_POS, -1, 1)
        step = step + self.rng.normal(0, 0.05, 3)
        rot = np.clip(wrap((self.home_orn if target_orn is None else target_orn) - orn) / MAX_ORN, -1, 1)
        return np.concatenate([np.clip(step, -1, 1), rot, [gripper]])


# CALVIN's evaluation space of initial conditions (calvin_agent's get_sequences), and the
# conditions and effects of the trained tasks (its multistep_sequences.tasks).
CONDITIONS = {
    "led": [0, 1],
    "lightbulb": [0, 1],
    "slider": ["right", "left"],
    "drawer": ["closed", "open"],
    "red_block": ["table", "slider_right", "slider_left"],
    "blue_block": ["table", "slider_right", "slider_left"],
    "pink_block": ["table", "slider_right", "slider_left"],
    "grasped": [0],
}
TASK_RULES = {
    "move_slider_left": ({"slider": "right"}, {"slider": "left"}),
    "move_slider_right": ({"slider": "left"}, {"slider": "right"}),
    "open_drawer": ({"drawer": "closed"}, {"drawer": "open"}),
    "close_drawer": ({"drawer": "open"}, {"drawer": "closed"}),
    "turn_on_lightbulb": ({"lightbulb": 0}, {"lightbulb": 1}),
    "turn_off_lightbulb": ({"lightbulb": 1}, {"lightbulb": 0}),
    "turn_on_led": ({"led": 0}, {"led": 1}),
    "turn_off_led": ({"led": 1}, {"led": 0}),
}


def evaluation_conditions():
    """CALVIN's initial conditions, in get_sequences' order: every combination with one or two
    blocks on the table and at most one in each half of the slider cabinet."""
    from itertools import product

    def ok(values):
        return values.count("table") in (1, 2) and values.count("slider_right") < 2 and values.count("slider_left") < 2

    return [dict(zip(CONDITIONS, values)) for values in product(*CONDITIONS.values()) if ok(values)]


def random_condition(rng):
    """An initial condition drawn uniformly from CALVIN's evaluation space."""
    conditions = evaluation_conditions()
    return conditions[rng.integers(len(conditions))]


def logical_state(info):
    """The articulated part of CALVIN's logical state, read from the scene info as its
    thresholds read it (half of each joint's travel)."""
    doors, lights = info["scene_info"]["doors"], info["scene_info"]["lights"]
    return {
        "slider": "left" if doors["base__slide"]["current_state"] > 0.14 else "right",
        "drawer": "open" if doors["base__drawer"]["current_state"] > 0.11 else "closed",
        "lightbulb": int(lights["lightbulb"]["logical_state"]),
        "led": int(lights["led"]["logical_state"]),
    }


# The two places of the slider cabinet (x of get_env_state_for_initial_condition's blocks).
SLIDER_LEFT_X, SLIDER_RIGHT_X = -0.24, 0.07
BUTTON_CLEAR_X = 0.12  # a block left of this, pushed 10 cm left, would hit the button
SLIDER_PITCH = -0.5  # the gripper tilted forward (rad), into the cabinet


def block_state(o, pos, objects, info, table, links):
    """Where a block is, in the words of CALVIN's task conditions, read from its contacts as
    PyBullet reports them: `grasped` (held by the robot alone), `slider_left`/`slider_right`
    (on the cabinet's plank), `drawer`, `stacked_top`/`stacked_bottom`, `table`, or `moving`."""
    robot = info["robot_info"]["uid"]
    touching = {(c[2], c[4]) for c in o["contacts"]}
    bodies = {b for b, _ in touching}
    others = [np.array(v["current_pos"]) for v in objects.values() if v["uid"] in bodies and v["uid"] != o["uid"]]
    if bodies == {robot}:
        return "grasped"
    if (table, links["plank_link"]) in touching:
        return "slider_left" if pos[0] < (SLIDER_LEFT_X + SLIDER_RIGHT_X) / 2 else "slider_right"
    if (table, links["drawer_link"]) in touching:
        return "drawer"
    for other in others:
        if abs(other[2] - pos[2]) > 0.03:
            return "stacked_top" if pos[2] > other[2] else "stacked_bottom"
    if (table, -1) in touching:
        return "table"
    return "moving"


def scene_state(info, blocks):
    """The logical state the task conditions read: the articulated part from the joints and
    the lights, each block's place from its contacts, and whether one is grasped."""
    state = logical_state(info)
    for name, (_, _, where) in blocks.items():
        state[name.split("_")[1] + "_block"] = where
    state["grasped"] = int(any(where == "grasped" for _, _, where in blocks.values()))
    return state


def can_do(task, state):
    """Whether `task`'s condition holds in `state`, as CALVIN's task conditions
    (calvin_agent's multistep_sequences) put them."""
    if task in TASK_RULES:
        return not state["grasped"] and all(state[k] == v for k, v in TASK_RULES[task][0].items())
    if task.startswith(("push_", "rotate_")) or (task.startswith("lift_") and task.endswith("_table")):
        return not state["grasped"] and state[task.split("_")[1] + "_block"] == "table"
    if task.startswith("lift_") and task.endswith("_slider"):
        where = state[task.split("_")[1] + "_block"]
        return not state["grasped"] and (where, state["slider"]) in (("slider_left", "right"), ("slider_right", "left"))
    if task == "place_in_slider":
        return bool(state["grasped"])
    if task == "place_in_drawer":
        return bool(state["grasped"]) and state["drawer"] == "open"
    if task == "stack_block":
        return bool(state["grasped"]) and any(state[c + "_block"] == "table" for c in COLORS)
    raise CollectError(f"no condition for task `{task}`")


def task_list(spec):
    """`articulated`, `all` (every task the expert does) or a comma-separated list of them."""
    if spec == "articulated":
        return list(ARTICULATED)
    if spec == "all":
        return ARTICULATED + BLOCKS
    tasks = spec.split(",")
    unknown = [t for t in tasks if t not in ARTICULATED + BLOCKS]
    if unknown:
        raise CollectError(f"--tasks: the expert has no plan for {unknown}; it does {ARTICULATED + BLOCKS}")
    return tasks


class Recorder:
    """A calvin_env scene, CALVIN's oracle and the expert; records chains of play."""

    def __init__(self, calvin_root, calvin_env_root, scene, egl=False, tasks=ARTICULATED, noise=0.004):
        root = Path(calvin_root).expanduser()
        sys.path.insert(0, str(root / "calvin_models"))
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from calvin_eval import import_calvin_helpers, make_env

        import hydra
        from omegaconf import OmegaConf

        import calvin_env

        helpers = import_calvin_helpers()
        self.initial_state = helpers.get_env_state_for_initial_condition
        env_root = Path(calvin_env_root) if calvin_env_root else Path(calvin_env.__file__).resolve().parents[1]
        self.env = make_env(env_root, None, egl, scene=scene, depth=True)
        self.oracle = hydra.utils.instantiate(OmegaConf.load(root / "calvin_models/conf/callbacks/rollout/tasks/new_playtable_tasks.yaml"))
        self.tasks = list(tasks)
        self.noise = noise
        self.scene = scene
        import git

        self.calvin_env_commit = git.Repo(env_root).head.commit.hexsha

    def frame(self, obs):
        return {
            "robot_obs": np.asarray(obs["robot_obs"], np.float64),
            "scene_obs": np.asarray(obs["scene_obs"], np.float64),
            "rgb_static": obs["rgb_obs"]["rgb_static"],
            "rgb_gripper": obs["rgb_obs"]["rgb_gripper"],
            "depth_static": obs["depth_obs"]["depth_static"].astype(np.float32),
            "depth_gripper": obs["depth_obs"]["depth_gripper"].astype(np.float32),
        }

    def chain(self, seed, length):
        """One chain of play from a random initial condition: (frames, segments, meta). Every
        attempt is a segment with the oracle's verdict (`oracle`: the tasks it reports between
        the segment's first and last frame; `accepted`: exactly the attempted one). The chain
        ends at its first rejected attempt; the writer drops that attempt."""
        rng = np.random.default_rng(seed)
        expert = Expert(self.env, rng, self.noise)
        condition = random_condition(rng)
        robot_obs, scene_obs = self.initial_state(condition)
        obs = self.env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        frames, segments = [], []
        previous = None
        for _ in range(length):
            state = scene_state(self.env.get_info(), expert.blocks())
            feasible = [t for t in self.tasks if t != previous and can_do(t, state)]
            if not feasible:
                break
            task = feasible[rng.integers(len(feasible))]
            start_frame, start_info = len(frames), self.env.get_info()
            for target, gripper, tolerance, max_steps, target_orn in expert.plan(task, obs["robot_obs"][:3]):
                for _ in range(max_steps):
                    tcp, orn = obs["robot_obs"][:3], obs["robot_obs"][3:6]
                    turned = target_orn is None or np.abs(wrap(target_orn - orn)).max() < 0.05
                    if target is not None and np.linalg.norm(target - tcp) < tolerance and turned:
                        break
                    rel = expert.action(tcp, orn, target, gripper, target_orn)
                    frame = self.frame(obs)
                    obs, _, _, _ = self.env.step(rel)
                    robot = self.env.robot
                    frame["rel_actions"] = rel
                    frame["actions"] = np.concatenate([robot.target_pos, robot.target_orn, [gripper]])
                    frames.append(frame)
            if len(frames) == start_frame:
                break
            done = sorted(self.oracle.get_task_info(start_info, self.env.get_info()))
            accepted = done == [task]
            segments.append({"task": task, "start": start_frame, "end": len(frames) - 1, "oracle": done, "accepted": accepted})
            if not accepted:
                break
            previous = task
        meta = {"scene": self.scene, "seed": seed, "condition": condition, "calvin_env_commit": self.calvin_env_commit}
        return frames, segments, meta


def stack(frames):
    return {k: np.stack([f[k] for f in frames]).astype(FRAME_KEYS[k][1]) if frames else np.zeros((0, *FRAME_KEYS[k][0]), FRAME_KEYS[k][1]) for k in FRAME_KEYS}


_RECORDER = None


def _worker_init(args):
    global _RECORDER
    _RECORDER = Recorder(args["calvin_root"], args["calvin_env_root"], args["scene"], args["egl"], args["tasks"], args["noise"])


def _worker_chain(job):
    seed, length = job
    frames, segments, meta = _RECORDER.chain(seed, length)
    return stack(frames), segments, meta


def chain_seed(seed, scene, k):
    """The seed of chain k: the same chains whatever the number of workers or restarts."""
    return int(np.random.SeedSequence([seed, ord(scene), k]).generate_state(1)[0])


def print_stats(stats, file=sys.stderr):
    print("expert success per task (kept / attempted, judged by CALVIN's oracle):", file=file)
    for task in sorted(stats):
        kept, rejected = stats[task]["kept"], stats[task]["rejected"]
        print(f"  {task:20s} {kept:5d} / {kept + rejected:5d}  {100 * kept / max(kept + rejected, 1):5.1f}%", file=file)


def cmd_collect(args):
    import multiprocessing as mp

    writer = SplitWriter(args.out, load_phrasings(Path(args.calvin_root).expanduser() / "calvin_models/conf/annotations/new_playtable.yaml"), seed=args.seed)
    first_chain = writer.state["chains"]
    if not same_config(writer.state.get("config"), vars_config(args)):
        raise CollectError(f"{writer.state_path}: field `config` is {writer.state['config']}: this folder was collected with other settings ({vars_config(args)})")
    writer.state["config"] = vars_config(args)
    todo = range(first_chain, args.chains)
    if first_chain:
        print(f"{args.out}: {first_chain} chains there, going on at episode {writer.next_id}", file=sys.stderr)
    init = {k: getattr(args, k) for k in ("calvin_root", "calvin_env_root", "scene", "egl", "noise")}
    init["tasks"] = task_list(args.tasks)
    jobs = [(chain_seed(args.seed, args.scene, k), args.chain_length) for k in todo]
    start = time.time()
    if args.workers > 1:
        pool = mp.get_context("fork").Pool(args.workers, _worker_init, (init,))
        results = pool.imap(_worker_chain, jobs)
    else:
        _worker_init(init)
        results = map(_worker_chain, jobs)
    for i, (frames, segments, meta) in enumerate(results):
        if args.keep_recordings:
            save_recording(Path(args.keep_recordings) / f"chain_{first_chain + i:05d}.npz", [{k: frames[k][t] for k in FRAME_KEYS} for t in range(len(frames["actions"]))], segments, meta)
        first, last, kept = writer.append(frames, segments)
        done = i + 1
        rate = (time.time() - start) / done
        print(f"chain {first_chain + done}/{args.chains}: {len(kept)} tasks, frames {first}..{last} | {writer.next_id} frames, {len(writer.indx)} segments | ETA {rate * (len(jobs) - done) / 60:.1f} min", file=sys.stderr)
    if args.workers > 1:
        pool.close()
        pool.join()
    print_stats(writer.state["stats"])


def vars_config(args):
    """The settings a folder's chains depend on; `tasks` as the list it names, so a folder
    never takes chains of another task set under the same name."""
    return {"scene": args.scene, "seed": args.seed, "chain_length": args.chain_length, "noise": args.noise, "tasks": task_list(args.tasks)}


def same_config(stored, config):
    """Whether a folder's stored settings are `config` (a task set stored by name is compared
    as the list it names)."""
    if stored is None:
        return True
    if isinstance(stored.get("tasks"), str):
        stored = dict(stored, tasks=task_list(stored["tasks"]))
    return stored == config


def cmd_record(args):
    rec = Recorder(args.calvin_root, args.calvin_env_root, args.scene, args.egl, task_list(args.tasks), args.noise)
    frames, segments, meta = rec.chain(chain_seed(args.seed, args.scene, 0), args.chain_length)
    if args.max_steps:
        # a short recording (the CI fixture): the accepted attempts that end before
        # --max-steps, and a rejected one cut there (the writer drops its frames anyway)
        short = []
        for s in segments:
            if s["accepted"] and s["end"] < args.max_steps:
                short.append(s)
            elif not s["accepted"] and s["start"] < args.max_steps:
                short.append(dict(s, end=min(s["end"], args.max_steps - 1), cut_from=s["end"]))
            else:
                break
        segments = short
        frames = frames[: segments[-1]["end"] + 1] if segments else []
    save_recording(args.out, frames, segments, meta)
    print(f"{args.out}: {len(frames)} steps, attempts: {[(s['task'], s['accepted']) for s in segments]}", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write", help="write recordings as a CALVIN split folder (numpy only)")
    w.add_argument("recordings", nargs="+")
    w.add_argument("--out", required=True)
    w.add_argument("--annotations", required=True, help="CALVIN's training phrasings (calvin_models/conf/annotations/new_playtable.yaml)")
    w.add_argument("--seed", type=int, default=0, help="seed of the phrasing choice")
    for name, helptext in (("collect", "record chains in calvin_env and append them to a split folder (resumable)"), ("record", "record one chain to a recording file")):
        c = sub.add_parser(name, help=helptext)
        c.add_argument("--calvin-root", default=os.environ.get("CALVIN_ROOT"), help="mees/calvin checkout (default $CALVIN_ROOT)")
        c.add_argument("--calvin-env-root", default=None, help="mees/calvin_env checkout (default: the installed calvin_env)")
        c.add_argument("--scene", default="D", choices=list("ABCD"))
        c.add_argument("--seed", type=int, default=0)
        c.add_argument("--chain-length", type=int, default=6, help="tasks per chain of play")
        c.add_argument("--noise", type=float, default=0.004, help="way-point noise (m)")
        c.add_argument("--egl", action="store_true", help="render with EGL (closer to the dataset's OpenGL frames, slower on a CPU)")
        c.add_argument("--out", required=True)
        c.add_argument("--tasks", default="articulated", help="`articulated` (the 8 of the slider, drawer, button and switch), `all` (also the block tasks) or a comma-separated task list")
        if name == "collect":
            c.add_argument("--chains", type=int, required=True, help="chains in the folder when done")
            c.add_argument("--workers", type=int, default=1, help="env processes (one per core)")
            c.add_argument("--keep-recordings", default=None, help="also save each chain as a recording in this folder")
        else:
            c.add_argument("--max-steps", type=int, default=0, help="keep only the segments that end before this step")
    args = ap.parse_args()
    try:
        if args.cmd != "write":
            task_list(args.tasks)
        if args.cmd == "write":
            cmd_write(args)
        elif not args.calvin_root:
            ap.error("set CALVIN_ROOT or pass --calvin-root")
        elif args.cmd == "collect":
            cmd_collect(args)
        else:
            cmd_record(args)
    except CollectError as e:
        print(f"calvin_collect: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
