"""Diagnosis: how a bundle's accuracy depends on the plan's scale.

    python -m floorloc_trainer.plan_scale --bundle ../models/sloft-tiny --sizes 192,224,256

Evaluates a bundle's weights on the test floors (as `evaluate` does) with
each plan re-preprocessed from its original raster at other input sizes:
the floorplan encoder is convolutional, so it runs at any size; its learned
position grid is resized bilinearly and the fusion's token grid follows the
size. For the CNN configurations with the semantic head (the shipped
0.10.0's kind); the ViT, the room-context attention and the geometric heads
have grids of their own and are refused. The pool's rasters are 1-3x the
bundle's input size, so at larger sizes some plans are upsampled. With `--thirds`, single-frame figures per third of the floors by the
plan's pixels per meter at the bundle's own input size (large floors have
few pixels per meter); with `--thirds --rooms`, in which room the peak falls
(the true one, another of the same type, one of another type). With
`--oracle`, what knowing part of the truth would be worth: the peak kept to
rooms of the true room's type, of that type and about its floor area, or
to the true room.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from . import evaluate
from .data import frames_to_tensor, replan, room_index_map
from .from_bundle import at_plan_size, model_from_bundle
from .train import load_or_build_pool


def figures(r: dict) -> dict:
    keys = ("r_0_5m", "r_1m", "r_1m_30deg", "median_xy_m", "median_yaw_deg", "frames")
    return {k: r[k] for k in keys}


ROOM_OUTCOMES = ("true room", "same type", "other type", "no room", "truth in no room")


@torch.no_grad()
def room_outcomes(model, pool: list, split: str = "test") -> list[dict]:
    """Single frames (the last of each walk): in which room the heatmap's peak
    falls, against the true room: the true room itself, another room of the
    same type, a room of another type, or no room; with the floor's room
    counts and the position error."""
    cfg = model.cfg
    rows = []
    for fs in pool:
        room, types = room_index_map(fs.seed, split, cfg)
        tokens = model.floorplan_encoder(torch.from_numpy(fs.plan)[None])
        frames = frames_to_tensor(fs.frames[:, -1], cfg.image.size, cfg.mean, cfg.std)
        heat, _, _ = model.fusion(model.image_encoder(frames), tokens.expand(frames.shape[0], -1, -1))
        side = room.shape[0]
        for w in range(frames.shape[0]):
            peak = int(np.argmax(np.where(fs.valid, heat[w, 0].numpy(), -np.inf)))
            pi, pj = divmod(peak, side)
            tx, ty = fs.xy[w, -1]
            true = room[min(int(ty), side - 1), min(int(tx), side - 1)]
            got = room[pi, pj]
            if true < 0:  # the ground truth is inside a room by construction; counted if the raster says not
                outcome = "truth in no room"
            elif got == true:
                outcome = "true room"
            elif got < 0:
                outcome = "no room"
            else:
                outcome = "same type" if types[got] == types[true] else "other type"
            rows.append({"outcome": outcome, "rooms": len(types),
                         "same_type_rooms": int((types == types[true]).sum()) if true >= 0 else 0,
                         "err_m": float(np.hypot(pj + 0.5 - tx, pi + 0.5 - ty) / fs.scale / fs.ppm)})
    return rows


def peak_within_1m(heat: np.ndarray, allowed: np.ndarray, truth_xy, px_per_m: float) -> bool:
    """Whether the heatmap's peak among the `allowed` pixels is within 1 m
    of the truth (x, y in the heatmap's pixels)."""
    peak = int(np.argmax(np.where(allowed, heat, -np.inf)))
    pi, pj = divmod(peak, heat.shape[1])
    return bool(np.hypot(pj + 0.5 - truth_xy[0], pi + 0.5 - truth_xy[1]) / px_per_m <= 1.0)


ORACLES = ("model", "true type", "true type, area within x1.25", "true type, area within x1.5",
           "true type, area within x2", "true room")


def oracle_masks(room: np.ndarray, types: np.ndarray, true: int, px_per_m: float) -> dict:
    """Where the peak may fall if some of the truth were known: anywhere
    (the model), rooms of the true room's type, those whose floor area is
    within a factor of the true room's, the true room itself."""
    safe = room.clip(0)
    area = np.bincount(room[room >= 0], minlength=len(types)) / px_per_m ** 2
    same = (room >= 0) & (types[safe] == types[true])
    ratio = np.abs(np.log(np.maximum(area[safe], 1e-9) / area[true]))
    return {"model": np.ones(room.shape, bool), "true type": same,
            **{f"true type, area within x{f}": same & (ratio <= np.log(f)) for f in (1.25, 1.5, 2)},
            "true room": room == true}


@torch.no_grad()
def oracle_ceilings(model, pool: list, split: str = "test") -> dict:
    """Single frames' R@1m with the peak taken among the pixels each oracle
    allows (`oracle_masks`): what knowing the room's type, its size or the
    room itself would be worth to this model's heatmaps."""
    cfg = model.cfg
    hits: dict = {k: [] for k in ORACLES}
    for fs in pool:
        room, types = room_index_map(fs.seed, split, cfg)
        tokens = model.floorplan_encoder(torch.from_numpy(fs.plan)[None])
        frames = frames_to_tensor(fs.frames[:, -1], cfg.image.size, cfg.mean, cfg.std)
        heat = model.fusion(model.image_encoder(frames), tokens.expand(frames.shape[0], -1, -1))[0][:, 0].numpy()
        side = room.shape[0]
        for w in range(frames.shape[0]):
            tx, ty = fs.xy[w, -1]
            true = room[min(int(ty), side - 1), min(int(tx), side - 1)]
            if true < 0:
                continue
            for k, mask in oracle_masks(room, types, true, fs.scale * fs.ppm).items():
                hits[k].append(peak_within_1m(heat[w], mask & fs.valid, (tx, ty), fs.scale * fs.ppm))
    return {"frames": len(hits["model"]), **{k: float(np.mean(v)) for k, v in hits.items()}}


def room_figures(rows: list[dict]) -> dict:
    within = [r["err_m"] <= 1 for r in rows if r["outcome"] == "true room"]
    return {"frames": len(rows), "rooms_per_floor": float(np.mean([r["rooms"] for r in rows])),
            "rooms_of_the_true_type": float(np.mean([r["same_type_rooms"] for r in rows])),
            **{k: float(np.mean([r["outcome"] == k for r in rows])) for k in ROOM_OUTCOMES},
            "r_1m": float(np.mean([r["err_m"] <= 1 for r in rows])),
            "r_1m_in_the_true_room": float(np.mean(within)) if within else float("nan")}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "sloft-tiny")
    ap.add_argument("--sizes", default="192,224,256")
    ap.add_argument("--test-floors", type=int, default=150)
    ap.add_argument("--test-walks", type=int, default=6)
    ap.add_argument("--thirds", action="store_true", help="single-frame figures per third of the floors by px/m")
    ap.add_argument("--rooms", action="store_true",
                    help="with --thirds: in which room the single frames' peaks fall (room_outcomes)")
    ap.add_argument("--oracle", action="store_true",
                    help="single-frame R@1m at the bundle's own size with the peak kept to the true room's "
                         "type, to rooms of that type and about its area, to the true room (oracle_ceilings)")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=Path(".cache"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    base = model_from_bundle(args.bundle).eval()
    cfg = base.cfg
    pool = load_or_build_pool("test", args.test_floors, cfg, args.test_walks, args.cache)
    if args.oracle:
        res = oracle_ceilings(base, pool)
        print(json.dumps(res), flush=True)
        return res
    own_ppm = np.array([fs.ppm * fs.scale for fs in pool])
    edges = np.quantile(own_ppm, [0, 1 / 3, 2 / 3, 1])
    results = {}
    for size in (int(s) for s in args.sizes.split(",")):
        model = at_plan_size(base, size)
        sized = replan(pool, size, cfg)
        with torch.no_grad():
            if args.thirds:
                res = {}
                for third, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
                    # half-open thirds, the last one closed
                    part = [fs for fs, p in zip(sized, own_ppm) if lo <= p and (p < hi or third == 2)]
                    key = f"{lo:.1f}-{hi:.1f} px/m at {cfg.floorplan.size}"
                    if args.rooms:
                        res[key] = room_figures(room_outcomes(model, part))
                    else:
                        single = evaluate.run(model, part, model.cfg, np.random.default_rng(0))["single"]
                        res[key] = figures(single)
            else:
                full = evaluate.run(model, sized, model.cfg, np.random.default_rng(0))
                res = {mode: figures(full[mode]) for mode in ("single", "sequence")}
        results[size] = res
        print(json.dumps({"size": size, **res}), flush=True)
    return results


if __name__ == "__main__":
    main()
