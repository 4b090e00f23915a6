"""Procedural synthetic world for training the tiny SLoFT model (numpy + Pillow).

A *floor* is a rectangular (or L-shaped) footprint cut into typed rooms and
corridors, with doors between rooms, windows on exterior walls and furniture
per room type. Everything is deterministic from an integer seed.

World frame (meters): origin at the top-left corner of the footprint's
bounding box, x to the right, y DOWN (the plan image before rotation).
Yaw (radians): 0 looks toward +x, positive is counter-clockwise as displayed,
so a yaw ``t`` looks along ``(cos t, -sin t)`` in this y-down frame.

This module is the public face: ``from floorloc_trainer.world import ...``.
Implementation: world_core (types, constants), world_layout (floors),
world_furniture, world_walk (poses, walks), world_plan (render_plan) and
world_view (render_view).
"""
from __future__ import annotations

import time

from .world_core import (ROOM_TYPE_INDEX, ROOM_TYPES, SEGMENT_KINDS, SPLIT_BASES, SPLIT_SIZE, WALL, WINDOW,
                         WORLD_VERSION, Floor, Furniture, Pose, Room, make_rng, vector_yaw, wrap_angle, yaw_vector)
from .world_furniture import FURNITURE_KINDS
from .world_layout import generate_floor, simple_floor
from .world_plan import PLAN_STYLES, Plan, draw_poses, render_plan
from .world_view import LABELS as VIEW_LABELS, render_view
from .world_walk import sample_pose, sample_walk


# --------------------------------------------------------------------------
# splits and timing


def split_seeds(split: str, count: int, start: int = 0) -> list[int]:
    """Floor seeds of a split; train/val/test come from disjoint ranges."""
    if split not in SPLIT_BASES:
        raise ValueError(f"unknown split {split!r}")
    if start < 0 or count < 0 or start + count > SPLIT_SIZE:
        raise ValueError("seed range exceeds the split")
    base = SPLIT_BASES[split]
    return list(range(base + start, base + start + count))


def benchmark(n_floors: int = 20, views_per_floor: int = 10, plan_px: int = 200) -> dict:
    """Single-thread speeds, per second of process CPU time (wall-clock rates,
    lower on a busy machine, under the *_wall keys): floors, plans (long side
    ~plan_px, random style and rotation), poses, views at 160x120 and 128x96
    (clean and with rng noise), 7-pose walks."""
    rng = make_rng(12345)
    out = {}

    def timed(name, n, fn):
        t0, c0 = time.perf_counter(), time.process_time()
        res = fn()
        out[name] = n / max(time.process_time() - c0, 1e-9)
        out[name + "_wall"] = n / max(time.perf_counter() - t0, 1e-9)
        return res

    floors = timed("floors_per_s", n_floors, lambda: [generate_floor(s) for s in range(n_floors)])
    timed("plans_per_s", n_floors, lambda: [
        render_plan(f, rng, ppm=plan_px / max(f.width, f.height), rotation_deg=float(rng.uniform(0, 360)))
        for f in floors])
    nv = n_floors * views_per_floor
    poses = timed("poses_per_s", nv, lambda: [(f, sample_pose(f, rng)) for f in floors for _ in range(views_per_floor)])
    timed("views_per_s", nv, lambda: [render_view(f, p) for f, p in poses])
    timed("views_noisy_per_s", nv, lambda: [render_view(f, p, rng=rng) for f, p in poses])
    timed("views_128x96_per_s", nv, lambda: [render_view(f, p, 128, 96) for f, p in poses])
    timed("walks_per_s", n_floors, lambda: [sample_walk(f, rng, 7) for f in floors])
    return out


def view_openness(n_floors: int = 150, walks: int = 4, split: str = "train") -> dict:
    """How far the walks' cameras see: per frame, the distance to the first
    wall along the optical axis and the longest of five rays +-20 deg (what
    the views of a pool look like; each floor's walks from its own rng)."""
    import numpy as np

    from .world_walk import VIEW_RAYS

    centre, longest = [], []
    for s in split_seeds(split, n_floors):
        f, rng = generate_floor(s), make_rng(s)
        for _ in range(walks):
            for p in sample_walk(f, rng, 7):
                d = f.wall_distance(p.x, p.y, p.yaw + VIEW_RAYS)
                centre.append(d[2])
                longest.append(d.max())
    c, m = np.array(centre), np.array(longest)
    return {"frames": len(c), "centre_median_m": float(np.median(c)), "centre_under_1_5m": float(np.mean(c < 1.5)),
            "longest_over_3m": float(np.mean(m >= 3.0)), "longest_under_2m": float(np.mean(m < 2.0))}


make_floor = generate_floor  # alias


__all__ = [
    "ROOM_TYPES", "ROOM_TYPE_INDEX", "WALL", "WINDOW", "SEGMENT_KINDS", "FURNITURE_KINDS", "SPLIT_BASES",
    "SPLIT_SIZE", "WORLD_VERSION", "Room", "Furniture", "Floor", "Pose", "Plan", "PLAN_STYLES", "VIEW_LABELS",
    "generate_floor", "make_floor", "simple_floor", "sample_pose", "sample_walk", "render_plan", "render_view", "draw_poses",
    "split_seeds", "benchmark", "view_openness", "wrap_angle", "yaw_vector", "vector_yaw", "make_rng",
]

if __name__ == "__main__":  # pragma: no cover
    import sys

    if sys.argv[1:2] == ["--openness"]:  # python -m floorloc_trainer.world --openness [FLOORS]
        print(f"world v{WORLD_VERSION}:", view_openness(int(sys.argv[2]) if len(sys.argv) > 2 else 150))
    else:
        for k, v in benchmark().items():
            print(f"{k}: {v:.1f}")
