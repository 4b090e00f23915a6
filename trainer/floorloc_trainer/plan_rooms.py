"""Pilot: how well can the floorplan encoder tell the room type under each token cell?

    python -m floorloc_trainer.plan_rooms --variant tiny --steps 600

The semantic match leans on the plan's per-cell room types, and the shipped
model names the room type of fewer than half the cells inside rooms. This
trains one floorplan encoder and the linear room classifier alone, on the
cached training pool's room maps, and scores the cells inside rooms of the
validation floors, split by the plan's pixels per meter (where labels are
large the classifier should do best, if reading them were the limit).

Variants (`--variant`): the tiny encoder as shipped, and the same with a
room-context stage (config.EncoderConfig.room_context).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import config as configs
from .data import OUTSIDE, build_room_maps
from .model import make_encoder
from .train import load_or_build_pool, load_or_build_rooms, resolve_precision


def cells(maps: np.ndarray, patch: int) -> torch.Tensor:
    return torch.from_numpy(maps[:, patch // 2::patch, patch // 2::patch].astype(np.int64)).flatten(1)


def score(enc, head, pool, maps, patch: int) -> dict:
    enc.eval()
    accs, ppm = [], []
    with torch.no_grad():
        for i, fs in enumerate(pool):
            pred = head(enc(torch.from_numpy(fs.plan)[None]))[0].argmax(1)
            truth = cells(maps[i:i + 1], patch)[0]
            inside = truth != OUTSIDE
            accs.append(float((pred[inside] == truth[inside]).float().mean()))
            ppm.append(fs.ppm * fs.scale)
    enc.train()
    accs, ppm = np.array(accs), np.array(ppm)
    order = np.argsort(ppm)
    parts = [{"px_per_m": [float(ppm[p].min()), float(ppm[p].max())], "acc": float(accs[p].mean())}
             for p in np.array_split(order, 3)]
    return {"acc": float(accs.mean()), "by_px_per_m": parts}


def pretrain(enc: nn.Module, head: nn.Module, pool, maps: np.ndarray, patch: int, steps: int,
             batch: int = 8, lr: float = 2e-3, seed: int = 0, precision: str = "fp32",
             val=None, every: int = 100, report=None) -> list[dict]:
    """Train the floorplan encoder `enc` and the room classifier `head` on the
    room maps of `pool` for `steps` steps (AdamW, 50 warm-up steps, cosine to 0,
    a random quarter turn per batch). val = (pool, maps): scored every
    `every` steps and at the end, each score passed to report(). precision
    "bf16": the forward pass under bfloat16 autocast. Returns the scores."""
    params = list(enc.parameters()) + list(head.parameters())
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.05)
    rng = np.random.default_rng(seed)
    t0, log = time.time(), []
    for step in range(1, steps + 1):
        idx = rng.choice(len(pool), batch, replace=False)
        x = torch.from_numpy(np.stack([pool[i].plan for i in idx]))
        k = int(rng.integers(0, 4))  # a quarter turn: plans come in every orientation
        x = torch.rot90(x, k, (2, 3))
        y = cells(np.rot90(maps[idx], k, (1, 2)), patch)
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, step / 50) * 0.5 * (1 + np.cos(np.pi * step / steps))
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            logits = head(enc(x))
        loss = F.cross_entropy(logits.float().flatten(0, 1), y.flatten())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 2.0)
        opt.step()
        if val is not None and (step % every == 0 or step == steps):
            s = score(enc, head, val[0], val[1], patch)
            s.update(step=step, loss=float(loss.detach()), seconds=round(time.time() - t0, 1))
            log.append(s)
            if report:
                report(s)
    return log


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="tiny", help="a config name (tiny, tiny-rooms, ...)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"],
                    help="auto: bf16 only where the CPU multiplies bf16 natively (train.resolve_precision)")
    ap.add_argument("--cache", default=".cache")
    ap.add_argument("--out", default=None, help="write the scores as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    args.precision = resolve_precision(args.precision, torch.device("cpu"))
    cfg = configs.get(args.variant)
    base = configs.get("tiny")  # the pools are the shipped config's
    cache = Path(args.cache)
    pool = load_or_build_pool("train", 800, base, 4, cache)
    maps = load_or_build_rooms("train", 800, base, cache)
    val_pool = load_or_build_pool("val", 60, base, 1, cache)
    val_maps = build_room_maps("val", 60, base, progress=False)
    enc = make_encoder(cfg.floorplan, context=True)
    head = nn.Linear(cfg.dim, OUTSIDE + 1)
    log = pretrain(enc, head, pool, maps, cfg.floorplan.patch, args.steps, args.batch, args.lr, args.seed,
                   args.precision, val=(val_pool, val_maps), report=lambda s: print(json.dumps(s), flush=True))
    if args.out:
        Path(args.out).write_text(json.dumps({"variant": args.variant, "log": log}, indent=1))


if __name__ == "__main__":
    main()
