"""The kernel table of `gr1 bench kernels`, measured with PyTorch on the same shapes.

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch numpy
    /tmp/tv/bin/python scripts/bench_torch_kernels.py --threads 2 --repeats 7

Medians of `repeats` runs after one warm-up, milliseconds. The ViT-B/16 encoder is the timm-style
block stack of bench_torch_train.py, with zero-initialised weights like gr1's benchmark.
"""
import argparse
import statistics
import time

import torch

from bench_torch_train import VitBlock


def timed(name, f, repeats):
    f()
    s = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        s.append((time.perf_counter() - t) * 1e3)
    print(f"{name:55} {statistics.median(s):10.2f}", flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    r = a.repeats
    print(f"torch {torch.__version__}, {a.threads} threads, medians of {r}, ms")
    with torch.no_grad():
        m = torch.randn(2048, 2048)
        timed("f32 matmul 2048^3", lambda: m @ m, r)
        x = torch.randn(1970, 768)
        for name, n in [("linear 1970x768 -> 2304 (qkv)", 2304), ("linear 1970x768 -> 3072 (fc1)", 3072)]:
            lin = torch.nn.Linear(768, n)
            timed(name, lambda: lin(x), r)
        x3 = torch.randn(1970, 3072)
        fc2 = torch.nn.Linear(3072, 768)
        timed("linear 1970x3072 -> 768 (fc2)", lambda: fc2(x3), r)
        q, k, v = (torch.randn(10, 12, 197, 64) for _ in range(3))
        timed("attention (10, 12, 197, 64), softmax(q k^T) v", lambda: ((q @ k.transpose(-2, -1)) * 0.125).softmax(-1) @ v, r)
        timed("attention, F.scaled_dot_product_attention", lambda: torch.nn.functional.scaled_dot_product_attention(q, k, v), r)
        s = torch.randn(10, 12, 197, 197)
        timed("softmax over the last dim (10, 12, 197, 197)", lambda: s.softmax(-1), r)
        ln = torch.nn.LayerNorm(768, eps=1e-6)
        timed("LayerNorm (1970 x 768)", lambda: ln(x), r)
        timed("GELU (erf), 1970 x 3072", lambda: torch.nn.functional.gelu(x3), r)
        mb = m.bfloat16()
        timed("bf16 matmul 2048^3", lambda: mb @ mb, r)
        blocks = torch.nn.Sequential(*[VitBlock(768, 12, 1e-6) for _ in range(12)]).eval()
        for p in blocks.parameters():
            torch.nn.init.zeros_(p)
        img = torch.randn(10, 197, 768)
        timed("whole MAE ViT-B/16 encoder (blocks), 10 images", lambda: blocks(img), r)
        bb = blocks.bfloat16()
        timed("whole MAE ViT-B/16 encoder, bf16", lambda: bb(img.bfloat16()), r)


if __name__ == "__main__":
    main()
