"""Data types, constants and angle helpers of the synthetic world (see world.py).

World frame (meters): origin at the top-left corner of the footprint's
bounding box, x to the right, y DOWN (the plan image before rotation).
Yaw (radians): 0 looks toward +x, positive is counter-clockwise as displayed,
so a yaw ``t`` looks along ``(cos t, -sin t)`` in this y-down frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ROOM_TYPES = [
    "kitchen", "bedroom", "bathroom", "office", "lounge",
    "corridor", "stairs", "dining", "storage",
]
ROOM_TYPE_INDEX = {t: i for i, t in enumerate(ROOM_TYPES)}

WALL, WINDOW = 0, 1  # wall segment kinds (doors are gaps, listed in Floor.doors)
SEGMENT_KINDS = ("wall", "window")

MIN_ROOM_DM = 25  # rooms are at least 2.5 m per side (corridors excepted)
DOOR_MIN_OVERLAP_DM = 14  # a shared wall must be this long to hold a door

SPLIT_BASES = {"train": 0, "val": 1_000_000, "test": 2_000_000}
SPLIT_SIZE = 1_000_000
# bumped whenever the same seed yields different floors, plans, views or walks; part of
# every cached pool's name and of a bundle's training description
# 2: walks look ahead along the path into open space (world_walk.open_yaw)
WORLD_VERSION = 2


def make_rng(seed: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(int(seed)))


# --------------------------------------------------------------------------
# data


@dataclass
class Room:
    index: int
    type: str
    rect: np.ndarray  # (4,) x0, y0, x1, y1 meters

    @property
    def type_index(self) -> int:
        return ROOM_TYPE_INDEX[self.type]

    @property
    def center(self) -> np.ndarray:
        return np.array([(self.rect[0] + self.rect[2]) / 2, (self.rect[1] + self.rect[3]) / 2])

    @property
    def size(self) -> tuple[float, float]:
        return float(self.rect[2] - self.rect[0]), float(self.rect[3] - self.rect[1])

    @property
    def area(self) -> float:
        w, h = self.size
        return w * h


@dataclass
class Furniture:
    kind: str
    room: int
    cx: float
    cy: float
    w: float  # extent along the box's local x
    d: float  # extent along the box's local y (local +y is the item's front)
    angle: float  # local -> world rotation: world = c + [[c,-s],[s,c]] @ local
    height: float

    @property
    def corners(self) -> np.ndarray:
        c, s = math.cos(self.angle), math.sin(self.angle)
        loc = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * [self.w / 2, self.d / 2]
        return np.stack([self.cx + c * loc[:, 0] - s * loc[:, 1],
                         self.cy + s * loc[:, 0] + c * loc[:, 1]], 1)

    @property
    def rect(self) -> list[float]:
        """Axis-aligned bounding rectangle x0, y0, x1, y1."""
        c, s = abs(math.cos(self.angle)), abs(math.sin(self.angle))
        ex = c * self.w / 2 + s * self.d / 2
        ey = s * self.w / 2 + c * self.d / 2
        return [self.cx - ex, self.cy - ey, self.cx + ex, self.cy + ey]


@dataclass
class Floor:
    seed: int
    width: float  # bounding box of the footprint, meters
    height: float
    rooms: list[Room]
    walls: np.ndarray  # (N,4) x0,y0,x1,y1 meters, axis-aligned
    wall_kind: np.ndarray  # (N,) WALL / WINDOW
    wall_rooms: np.ndarray  # (N,2) room on each side (north/west first), -1 = outside
    doors: np.ndarray  # (D,4) door gaps x0,y0,x1,y1 meters
    door_rooms: np.ndarray  # (D,2)
    door_hinge: np.ndarray  # (D,) 0 or 1: endpoint the leaf hangs on
    door_swing: np.ndarray  # (D,) room index the leaf swings into
    furniture: list[Furniture]
    outline: np.ndarray  # (K,2) footprint polygon, clockwise as displayed
    cutout: np.ndarray | None  # (4,) rect cut from the bounding box (L-shape) or None
    grid: np.ndarray  # (H_dm, W_dm) int16 room index per 0.1 m cell, -1 outside
    ceiling_h: float = 2.7
    door_h: float = 2.05
    sill_h: float = 0.9
    lintel_h: float = 2.1
    look_seed: int = 0  # per-floor colour jitter for the renderers
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def room_types(self) -> list[str]:
        return [r.type for r in self.rooms]

    @property
    def room_rects(self) -> np.ndarray:
        return np.array([r.rect for r in self.rooms]).reshape(-1, 4)

    @property
    def is_ambiguous(self) -> bool:
        """True when a room type other than corridor occurs twice or more."""
        types = [t for t in self.room_types if t != "corridor"]
        return len(types) != len(set(types))

    @property
    def area(self) -> float:
        a = self.width * self.height
        if self.cutout is not None:
            a -= (self.cutout[2] - self.cutout[0]) * (self.cutout[3] - self.cutout[1])
        return float(a)

    def room_at(self, x, y) -> np.ndarray | int:
        """Room index at world points (meters), -1 outside the footprint."""
        xa, ya = np.asarray(x, float), np.asarray(y, float)
        ix = np.floor(xa * 10.0).astype(np.int64)
        iy = np.floor(ya * 10.0).astype(np.int64)
        h, w = self.grid.shape
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        out = np.where(inside, self.grid[np.clip(iy, 0, h - 1), np.clip(ix, 0, w - 1)], -1)
        return int(out) if out.ndim == 0 else out

    def furniture_arrays(self) -> dict:
        """Cached arrays of the furniture boxes (centres, half extents, rotation)."""
        fa = self.cache.get("furniture")
        if fa is None:
            f = self.furniture
            fa = {
                "c": np.array([[b.cx, b.cy] for b in f], float).reshape(-1, 2),
                "half": np.array([[b.w / 2, b.d / 2] for b in f], float).reshape(-1, 2),
                "cos": np.array([math.cos(b.angle) for b in f], float),
                "sin": np.array([math.sin(b.angle) for b in f], float),
                "h": np.array([b.height for b in f], float),
            }
            self.cache["furniture"] = fa
        return fa

    def point_free(self, x: float, y: float, clearance: float = 0.2) -> bool:
        """Inside the footprint and at least `clearance` away from furniture."""
        if self.room_at(x, y) < 0:
            return False
        fa = self.furniture_arrays()
        if len(fa["h"]) == 0:
            return True
        dx, dy = x - fa["c"][:, 0], y - fa["c"][:, 1]
        lx = fa["cos"] * dx + fa["sin"] * dy
        ly = -fa["sin"] * dx + fa["cos"] * dy
        inside = (np.abs(lx) < fa["half"][:, 0] + clearance) & (np.abs(ly) < fa["half"][:, 1] + clearance)
        return not bool(inside.any())

    def wall_distance(self, x: float, y: float, yaw, max_m: float = 30.0) -> np.ndarray:
        """Meters from (x, y) along each world yaw to the first wall or window
        (door gaps let rays through; furniture does not stop them), capped at
        max_m. Walls are axis-aligned segments, so this is exact."""
        yaw = np.atleast_1d(np.asarray(yaw, float))
        dx, dy = np.cos(yaw)[:, None], -np.sin(yaw)[:, None]
        seg = self.cache.get("wall_segments")
        if seg is None:  # per wall: horizontal?, extent along it, its line (cached like the furniture)
            w = np.asarray(self.walls, float)
            horiz = (w[:, 1] == w[:, 3])[None]
            seg = (horiz, np.where(horiz, np.minimum(w[:, 0], w[:, 2]), np.minimum(w[:, 1], w[:, 3])),
                   np.where(horiz, np.maximum(w[:, 0], w[:, 2]), np.maximum(w[:, 1], w[:, 3])),
                   np.where(horiz, w[:, 1], w[:, 0]))
            self.cache["wall_segments"] = seg
        horiz, lo, hi, line = seg
        o_n, d_n = np.where(horiz, y, x), np.where(horiz, dy, dx)  # across the wall
        o_a, d_a = np.where(horiz, x, y), np.where(horiz, dx, dy)  # along it
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (line - o_n) / d_n
        along = o_a + t * d_a
        hit = (t > 1e-9) & (along >= lo - 1e-9) & (along <= hi + 1e-9) & np.isfinite(t)
        return np.minimum(np.where(hit, t, np.inf).min(axis=1), max_m)

    def door_count(self, room: int) -> int:
        return int((self.door_rooms == room).any(1).sum()) if len(self.door_rooms) else 0


@dataclass
class Pose:
    x: float  # meters, world frame
    y: float
    yaw: float  # radians, world frame (see module doc)
    cam_height: float = 1.5
    hfov_deg: float = 70.0
    pitch_deg: float = 0.0  # positive looks up (the horizon moves down)
    roll_deg: float = 0.0  # positive rolls the camera clockwise: the image turns counter-clockwise
    room_index: int = -1

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def yaw_deg(self) -> float:
        return math.degrees(wrap_angle(self.yaw))


def wrap_angle(a):
    """Wrap radians to (-pi, pi]."""
    w = np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)
    return float(w) if np.ndim(w) == 0 else w


def yaw_vector(yaw) -> np.ndarray:
    """Unit direction of a yaw in the y-down world / pixel frame."""
    yaw = np.asarray(yaw, float)
    return np.stack([np.cos(yaw), -np.sin(yaw)], -1)


def vector_yaw(dx, dy):
    """Yaw of a direction given in the y-down frame."""
    return np.arctan2(-np.asarray(dy, float), np.asarray(dx, float))
