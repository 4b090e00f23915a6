"""Geometric training targets: how far the camera sees, and how far one
would see from every floorplan cell.

The synthetic world's walls (windows included; doors are gaps) are drawn
into a mask at twice the preprocessed floorplan resolution, and rays are
marched through it:

- per floorplan token cell and per direction (`DIRS` directions, 0 = +x,
  counter-clockwise as displayed, like plan yaw): the distance to the first
  wall, in token cells, and whether that wall is a window. These are the targets of the model's plan-side depth
  head (model.Fusion), which learns to read them from the plan image.
- per training frame: the distance to the first wall along the optical axis
  and at `VIEW_OFFSETS` bins to either side, in meters, and whether it is a
  window. These are the targets
  of the view-side depth head, which reads them from the camera image.

Both are free to compute here and never needed at run time: the model
predicts them, and its geometric match compares the two (in log space, so a
wrong scale is a constant offset; the meters-to-cells scale is predicted
from the plan too).
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from .config import ModelConfig
from .world_core import WINDOW
from .preprocess import letterbox_geometry

DIRS = 36  # ray directions per cell (10 degrees apart); the model's yaw bins
VIEW_OFFSETS = (-2, -1, 0, 1, 2)  # view rays, in bins relative to the optical axis (+ = CCW)
UPSAMPLE = 2  # wall mask pixels per preprocessed floorplan pixel
MAX_CELLS = 64.0  # rays stop here (token cells)
WALL_HIT, WINDOW_HIT = 1, 2  # wall_mask values


def wall_mask(floor, plan, sf: int) -> np.ndarray:
    """uint8 [sf*U, sf*U]: the floor's walls (1) and windows (2), drawn U px
    wide in the preprocessed floorplan frame at U = UPSAMPLE times its
    resolution; 0 elsewhere."""
    geo = letterbox_geometry(plan.size[0], plan.size[1], sf)
    u = UPSAMPLE
    img = Image.new("L", (sf * u, sf * u), 0)
    d = ImageDraw.Draw(img)
    for (x0, y0, x1, y1), kind in zip(floor.walls, floor.wall_kind):
        p = plan.to_px(np.array([[x0, y0], [x1, y1]])) * geo.scale * u
        d.line([tuple(p[0]), tuple(p[1])], fill=WINDOW_HIT if kind == WINDOW else WALL_HIT, width=u)
    return np.asarray(img)


def raycast(mask: np.ndarray, origin: np.ndarray, theta: np.ndarray, max_px: float,
            step: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(distance in mask pixels, wall_mask value hit) from origin [M,2]
    (x, y) along plan angles theta [M,D] (direction (cos t, -sin t)) to the
    first non-zero mask pixel; the mask's border counts as a wall; rays
    stop at max_px (value 0). All rays march in
    step together and leave the loop when they hit, so the cost follows the
    distances actually seen."""
    h, w = mask.shape
    m, nd = theta.shape
    ox = np.repeat(origin[:, 0].astype(np.float32), nd)
    oy = np.repeat(origin[:, 1].astype(np.float32), nd)
    th = theta.reshape(-1).astype(np.float32)
    dx, dy = np.cos(th), -np.sin(th)
    out = np.full(m * nd, max_px, np.float32)
    kind = np.zeros(m * nd, np.uint8)
    alive = np.arange(m * nd)
    t = 0.0
    while alive.size and t < max_px:
        t += step
        ix = np.floor(ox[alive] + t * dx[alive]).astype(np.int32)
        iy = np.floor(oy[alive] + t * dy[alive]).astype(np.int32)
        inside = (ix >= 0) & (iy >= 0) & (ix < w) & (iy < h)
        v = np.full(alive.size, WALL_HIT, np.uint8)
        v[inside] = mask[iy[inside], ix[inside]]
        hit = v > 0
        out[alive[hit]] = t
        kind[alive[hit]] = v[hit]
        alive = alive[~hit]
    return np.minimum(out, max_px).reshape(m, nd), kind.reshape(m, nd)


def plan_depth_targets(mask: np.ndarray, grid: int, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """(float16 [DIRS, grid, grid] log of the distance in token cells from
    every token centre to the first wall, per direction; bool, same shape:
    that wall is a window)."""
    u = UPSAMPLE
    c = (np.arange(grid) + 0.5) * patch * u
    origin = np.stack(np.meshgrid(c, c, indexing="xy"), -1).reshape(-1, 2)  # row-major cells
    theta = np.broadcast_to(np.arange(DIRS) * (2 * math.pi / DIRS), (origin.shape[0], DIRS))
    d, k = raycast(mask, origin, theta, MAX_CELLS * patch * u)
    d = np.log(np.clip(d / (patch * u), 0.25, MAX_CELLS)).T.reshape(DIRS, grid, grid).astype(np.float16)
    return d, (k == WINDOW_HIT).T.reshape(DIRS, grid, grid)


def plan_wall_targets(mask: np.ndarray, grid: int) -> np.ndarray:
    """uint8 [grid, grid]: per token cell, WINDOW_HIT if a window passes
    through it, else WALL_HIT if a wall does, else 0 (the wall map the
    marched plan side predicts)."""
    s = mask.shape[0] // grid
    blocks = mask[: grid * s, : grid * s].reshape(grid, s, grid, s)
    return blocks.max(axis=(1, 3)).astype(np.uint8)


def view_depth_targets(mask: np.ndarray, xy: np.ndarray, yaw: np.ndarray,
                       px_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(float32 [..., len(VIEW_OFFSETS)] log meters to the first wall from
    preprocessed plan pixels xy [..., 2] along plan yaw [...] plus the view
    offsets; bool, same shape: that wall is a window). px_per_m:
    preprocessed pixels per meter."""
    off = np.asarray(VIEW_OFFSETS, np.float32) * (2 * math.pi / DIRS)
    flat_xy = xy.reshape(-1, 2) * UPSAMPLE
    theta = yaw.reshape(-1, 1) + off[None]
    d, k = raycast(mask, flat_xy, theta, 40.0 * px_per_m * UPSAMPLE)
    shape = (*yaw.shape, len(VIEW_OFFSETS))
    d = np.log(np.clip(d / (px_per_m * UPSAMPLE), 0.1, 40.0)).reshape(shape).astype(np.float32)
    return d, (k == WINDOW_HIT).reshape(shape)


def floor_targets(seed: int, split: str, cfg: ModelConfig, xy: np.ndarray, yaw: np.ndarray) -> dict:
    """All geometric targets of one pool floor (xy, yaw: the pool's frames)."""
    from .data import _floor_and_plan

    floor, plan, _ = _floor_and_plan(seed, split, cfg)
    sf = cfg.floorplan.size
    geo = letterbox_geometry(plan.size[0], plan.size[1], sf)
    mask = wall_mask(floor, plan, sf)
    px_per_m = geo.scale * plan.ppm
    pd, pw = plan_depth_targets(mask, cfg.floorplan.grid, cfg.floorplan.patch)
    vd, vw = view_depth_targets(mask, xy, yaw, px_per_m)
    return {"plan_depth": pd, "plan_window": pw, "view_depth": vd, "view_window": vw,
            "plan_wall": plan_wall_targets(mask, cfg.floorplan.grid),
            "log_cells_per_m": float(math.log(px_per_m / cfg.floorplan.patch))}


def build_targets(split: str, pool, cfg: ModelConfig, progress: bool = True) -> dict:
    """Stacked targets for a pool (list of data.FloorSample)."""
    it = pool
    if progress:
        from tqdm import tqdm

        it = tqdm(pool, desc=f"{split} geometry", unit="floor")
    t = [floor_targets(fs.seed, split, cfg, fs.xy, fs.yaw) for fs in it]
    return {k: np.stack([x[k] for x in t]) if k != "log_cells_per_m"
            else np.asarray([x[k] for x in t], np.float32) for k in t[0]}


def oracle(floors: int = 40, split: str = "val", window: bool = True, rooms: bool = True) -> dict:
    """The ceiling of the geometric match: score every cell and yaw bin of a
    floorplan with the model's cost, fed the ray-cast targets themselves
    (and, if rooms, only cells of the camera's room type), and take the
    best. Returns R@1m, R@1m30deg and the medians over the split's frames."""
    from . import config as configs
    from .data import OUTSIDE, build_pool, room_map

    cfg = configs.tiny()
    g, r = cfg.floorplan.grid, cfg.floorplan.patch
    pool = build_pool(split, floors, cfg, walks=1, progress=False)
    off = np.asarray(VIEW_OFFSETS)
    idx = (np.arange(DIRS)[:, None] + off[None]) % DIRS  # [k, v]: plan direction of yaw bin j, view ray o
    errs, yerrs = [], []
    for fs in pool:
        t = floor_targets(fs.seed, split, cfg, fs.xy, fs.yaw)
        plan_d = t["plan_depth"].astype(np.float32)[idx]  # [k, v, g, g]
        plan_w = t["plan_window"].astype(np.float32)[idx]
        cell_room = room_map(fs.seed, split, cfg)[r // 2::r, r // 2::r]
        inside = fs.valid[r // 2::r, r // 2::r] & (cell_room != OUTSIDE)
        px_per_m = math.exp(t["log_cells_per_m"]) * r
        for f in range(fs.xy.shape[1]):
            view_d = t["view_depth"][0, f] + t["log_cells_per_m"]
            view_w = t["view_window"][0, f].astype(np.float32)
            cost = ((plan_d - view_d[None, :, None, None]) ** 2).sum(1)
            if window:
                cost = cost + ((plan_w - view_w[None, :, None, None]) ** 2).sum(1)
            xy = fs.xy[0, f]
            ok = inside
            if rooms:
                ok = ok & (cell_room == cell_room[min(int(xy[1] // r), g - 1), min(int(xy[0] // r), g - 1)])
            best = np.where(ok, -cost.min(0), -np.inf)
            i, j = np.unravel_index(int(np.argmax(best)), best.shape)
            errs.append(math.hypot((j + 0.5) * r - xy[0], (i + 0.5) * r - xy[1]) / px_per_m)
            dy = int(cost[:, i, j].argmin()) * 2 * math.pi / DIRS - float(fs.yaw[0, f])
            yerrs.append(abs(math.degrees(math.atan2(math.sin(dy), math.cos(dy)))))
    e, y = np.asarray(errs), np.asarray(yerrs)
    return {"frames": int(e.size), "r_1m": float((e <= 1).mean()), "r_1m_30deg": float(((e <= 1) & (y <= 30)).mean()),
            "median_xy_m": float(np.median(e)), "median_yaw_deg": float(np.median(y))}


if __name__ == "__main__":
    import argparse
    import json

    ap = argparse.ArgumentParser(description="the geometric match's ceiling, fed its own targets")
    ap.add_argument("--floors", type=int, default=40)
    ap.add_argument("--split", default="val", choices=["train", "val", "test"])
    a = ap.parse_args()
    for window, rooms in ((True, True), (False, True), (True, False)):
        res = oracle(a.floors, a.split, window, rooms)
        print(json.dumps({"window_flag": window, "room_type": rooms} | res))
