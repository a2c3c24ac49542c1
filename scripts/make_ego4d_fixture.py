"""A 2-clip Ego4D-style clip folder for gr1-data's tests: manifest.jsonl plus frames 1/3 s
apart (PNG, 64 x 48), and a miniature narration.json in Ego4D's layout.

    /tmp/tv/bin/pip install numpy pillow
    /tmp/tv/bin/python scripts/make_ego4d_fixture.py tests/fixtures/ego4d
"""
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image

root = Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/ego4d")
clips = [
    ("vid_a_00000", "vid_a", 10.0, "C picks up a cup", 10),
    ("vid_b_00003", "vid_b", 42.5, "C opens the drawer", 7),
]
lines = []
for cid, src, start, text, n in clips:
    d = root / "frames" / cid
    d.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        y, x = np.mgrid[0:48, 0:64]
        img = np.stack([(x * 4 + i * 9) % 256, (y * 5) % 256, np.full_like(x, (i * 25) % 256)], -1).astype(np.uint8)
        Image.fromarray(img).save(d / f"{i:06d}.png")
    lines.append(json.dumps({"clip_id": cid, "source": src, "start_sec": start, "end_sec": start + 3.0,
                             "narration": text, "frames_dir": f"frames/{cid}", "fps": 3.0}))
(root / "manifest.jsonl").write_text("\n".join(lines) + "\n")
narr = {
    "vid_a": {"narration_pass_1": {"narrations": [
        {"timestamp_sec": 11.5, "timestamp_frame": 345, "narration_text": "#C C picks up a cup", "annotation_uid": "u1"},
        {"timestamp_sec": 20.0, "timestamp_frame": 600, "narration_text": "#C C puts the cup down #unsure", "annotation_uid": "u2"}]}},
    "vid_b": {"narration_pass_2": {"narrations": [
        {"timestamp_sec": 44.0, "timestamp_frame": 1320, "narration_text": "#C C opens the drawer", "annotation_uid": "u3"}]}},
}
(root / "narration.json").write_text(json.dumps(narr, indent=1))
print("wrote", root)
