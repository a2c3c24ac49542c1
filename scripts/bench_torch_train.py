"""PyTorch side of `gr1 bench train`: GR-1's fine-tuning step (forward + backward + AdamW) at the
official configuration, written for this project from the GR-1 specification it follows (no official
code), to run beside gr1 on the same machine at the same time.

    python3 -m venv /tmp/tv && /tmp/tv/bin/pip install torch numpy
    /tmp/tv/bin/python scripts/bench_torch_train.py --batch 4 --repeats 2
    gr1 bench train --preset calvin --batch 4 --repeats 2

The machines here change speed by a third within minutes, so a ratio is only meaningful between
runs that follow each other; alternate the two programs and compare neighbours (docs/PERFORMANCE.md).

What it builds (random initialisation, f32, the model in training mode, dropout 0.1): CLIP ViT-B/32's
text transformer and the MAE ViT-B/16 encoder, both frozen; the perceiver resampler (3 layers, 4
heads of 128, 9 latents); GR-1's embeddings, `embed_ln` and the 43-token layout per timestep; the
12-layer GPT-2 trunk (384 wide, 12 heads, ReLU MLP, no position embedding) with the causal mask and
the key mask that hides the [ACT]/[OBS] query tokens; the action head; the video decoder (2 blocks, 16
heads) for both cameras. Loss: Smooth-L1 (arm) + BCE on the logit (gripper) + MSE on the normalised
patches of the frame 3 steps ahead, both cameras. It prints the trainable parameter count
(45,988,039, GR-1's), the median step and the process's peak RSS.
"""
import argparse
import math
import resource
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


class VitBlock(nn.Module):
    """timm's pre-norm block: the MAE encoder's (eps 1e-6) and the video decoder's (eps 1e-5)."""

    def __init__(self, dim, heads, eps):
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(dim, eps=eps), nn.LayerNorm(dim, eps=eps)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.fc1, self.fc2 = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x):
        b, n, c = x.shape
        q, k, v = self.qkv(self.norm1(x)).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        a = ((q @ k.transpose(-2, -1)) * (c // self.heads) ** -0.5).softmax(-1) @ v
        x = x + self.proj(a.transpose(1, 2).reshape(b, n, c))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class Mae(nn.Module):
    """MAE ViT-B/16 encoder: CLS and the 196 patch tokens after the final norm."""

    def __init__(self, dim=768, depth=12, heads=12):
        super().__init__()
        self.patch = nn.Conv2d(3, dim, 16, 16)
        self.cls = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos = nn.Parameter(torch.zeros(1, 197, dim))
        self.blocks = nn.ModuleList([VitBlock(dim, heads, 1e-6) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, img):
        x = self.patch(img).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls.expand(x.shape[0], -1, -1), x], 1) + self.pos
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)
        return x[:, 0], x[:, 1:]


class ClipText(nn.Module):
    """CLIP ViT-B/32's text transformer: 12 layers of 512, 8 heads, QuickGELU, causal."""

    def __init__(self, width=512, layers=12, heads=8, ctx=77, vocab=49408):
        super().__init__()
        self.tok = nn.Embedding(vocab, width)
        self.pos = nn.Parameter(torch.zeros(ctx, width))
        self.layers = nn.ModuleList(
            [nn.TransformerEncoderLayer(width, heads, 4 * width, 0.0, lambda x: x * torch.sigmoid(1.702 * x),
                                        batch_first=True, norm_first=True) for _ in range(layers)])
        self.ln = nn.LayerNorm(width)
        self.proj = nn.Parameter(torch.randn(width, width) * width ** -0.5)
        self.register_buffer("mask", torch.full((ctx, ctx), float("-inf")).triu(1))

    def forward(self, ids):
        x = self.tok(ids) + self.pos
        for layer in self.layers:
            x = layer(x, src_mask=self.mask)
        x = self.ln(x)
        return x[torch.arange(x.shape[0]), ids.argmax(-1)] @ self.proj


class PerceiverLayer(nn.Module):
    def __init__(self, dim=768, heads=4, dim_head=128):
        super().__init__()
        self.heads, inner = heads, heads * dim_head
        self.norm_media, self.norm_latents = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_kv = nn.Linear(dim, 2 * inner, bias=False)
        self.to_out = nn.Linear(inner, dim, bias=False)
        self.ff = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 4 * dim, bias=False), nn.GELU(),
                                nn.Linear(4 * dim, dim, bias=False))

    def forward(self, x, lat):
        x, l_ = self.norm_media(x), self.norm_latents(lat)
        b, h = x.shape[0], self.heads
        q = self.to_q(l_)
        k, v = self.to_kv(torch.cat([x, l_], 1)).chunk(2, -1)
        q, k, v = (t.reshape(b, t.shape[1], h, -1).transpose(1, 2) for t in (q, k, v))
        a = ((q * q.shape[-1] ** -0.5) @ k.transpose(-2, -1)).softmax(-1) @ v
        lat = self.to_out(a.transpose(1, 2).reshape(b, -1, h * q.shape[-1])) + lat
        return self.ff(lat) + lat


class Resampler(nn.Module):
    def __init__(self, dim=768, depth=3, latents=9):
        super().__init__()
        self.latents = nn.Parameter(torch.randn(latents, dim))
        self.media_pos = nn.Parameter(torch.randn(1, 1, dim))
        self.layers = nn.ModuleList([PerceiverLayer(dim) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)

    def forward(self, x):
        x = x + self.media_pos
        lat = self.latents.expand(x.shape[0], -1, -1)
        for layer in self.layers:
            lat = layer(x, lat)
        return self.norm(lat)


class GptBlock(nn.Module):
    """GPT-2's pre-norm block (Conv1D weights as Linear), ReLU MLP, dropout 0.1."""

    def __init__(self, dim=384, heads=12, p=0.1):
        super().__init__()
        self.heads, self.p = heads, p
        self.ln_1, self.ln_2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.c_attn, self.c_proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.c_fc, self.mlp_proj = nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)

    def forward(self, x, bias):
        b, n, c = x.shape
        q, k, v = self.c_attn(self.ln_1(x)).reshape(b, n, 3, self.heads, c // self.heads).permute(2, 0, 3, 1, 4)
        w = (q @ k.transpose(-2, -1)) / math.sqrt(c // self.heads) + bias
        a = F.dropout(w.softmax(-1), self.p, self.training) @ v
        x = x + F.dropout(self.c_proj(a.transpose(1, 2).reshape(b, n, c)), self.p, self.training)
        return x + F.dropout(self.mlp_proj(F.relu(self.c_fc(self.ln_2(x)))), self.p, self.training)


def sincos_2d(dim=384, grid=14):
    omega = 1.0 / 10000 ** (torch.arange(dim // 4, dtype=torch.float64) / (dim / 4))
    p = torch.arange(grid, dtype=torch.float64)
    e = lambda t: torch.cat([torch.sin(t[:, None] * omega), torch.cos(t[:, None] * omega)], 1)
    rows, cols = torch.meshgrid(p, p, indexing="ij")
    return torch.cat([e(cols.flatten()), e(rows.flatten())], 1).float()


class Gr1(nn.Module):
    def __init__(self, h=384, l=10, layers=12, latents=9):
        super().__init__()
        self.h, self.l, self.nl = h, l, latents
        self.clip, self.mae = ClipText(), Mae()
        for p in list(self.clip.parameters()) + list(self.mae.parameters()):
            p.requires_grad = False
        self.resampler = Resampler(latents=latents)
        self.embed_arm_state, self.embed_gripper_state = nn.Linear(6, h), nn.Linear(2, h)
        self.embed_state, self.embed_timestep = nn.Linear(2 * h, h), nn.Embedding(l, h)
        self.embed_lang = nn.Linear(512, h)
        self.embed_img, self.embed_hand_img = nn.Linear(768, h), nn.Linear(768, h)
        self.embed_patch, self.embed_hand_patch = nn.Linear(768, h), nn.Linear(768, h)
        self.embed_ln = nn.LayerNorm(h)
        self.action_queries = nn.Embedding(1, h)
        self.obs_queries, self.obs_hand_queries = nn.Embedding(latents + 1, h), nn.Embedding(latents + 1, h)
        self.wte = nn.Embedding(1, h)  # GPT-2's unused token embedding, trainable in GR-1
        self.blocks = nn.ModuleList([GptBlock(h) for _ in range(layers)])
        self.ln_f = nn.LayerNorm(h)
        self.pred_act_mlps = nn.Sequential(nn.Linear(h, h // 2), nn.Linear(h // 2, h // 2))
        self.pred_arm_act, self.pred_gripper_act = nn.Linear(h // 2, 6), nn.Linear(h // 2, 1)
        self.decoder_embed = nn.Linear(h, h)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, h))
        self.decoder_blocks = nn.ModuleList([VitBlock(h, 16, 1e-5) for _ in range(2)])
        self.decoder_norm, self.decoder_pred = nn.LayerNorm(h), nn.Linear(h, 768)
        self.register_buffer("decoder_pos_embed", sincos_2d(h))

    def encode(self, img):
        cls, patches = self.mae(img.flatten(0, 1))
        b = img.shape[0]
        return cls.reshape(b, self.l, 768), self.resampler(patches).reshape(b, self.l, self.nl, 768)

    def decode(self, x):
        b = x.shape[0]
        y = torch.cat([self.decoder_embed(x).flatten(0, 1),
                       (self.mask_token + self.decoder_pos_embed).expand(b * self.l, -1, -1)], 1)
        for blk in self.decoder_blocks:
            y = blk(y)
        return self.decoder_pred(self.decoder_norm(y))[:, self.nl + 1:].reshape(b, self.l, 196, 768)

    def forward(self, rgb, hand, arm, gripper, ids, mask):
        b, l, h, t = rgb.shape[0], self.l, self.h, self.embed_timestep.weight
        state = self.embed_state(torch.cat([self.embed_arm_state(arm), self.embed_gripper_state(gripper)], -1)) + t
        lang = self.clip(ids)
        lang = self.embed_lang(lang / (lang.norm(dim=1, keepdim=True) + 1e-6))[:, None] + t
        cls, patches = self.encode(rgb)
        hcls, hpatches = self.encode(hand)
        q = lambda e, n: e.weight.reshape(1, 1, n, h).expand(b, l, n, h)
        tokens = torch.cat([lang[:, :, None], state[:, :, None], self.embed_patch(patches) + t[:, None],
                            (self.embed_img(cls) + t)[:, :, None], self.embed_hand_patch(hpatches) + t[:, None],
                            (self.embed_hand_img(hcls) + t)[:, :, None], q(self.action_queries, 1),
                            q(self.obs_queries, self.nl + 1), q(self.obs_hand_queries, self.nl + 1)], 2)
        n = tokens.shape[2]
        x = F.dropout(self.embed_ln(tokens.reshape(b, l * n, h)), 0.1, self.training)
        obs = 2 * self.nl + 4  # observation tokens a timestep: lang, state, 2 x (latents + CLS)
        keys = torch.cat([mask[:, :, None].expand(b, l, obs), torch.zeros(b, l, n - obs, device=x.device)],
                         2).reshape(b, 1, 1, l * n)
        causal = torch.ones(l * n, l * n, device=x.device).tril()
        bias = torch.where(causal.bool(), 0.0, -10000.0) + (1 - keys) * -10000.0
        for blk in self.blocks:
            x = blk(x, bias)
        x = self.ln_f(x).reshape(b, l, n, h)
        a = self.pred_act_mlps(x[:, :, obs])
        s = obs + 1
        return (self.pred_arm_act(a), self.pred_gripper_act(a),
                self.decode(x[:, :, s:s + self.nl + 1]), self.decode(x[:, :, s + self.nl + 1:]))


def patch_targets(img):
    """(b, l, 3, 224, 224) -> (b, l, 196, 768) in (py, px, c) order, normalised per patch."""
    b, l = img.shape[:2]
    t = img.reshape(b, l, 3, 14, 16, 14, 16).permute(0, 1, 3, 5, 4, 6, 2).reshape(b, l, 196, 768)
    return (t - t.mean(-1, keepdim=True)) / (t.var(-1, unbiased=True, keepdim=True).sqrt() + 1e-6)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2, help="timed steps after one warm-up")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]")
    ap.add_argument("--autocast", action="store_true", help="bf16 autocast (torch.autocast), as for gr1 --precision bf16")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    cuda = dev.type == "cuda"
    m = Gr1().train().to(dev)
    params = [p for p in m.parameters() if p.requires_grad]
    where = torch.cuda.get_device_name(dev) if cuda else f"{a.threads} threads"
    print(f"torch {torch.__version__}, {where}, {'bf16 autocast' if a.autocast else 'f32'}; "
          f"trainable parameters {sum(p.numel() for p in params):,}")
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01)
    b, l, shift = a.batch, 10, 3
    rgb, hand = torch.randn(b, l, 3, 224, 224), torch.randn(b, l, 3, 224, 224)
    arm, gripper = torch.randn(b, l, 6), F.one_hot(torch.randint(0, 2, (b, l)), 2).float()
    ids = torch.randint(1, 49406, (b, 77))
    ids[:, 12] = 49407
    mask = torch.ones(b, l)
    arm_t, grip_t = torch.randn(b, l, 6), torch.randint(0, 2, (b, l, 1)).float()
    rgb, hand, arm, gripper, ids, mask, arm_t, grip_t = (
        t.to(dev) for t in (rgb, hand, arm, gripper, ids, mask, arm_t, grip_t))
    targets, hand_targets = patch_targets(rgb), patch_targets(hand)

    def step():
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=a.autocast):
            arm_p, grip_p, obs_p, hand_p = m(rgb, hand, arm, gripper, ids, mask)
        arm_p, grip_p, obs_p, hand_p = (t.float() for t in (arm_p, grip_p, obs_p, hand_p))
        loss = (F.smooth_l1_loss(arm_p, arm_t) + F.binary_cross_entropy_with_logits(grip_p, grip_t)
                + F.mse_loss(obs_p[:, :-shift], targets[:, shift:])
                + F.mse_loss(hand_p[:, :-shift], hand_targets[:, shift:]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item()

    times = []
    if cuda:
        torch.cuda.reset_peak_memory_stats(dev)
    for i in range(a.repeats + 1):
        t = time.perf_counter()
        loss = step()  # .item() waits for the device
        times.append(time.perf_counter() - t)
        print(f"step {i}{' (warm-up)' if i == 0 else ''}: {times[-1]:.2f} s, loss {loss:.4f}", flush=True)
    med = statistics.median(times[1:])
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    gpu = f", peak GPU memory {torch.cuda.max_memory_allocated(dev) / 2**30:.2f} GiB" if cuda else ""
    print(f"batch {b}: step {med * 1e3:.0f} ms, {b / med:.3f} samples/s, peak RSS {rss:.2f} GiB{gpu}")


if __name__ == "__main__":
    main()
