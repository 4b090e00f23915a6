"""Which side limits the geometric match? Swap each of its inputs between the
truth and a model's prediction and search the best cell and yaw bin.

    python -m floorloc_trainer.diagnose --config tiny-geo --checkpoint runs/geo3/last.pt \
        --walls runs/walls2/walls.pt --floors 40

For every validation frame the match cost (the model's: squared log distance
differences over the view rays plus squared window differences) is computed
for every cell and yaw bin, and the best cell among those of the room type
in view is the answer (as `geometry.oracle`, which feeds the truth to every
input). The inputs:

- plan side: the ray casts (truth), the march of the true fine wall map,
  the march of a trained wall net (`--walls`, model.PlanWalls) with its
  logits as they are and sharpened, or the checkpoint's own plan head;
- view side and scale: the ray casts or the checkpoint's heads;
- room type in view: the truth or the checkpoint's image classifier; the
  room type of every cell: the truth or the checkpoint's plan classifier.
"""
from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from . import config as configs
from .data import OUTSIDE, build_pool, frames_to_tensor, room_map
from .export import load_model
from .geometry import DIRS, VIEW_OFFSETS, floor_targets
from .model import PlanWalls


def march_with(net: PlanWalls, plan: np.ndarray, logits: torch.Tensor | None, sharpen: float):
    """(log depth, P(window)) [DIRS, g, g] marched by net from its own logits
    (or the given ones), the wall logit scaled by sharpen."""
    with torch.no_grad():
        lo = net.logits(torch.from_numpy(plan)[None]) if logits is None else logits
        rays = net.march(lo, sharpen)[0]
    g = net.g
    r = rays.T.reshape(2 * DIRS, g, g).numpy()
    return r[:DIRS], r[DIRS:]


def run(config: str, checkpoint: str, walls: str | None, floors: int) -> dict:
    from .walls import wall_targets

    model, _ = load_model(config, checkpoint, 0)
    cfg = model.cfg
    if not cfg.geometric:
        raise SystemExit(f"{config} has no geometric match")
    g, r = cfg.floorplan.grid, cfg.floorplan.patch
    wcfg = configs.get("tiny-walls")
    net = PlanWalls(wcfg).eval()
    if walls:
        net.load_state_dict(torch.load(walls, map_location="cpu"))
    pool = build_pool("val", floors, cfg, walks=1, progress=False)
    idx = (np.arange(DIRS)[:, None] + np.asarray(VIEW_OFFSETS)[None]) % DIRS  # [k, v]
    found: dict = {}
    for fs in pool:
        t = floor_targets(fs.seed, "val", cfg, fs.xy, fs.yaw)
        fine = torch.from_numpy(wall_targets([fs], "val", wcfg, progress=False)[0].astype(np.float32))
        true_logits = torch.stack([(fine > 0).float() * 40 - 20, (fine == 2).float() * 40 - 20])[None]
        sides = {"ray casts": (t["plan_depth"].astype(np.float32), t["plan_window"].astype(np.float32)),
                 "march, true wall map": march_with(net, fs.plan, true_logits, 1.0)}
        if walls:
            sides["march, wall net"] = march_with(net, fs.plan, None, 1.0)
            sides[f"march, wall net x{wcfg.walls_sharpen:g}"] = march_with(net, fs.plan, None, wcfg.walls_sharpen)
        with torch.no_grad():
            plan_tok = model.floorplan_encoder(torch.from_numpy(fs.plan)[None])
            frames = frames_to_tensor(fs.frames, cfg.image.size, cfg.mean, cfg.std)[0]
            tok = model.image_encoder(frames)
            n = tok.shape[0]
            out = model.fusion(tok, plan_tok.expand(n, -1, -1), per_cell=True)[3]
            if "plan_depth" in out:
                sides["the checkpoint's plan head"] = (out["plan_depth"][0].numpy(),
                                                       torch.sigmoid(out["plan_window"][0]).numpy())
        pred_room = out["img_room"].argmax(1).numpy()
        pred_cells = out["plan_room"][0].argmax(1).reshape(g, g).numpy()  # the room type read off the plan
        cell_room = room_map(fs.seed, "val", cfg)[r // 2::r, r // 2::r]
        inside = fs.valid[r // 2::r, r // 2::r] & (cell_room != OUTSIDE)
        true_scale = t["log_cells_per_m"]
        px_per_m = math.exp(true_scale) * r
        for f in range(n):
            xy = fs.xy[0, f]
            true_room = cell_room[min(int(xy[1] // r), g - 1), min(int(xy[0] // r), g - 1)]
            pv = (out["view_depth"][f].numpy() + float(out["log_scale"][0, 0]),
                  torch.sigmoid(out["view_window"][f]).numpy())
            views = {"true": (t["view_depth"][0, f] + true_scale, t["view_window"][0, f].astype(np.float32),
                              true_room, cell_room),
                     "predicted": (*pv, pred_room[f], cell_room),
                     "predicted, and the plan's room types too": (*pv, pred_room[f], pred_cells)}
            for side, (pd, pw) in sides.items():
                for view, (vd, vw, room, cells) in views.items():
                    cost = ((pd[idx] - vd[None, :, None, None]) ** 2).sum(1) \
                        + ((pw[idx] - vw[None, :, None, None]) ** 2).sum(1)
                    ok = inside & (cells == room)
                    ok = ok if ok.any() else inside
                    best = np.where(ok, -cost.min(0), -np.inf)
                    i, j = np.unravel_index(int(np.argmax(best)), best.shape)
                    err = math.hypot((j + 0.5) * r - xy[0], (i + 0.5) * r - xy[1]) / px_per_m
                    dy = int(cost[:, i, j].argmin()) * 2 * math.pi / DIRS - float(fs.yaw[0, f])
                    found.setdefault((side, view), []).append(
                        (err, abs(math.degrees(math.atan2(math.sin(dy), math.cos(dy))))))
    res = {}
    for (side, view), v in found.items():
        e, y = np.asarray(v).T
        res[(side, view)] = {"frames": int(e.size), "r_1m": float((e <= 1).mean()),
                             "r_1m_30deg": float(((e <= 1) & (y <= 30)).mean()),
                             "median_xy_m": float(np.median(e)), "median_yaw_deg": float(np.median(y))}
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny-geo", choices=sorted(configs.CONFIGS))
    ap.add_argument("--checkpoint", required=True, help="a geometric model's checkpoint (its view side)")
    ap.add_argument("--walls", help="a trained wall net (floorloc_trainer.walls)")
    ap.add_argument("--floors", type=int, default=40)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| plan side | view side, scale, room type | R@1m % | R@1m30deg % | median m | median yaw deg |")
    print("|---|---|---|---|---|---|")
    for (side, view), m in run(a.config, a.checkpoint, a.walls, a.floors).items():
        print(f"| {side} | {view} | {100 * m['r_1m']:.1f} | {100 * m['r_1m_30deg']:.1f} | "
              f"{m['median_xy_m']:.2f} | {m['median_yaw_deg']:.1f} |")
    print(f"({m['frames']} validation frames)")


if __name__ == "__main__":
    main()
