"""A tiny dataset in the real CALVIN layout, for gr1-data's tests.

It writes what a `task_D_D` / `calvin_debug_dataset` folder holds, with the same file names,
keys, shapes and dtypes (mees/calvin dataset/README.md; calvin_env datarenderer.save_step):
`training/` and `validation/`, one `episode_%07d.npz` per frame written with
`np.savez_compressed` (validation's last episode with plain `np.savez`, as some fix-up scripts
do), `ep_start_end_ids.npy` (inclusive ends), `ep_lens.npy`, and
`lang_annotations/auto_lang_ann.npy`: `np.save` of the annotation dict, a 0-d object array
whose payload is a pickle. Images are smooth random patterns so that resizing is exercised.

    /tmp/tv/bin/pip install numpy
    /tmp/tv/bin/python scripts/make_calvin_fixture.py tests/fixtures/calvin
"""
import sys
from pathlib import Path

import numpy as np

TASKS = ["open_drawer", "move_slider_left", "turn_on_led", "lift_red_block_table"]
PHRASES = {
    "open_drawer": "open the drawer",
    "move_slider_left": "push the sliding door to the left side",
    "turn_on_led": "turn on the led light",
    "lift_red_block_table": "lift the red block from the table",
}


def frame(rng, idx):
    y, x = np.mgrid[0:200, 0:200]
    static = np.stack([(x + idx * 3) % 256, (y * 2 + idx) % 256, (x + y + rng.integers(0, 40)) % 256], -1)
    yg, xg = np.mgrid[0:84, 0:84]
    gripper = np.stack([(xg * 3) % 256, (yg + idx * 5) % 256, np.full_like(xg, idx % 256)], -1)
    robot_obs = rng.normal(size=15).astype(np.float32)
    robot_obs[14] = 1.0 if (idx // 7) % 2 == 0 else -1.0
    rel = np.clip(rng.normal(scale=0.5, size=7), -1, 1).astype(np.float32)
    rel[6] = robot_obs[14]
    return {
        "actions": rng.normal(size=7).astype(np.float32),
        "rel_actions": rel,
        "robot_obs": robot_obs,
        "scene_obs": rng.normal(size=24).astype(np.float32),
        "rgb_static": static.astype(np.uint8),
        "rgb_gripper": gripper.astype(np.uint8),
        # Unused by GR-1; smooth so that the committed fixture stays small.
        "rgb_tactile": np.zeros((160, 120, 6), dtype=np.uint8),
        "depth_static": ((x + y) / 400.0).astype(np.float32),
        "depth_gripper": ((xg + yg) / 168.0).astype(np.float32),
        "depth_tactile": np.zeros((160, 120, 2), dtype=np.float32),
    }


def split(root, name, episodes, start, seed):
    d = root / name
    (d / "lang_annotations").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    ids, idx = [], start
    for e, length in enumerate(episodes):
        ids.append((idx, idx + length - 1))
        for _ in range(length):
            save = np.savez if (name == "validation" and e == len(episodes) - 1) else np.savez_compressed
            save(d / f"episode_{idx:07d}.npz", **frame(rng, idx))
            idx += 1
    np.save(d / "ep_start_end_ids.npy", np.array(ids, dtype=np.int64))
    np.save(d / "ep_lens.npy", np.array(episodes, dtype=np.int64))
    # Annotated segments: a few per episode, not covering every frame.
    indx, ann, task = [], [], []
    for e, (s, t) in enumerate(ids):
        for k in range(2):
            a = s + k * 6
            b = min(a + 8, t)
            if b - a >= 3:
                name_ = TASKS[(e * 2 + k) % len(TASKS)]
                indx.append((np.int64(a), np.int64(b)))
                ann.append(PHRASES[name_])
                task.append(name_)
    lang = {
        "info": {"episodes": [], "indx": indx},
        "language": {"ann": ann, "task": task, "emb": rng.normal(size=(len(ann), 1, 384)).astype(np.float32)},
    }
    np.save(d / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)


def main():
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/calvin")
    split(root, "training", [14, 9, 17], 0, 0)
    split(root, "validation", [12, 4], 1000, 1)
    print("numpy", np.__version__, "->", root)


if __name__ == "__main__":
    main()
