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
few pixels per meter).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from . import evaluate
from .config import ModelConfig
from .data import FloorSample
from .from_bundle import model_from_bundle
from .model import SLoFT
from .preprocess import preprocess
from .train import load_or_build_pool


def at_plan_size(model: SLoFT, size: int) -> SLoFT:
    """The same weights with the floorplan input at `size` pixels a side."""
    cfg = model.cfg
    plan_cfg = dataclasses.replace(cfg.floorplan, size=size)
    if cfg.floorplan.kind != "cnn" or cfg.floorplan.room_context == "attn" or cfg.geometric:
        raise ValueError(f"{cfg.name}: only CNN plan encoders without grid attention or geometric heads")
    # the context branches go down twice more by 2 and come back up
    if size % (4 * cfg.floorplan.patch):
        raise ValueError(f"size {size} is not a multiple of 4x the plan's token stride {cfg.floorplan.patch}")
    new_cfg: ModelConfig = dataclasses.replace(cfg, floorplan=plan_cfg)
    g0, g1 = cfg.floorplan.grid, plan_cfg.grid
    state = {}
    for key, value in model.state_dict().items():
        if key.startswith("floorplan_encoder") and value.ndim == 3 and value.shape[1] == g0 * g0:
            grid = value.reshape(1, g0, g0, -1).permute(0, 3, 1, 2)
            grid = F.interpolate(grid, size=(g1, g1), mode="bilinear", align_corners=False)
            value = grid.permute(0, 2, 3, 1).reshape(1, g1 * g1, -1)
        state[key] = value
    out = SLoFT(new_cfg)
    out.load_state_dict(state)
    return out.eval()


def replan(pool: list[FloorSample], size: int, cfg: ModelConfig) -> list[FloorSample]:
    """The pool with every plan preprocessed from its raster at `size`."""
    out = []
    for fs in pool:
        tensor, geo = preprocess(fs.plan_image, size, cfg.mean, cfg.std)
        valid = np.zeros((size, size), bool)
        valid[: geo.height, : geo.width] = True
        xy = (fs.xy / fs.scale * geo.scale).astype(np.float32)
        out.append(dataclasses.replace(fs, plan=tensor, valid=valid, scale=geo.scale, xy=xy))
    return out


def figures(r: dict) -> dict:
    keys = ("r_0_5m", "r_1m", "r_1m_30deg", "median_xy_m", "median_yaw_deg", "frames")
    return {k: r[k] for k in keys}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "sloft-tiny")
    ap.add_argument("--sizes", default="192,224,256")
    ap.add_argument("--test-floors", type=int, default=150)
    ap.add_argument("--test-walks", type=int, default=6)
    ap.add_argument("--thirds", action="store_true", help="single-frame figures per third of the floors by px/m")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--cache", type=Path, default=Path(".cache"))
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    base = model_from_bundle(args.bundle).eval()
    cfg = base.cfg
    pool = load_or_build_pool("test", args.test_floors, cfg, args.test_walks, args.cache)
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
                    single = evaluate.run(model, part, model.cfg, np.random.default_rng(0))["single"]
                    res[f"{lo:.1f}-{hi:.1f} px/m at {cfg.floorplan.size}"] = figures(single)
            else:
                full = evaluate.run(model, sized, model.cfg, np.random.default_rng(0))
                res = {mode: figures(full[mode]) for mode in ("single", "sequence")}
        results[size] = res
        print(json.dumps({"size": size, **res}), flush=True)
    return results


if __name__ == "__main__":
    main()
