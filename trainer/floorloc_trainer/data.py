"""Training and evaluation samples from the synthetic world.

A *pool* holds, for each floor, one rasterised plan (already preprocessed to
the model's floorplan input) and a few walks of up to 7 frames (camera views
already letterboxed to the image input size, kept as uint8 to save memory),
with every frame's ground truth in preprocessed-plan pixels and plan yaw.
Building a pool is deterministic from (split, seed); batches are drawn from it
with augmentation so that one plan encode serves several frames.
"""
from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
from dataclasses import dataclass, replace
from functools import partial

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from . import world
from .config import ModelConfig
from .preprocess import letterbox_geometry, preprocess

VIEW_W, VIEW_H = 160, 120  # rendered camera frames (4:3), downscaled like served frames
SPLIT_SALT = {"train": 11, "val": 23, "test": 37}


@dataclass
class FloorSample:
    seed: int
    plan: np.ndarray  # float32 [3, Sf, Sf], preprocessed
    valid: np.ndarray  # bool [Sf, Sf], inside the resized plan
    scale: float  # preprocessed px per original plan px
    ppm: float  # original plan pixels per meter
    plan_image: np.ndarray  # the original plan (uint8 HxWx3), for fixtures and overlays
    frames: np.ndarray  # uint8 [W, T, Hi, Wi, 3], letterboxed views (top-left, no padding)
    xy: np.ndarray  # float32 [W, T, 2] ground truth in preprocessed plan pixels
    yaw: np.ndarray  # float32 [W, T] plan yaw, radians
    ambiguous: bool


def view_to_input_uint8(view: np.ndarray, size: int) -> np.ndarray:
    """Downscale a rendered view as the service would (aspect kept); uint8."""
    geo = letterbox_geometry(view.shape[1], view.shape[0], size)
    img = Image.fromarray(view)
    if (geo.width, geo.height) != (img.width, img.height):
        img = img.resize((geo.width, geo.height), Image.BILINEAR)
    return np.asarray(img)


def _floor_and_plan(seed: int, split: str, cfg: ModelConfig):
    """The floor of a seed and its plan as the pool renders it; returns the
    rng, positioned for drawing the walks."""
    floor = world.make_floor(seed)
    rng = np.random.default_rng([seed, SPLIT_SALT[split]])
    rotation = float(rng.choice([0.0, 90.0, 180.0, 270.0]))
    # plans arrive at any resolution; render them between 1x and 3x the model's
    # input so the downscale (and what it does to labels and thin lines) varies
    ppm = float(rng.uniform(1.0, 3.0)) * cfg.raster_base / max(floor.width, floor.height)
    plan = world.render_plan(floor, rng, ppm=ppm, rotation_deg=rotation)
    return floor, plan, rng


OUTSIDE = len(world.ROOM_TYPES)  # room-map class of walls' outside, padding, no room


def room_index_map(seed: int, split: str, cfg: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """int64 [Sf, Sf]: the index of the room (in floor.rooms) under every
    preprocessed floorplan pixel of the pool's plan of this floor, -1 where
    there is none (walls, outside, padding); and the room types by index."""
    floor, plan, _ = _floor_and_plan(seed, split, cfg)
    sf = cfg.floorplan.size
    geo = letterbox_geometry(plan.size[0], plan.size[1], sf)
    c = (np.arange(sf) + 0.5) / geo.scale
    px = np.stack(np.meshgrid(c, c, indexing="xy"), -1).reshape(-1, 2)  # (x, y) original plan px
    xy_m = plan.to_world(px)
    ix, iy = np.floor(xy_m[:, 0] * 10).astype(int), np.floor(xy_m[:, 1] * 10).astype(int)
    gh, gw = floor.grid.shape
    inside = (ix >= 0) & (iy >= 0) & (ix < gw) & (iy < gh)
    room = np.full(px.shape[0], -1, np.int64)
    room[inside] = floor.grid[iy[inside], ix[inside]]
    room = room.reshape(sf, sf)
    room[geo.height:, :] = -1
    room[:, geo.width:] = -1
    return room, np.array([r.type_index for r in floor.rooms], np.uint8)


def room_map(seed: int, split: str, cfg: ModelConfig) -> np.ndarray:
    """uint8 [Sf, Sf]: the room type under every preprocessed floorplan pixel
    of the pool's plan of this floor (OUTSIDE where there is no room)."""
    room, types = room_index_map(seed, split, cfg)
    return np.append(types, np.uint8(OUTSIDE))[room]  # room -1 picks OUTSIDE


def pool_workers() -> int:
    """Processes that build a pool's floors: every CPU this process may use
    (FLOORLOC_POOL_WORKERS overrides; 1 builds in this process)."""
    env = os.environ.get("FLOORLOC_POOL_WORKERS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def per_floor(fn, seeds, desc: str | None, workers: int | None = None) -> list:
    """[fn(seed) for seed in seeds], in order, over pool_workers() processes.
    Every floor is built from its seed alone, so the result is the same
    whatever the number of workers (test_a_pool_is_the_same_built_in_parallel).
    The workers are spawned, not forked: a fork of a process whose OpenMP
    pool has run can hang in the child. A spawned worker imports the
    caller's main module, so a script fed on stdin (`python -`) needs
    FLOORLOC_POOL_WORKERS=1."""
    from tqdm import tqdm

    workers = pool_workers() if workers is None else workers
    seeds = list(seeds)
    parallel = workers > 1 and len(seeds) >= 2 * workers
    with (mp.get_context("spawn").Pool(workers, initializer=_single_threaded) if parallel
          else contextlib.nullcontext()) as pool:
        results = pool.imap(fn, seeds, chunksize=4) if parallel else map(fn, seeds)
        return list(tqdm(results, total=len(seeds), desc=desc, unit="floor", disable=desc is None))


def _single_threaded() -> None:
    torch.set_num_threads(1)


def build_room_maps(split: str, floors: int, cfg: ModelConfig, progress: bool = True,
                    workers: int | None = None) -> np.ndarray:
    seeds = world.split_seeds(split, floors)
    fn = partial(room_map, split=split, cfg=cfg)
    return np.stack(per_floor(fn, seeds, f"{split} room maps" if progress else None, workers))


def make_floor_sample(seed: int, split: str, cfg: ModelConfig, walks: int, frames: int) -> FloorSample:
    floor, plan, rng = _floor_and_plan(seed, split, cfg)
    sf = cfg.floorplan.size
    tensor, geo = preprocess(plan.image, sf, cfg.mean, cfg.std)
    valid = np.zeros((sf, sf), bool)
    valid[: geo.height, : geo.width] = True
    views, xys, yaws = [], [], []
    for _ in range(walks):
        poses = world.sample_walk(floor, rng, frames)
        vs, xy, yw = [], [], []
        for pose in poses:
            view = world.render_view(floor, pose, VIEW_W, VIEW_H, rng=rng)
            vs.append(view_to_input_uint8(view, cfg.image.size))
            px = plan.to_px(np.array([pose.x, pose.y]))
            xy.append(px * geo.scale)
            yw.append(plan.yaw_to_plan(pose.yaw))
        views.append(np.stack(vs))
        xys.append(np.stack(xy))
        yaws.append(yw)
    return FloorSample(seed, tensor, valid, geo.scale, plan.ppm, plan.image, np.stack(views),
                       np.asarray(xys, np.float32), np.asarray(yaws, np.float32), bool(floor.is_ambiguous))


def replan(pool: list[FloorSample], size: int, cfg: ModelConfig, in_place: bool = False) -> list[FloorSample]:
    """The pool with every plan preprocessed again from its raster at `size`
    pixels a side (the ground truth moved alike): what make_floor_sample gives
    for a configuration of that plan size on the same rasters. in_place: the
    samples are replaced in `pool` itself, one at a time (a large pool's old
    plans are freed as it goes)."""
    out = pool if in_place else [None] * len(pool)
    for i, fs in enumerate(pool):
        tensor, geo = preprocess(fs.plan_image, size, cfg.mean, cfg.std)
        valid = np.zeros((size, size), bool)
        valid[: geo.height, : geo.width] = True
        xy = (fs.xy / fs.scale * geo.scale).astype(np.float32)
        out[i] = replace(fs, plan=tensor, valid=valid, scale=geo.scale, xy=xy)
    return out


def build_pool(split: str, floors: int, cfg: ModelConfig, walks: int = 4, frames: int = 7,
               progress: bool = True, workers: int | None = None) -> list[FloorSample]:
    seeds = world.split_seeds(split, floors)
    fn = partial(make_floor_sample, split=split, cfg=cfg, walks=walks, frames=frames)
    return per_floor(fn, seeds, f"{split} floors" if progress else None, workers)


def frames_to_tensor(frames: np.ndarray, size: int, mean, std) -> torch.Tensor:
    """uint8 [..., h, w, 3] (already letterboxed size) -> normalised, padded [..., 3, size, size]."""
    x = torch.from_numpy(frames).float().div_(255.0)
    x = (x - torch.tensor(mean)) / torch.tensor(std)
    x = x.movedim(-1, -3)
    h, w = x.shape[-2:]
    return F.pad(x, (0, size - w, 0, size - h))


def augment_frames(x: torch.Tensor, rng: np.random.Generator, mean, std, hw: tuple[int, int]) -> torch.Tensor:
    """Colour jitter and random erasing on normalised [B,3,S,S] frames whose
    image content covers the top-left hw = (h, w)."""
    b = x.shape[0]
    m = torch.tensor(mean)[None, :, None, None]
    s = torch.tensor(std)[None, :, None, None]
    img = x * s + m
    bright = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 1))).float()
    contrast = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 1))).float()
    tint = torch.from_numpy(rng.uniform(0.92, 1.08, (b, 3, 1, 1))).float()
    mu = img.mean(dim=(1, 2, 3), keepdim=True)
    img = ((img - mu) * contrast + mu) * bright * tint
    out = (img.clamp(0, 1) - m) / s
    out[:, :, hw[0]:, :] = 0.0  # keep the padding exactly at pad_value
    out[:, :, :, hw[1]:] = 0.0
    for i in range(b):
        if rng.random() < 0.3:
            hh, ww = int(rng.integers(hw[0] // 12, hw[0] // 3)), int(rng.integers(hw[1] // 12, hw[1] // 3))
            y0, x0 = int(rng.integers(0, hw[0] - hh)), int(rng.integers(0, hw[1] - ww))
            out[i, :, y0:y0 + hh, x0:x0 + ww] = torch.from_numpy(rng.normal(0, 1, (3, 1, 1))).float()
    return out


def plan_affine(s: int, xy: np.ndarray, yaw: np.ndarray, rng: np.random.Generator, valid: np.ndarray,
                max_rot_deg=20.0, max_shift=0.1):
    """Draws a rotation (up to +-max_rot_deg, counter-clockwise as displayed)
    and translation (up to max_shift of the side) of one preprocessed plan of
    side s, and transforms the ground truth alike. Returns (theta for
    affine_grid, xy, yaw); theta is None (no change) if a ground-truth point
    would leave the valid area."""
    theta = math.radians(rng.uniform(-max_rot_deg, max_rot_deg))
    t = rng.uniform(-max_shift, max_shift, 2) * s
    c = np.array([s / 2.0, s / 2.0])
    # displayed counter-clockwise rotation by theta in a y-down image
    rot = np.array([[math.cos(theta), math.sin(theta)], [-math.sin(theta), math.cos(theta)]])
    new_xy = (xy - c) @ rot.T + c + t
    ok = np.all((new_xy >= 0) & (new_xy < s))
    if ok:
        ij = np.clip(new_xy.astype(int), 0, s - 1)
        ok = bool(valid[ij[..., 1], ij[..., 0]].all())
    if not ok:
        return None, xy, yaw
    # grid_sample pulls: output pixel p comes from inv (p - c - t) + c; in
    # normalised coords (align_corners=False) u = 2p/s - 1, pixel edges at integers
    inv = rot.T
    off = c - inv @ (c + t)
    b = inv @ np.ones(2) + off * (2.0 / s) - 1.0
    return np.concatenate([inv, b[:, None]], axis=1), new_xy.astype(np.float32), (yaw + theta).astype(np.float32)


def warp_plans(plans: torch.Tensor, thetas: list, mode: str = "bilinear") -> torch.Tensor:
    """Applies the plan_affine thetas (None = identity) to [P,C,S,S] plans."""
    idx = [i for i, th in enumerate(thetas) if th is not None]
    if not idx:
        return plans
    th = torch.tensor(np.stack([thetas[i] for i in idx]), dtype=torch.float32)
    sub = plans[idx]
    grid = F.affine_grid(th, list(sub.shape), align_corners=False)
    out = plans.clone()
    out[idx] = F.grid_sample(sub, grid, mode=mode, padding_mode="zeros", align_corners=False)
    return out


def rotate_directions(maps: torch.Tensor, thetas: list) -> torch.Tensor:
    """[P, 2k, g, g] per-direction maps (k directions around the circle,
    twice: depth, then window) of plans warped by plan_affine thetas: the
    direction phi of a warped plan is phi - rotation in the original, so the
    channels are shifted (linearly between neighbours) by the rotation."""
    out = maps.clone()
    k = maps.shape[1] // 2
    for i, th in enumerate(thetas):
        if th is None:
            continue
        s = math.atan2(th[1, 0], th[0, 0]) / (2 * math.pi / k)  # rotation in bins
        m = math.ceil(s)
        f = m - s
        for part in (slice(0, k), slice(k, 2 * k)):
            x = maps[i, part]
            out[i, part] = (1 - f) * torch.roll(x, m, dims=0) + f * torch.roll(x, m - 1, dims=0)
    return out


class Batcher:
    """Draws single-frame and sequence batches from a pool."""

    def __init__(self, pool: list[FloorSample], cfg: ModelConfig, seed: int, augment: bool = True,
                 rooms: np.ndarray | None = None, geometry: dict | None = None,
                 plan_rays: np.ndarray | None = None):
        """rooms: the pool's room maps (build_room_maps), for the auxiliary
        room-type targets; geometry: the pool's ray-cast targets
        (geometry.build_targets; needs rooms), for the geometric match's
        depth heads; plan_rays: the pool plans' marched rays (walls.plan_rays),
        for a tiny-walls model. None leaves any of them out of the batches."""
        if rooms is not None and cfg.room_classes != OUTSIDE + 1:
            raise ValueError(f"room maps have {OUTSIDE + 1} classes, the model {cfg.room_classes}")
        if geometry is not None and rooms is None:
            raise ValueError("geometry targets are masked by the room maps: pass both")
        self.pool, self.cfg, self.augment, self.rooms, self.geometry = pool, cfg, augment, rooms, geometry
        self.plan_rays = plan_rays
        self.rng = np.random.default_rng(seed)

    def batch(self, plans: int, frames_per_plan: int, seq_len: int = 1) -> dict:
        """plans x frames_per_plan targets; with seq_len > 1 each target comes
        with the seq_len - 1 frames before it in its walk."""
        cfg, rng = self.cfg, self.rng
        idx = rng.choice(len(self.pool), plans, replace=False)
        plan_t, valid_t, frames, xy, yaw, plan_of, thetas = [], [], [], [], [], [], []
        frame_room, room_maps, view_geo, plan_geo, scale = [], [], [], [], []
        for pi, i in enumerate(idx):
            fs = self.pool[i]
            n_walks, n_t = fs.xy.shape[:2]
            w = rng.integers(0, n_walks, frames_per_plan)
            t = rng.integers(seq_len - 1, n_t, frames_per_plan)
            sel_xy = fs.xy[w, t]
            sel_yaw = fs.yaw[w, t]
            if self.rooms is not None:
                ij = np.clip(sel_xy.astype(int), 0, fs.plan.shape[-1] - 1)
                frame_room.append(self.rooms[i][ij[:, 1], ij[:, 0]])
                room_maps.append(self.rooms[i])
            if self.geometry is not None:  # before augmentation: what the camera sees does not move
                geo = self.geometry
                view_geo.append(np.concatenate([geo["view_depth"][i][w, t], geo["view_window"][i][w, t]], axis=1))
                plan_geo.append(np.concatenate([geo["plan_depth"][i], geo["plan_window"][i]]).astype(np.float32))
                scale.append(geo["log_cells_per_m"][i])
            theta = None
            if self.augment and rng.random() < 0.8:
                theta, sel_xy, sel_yaw = plan_affine(fs.plan.shape[-1], sel_xy, sel_yaw, rng, fs.valid)
            plan_t.append(fs.plan)
            thetas.append(theta)
            valid_t.append(fs.valid)
            for k in range(frames_per_plan):
                frames.append(fs.frames[w[k], t[k] - seq_len + 1: t[k] + 1])
                plan_of.append(pi)
            xy.append(sel_xy)
            yaw.append(sel_yaw)
        frames = np.stack(frames)
        hw = frames.shape[-3:-1]
        f = frames_to_tensor(frames, cfg.image.size, cfg.mean, cfg.std)  # [B, M, 3, S, S]
        b, m = f.shape[:2]
        f = f.reshape(b * m, *f.shape[2:])
        if self.augment:
            f = augment_frames(f, rng, cfg.mean, cfg.std, hw)
        plan_of = torch.tensor(plan_of)
        out = {}
        if self.rooms is not None:
            # the room map warped like its plan (nearest), read at token centres
            maps = torch.from_numpy(np.stack(room_maps)).float()[:, None]
            warped = warp_plans(maps + 1.0, thetas, mode="nearest")[:, 0]  # 0 = moved in from outside
            r = cfg.floorplan.patch
            cells = warped[:, r // 2::r, r // 2::r].round().long() - 1
            out["plan_rooms"] = cells.masked_fill(cells < 0, OUTSIDE).flatten(1)  # [P, g*g]
            out["frame_room"] = torch.from_numpy(np.concatenate(frame_room)).long()  # [B]
        if self.geometry is not None:
            out["view_geo"] = torch.from_numpy(np.concatenate(view_geo).astype(np.float32))  # [B, 2v]
            # nearest, not bilinear: a bilinear mix of neighbouring cells' ray
            # lengths across a wall is no cell's ray length. The source cell
            # nearest to a warped cell centre is up to ~0.7 cells away; where
            # it lies in another room than the centre (a wall between them)
            # the cell is left out of the loss.
            out["plan_geo"] = rotate_directions(
                warp_plans(torch.from_numpy(np.stack(plan_geo)), thetas, mode="nearest"), thetas)
            src = torch.from_numpy(np.stack(room_maps)[:, r // 2::r, r // 2::r]).float()[:, None] + 1.0
            src = warp_plans(src, thetas, mode="nearest")[:, 0].round().long().flatten(1) - 1
            out["log_cells_per_m"] = torch.tensor(scale, dtype=torch.float32)  # [P]
            out["plan_inside"] = ((out["plan_rooms"] != OUTSIDE) & (src == out["plan_rooms"])).float()  # [P, g*g]
            if "plan_wall" in geo:  # the wall map a marched plan side predicts, moved like the plan
                walls = torch.from_numpy(np.stack([geo["plan_wall"][i] for i in idx])).float()[:, None]
                out["plan_wall"] = warp_plans(walls, thetas, mode="nearest")[:, 0].round().long().flatten(1)
        if self.plan_rays is not None:  # moved like the plan, as the ray-cast targets are
            rays = torch.from_numpy(self.plan_rays[idx].astype(np.float32))
            out["plan_rays"] = rotate_directions(warp_plans(rays, thetas, mode="nearest"), thetas)
        return out | {
            "plans": warp_plans(torch.from_numpy(np.stack(plan_t)), thetas),
            "plan_of": plan_of,
            "frames": f.reshape(b, m, *f.shape[1:]),
            "xy": torch.from_numpy(np.concatenate(xy)).float(),
            "yaw": torch.from_numpy(np.concatenate(yaw)).float(),
            "valid": torch.from_numpy(np.stack(valid_t)[plan_of.numpy()][:, None].astype(np.float32)),
        }
