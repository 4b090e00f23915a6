"""Is the heading in the view? A probe, separate from SLoFT.

The shipped model learns no yaw, not even at the ground-truth cell (its
per-cell yaw-bin cross-entropy stays near chance). This probe asks whether
a frame and the plan around the camera's true position say the heading at
all: a small network sees the 128 px frame and a crop of the preprocessed
plan centred on the camera (half the plan's side across, so the room and
its neighbours; rotated by a random angle so that only the heading
relative to the crop can be learned) and classifies the
heading relative to the crop into 12 bins. The control sees the same frames
and a blank crop: with the random rotation it can do no better than chance.
A check of the pipeline ("marked") draws the true heading into the crop as
a line from its centre: that must be learned at once.

    python -m floorloc_trainer.probe_yaw --steps 800
    python -m floorloc_trainer.probe_yaw --steps 800 --modes crop --open-m 3   # views that look into the room

Reads the training and validation pools that `train` cached (.cache/).
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import config as configs
from .data import frames_to_tensor
from .model import conv_bn
from .train import load_or_build_geometry, load_or_build_pool

BINS = 12
CROP_PX = 96  # preprocessed plan pixels across the crop (half the 192 px plan)
CROP_SIDE = 64  # samples across the crop


def crops(plans: torch.Tensor, xy: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """plans [B,3,S,S], xy [B,2] preprocessed pixels, phi [B] radians ->
    [B,3,CROP_SIDE,CROP_SIDE]: crop pixel (u, v) (normalised, y down) reads
    the plan at xy + half * R(phi) (u, v), R rotating x towards y. A plan
    direction of yaw t then points along crop yaw t + phi."""
    s = plans.shape[-1]
    c = xy * (2.0 / s) - 1.0  # align_corners=False: pixel edges at integers
    half = CROP_PX / s
    cos, sin = torch.cos(phi) * half, torch.sin(phi) * half
    theta = torch.stack([torch.stack([cos, -sin, c[:, 0]], 1), torch.stack([sin, cos, c[:, 1]], 1)], 1)
    grid = F.affine_grid(theta, [len(xy), 3, CROP_SIDE, CROP_SIDE], align_corners=False)
    return F.grid_sample(plans, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


class Probe(nn.Module):
    def __init__(self):
        super().__init__()
        self.view = nn.Sequential(conv_bn(3, 24, 2), conv_bn(24, 48, 2), conv_bn(48, 64, 2), conv_bn(64, 64, 2),
                                  nn.Flatten(), nn.Linear(64 * 8 * 8, 256), nn.ReLU())
        self.plan = nn.Sequential(conv_bn(3, 24, 2), conv_bn(24, 48, 2), conv_bn(48, 64, 2))  # 64 -> 8x8
        self.film = nn.Linear(256, 128)
        self.head = nn.Sequential(conv_bn(64, 64), nn.Flatten(), nn.Linear(64 * 8 * 8, 256), nn.ReLU(),
                                  nn.Linear(256, BINS))

    def forward(self, frames: torch.Tensor, crop: torch.Tensor) -> torch.Tensor:
        v = self.view(frames)
        g, b = self.film(v).chunk(2, dim=1)
        p = self.plan(crop) * (1.0 + g[:, :, None, None]) + b[:, :, None, None]
        return self.head(p)


class Samples:
    def __init__(self, pool, cfg, seed: int, keep: np.ndarray | None = None):
        """keep [floors, walks, frames]: the frames to draw from (all if None)."""
        self.pool, self.cfg = pool, cfg
        self.rng = np.random.default_rng(seed)
        self.plans = torch.from_numpy(np.stack([fs.plan for fs in pool]))
        shape = (len(pool), *pool[0].xy.shape[:2])
        self.frames = np.argwhere(np.ones(shape, bool) if keep is None else keep)  # [n, (floor, walk, frame)]

    def batch(self, n: int, mode: str):
        rng, cfg = self.rng, self.cfg
        picked = self.frames[rng.integers(0, len(self.frames), n)]
        f = picked[:, 0]
        frames, xy, yaw = [], [], []
        for i, w, t in picked:
            fs = self.pool[i]
            frames.append(fs.frames[w, t])
            xy.append(fs.xy[w, t])
            yaw.append(fs.yaw[w, t])
        phi = torch.from_numpy(rng.uniform(0, 2 * math.pi, n)).float()
        crop = crops(self.plans[f], torch.from_numpy(np.stack(xy)).float(), phi)
        rel = (torch.from_numpy(np.asarray(yaw, np.float32)) + phi) % (2 * math.pi)
        if mode == "blank":
            crop = torch.zeros_like(crop)
        elif mode == "marked":  # crop yaw t points along crop pixels (cos t, -sin t) from the centre
            r = torch.arange(4, CROP_SIDE // 2 - 2, dtype=torch.float32)
            u = (CROP_SIDE / 2 + r[None] * torch.cos(rel)[:, None]).long().clamp(0, CROP_SIDE - 1)
            v = (CROP_SIDE / 2 - r[None] * torch.sin(rel)[:, None]).long().clamp(0, CROP_SIDE - 1)
            crop[torch.arange(n)[:, None], 0, v, u] = 3.0
        label = torch.round(rel / (2 * math.pi / BINS)).long() % BINS
        return frames_to_tensor(np.stack(frames), cfg.image.size, cfg.mean, cfg.std), crop, label


def run(train: Samples, val: Samples, steps: int, mode: str, seed: int) -> dict:
    torch.manual_seed(seed)
    net = Probe()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=1e-3, total_steps=steps, pct_start=0.1)
    vb = [val.batch(128, mode) for _ in range(4)]
    t0 = time.time()
    for step in range(1, steps + 1):
        net.train()
        x, c, y = train.batch(64, mode)
        loss = F.cross_entropy(net(x, c), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 200 == 0 or step == steps:
            net.eval()
            with torch.no_grad():
                logits = [(net(x, c), y) for x, c, y in vb]
            ce = float(np.mean([F.cross_entropy(lg, y).item() for lg, y in logits]))
            err = torch.cat([(lg.argmax(1) - y) % BINS for lg, y in logits])
            acc = float((err == 0).float().mean())
            near = float(((err <= 1) | (err == BINS - 1)).float().mean())
            print(f"{mode:6s} step {step}: train CE {loss.item():.3f}, val CE {ce:.3f} "
                  f"(chance {math.log(BINS):.3f}), bin {acc:.1%}, within one bin {near:.1%} "
                  f"({time.time() - t0:.0f} s)", flush=True)
    return {"val_ce": ce, "bin": acc, "within_one_bin": near}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--floors", type=int, default=800)
    ap.add_argument("--cache", default=".cache")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--modes", default="crop,blank,marked", help="which inputs to run, in order")
    ap.add_argument("--open-m", type=float, default=0.0,
                    help="only frames whose longest geometric ray (+-20 deg) reaches this far (m); validated "
                         "on the last 100 training floors, held out (needs the geometry cache of tiny-geo)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = configs.get("tiny")
    cache = Path(args.cache) if args.cache else None
    pool = load_or_build_pool("train", args.floors, cfg, 4, cache)
    if args.open_m > 0:
        geo = load_or_build_geometry("train", args.floors, 4, pool, configs.get("tiny-geo"), cache)
        keep = np.exp(np.stack(geo["view_depth"])).max(-1) >= args.open_m  # [floors, walks, frames]
        print(f"frames with a ray reaching {args.open_m} m: {keep.mean():.1%}")
        train = Samples(pool[:-100], cfg, args.seed, keep[:-100])
        val = Samples(pool[-100:], cfg, args.seed + 1, keep[-100:])
    else:
        train = Samples(pool, cfg, args.seed)
        val = Samples(load_or_build_pool("val", 60, cfg, 1, cache), cfg, args.seed + 1)
    for mode in args.modes.split(","):
        run(train, val, args.steps, mode, args.seed)


if __name__ == "__main__":
    main()
