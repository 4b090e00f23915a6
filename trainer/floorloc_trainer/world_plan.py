"""Floor plan rasterisation for the synthetic world (see world.py).

Pixel coordinates are continuous: pixel (i, j) covers [i, i+1) x [j, j+1),
its centre is (i + 0.5, j + 0.5); the integer pixel holding a point p is
floor(p). This is the floorplan pixel frame of docs/model-bundle.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from . import world_core as _w

PLAN_STYLES = ("mono", "filled", "hatched", "blueprint", "outline")

ROOM_FILLS = {
    "kitchen": (250, 234, 175), "bedroom": (222, 210, 242), "bathroom": (196, 234, 246),
    "office": (212, 236, 204), "lounge": (250, 214, 188), "corridor": (232, 232, 232),
    "stairs": (205, 212, 226), "dining": (246, 206, 214), "storage": (226, 214, 190),
}
ABBREV = {"kitchen": "kit", "bedroom": "bed", "bathroom": "bath", "office": "off", "lounge": "lng",
          "corridor": "corr", "stairs": "st", "dining": "din", "storage": "stor"}


@lru_cache(maxsize=64)
def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: fixed bitmap font
        return ImageFont.load_default()


@lru_cache(maxsize=2048)
def _text_tile(text: str, size: int, vertical: bool) -> Image.Image:
    """An 'L' mask of the text, tightly cropped (rotated 90 deg when vertical)."""
    f = _font(size)
    l, t, r, b = f.getbbox(text)
    tile = Image.new("L", (max(1, r - l), max(1, b - t)), 0)
    ImageDraw.Draw(tile).text((-l, -t), text, fill=255, font=f)
    return tile.transpose(Image.Transpose.ROTATE_90) if vertical else tile


@dataclass
class Plan:
    image: np.ndarray  # (H, W, 3) uint8
    ppm: float  # pixels per meter of this image
    rotation_deg: float  # counter-clockwise as displayed
    style: str
    affine: np.ndarray  # (2, 3): plan px = affine[:, :2] @ world_m + affine[:, 2]

    @property
    def meters_per_px(self) -> float:
        return 1.0 / self.ppm

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])

    def to_px(self, xy_m) -> np.ndarray:
        xy = np.asarray(xy_m, float)
        return xy @ self.affine[:, :2].T + self.affine[:, 2]

    def to_world(self, xy_px) -> np.ndarray:
        inv = np.linalg.inv(self.affine[:, :2])
        return (np.asarray(xy_px, float) - self.affine[:, 2]) @ inv.T

    def yaw_to_plan(self, yaw_rad):
        """World yaw -> plan yaw; both: 0 = +x, CCW as displayed positive."""
        return _w.wrap_angle(np.asarray(yaw_rad, float) + math.radians(self.rotation_deg))

    def yaw_to_world(self, yaw_plan_rad):
        return _w.wrap_angle(np.asarray(yaw_plan_rad, float) - math.radians(self.rotation_deg))

    def pose_to_plan(self, pose) -> tuple[float, float, float]:
        """(x_px, y_px, yaw_plan_rad) of a world pose."""
        p = self.to_px([pose.x, pose.y])
        return float(p[0]), float(p[1]), float(self.yaw_to_plan(pose.yaw))


def _jitter(rng, col, amount=10):
    return tuple(int(np.clip(c + rng.integers(-amount, amount + 1), 0, 255)) for c in col)


def _make_style(name, rng):
    dark = _jitter(rng, (25, 25, 28), 20)
    s = dict(name=name, bg=(255, 255, 255), wall=dark, wall_mode="solid", fill=False, fill_alpha=1.0,
             furn=_jitter(rng, (105, 105, 112), 25), text=dark, win_fill=None, centre_line=rng.random() < 0.4,
             ext_t=rng.uniform(0.18, 0.3), int_t=rng.uniform(0.08, 0.15), text_m=rng.uniform(0.32, 0.55),
             case=("upper", "title", "lower")[int(rng.integers(3))], furniture=rng.random() < 0.92,
             hatch_period=int(rng.integers(3, 6)))
    if name == "filled":
        s.update(bg=(250, 250, 248), wall=_jitter(rng, (70, 70, 76), 20), fill=True, win_fill=(205, 228, 246))
    elif name == "hatched":
        s.update(wall_mode="hatched")
    elif name == "blueprint":
        s.update(bg=_jitter(rng, (30, 62, 122), 12), wall=(238, 242, 252), furn=(170, 192, 232),
                 text=(240, 244, 255))
    elif name == "outline":
        s.update(bg=_jitter(rng, (246, 242, 232), 6), wall=_jitter(rng, (60, 50, 42), 15), wall_mode="outline",
                 fill=rng.random() < 0.5, fill_alpha=0.55)
    return s


def _label(t, case):
    return t.upper() if case == "upper" else (t.title() if case == "title" else t)


def render_plan(floor, rng: np.random.Generator, ppm: float | None = None, style: str | int | None = None,
                rotation_deg: float | None = None, margin_px: int | None = None) -> Plan:
    """Rasterise a floor. ppm None: random 8-40 px/m with the long side kept in
    ~100-800 px; style: a PLAN_STYLES name or index, None random; rotation_deg:
    counter-clockwise as displayed, None = 0 (canvas expanded, white fill)."""
    L = max(floor.width, floor.height)
    if ppm is None:
        ppm = float(np.exp(rng.uniform(math.log(8.0), math.log(40.0))))
        ppm = float(np.clip(ppm, 100.0 / L, 800.0 / L))
    ppm = float(ppm)
    if style is None:
        style = PLAN_STYLES[int(rng.choice(len(PLAN_STYLES), p=[0.25, 0.3, 0.2, 0.1, 0.15]))]
    elif isinstance(style, (int, np.integer)):
        style = PLAN_STYLES[int(style) % len(PLAN_STYLES)]
    st = _make_style(style, rng)
    rot = 0.0 if rotation_deg is None else float(rotation_deg)
    m = int(rng.integers(4, 17)) if margin_px is None else int(margin_px)
    m = max(m, int(math.ceil(st["ext_t"] * ppm / 2)) + 2)
    W0 = int(math.ceil(floor.width * ppm)) + 2 * m
    H0 = int(math.ceil(floor.height * ppm)) + 2 * m
    # world meters -> plan pixels; the rotation (CCW as displayed, y down) is
    # applied to the drawing coordinates, so nothing is resampled
    A = np.array([[ppm, 0.0, m], [0.0, ppm, m]])
    W1, H1 = W0, H0
    if rot % 360.0 != 0.0:
        th = math.radians(rot)
        c, s = math.cos(th), math.sin(th)
        W1 = int(math.ceil(abs(W0 * c) + abs(H0 * s) - 1e-6))
        H1 = int(math.ceil(abs(W0 * s) + abs(H0 * c) - 1e-6))
        R = np.array([[c, s], [-s, c]])
        c0, c1 = np.array([W0 / 2, H0 / 2]), np.array([W1 / 2, H1 / 2])
        A = np.concatenate([R @ A[:, :2], (R @ (A[:, 2] - c0) + c1)[:, None]], 1)
    a00, a01, a02, a10, a11, a12 = (float(v) for v in A.ravel())
    a02 -= 0.5  # PIL draws pixel centres at integers
    a12 -= 0.5

    def D(xy):  # world meters -> PIL drawing coordinates
        x, y = xy[0], xy[1]
        return (a00 * x + a01 * y + a02, a10 * x + a11 * y + a12)

    def Drect(x0, y0, x1, y1):
        return [D((x0, y0)), D((x1, y0)), D((x1, y1)), D((x0, y1))]

    pil = Image.new("RGB", (W1, H1), (255, 255, 255))
    draw = ImageDraw.Draw(pil)
    mm = m / ppm
    draw.polygon(Drect(-mm, -mm, (W0 - m) / ppm, (H0 - m) / ppm), fill=st["bg"])  # the unrotated canvas
    if st["fill"]:
        for r in floor.rooms:
            col = np.array(_jitter(rng, ROOM_FILLS[r.type], 6), float)
            col = st["fill_alpha"] * col + (1 - st["fill_alpha"]) * np.array(st["bg"], float)
            draw.polygon(Drect(*r.rect.tolist()), fill=tuple(int(v) for v in col))
    lw = max(1, int(round(ppm / 28)))
    if st["furniture"]:
        for f in floor.furniture:
            _draw_furniture(draw, f, D, st["furn"], st["bg"] if st["name"] != "blueprint" else None, lw)
        _draw_stair_arrows(draw, floor, D, st["furn"], lw)

    # walls: rectangles around the segments; ends that meet a door are not extended
    door_ends = {(round(x, 3), round(y, 3)) for d in floor.doors.tolist() for (x, y) in (d[:2], d[2:])}
    hatched = st["wall_mode"] != "solid"
    if hatched:
        mask_img = Image.new("L", (W1, H1), 0)
        mdraw = ImageDraw.Draw(mask_img)
    windows = []
    for seg, kind, rooms in zip(floor.walls.tolist(), floor.wall_kind.tolist(), floor.wall_rooms.tolist()):
        t = max((st["ext_t"] if min(rooms) < 0 else st["int_t"]) * ppm, 1.5) / ppm
        inset = 0.5 / ppm if t * ppm >= 4 else 0.0  # PIL fills boundary pixels: thick walls drawn 0.5 px inside
        e0 = 0.0 if (round(seg[0], 3), round(seg[1], 3)) in door_ends or kind == _w.WINDOW else t / 2
        e1 = 0.0 if (round(seg[2], 3), round(seg[3], 3)) in door_ends or kind == _w.WINDOW else t / 2
        h = t / 2 - inset
        x0, y0, x1, y1 = seg
        if y0 == y1:
            r = (min(x0, x1) - e0 + inset, y0 - h, max(x0, x1) + e1 - inset, y0 + h)
        else:
            r = (x0 - h, min(y0, y1) - e0 + inset, x0 + h, max(y0, y1) + e1 - inset)
        if kind == _w.WINDOW:
            windows.append((r, y0 == y1))
        elif hatched:
            mdraw.polygon(Drect(*r), fill=255)
        else:
            draw.polygon(Drect(*r), fill=st["wall"])
    if hatched:
        img = np.array(pil)
        mask = np.asarray(mask_img) > 0
        inner = mask.copy()
        inner[1:, :] &= mask[:-1, :]
        inner[:-1, :] &= mask[1:, :]
        inner[:, 1:] &= mask[:, :-1]
        inner[:, :-1] &= mask[:, 1:]
        edge = mask & ~inner
        if st["wall_mode"] == "hatched":
            yy, xx = np.nonzero(inner)
            on = ((xx + yy) % st["hatch_period"]) == 0
            img[yy[on], xx[on]] = st["wall"]
            img[yy[~on], xx[~on]] = st["bg"]
        else:
            img[inner] = st["bg"]
        img[edge] = st["wall"]
        pil = Image.fromarray(img)
        draw = ImageDraw.Draw(pil)
    # windows: thin double lines (and sometimes a centre line) across the wall
    win_fill = st["win_fill"] if st["win_fill"] is not None else st["bg"]
    for (x0, y0, x1, y1), horiz in windows:
        draw.polygon(Drect(x0, y0, x1, y1), fill=win_fill)
        if horiz:
            lines = [((x0, y0), (x1, y0)), ((x0, y1), (x1, y1)), ((x0, y0), (x0, y1)), ((x1, y0), (x1, y1))]
            if st["centre_line"] and (y1 - y0) * ppm >= 5:
                lines.append(((x0, (y0 + y1) / 2), (x1, (y0 + y1) / 2)))
        else:
            lines = [((x0, y0), (x0, y1)), ((x1, y0), (x1, y1)), ((x0, y0), (x1, y0)), ((x0, y1), (x1, y1))]
            if st["centre_line"] and (x1 - x0) * ppm >= 5:
                lines.append((((x0 + x1) / 2, y0), ((x0 + x1) / 2, y1)))
        for p, q in lines:
            draw.line([D(p), D(q)], fill=st["wall"], width=1)
    # doors: leaf + quarter swing arc
    for seg, hinge, swing in zip(floor.doors, floor.door_hinge, floor.door_swing):
        a, b = (seg[:2], seg[2:]) if hinge == 0 else (seg[2:], seg[:2])
        width = float(np.hypot(*(b - a)))
        nrm = np.array([0.0, 1.0]) if seg[1] == seg[3] else np.array([1.0, 0.0])
        if np.dot(floor.rooms[int(swing)].center - a, nrm) < 0:
            nrm = -nrm
        open_end = a + nrm * width
        ha, hb, ho = np.array(D(a)), np.array(D(b)), np.array(D(open_end))
        draw.line([tuple(ha), tuple(ho)], fill=st["wall"], width=lw)
        rpx = width * ppm
        a_closed = math.degrees(math.atan2(hb[1] - ha[1], hb[0] - ha[0]))
        a_open = math.degrees(math.atan2(ho[1] - ha[1], ho[0] - ha[0]))
        if (a_open - a_closed) % 360 > 180:
            a_closed, a_open = a_open, a_closed
        draw.arc([ha[0] - rpx, ha[1] - rpx, ha[0] + rpx, ha[1] + rpx], a_closed, a_open, fill=st["furn"],
                 width=1)
    # labels
    size0 = max(6, int(round(st["text_m"] * ppm)))
    for r in floor.rooms:
        _draw_label(pil, r, D, ppm, rot, size0, st)
    return Plan(image=np.asarray(pil).copy(), ppm=ppm, rotation_deg=rot, style=style, affine=A)


def _draw_label(pil, room, D, ppm, rot, size0, st):
    x0, y0, x1, y1 = room.rect.tolist()
    rw, rh = (x1 - x0) * ppm * 0.9, (y1 - y0) * ppm * 0.9
    cx, cy = D(((x0 + x1) / 2, (y0 + y1) / 2))
    cx, cy = cx + 0.5, cy + 0.5
    full, short = _label(room.type, st["case"]), _label(ABBREV[room.type], st["case"])
    orders = (True, False) if rh > rw else (False, True)
    for text in (full, short):
        for size in sorted({max(6, size0), max(6, int(size0 * 0.75))}, reverse=True):
            for vertical in orders:
                tile = _text_tile(text, size, vertical)
                if tile.width <= rw and tile.height <= rh:
                    if rot % 360.0 != 0.0:
                        tile = tile.rotate(rot, resample=Image.Resampling.BILINEAR, expand=True)
                    pil.paste(st["text"], (int(round(cx - tile.width / 2)), int(round(cy - tile.height / 2))), tile)
                    return


def _local(f, D):
    c, s = math.cos(f.angle), math.sin(f.angle)

    def L(lx, ly):
        return D((f.cx + c * lx - s * ly, f.cy + s * lx + c * ly))
    return L


def _poly(draw, L, pts, col, fill, lw):
    draw.polygon([L(x, y) for x, y in pts], outline=col, fill=fill, width=lw)


def _ellipse(draw, L, cx, cy, rx, ry, col, fill, lw, n=16):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    draw.polygon([L(cx + rx * math.cos(a), cy + ry * math.sin(a)) for a in t], outline=col, fill=fill, width=lw)


def _draw_furniture(draw, f, D, col, fill, lw):
    L = _local(f, D)
    w, d = f.w / 2, f.d / 2
    box = [(-w, -d), (w, -d), (w, d), (-w, d)]
    k = f.kind
    _poly(draw, L, box, col, fill, lw)
    if k == "bed":
        n = 2 if f.w > 1.2 else 1
        pw = (f.w - 0.15 * (n + 1)) / n
        for i in range(n):
            x0 = -w + 0.15 + i * (pw + 0.15)
            _poly(draw, L, [(x0, -d + 0.08), (x0 + pw, -d + 0.08), (x0 + pw, -d + 0.38), (x0, -d + 0.38)],
                  col, None, 1)
        draw.line([L(-w, -d + 0.6), L(w, -d + 0.6)], fill=col, width=1)
        draw.line([L(-w, -d + 0.6), L(w, -d + 1.0)], fill=col, width=1)
    elif k in ("sofa", "armchair"):
        _poly(draw, L, [(-w, -d), (w, -d), (w, -d + 0.22), (-w, -d + 0.22)], col, None, 1)
        for sx in (-1, 1):
            draw.line([L(sx * (w - 0.18), -d + 0.22), L(sx * (w - 0.18), d)], fill=col, width=1)
    elif k in ("tub",):
        _poly(draw, L, [(-w + 0.07, -d + 0.07), (w - 0.07, -d + 0.07), (w - 0.07, d - 0.07), (-w + 0.07, d - 0.07)],
              col, None, 1)
        _ellipse(draw, L, -w + 0.25, 0, 0.04, 0.04, col, None, 1, 8)
    elif k == "toilet":
        draw.line([L(-w, -d + 0.18), L(w, -d + 0.18)], fill=col, width=1)
        _ellipse(draw, L, 0, 0.1, w * 0.85, d - 0.23, col, None, 1)
    elif k == "vanity":
        _ellipse(draw, L, 0, 0.02, min(w, 0.25) * 0.8, d * 0.6, col, None, 1)
    elif k in ("shower", "fridge", "box"):
        draw.line([L(-w, -d), L(w, d)], fill=col, width=1)
        draw.line([L(-w, d), L(w, -d)], fill=col, width=1)
    elif k == "shelves":
        draw.line([L(-w, 0), L(w, 0)], fill=col, width=1)
        for x in np.arange(-w, w, 0.4)[1:]:
            draw.line([L(x, -d), L(x, d)], fill=col, width=1)
    elif k == "counter":
        draw.line([L(-w, d - 0.05), L(w, d - 0.05)], fill=col, width=1)
        if f.w > 1.5:  # sink and hob
            _poly(draw, L, [(-w + 0.25, -d + 0.1), (-w + 0.75, -d + 0.1), (-w + 0.75, d - 0.15),
                            (-w + 0.25, d - 0.15)], col, None, 1)
            for hx in (0.15, 0.45):
                for hy in (-0.12, 0.12):
                    _ellipse(draw, L, w - 0.6 + hx, hy, 0.08, 0.08, col, None, 1, 8)
    elif k == "wardrobe":
        draw.line([L(-w, d - 0.08), L(w, d - 0.08)], fill=col, width=1)
        draw.line([L(0, -d), L(0, d - 0.08)], fill=col, width=1)
    elif k == "chair":
        draw.line([L(-w, -d + 0.1), L(w, -d + 0.1)], fill=col, width=1)
    elif k == "desk":
        _poly(draw, L, [(-w + 0.1, -d + 0.05), (-w + 0.45, -d + 0.05), (-w + 0.45, -d + 0.3), (-w + 0.1, -d + 0.3)],
              col, None, 1)
    elif k == "tv_stand":
        draw.line([L(-w + 0.1, -d + 0.08), L(w - 0.1, -d + 0.08)], fill=col, width=2)
    elif k in ("dining_table", "low_table", "island"):
        _poly(draw, L, [(-w + 0.06, -d + 0.06), (w - 0.06, -d + 0.06), (w - 0.06, d - 0.06), (-w + 0.06, d - 0.06)],
              col, None, 1)


def _draw_stair_arrows(draw, floor, D, col, lw):
    steps = [f for f in floor.furniture if f.kind == "step"]
    by_room: dict[int, list] = {}
    for f in steps:
        by_room.setdefault(f.room, []).append(f)
    for fl in by_room.values():
        fl.sort(key=lambda f: f.height)
        a, b = np.array(D([fl[0].cx, fl[0].cy])), np.array(D([fl[-1].cx, fl[-1].cy]))
        draw.line([tuple(a), tuple(b)], fill=col, width=lw)
        v = b - a
        n = float(np.hypot(*v))
        if n < 1e-6:
            continue
        v /= n
        side = np.array([-v[1], v[0]])
        hl = max(3.0, n * 0.15)
        draw.polygon([tuple(b), tuple(b - v * hl + side * hl * 0.5), tuple(b - v * hl - side * hl * 0.5)], fill=col)


def draw_poses(plan: Plan, poses, color=(230, 30, 30), length_m: float = 0.8, path: bool = False) -> np.ndarray:
    """A copy of the plan image with each pose drawn as a dot and a yaw arrow."""
    pil = Image.fromarray(plan.image.copy())
    draw = ImageDraw.Draw(pil)
    r = max(2.0, 0.12 * plan.ppm)
    prev = None
    for k, p in enumerate(poses):
        x, y, yaw = plan.pose_to_plan(p)
        c = color if k == len(poses) - 1 or not path else tuple(int(v * 0.6 + 100) for v in color)
        tip = (x + math.cos(yaw) * length_m * plan.ppm, y - math.sin(yaw) * length_m * plan.ppm)
        if path and prev is not None:
            draw.line([(prev[0] - 0.5, prev[1] - 0.5), (x - 0.5, y - 0.5)], fill=(40, 160, 40), width=1)
        draw.line([(x - 0.5, y - 0.5), (tip[0] - 0.5, tip[1] - 0.5)], fill=c, width=2)
        draw.ellipse([x - 0.5 - r, y - 0.5 - r, x - 0.5 + r, y - 0.5 + r], fill=c)
        prev = (x, y)
    return np.asarray(pil)
