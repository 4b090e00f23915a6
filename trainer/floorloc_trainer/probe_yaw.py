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

With `--bundle`, the probe reads what that bundle's frozen encoders make of
the same frames and plans instead of the pixels (`--view tokens`: the 16x16
image tokens; `--plan tokens`: the crop is cut from the 48x48 floorplan
tokens): does the heading survive the encoders the fusion stage is given?

    python -m floorloc_trainer.probe_yaw --bundle ../models/sloft-tiny --floors 3200 --walks 2 \
        --modes crop --view tokens --plan tokens

Reads the training and validation pools that `train` cached (.cache/), and
with `--bundle` the token caches of `retrain_fusion` / `retrain_aggregator`.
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
TOKEN_SIDE = 16  # samples across a crop of the floorplan tokens (24 token cells across for tiny)
DENSE_SIDE = 24  # --head dense: one sample per token cell, 24 across


def crops(plans: torch.Tensor, xy: torch.Tensor, phi: torch.Tensor, size: int | None = None,
          side: int = CROP_SIDE) -> torch.Tensor:
    """plans [B,C,S,S] (pixels, or a token grid covering the same plan),
    xy [B,2] preprocessed pixels of a size-px plan (default S), phi [B] radians ->
    [B,C,side,side]: crop pixel (u, v) (normalised, y down) reads
    the plan at xy + half * R(phi) (u, v), R rotating x towards y. A plan
    direction of yaw t then points along crop yaw t + phi."""
    s = size or plans.shape[-1]
    c = xy * (2.0 / s) - 1.0  # align_corners=False: pixel edges at integers
    half = CROP_PX / s
    cos, sin = torch.cos(phi) * half, torch.sin(phi) * half
    theta = torch.stack([torch.stack([cos, -sin, c[:, 0]], 1), torch.stack([sin, cos, c[:, 1]], 1)], 1)
    grid = F.affine_grid(theta, [len(xy), plans.shape[1], side, side], align_corners=False)
    return F.grid_sample(plans, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def token_grid(tokens: torch.Tensor) -> torch.Tensor:
    """[B, g*g, C] tokens -> [B, C, g, g] (row-major cells)."""
    b, k, c = tokens.shape
    g = int(round(math.sqrt(k)))
    return tokens.transpose(1, 2).reshape(b, c, g, g)


class Probe(nn.Module):
    def __init__(self, view: str = "frames", plan: str = "pixels", dim: int = 96, head: str = "window"):
        super().__init__()
        self.dense = head == "dense"
        if view == "frames":  # 128 px -> 8x8
            self.view = nn.Sequential(conv_bn(3, 24, 2), conv_bn(24, 48, 2), conv_bn(48, 64, 2), conv_bn(64, 64, 2),
                                      nn.Flatten(), nn.Linear(64 * 8 * 8, 256), nn.ReLU())
        else:  # the image encoder's 16x16 tokens -> 8x8, the same head
            self.view = nn.Sequential(conv_bn(dim, 64, 2), nn.Flatten(), nn.Linear(64 * 8 * 8, 256), nn.ReLU())
        if plan == "pixels":  # CROP_SIDE 64 samples -> 8x8
            self.plan = nn.Sequential(conv_bn(3, 24, 2), conv_bn(24, 48, 2), conv_bn(48, 64, 2))
        else:  # TOKEN_SIDE 16 samples of the token grid -> 8x8
            self.plan = nn.Sequential(conv_bn(dim, 64, 2))
        self.film = nn.Linear(256, 128)
        self.head = nn.Sequential(conv_bn(64, 64), nn.Flatten(), nn.Linear(64 * 8 * 8, 256), nn.ReLU(),
                                  nn.Linear(256, BINS))
        if self.dense:  # model.HeadingHead's shape: a crop of DENSE_SIDE token cells -> half, 32 wide
            self.plan = conv_bn(dim, 32, 2)
            self.film = nn.Linear(256, 64)
            self.head = nn.Sequential(conv_bn(32, 32, dilation=1), conv_bn(32, 32, dilation=2),
                                      conv_bn(32, 32, dilation=4), nn.Conv2d(32, BINS, 1))

    def forward(self, frames: torch.Tensor, crop: torch.Tensor) -> torch.Tensor:
        v = self.view(frames)
        g, b = self.film(v).chunk(2, dim=1)
        p = self.plan(crop) * (1.0 + g[:, :, None, None]) + b[:, :, None, None]
        if self.dense:  # the logits of the 2x2 cells around the crop's centre
            h = self.head(p)
            c = h.shape[-1] // 2
            return h[:, :, c - 1:c + 1, c - 1:c + 1].mean(dim=(2, 3))
        return self.head(p)


class Samples:
    def __init__(self, pool, cfg, seed: int, keep: np.ndarray | None = None, tokens=None, view: str = "frames",
                 plan: str = "pixels", head: str = "window", jitter: float = 0.0, rotate: bool = True):
        """keep [floors, walks, frames]: the frames to draw from (all if None).
        tokens: (plan tokens [F, g*g, C], frame tokens [F, W, T, K, C]) of
        the pool through a bundle's encoders, read where view / plan say."""
        self.pool, self.cfg = pool, cfg
        self.rng = np.random.default_rng(seed)
        self.view, self.plan, self.head, self.jitter, self.rotate = view, plan, head, jitter, float(rotate)
        self.tokens = tokens
        self.size = pool[0].plan.shape[-1]
        if plan == "pixels":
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
            if self.view == "frames":
                frames.append(fs.frames[w, t])
            xy.append(fs.xy[w, t])
            yaw.append(fs.yaw[w, t])
        phi = torch.from_numpy(rng.uniform(0, 2 * math.pi, n) * self.rotate).float()
        at = torch.from_numpy(np.stack(xy)).float()
        if self.jitter:  # the crop's centre off the camera by up to jitter px (a grid cell's centre)
            at = at + torch.from_numpy(rng.uniform(-self.jitter, self.jitter, (n, 2))).float()
        if self.plan == "pixels":
            crop = crops(self.plans[f], at, phi)
        else:
            grid = token_grid(torch.from_numpy(self.tokens[0][f].astype(np.float32)))
            crop = crops(grid, at, phi, self.size, DENSE_SIDE if self.head == "dense" else TOKEN_SIDE)
        rel = (torch.from_numpy(np.asarray(yaw, np.float32)) + phi) % (2 * math.pi)
        if mode == "blank":
            crop = torch.zeros_like(crop)
        elif mode == "marked":  # crop yaw t points along crop pixels (cos t, -sin t) from the centre
            side = crop.shape[-1]
            r = torch.arange(side // 16, side // 2 - side // 32, dtype=torch.float32)
            u = (side / 2 + r[None] * torch.cos(rel)[:, None]).long().clamp(0, side - 1)
            v = (side / 2 - r[None] * torch.sin(rel)[:, None]).long().clamp(0, side - 1)
            crop[torch.arange(n)[:, None], 0, v, u] = 3.0
        label = torch.round(rel / (2 * math.pi / BINS)).long() % BINS
        if self.view == "frames":
            x = frames_to_tensor(np.stack(frames), cfg.image.size, cfg.mean, cfg.std)
        else:
            rows = self.tokens[1][picked[:, 0], picked[:, 1], picked[:, 2]]
            x = token_grid(torch.from_numpy(rows.astype(np.float32)))
        return x, crop, label


def run(train: Samples, val: Samples, steps: int, mode: str, seed: int) -> dict:
    torch.manual_seed(seed)
    dim = train.tokens[0].shape[-1] if train.tokens is not None else 96
    net = Probe(train.view, train.plan, dim=dim, head=train.head)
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
            print(f"{mode:6s} view {train.view} plan {train.plan} head {train.head} jitter {train.jitter} "
                  f"rotate {train.rotate:.0f} step {step}: train CE {loss.item():.3f}, val CE {ce:.3f} "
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
    ap.add_argument("--walks", type=int, default=4, help="walks per training floor (the pool's)")
    ap.add_argument("--bundle", help="read this bundle's encoder tokens of the pools (--view / --plan tokens)")
    ap.add_argument("--view", choices=("frames", "tokens"), default="frames")
    ap.add_argument("--plan", choices=("pixels", "tokens"), default="pixels")
    ap.add_argument("--head", choices=("window", "dense"), default="window",
                    help="dense: the fusion's heading head (model.HeadingHead) on a crop of the plan tokens, "
                         "read at the crop's centre (--plan tokens)")
    ap.add_argument("--no-rotate", action="store_true", help="crops in the plan's own orientation: the "
                    "heading to learn is the plan's (as the fusion's heads learn it), not the crop's")
    ap.add_argument("--jitter", type=float, default=0.0, help="crop centres off the camera by up to this many "
                    "preprocessed plan px")
    ap.add_argument("--open-m", type=float, default=0.0,
                    help="only frames whose longest geometric ray (+-20 deg) reaches this far (m); validated "
                         "on the last 100 training floors, held out (needs the geometry cache of tiny-geo)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = configs.get("tiny")
    cache = Path(args.cache) if args.cache else None
    if (args.view == "tokens" or args.plan == "tokens") and not args.bundle:
        raise SystemExit("--view tokens / --plan tokens read a bundle's tokens: pass --bundle")
    if args.bundle and args.open_m > 0:
        raise SystemExit("--open-m holds out training floors; it does not combine with --bundle")
    if args.head == "dense" and args.plan != "tokens":
        raise SystemExit("--head dense reads the plan tokens: pass --plan tokens")
    pool = load_or_build_pool("train", args.floors, cfg, args.walks, cache)
    kw = {"view": args.view, "plan": args.plan, "head": args.head, "jitter": args.jitter,
          "rotate": not args.no_rotate}
    if args.bundle:
        from types import SimpleNamespace

        from .from_bundle import bundle_config
        from .retrain_aggregator import Stages, pool_tokens

        bundle = Path(args.bundle)
        bcfg, _ = bundle_config(bundle)
        val_pool = load_or_build_pool("val", 60, cfg, 1, cache)
        plans, frames, vplans, vframes = pool_tokens(
            bundle, Stages(bundle, bcfg, None, None, args.threads), bcfg, pool, val_pool,
            SimpleNamespace(floors=args.floors, walks=args.walks, val_floors=60), cache)
        train = Samples(pool, cfg, args.seed, tokens=(plans, frames), **kw)
        val = Samples(val_pool, cfg, args.seed + 1, tokens=(vplans, vframes), **kw)
    elif args.open_m > 0:
        geo = load_or_build_geometry("train", args.floors, args.walks, pool, configs.get("tiny-geo"), cache)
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
