"""The wall map of `--config tiny-walls`, trained on its own (model.PlanWalls).

    python -m floorloc_trainer.walls --config tiny-walls --out runs/walls/walls.pt --steps 600

A small fully convolutional net reads, per fine cell of the floorplan
(2 per token cell for tiny), whether a wall passes through it and whether
that wall is a window, supervised by the synthetic world's walls drawn in
the preprocessed plan frame (geometry.wall_mask). `floorloc_trainer.train`
runs this first for a tiny-walls model (or loads --walls), freezes it, and
trains the rest on its marched rays (`plan_rays`), computed once per
training plan: what the rest of the model learns from is the plan side it
will get at run time, not the ray casts it could never see.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from . import config as configs
from .config import ModelConfig
from .geometry import plan_wall_targets, wall_mask
from .losses import wall_losses
from .model import PlanWalls


def wall_targets(pool, split: str, cfg: ModelConfig, progress: bool = True) -> np.ndarray:
    """uint8 [F, fine, fine]: per pool floor and fine cell 0 (free), 1
    (wall) or 2 (window), in the preprocessed floorplan frame."""
    from .data import _floor_and_plan

    it = pool
    if progress:
        from tqdm import tqdm

        it = tqdm(pool, desc=f"{split} wall maps", unit="floor")
    out = []
    for fs in it:
        floor, plan, _ = _floor_and_plan(fs.seed, split, cfg)
        out.append(plan_wall_targets(wall_mask(floor, plan, cfg.floorplan.size), cfg.walls_fine))
    return np.stack(out)


def train_walls(net: PlanWalls, pool, targets: np.ndarray, steps: int, seed: int, batch: int = 16,
                lr: float = 2e-3, log=print) -> dict:
    """Trains net in place on the pool's plans (augmented like the main
    training: rotation and translation, the targets moved alike); returns
    the last losses."""
    from .data import plan_affine, warp_plans

    rng = np.random.default_rng(seed + 7)
    torch.manual_seed(seed + 7)
    plans = torch.from_numpy(np.stack([fs.plan for fs in pool]))
    maps = torch.from_numpy(targets.astype(np.float32))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    net.train()
    t0 = time.time()
    last = {}
    for step in range(steps):
        for g in opt.param_groups:
            g["lr"] = lr * min(1.0, (step + 1) / 50) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * step / steps)))
        idx = rng.choice(len(pool), batch, replace=False)
        thetas = [plan_affine(plans.shape[-1], np.zeros((1, 2)), np.zeros(1), rng, pool[i].valid)[0]
                  if rng.random() < 0.8 else None for i in idx]
        x = warp_plans(plans[idx], thetas)
        y = warp_plans(maps[idx][:, None], thetas, mode="nearest")[:, 0].round().long()
        l_wall, l_win = wall_losses(net.logits(x), y)
        opt.zero_grad(set_to_none=True)
        (l_wall + l_win).backward()
        opt.step()
        last = {"wall": l_wall.item(), "window": l_win.item()}
        if step % 100 == 0 or step == steps - 1:
            log(f"walls step {step + 1}/{steps}: wall BCE {last['wall']:.3f}, window BCE {last['window']:.3f}, "
                f"{time.time() - t0:.0f}s")
    net.eval()
    return last


@torch.no_grad()
def plan_rays(net: PlanWalls, pool, batch: int = 8) -> np.ndarray:
    """float16 [F, 2*DIRS, g, g]: the marched rays of every pool plan (log
    depth per direction, then P(window)), laid out like the ray-cast targets."""
    net.eval()
    out = []
    g = net.g
    for i in range(0, len(pool), batch):
        x = torch.from_numpy(np.stack([fs.plan for fs in pool[i:i + batch]]))
        r = net(x)  # [b, g*g, 2k]
        out.append(r.transpose(1, 2).reshape(r.shape[0], -1, g, g).numpy().astype(np.float16))
    return np.concatenate(out)


@torch.no_grad()
def evaluate_walls(net: PlanWalls, pool, targets: np.ndarray) -> dict:
    net.eval()
    plans = torch.from_numpy(np.stack([fs.plan for fs in pool]))
    lw, ln = wall_losses(net.logits(plans), torch.from_numpy(targets.astype(np.int64)))
    return {"wall_bce": float(lw), "window_bce": float(ln), "floors": len(pool)}


def main(argv=None):
    from .train import load_or_build_pool

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny-walls", choices=sorted(configs.CONFIGS))
    ap.add_argument("--out", required=True, help="state dict of the wall net (.pt)")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--floors", type=int, default=800)
    ap.add_argument("--walks", type=int, default=4)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--cache", default=".cache")
    a = ap.parse_args(argv)
    from pathlib import Path

    if a.threads:
        torch.set_num_threads(a.threads)
    cfg = configs.get(a.config)
    cache = Path(a.cache) if a.cache else None
    pool = load_or_build_pool("train", a.floors, cfg, a.walks, cache)
    net = PlanWalls(cfg)
    targets = load_or_build_walls("train", a.floors, pool, cfg, cache)
    train_walls(net, pool, targets, a.steps, a.seed)
    val = load_or_build_pool("val", 60, cfg, 1, cache)
    print("val", evaluate_walls(net, val, wall_targets(val, "val", cfg, progress=False)))
    torch.save(net.state_dict(), a.out)


def load_or_build_walls(split: str, floors: int, pool, cfg: ModelConfig, cache_dir) -> np.ndarray:
    from .train import _sized, cached

    return cached(cache_dir, f"walls-{cfg.data_name}{_sized(cfg)}-{split}-{floors}-{cfg.walls_fine}.pkl",
                  lambda: wall_targets(pool, split, cfg))


if __name__ == "__main__":
    main()
