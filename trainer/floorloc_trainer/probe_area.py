"""Probe: does the view say how large its room is, and would that pick the room?

`plan_scale --oracle` found that knowing the true room's floor area to
within 25 % would lift 0.10.0's single-frame R@1m from 29 % to 36 %. This
probe asks what a view can actually say about it. A small head (token
attention pooling + MLP) reads the bundle's frozen 16x16 image tokens and
regresses the log floor area (m^2) of the room the camera stands in, on
the training pool's frames; on the test floors it reports the residual's
spread, and then what the estimate is worth to the bundle's heatmaps when
it is added to them as a Gaussian prior in log area over each cell's room
(the plan side's areas taken from the ground truth: an upper bound for a
plan-side estimate, and it needs the plan's scale in meters, which the
model does not see).

    python -m floorloc_trainer.probe_area --floors 3000      # about 6 minutes here

Reads the pools that `train` cached (.cache/).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .data import frames_to_tensor, room_index_map
from .from_bundle import model_from_bundle
from .plan_scale import peak_within_1m
from .train import load_or_build_pool


def cell_log_areas(room: np.ndarray, rooms: int, px_per_m: float) -> np.ndarray:
    """float [S, S]: the log floor area (m^2) of the room under every cell
    of a room-index map (-inf where there is no room)."""
    area = np.bincount(room[room >= 0], minlength=rooms) / px_per_m ** 2
    log_area = np.log(np.maximum(area, 1e-12))
    return np.where(room >= 0, log_area[room.clip(0)], -np.inf)


def with_area_prior(heat: np.ndarray, log_area: np.ndarray, estimate: float, sigma: float) -> np.ndarray:
    """The heatmap's logits plus a Gaussian log-prior on each cell's room's
    log area around the view's estimate; cells in no room are ruled out."""
    prior = -0.5 * ((log_area - estimate) / sigma) ** 2
    return np.where(np.isfinite(log_area), heat + prior, -np.inf)


class AreaHead(nn.Module):
    """Image tokens [B, N, D] -> a standardised log area [B]: four learned
    attention poolings and the mean, then an MLP."""

    def __init__(self, dim: int, hidden: int = 128, pools: int = 4):
        super().__init__()
        self.proj = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU())
        self.queries = nn.Parameter(torch.randn(pools, hidden) * 0.1)
        self.out = nn.Sequential(nn.Linear((pools + 1) * hidden, hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        z = self.proj(tokens.float())
        weights = torch.softmax(torch.einsum("bnh,qh->bqn", z, self.queries), -1)
        pooled = torch.einsum("bqn,bnh->bqh", weights, z).flatten(1)
        return self.out(torch.cat([pooled, z.mean(1)], 1))[:, 0]


@torch.no_grad()
def tokens_and_areas(model, pool: list, split: str, last_only: bool):
    """The frozen image tokens of a pool's frames (float16) and the log area
    of each frame's true room (NaN where the raster puts it in no room)."""
    cfg = model.cfg
    tokens, areas = [], []
    for fs in pool:
        room, types = room_index_map(fs.seed, split, cfg)
        log_area = cell_log_areas(room, len(types), fs.scale * fs.ppm)
        frames = fs.frames[:, -1:] if last_only else fs.frames
        xy = fs.xy[:, -frames.shape[1]:].reshape(-1, 2)
        side = room.shape[0]
        for tx, ty in xy:
            a = log_area[min(int(ty), side - 1), min(int(tx), side - 1)]
            areas.append(a if np.isfinite(a) else np.nan)
        x = frames_to_tensor(frames.reshape(-1, *frames.shape[2:]), cfg.image.size, cfg.mean, cfg.std)
        tokens.append(model.image_encoder(x).half())
    return torch.cat(tokens), torch.tensor(areas, dtype=torch.float32)


def fit_head(tokens: torch.Tensor, areas: torch.Tensor, steps: int, seed: int):
    keep = ~torch.isnan(areas)
    tokens, areas = tokens[keep], areas[keep]
    mu, sd = float(areas.mean()), float(areas.std())
    torch.manual_seed(seed)
    head = AreaHead(tokens.shape[-1])
    opt = torch.optim.AdamW(head.parameters(), 2e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(areas), (128,), generator=gen)
        loss = ((head(tokens[idx]) - (areas[idx] - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return head.eval(), mu, sd


@torch.no_grad()
def prior_gains(model, pool: list, estimates: np.ndarray, sigmas) -> dict:
    """Single frames' R@1m of the bundle's heatmaps alone and with the area
    prior at each sigma, the estimate either the head's or the truth's."""
    cfg = model.cfg
    hits: dict = {}
    i = 0
    for fs in pool:
        room, types = room_index_map(fs.seed, "test", cfg)
        ppm = fs.scale * fs.ppm
        log_area = cell_log_areas(room, len(types), ppm)
        frames = frames_to_tensor(fs.frames[:, -1], cfg.image.size, cfg.mean, cfg.std)
        tokens = model.floorplan_encoder(torch.from_numpy(fs.plan)[None])
        heat = model.fusion(model.image_encoder(frames), tokens.expand(frames.shape[0], -1, -1))[0][:, 0].numpy()
        side = room.shape[0]
        for w in range(frames.shape[0]):
            tx, ty = fs.xy[w, -1]
            truth = log_area[min(int(ty), side - 1), min(int(tx), side - 1)]
            hits.setdefault("model", []).append(peak_within_1m(heat[w], fs.valid, (tx, ty), ppm))
            for sigma in sigmas:
                for name, centre in (("estimated", estimates[i]), ("true", truth)):
                    if not np.isfinite(centre):
                        continue
                    score = with_area_prior(heat[w], log_area, float(centre), sigma)
                    hits.setdefault(f"{name} area, sigma {sigma}", []).append(
                        peak_within_1m(score, fs.valid, (tx, ty), ppm))
            i += 1
    return {k: float(np.mean(v)) for k, v in hits.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "sloft-tiny")
    ap.add_argument("--floors", type=int, default=3000, help="training floors read (of the cached 6400 x 1 pool)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--sigmas", default="0.2,0.3,0.4,0.5")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path(".cache"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = model_from_bundle(args.bundle).eval()
    cfg = model.cfg
    start = time.time()
    train = load_or_build_pool("train", 6400, cfg, 1, args.cache)[: args.floors]
    test = load_or_build_pool("test", 150, cfg, 6, args.cache)
    x_train, y_train = tokens_and_areas(model, train, "train", last_only=False)
    x_test, y_test = tokens_and_areas(model, test, "test", last_only=True)
    head, mu, sd = fit_head(x_train, y_train, args.steps, args.seed)
    with torch.no_grad():
        estimates = (head(x_test) * sd + mu).numpy()
    known = ~np.isnan(y_test.numpy())
    residual = estimates[known] - y_test.numpy()[known]
    res = {"train_frames": int((~torch.isnan(y_train)).sum()), "test_frames": int(known.sum()),
           "log_area_std_train": sd, "log_area_std_test": float(np.std(y_test.numpy()[known])),
           "residual_std_test": float(np.std(residual)),
           **prior_gains(model, test, estimates, [float(s) for s in args.sigmas.split(",")]),
           "minutes": round((time.time() - start) / 60, 1)}
    print(json.dumps(res), flush=True)
    return res


if __name__ == "__main__":
    main()
