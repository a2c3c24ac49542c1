"""A client for `gr1 serve`, speaking openpi's wire format.

It mirrors Physical-Intelligence/openpi's openpi_client: msgpack with numpy arrays packed as
{b"__ndarray__": True, b"data": bytes, b"dtype": str, b"shape": tuple} (binary marker keys),
a metadata frame on connect, one observation dict per request and a reply dict with "actions".
A text frame from the server is an error.

    pip install msgpack numpy websockets
    python3 scripts/gr1_client.py --url ws://127.0.0.1:8000 --check 5

`--check N` sends N deterministic observations (the same ones gr1's Rust tests build) and
prints one JSON line per step with the actions, for comparison with the Rust library.
"""
import argparse
import functools
import json
import sys

import msgpack
import numpy as np
from websockets.sync.client import connect


def pack_array(obj):
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


packb = functools.partial(msgpack.packb, default=pack_array)
unpackb = functools.partial(msgpack.unpackb, object_hook=unpack_array)


class Gr1Client:
    """openpi-style policy client: `infer(obs) -> reply dict`."""

    def __init__(self, url="ws://127.0.0.1:8000", max_size=None):
        self._ws = connect(url, compression=None, max_size=max_size)
        self.metadata = unpackb(self._ws.recv())

    def infer(self, obs):
        self._ws.send(packb(obs))
        reply = self._ws.recv()
        if isinstance(reply, str):
            raise RuntimeError(f"server error: {reply}")
        return unpackb(reply)

    def send_raw(self, data):
        """Sends raw bytes; returns the raw reply (bytes, or str for an error)."""
        self._ws.send(data)
        return self._ws.recv()

    def close(self):
        self._ws.close()


def observation(rgb, wrist, state, prompt, reset=False):
    obs = {
        "observation/image": np.ascontiguousarray(rgb, dtype=np.uint8),
        "observation/state": np.asarray(state, dtype=np.float32),
        "prompt": prompt,
        "reset": reset,
    }
    if wrist is not None:
        obs["observation/wrist_image"] = np.ascontiguousarray(wrist, dtype=np.uint8)
    return obs


def test_frame(side, step, salt):
    """The deterministic frame of gr1's Rust tests."""
    y, x, c = np.meshgrid(np.arange(side), np.arange(side), np.arange(3), indexing="ij")
    return ((7 * y + 3 * x + 11 * c + 13 * step + salt) % 256).astype(np.uint8)


def test_robot_obs(step):
    v = np.sin((np.arange(15) + step) * np.float32(0.37)).astype(np.float32)
    v[14] = 1.0 if (step // 4) % 2 == 0 else -1.0
    return v


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", default="ws://127.0.0.1:8000")
    ap.add_argument("--check", type=int, default=3, help="deterministic steps to send")
    ap.add_argument("--prompt", default="open the drawer")
    ap.add_argument("--salt", type=int, default=0)
    args = ap.parse_args()
    client = Gr1Client(args.url)
    print(json.dumps({"metadata": {k: (v if not isinstance(v, bytes) else v.decode()) for k, v in client.metadata.items()}}))
    for step in range(args.check):
        obs = observation(
            test_frame(200, step, args.salt),
            test_frame(84, step, args.salt + 1),
            test_robot_obs(step),
            args.prompt,
            reset=step == 0,
        )
        reply = client.infer(obs)
        actions = reply["actions"]
        assert isinstance(actions, np.ndarray) and actions.shape == (1, 7) and actions.dtype == np.float32
        print(json.dumps({"step": step, "actions": actions[0].tolist(), "infer_ms": reply["server_timing"]["infer_ms"]}))
    client.close()


if __name__ == "__main__":
    sys.exit(main())
