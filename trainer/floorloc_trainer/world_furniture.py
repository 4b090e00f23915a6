"""Furniture per room type, placed greedily against walls and clear of doors."""
from __future__ import annotations

import math

from .world_core import Furniture, Room


# --------------------------------------------------------------------------
# furniture (meters)


class _Placer:
    """Greedy placement with axis-aligned bounding box collision tests."""

    def __init__(self, rng, room: Room, door_zones, out, ceiling_h):
        self.rng, self.room, self.out = rng, room, out
        self.rr = [float(v) for v in room.rect]
        self.blocked = list(door_zones)
        self.ceiling_h = ceiling_h

    def free(self, rect, gap=0.05):
        x0, y0, x1, y1 = self.rr
        if rect[0] < x0 + 0.01 or rect[1] < y0 + 0.01 or rect[2] > x1 - 0.01 or rect[3] > y1 - 0.01:
            return False
        for b in self.blocked:
            if rect[0] < b[2] + gap and b[0] < rect[2] + gap and rect[1] < b[3] + gap and b[1] < rect[3] + gap:
                return False
        return True

    def add(self, kind, cx, cy, w, d, angle, h, force=False, block=True):
        f = Furniture(kind, self.room.index, float(cx), float(cy), float(w), float(d), float(angle), float(h))
        r = f.rect
        if not force and not self.free(r):
            return None
        self.out.append(f)
        if block:
            self.blocked.append(r)
        return f

    def wall_slot(self, w, d, side, along, off=0.03):
        """Centre and angle of a w x d item with its back against wall `side`
        (0 north, 1 south, 2 west, 3 east); `along` in [0,1] positions it."""
        x0, y0, x1, y1 = self.rr
        if side in (0, 1):
            span = (x1 - x0) - w - 0.1
            cx = x0 + 0.05 + w / 2 + max(span, 0) * along
            cy = y0 + off + d / 2 if side == 0 else y1 - off - d / 2
            ang = 0.0 if side == 0 else math.pi
        else:
            span = (y1 - y0) - w - 0.1
            cy = y0 + 0.05 + w / 2 + max(span, 0) * along
            cx = x0 + off + d / 2 if side == 2 else x1 - off - d / 2
            ang = -math.pi / 2 if side == 2 else math.pi / 2
        return cx, cy, ang

    def against_wall(self, kind, w, d, h, sides=None, tries=12, along=None):
        rng = self.rng
        sides = list(range(4)) if sides is None else list(sides)
        for _ in range(tries):
            side = sides[int(rng.integers(len(sides)))]
            a = rng.random() if along is None else along
            cx, cy, ang = self.wall_slot(w, d, side, a)
            f = self.add(kind, cx, cy, w, d, ang, h)
            if f is not None:
                return f, side
        return None, None

    def in_front(self, base: Furniture, kind, w, d, h, dist, angle_jitter=0.0, lateral=0.0):
        """An item placed in front of `base` (along its local +y), facing it."""
        c, s = math.cos(base.angle), math.sin(base.angle)
        ly = base.d / 2 + dist + d / 2
        cx = base.cx + c * lateral - s * ly
        cy = base.cy + s * lateral + c * ly
        ang = base.angle + math.pi + self.rng.uniform(-angle_jitter, angle_jitter)
        return self.add(kind, cx, cy, w, d, ang, h)


def furnish(rng, floor_rooms, door_segs, door_rooms, ceiling_h):
    out: list[Furniture] = []
    door_list = list(zip(door_segs.tolist(), door_rooms.tolist()))
    for room in floor_rooms:
        zones = []
        for (dx0, dy0, dx1, dy1), pair in door_list:
            if room.index not in pair:
                continue
            x0, y0, x1, y1 = room.rect
            if dy0 == dy1:  # horizontal door
                into = 1.0 if abs(dy0 - y0) < 1e-6 else -1.0
                zones.append([min(dx0, dx1) - 0.2, min(dy0, dy0 + into * 1.1), max(dx0, dx1) + 0.2,
                              max(dy0, dy0 + into * 1.1)])
            else:
                into = 1.0 if abs(dx0 - x0) < 1e-6 else -1.0
                zones.append([min(dx0, dx0 + into * 1.1), min(dy0, dy1) - 0.2, max(dx0, dx0 + into * 1.1),
                              max(dy0, dy1) + 0.2])
        p = _Placer(rng, room, zones, out, ceiling_h)
        _FURNISH[room.type](p, rng, room)
    return out


def _f_bedroom(p, rng, room):
    w, h = room.size
    bw = rng.uniform(1.4, 1.8) if min(w, h) >= 3.0 else rng.uniform(0.9, 1.1)
    bed, side = p.against_wall("bed", bw, 2.0, 0.5)
    if bed is not None:
        for lat in (-1, 1):
            if rng.random() < 0.8:
                c, s = math.cos(bed.angle), math.sin(bed.angle)
                lx = lat * (bed.w / 2 + 0.3)
                ly = -bed.d / 2 + 0.23
                p.add("nightstand", bed.cx + c * lx - s * ly, bed.cy + s * lx + c * ly, 0.45, 0.4, bed.angle, 0.55)
    if rng.random() < 0.65:
        p.against_wall("wardrobe", rng.uniform(1.0, 2.0), 0.6, 2.0)


def _f_office(p, rng, room):
    n = 1 if room.area < 12 else int(rng.integers(1, 3))
    for _ in range(n):
        desk, _s = p.against_wall("desk", rng.uniform(1.2, 1.6), 0.7, 0.75)
        if desk is not None:
            p.in_front(desk, "chair", 0.5, 0.5, 0.5, 0.06, angle_jitter=0.5, lateral=rng.uniform(-0.2, 0.2))
    if rng.random() < 0.6:
        p.against_wall("cabinet", rng.uniform(0.8, 1.2), 0.4, rng.uniform(1.2, 1.8))


def _f_kitchen(p, rng, room):
    w, h = room.size
    sides = list(rng.permutation(4))
    n_runs = 1 if rng.random() < 0.5 else 2
    for side in sides[:n_runs]:
        wall_len = w if side in (0, 1) else h
        L = min(wall_len - 0.1, rng.uniform(1.8, 3.6))
        p.against_wall("counter", L, 0.6, 0.9, sides=[side], tries=4)
    p.against_wall("fridge", 0.7, 0.7, 1.8, tries=8)
    if min(w, h) >= 3.4 and rng.random() < 0.7:
        x0, y0, x1, y1 = room.rect
        iw, idp = rng.uniform(1.2, 2.0), rng.uniform(0.8, 1.0)
        ang = 0.0 if w >= h else math.pi / 2
        p.add("island", (x0 + x1) / 2 + rng.uniform(-0.3, 0.3), (y0 + y1) / 2 + rng.uniform(-0.3, 0.3),
              iw, idp, ang, 0.9)


def _f_lounge(p, rng, room):
    sofa, side = p.against_wall("sofa", rng.uniform(1.8, 2.4), 0.9, 0.8)
    if sofa is not None:
        p.in_front(sofa, "low_table", rng.uniform(0.9, 1.2), rng.uniform(0.5, 0.7), 0.4, 0.4,
                   angle_jitter=0.15)
        opposite = {0: 1, 1: 0, 2: 3, 3: 2}[side]
        if rng.random() < 0.6:
            p.against_wall("tv_stand", rng.uniform(1.2, 1.8), 0.4, 0.5, sides=[opposite], tries=4)
    if rng.random() < 0.5:
        x0, y0, x1, y1 = room.rect
        for _ in range(6):
            cx, cy = rng.uniform(x0 + 0.6, x1 - 0.6), rng.uniform(y0 + 0.6, y1 - 0.6)
            if p.add("armchair", cx, cy, 0.8, 0.8, rng.uniform(-math.pi, math.pi), 0.8):
                break


def _f_bathroom(p, rng, room):
    w, h = room.size
    if max(w, h) >= 1.9 and rng.random() < 0.7:
        p.against_wall("tub", rng.uniform(1.6, 1.7), rng.uniform(0.7, 0.75), 0.55)
    else:
        p.against_wall("shower", 0.9, 0.9, 0.1)
    p.against_wall("toilet", 0.4, 0.65, 0.45)
    p.against_wall("vanity", rng.uniform(0.6, 0.9), 0.45, 0.85)


def _f_dining(p, rng, room):
    x0, y0, x1, y1 = room.rect
    w, h = room.size
    tw = min(rng.uniform(1.4, 2.2), max(w, h) - 1.6)
    td = rng.uniform(0.9, 1.0)
    if tw < 0.9:
        tw = 0.9
    ang = (0.0 if w >= h else math.pi / 2) + (rng.uniform(-0.25, 0.25) if rng.random() < 0.3 else 0.0)
    t = p.add("dining_table", (x0 + x1) / 2 + rng.uniform(-0.3, 0.3), (y0 + y1) / 2 + rng.uniform(-0.3, 0.3),
              tw, td, ang, 0.75)
    if t is not None:
        c, s = math.cos(t.angle), math.sin(t.angle)
        n = max(1, int(tw / 0.6))
        table_rect = p.blocked.pop()  # chairs tuck in under the table edge
        for k in range(n):
            lx = -tw / 2 + tw * (k + 0.5) / n
            for sign in (-1, 1):
                ly = sign * (td / 2 + 0.15)
                p.add("chair", t.cx + c * lx - s * ly, t.cy + s * lx + c * ly, 0.42, 0.42,
                      t.angle + (math.pi if sign > 0 else 0.0), 0.5)
        p.blocked.append(table_rect)
    if rng.random() < 0.5:
        p.against_wall("sideboard", rng.uniform(1.2, 1.8), 0.45, 0.9)


def _f_storage(p, rng, room):
    w, h = room.size
    for side in list(rng.permutation(4))[: int(rng.integers(2, 4))]:
        L = (w if side in (0, 1) else h) - rng.uniform(0.1, 0.8)
        if L > 0.6:
            p.against_wall("shelves", L, rng.uniform(0.4, 0.5), rng.uniform(1.8, 2.2), sides=[side], tries=3)
    if rng.random() < 0.5:
        x0, y0, x1, y1 = room.rect
        for _ in range(4):
            p.add("box", rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5), 0.5, 0.5,
                  rng.uniform(-0.4, 0.4), 0.5)


def _f_stairs(p, rng, room):
    w, h = room.size
    fw = rng.uniform(1.0, 1.2)
    along_x = w >= h
    L = w if along_x else h
    n_max = int(min((L - 1.0) / 0.28, (p.ceiling_h - 0.25) / 0.17))
    x0, y0, x1, y1 = room.rect
    for attempt in range(12):
        n = n_max - 2 * (attempt // 3)  # shorter flights when doors are in the way
        if n < 4:
            return
        run = n * 0.28
        side = int(rng.integers(2))  # which long wall the flight runs along
        forward = 1 if rng.random() < 0.5 else -1
        start = rng.uniform(0.0, max(0.0, L - 0.6 - run))
        if along_x:
            s0 = x0 + 0.3 + start if forward > 0 else x1 - 0.3 - start
            cy = y0 + 0.02 + fw / 2 if side == 0 else y1 - 0.02 - fw / 2
            rect = [min(s0, s0 + forward * run), cy - fw / 2, max(s0, s0 + forward * run), cy + fw / 2]
        else:
            s0 = y0 + 0.3 + start if forward > 0 else y1 - 0.3 - start
            cx = x0 + 0.02 + fw / 2 if side == 0 else x1 - 0.02 - fw / 2
            rect = [cx - fw / 2, min(s0, s0 + forward * run), cx + fw / 2, max(s0, s0 + forward * run)]
        if not p.free(rect):
            continue
        for k in range(n):
            c = s0 + forward * (k + 0.5) * 0.28
            # local +y (front) points down the flight, toward the lower steps
            if along_x:
                p.add("step", c, cy, fw, 0.28, (math.pi / 2 if forward > 0 else -math.pi / 2), 0.17 * (k + 1),
                      force=True, block=False)
            else:
                p.add("step", cx, c, fw, 0.28, (math.pi if forward > 0 else 0.0), 0.17 * (k + 1),
                      force=True, block=False)
        p.blocked.append(rect)
        return


def _f_corridor(p, rng, room):
    w, h = room.size
    if min(w, h) >= 1.8 and rng.random() < 0.2:
        p.against_wall("cabinet", 0.8, 0.35, 0.9)


_FURNISH = {"bedroom": _f_bedroom, "office": _f_office, "kitchen": _f_kitchen, "lounge": _f_lounge,
            "bathroom": _f_bathroom, "dining": _f_dining, "storage": _f_storage, "stairs": _f_stairs,
            "corridor": _f_corridor}
FURNITURE_KINDS = ["bed", "nightstand", "wardrobe", "desk", "chair", "cabinet", "counter", "fridge", "island",
                   "sofa", "low_table", "tv_stand", "armchair", "tub", "shower", "toilet", "vanity",
                   "dining_table", "sideboard", "shelves", "box", "step"]
