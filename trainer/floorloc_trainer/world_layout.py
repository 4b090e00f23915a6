"""Floor generation: footprint, rooms, doors, walls, windows (see world.py).

Layout is computed in integer decimeters (exact comparisons), stored in meters.
"""
from __future__ import annotations

from collections import defaultdict

import numpy as np

from .world_core import (DOOR_MIN_OVERLAP_DM, MIN_ROOM_DM, WALL, WINDOW, Floor, Furniture, Room, make_rng)
from .world_furniture import furnish


# --------------------------------------------------------------------------
# layout (all in integer decimeters)


def _partition(rng, rect, out, prefer=None):
    """Recursive guillotine split. prefer: 'x' (cut at an x) or 'y' or None."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    area = w * h / 100.0
    target = rng.uniform(8.0, 26.0)
    can_x, can_y = w >= 2 * MIN_ROOM_DM, h >= 2 * MIN_ROOM_DM
    elongated = max(w, h) > 2.6 * min(w, h)
    if (area <= target and not elongated) or not (can_x or can_y):
        out.append((rect, False))
        return
    if can_x and can_y:
        if prefer is not None and rng.random() < 0.75:
            axis = prefer
        else:
            longer = "x" if w >= h else "y"
            axis = longer if rng.random() < 0.8 else ("y" if longer == "x" else "x")
    else:
        axis = "x" if can_x else "y"
    if axis == "x":
        c = x0 + int(rng.integers(MIN_ROOM_DM, w - MIN_ROOM_DM + 1))
        parts = [(x0, y0, c, y1), (c, y0, x1, y1)]
    else:
        c = y0 + int(rng.integers(MIN_ROOM_DM, h - MIN_ROOM_DM + 1))
        parts = [(x0, y0, x1, c), (x0, c, x1, y1)]
    for p in parts:
        _partition(rng, p, out, prefer)


def _partition_part(rng, rect, out):
    """A top-level part: sometimes a corridor strip along its long axis."""
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    long_, short = max(w, h), min(w, h)
    cw = int(rng.integers(12, 19))
    if long_ >= 100 and short >= 2 * MIN_ROOM_DM + cw and rng.random() < 0.6:
        a = int(rng.integers(MIN_ROOM_DM, short - MIN_ROOM_DM - cw + 1))
        if w >= h:  # corridor runs along x; rooms are cut by x splits
            parts = [(x0, y0, x1, y0 + a), (x0, y0 + a + cw, x1, y1)]
            corridor = (x0, y0 + a, x1, y0 + a + cw)
            prefer = "x"
        else:
            parts = [(x0, y0, x0 + a, y1), (x0 + a + cw, y0, x1, y1)]
            corridor = (x0 + a, y0, x0 + a + cw, y1)
            prefer = "y"
        out.append((corridor, True))
        for p in parts:
            _partition(rng, p, out, prefer)
    else:
        _partition(rng, rect, out)


def _side_dm(rng):
    """6-30 m, skewed toward small floors (median ~14 m)."""
    return int(round(60 + 240 * rng.random() ** 1.6))


def _footprint(rng):
    W = _side_dm(rng)
    H = _side_dm(rng)
    if W < 90 or H < 90 or rng.random() >= 0.3:
        return W, H, None, [(0, 0, W, H)]
    cw = int(rng.integers(30, W - 30 + 1))
    ch = int(rng.integers(30, H - 30 + 1))
    # canonical cut at the top-right corner, then mirror
    cut = (W - cw, 0, W, ch)
    if rng.random() < 0.5:
        parts = [(0, 0, W - cw, H), (W - cw, ch, W, H)]
    else:
        parts = [(0, 0, W - cw, ch), (0, ch, W, H)]
    fx, fy = rng.random() < 0.5, rng.random() < 0.5

    def mirror(r):
        a, b, c, d = r
        if fx:
            a, c = W - c, W - a
        if fy:
            b, d = H - d, H - b
        return (a, b, c, d)

    return W, H, mirror(cut), [mirror(p) for p in parts]


def _outline(W, H, cut):
    """Footprint polygon in meters, clockwise as displayed (y down)."""
    if cut is None:
        return np.array([[0, 0], [W, 0], [W, H], [0, H]], float) / 10.0
    a, b, c, d = cut
    pts = []
    for (px, py) in [(0, 0), (W, 0), (W, H), (0, H)]:
        if not (a <= px <= c and b <= py <= d):
            pts.append((px, py))
            continue
        ix = a if px == c else c  # inner corner of the cut
        iy = b if py == d else d
        pts.extend({(0, 0): [(0, iy), (ix, iy), (ix, 0)],
                    (W, 0): [(ix, 0), (ix, iy), (W, iy)],
                    (W, H): [(W, iy), (ix, iy), (ix, H)],
                    (0, H): [(ix, H), (ix, iy), (0, iy)]}[(px, py)])
    return np.array(pts, float) / 10.0


def _assign_types(rng, rects, is_corr):
    n = len(rects)
    types = [None] * n
    free = []
    for i, ((x0, y0, x1, y1), c) in enumerate(zip(rects, is_corr)):
        w, h = x1 - x0, y1 - y0
        if c or min(w, h) < MIN_ROOM_DM or (min(w, h) <= 30 and max(w, h) >= 3 * min(w, h) and rng.random() < 0.7):
            types[i] = "corridor"
        else:
            free.append(i)
    area = {i: (rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]) / 100.0 for i in free}
    order = list(rng.permutation(free))
    unique = rng.random() < 0.45
    used: list[str] = []

    def take(i, t):
        types[i] = t
        order.remove(i)
        used.append(t)

    if len(order) >= 5 and rng.random() < 0.5:
        cand = [i for i in order if 6.0 <= area[i] <= 20.0]
        if cand:
            take(cand[int(rng.integers(len(cand)))], "stairs")
    if len(order) >= 3 and rng.random() < 0.85:
        small = sorted(order, key=lambda i: area[i])[: max(1, len(order) // 3)]
        take(small[int(rng.integers(len(small)))], "bathroom")
    if len(order) >= 2 and rng.random() < 0.85:
        big = [i for i in order if area[i] >= 8.0] or order
        take(big[int(rng.integers(len(big)))], "kitchen")
    big_w = {"bedroom": 0.32, "office": 0.2, "lounge": 0.16, "dining": 0.12, "kitchen": 0.05,
             "storage": 0.05, "bathroom": 0.05, "stairs": 0.05}
    small_w = {"bathroom": 0.4, "storage": 0.4, "office": 0.15, "bedroom": 0.05}
    for i in list(order):
        wts = dict(small_w if area[i] < 7.0 else big_w)
        if unique:
            left = {t: v for t, v in wts.items() if t not in used}
            wts = left or wts
        names = list(wts)
        p = np.array([wts[t] for t in names])
        take(i, names[int(rng.choice(len(names), p=p / p.sum()))])
    return types


def _adjacency(rects):
    """Pairs of rooms sharing a wall: (i, j, orient, line, a, b), all in dm.
    orient 'v': shared line x=line, interval y in [a, b]; 'h': y=line, x in [a, b]."""
    adj = []
    for i in range(len(rects)):
        ax0, ay0, ax1, ay1 = rects[i]
        for j in range(i + 1, len(rects)):
            bx0, by0, bx1, by1 = rects[j]
            if ax1 == bx0 or bx1 == ax0:
                a, b = max(ay0, by0), min(ay1, by1)
                if b > a:
                    adj.append((i, j, "v", ax1 if ax1 == bx0 else ax0, a, b))
            elif ay1 == by0 or by1 == ay0:
                a, b = max(ax0, bx0), min(ax1, bx1)
                if b > a:
                    adj.append((i, j, "h", ay1 if ay1 == by0 else ay0, a, b))
    return adj


def _doors(rng, rects, types, adj):
    """Spanning tree of door-capable adjacencies plus a few loops; None if disconnected."""
    n = len(rects)
    cap = [e for e in adj if e[5] - e[4] >= DOOR_MIN_OVERLAP_DM]
    if n == 1:
        return []
    nbrs = defaultdict(list)
    for k, e in enumerate(cap):
        nbrs[e[0]].append(k)
        nbrs[e[1]].append(k)
    corr = [i for i in range(n) if types[i] == "corridor"]
    start = corr[0] if corr else int(np.argmax([(r[2] - r[0]) * (r[3] - r[1]) for r in rects]))
    seen = {start}
    chosen = []
    frontier = list(nbrs[start])
    private = {"bathroom", "storage", "stairs"}
    while frontier:
        wts = []
        for k in frontier:
            i, j = cap[k][0], cap[k][1]
            wgt = 3.0 if "corridor" in (types[i], types[j]) else 1.0
            if types[i] in private and types[j] in private:
                wgt *= 0.2
            wts.append(wgt)
        wts = np.array(wts)
        k = frontier[int(rng.choice(len(frontier), p=wts / wts.sum()))]
        frontier = [f for f in frontier if f != k]
        i, j = cap[k][0], cap[k][1]
        new = j if i in seen else i
        if new in seen:
            continue
        seen.add(new)
        chosen.append(k)
        frontier.extend(f for f in nbrs[new] if f not in chosen)
    if len(seen) < n:
        return None
    for k in range(len(cap)):
        i, j = cap[k][0], cap[k][1]
        if k not in chosen and types[i] not in private and types[j] not in private and rng.random() < 0.15:
            chosen.append(k)
    doors = []
    for k in sorted(chosen):
        i, j, orient, line, a, b = cap[k]
        width = int(rng.integers(8, 11))
        lo = a + 2
        hi = b - 2 - width
        p = int(rng.integers(lo, hi + 1)) if hi > lo else (a + b - width) // 2
        if types[i] == "corridor" and types[j] != "corridor":
            swing = j
        elif types[j] == "corridor" and types[i] != "corridor":
            swing = i
        else:
            swing = i if rng.random() < 0.5 else j
        doors.append((i, j, orient, line, p, p + width, int(rng.integers(2)), swing))
    return doors


def _walls(rng, rects, types, doors):
    """Elementary wall segments with doors cut out and windows on exterior walls."""
    lines = {"h": defaultdict(list), "v": defaultdict(list)}
    for r, (x0, y0, x1, y1) in enumerate(rects):
        lines["h"][y0].append((x0, x1, r, 1))  # room lies after the line (south)
        lines["h"][y1].append((x0, x1, r, 0))  # room lies before the line (north)
        lines["v"][x0].append((y0, y1, r, 1))  # east of the line
        lines["v"][x1].append((y0, y1, r, 0))  # west of the line
    door_at = defaultdict(list)
    for d in doors:
        door_at[(d[2], d[3])].append(d)
    segs = []  # (orient, line, a, b, kind, room_before, room_after)
    for orient in ("h", "v"):
        for line in sorted(lines[orient]):
            items = lines[orient][line]
            bps = sorted({p for it in items for p in it[:2]})
            pieces = []
            for a, b in zip(bps[:-1], bps[1:]):
                side = [-1, -1]
                for (s0, s1, r, after) in items:
                    if s0 <= a and b <= s1:
                        side[after] = r
                if side == [-1, -1]:
                    continue
                if pieces and pieces[-1][1] == a and pieces[-1][2] == side:
                    pieces[-1][1] = b
                else:
                    pieces.append([a, b, side])
            for a, b, side in pieces:
                gaps = []
                for d in door_at[(orient, line)]:
                    if a <= d[4] and d[5] <= b and {d[0], d[1]} == set(side):
                        gaps.append((d[4], d[5], None))
                if -1 in side:
                    r = side[0] if side[0] >= 0 else side[1]
                    p_win = {"corridor": 0.3, "storage": 0.2, "stairs": 0.4, "bathroom": 0.6}.get(types[r], 0.85)
                    L = b - a
                    if L >= 15 and rng.random() < p_win:
                        nw = 1 if L < 40 else int(rng.integers(1, min(3, L // 35) + 1))
                        slot = L / nw
                        for k in range(nw):
                            hiw = min(slot - 6, 8 if types[r] == "bathroom" else 18)
                            low = 6 if types[r] == "bathroom" else 8
                            if hiw < low:
                                continue
                            ww = int(rng.integers(low, int(hiw) + 1))
                            c0 = a + slot * k + (slot - ww) / 2
                            c0 = int(round(c0 + rng.uniform(-1, 1) * max(0.0, (slot - ww) / 2 - 3)))
                            gaps.append((c0, c0 + ww, WINDOW))
                gaps.sort()
                cur = a
                for g0, g1, kind in gaps:
                    if g0 > cur:
                        segs.append((orient, line, cur, g0, WALL, side[0], side[1]))
                    if kind is not None:
                        segs.append((orient, line, g0, g1, kind, side[0], side[1]))
                    cur = g1
                if cur < b:
                    segs.append((orient, line, cur, b, WALL, side[0], side[1]))
    walls = np.array([[a, line, b, line] if o == "h" else [line, a, line, b]
                      for (o, line, a, b, *_r) in segs], float).reshape(-1, 4) / 10.0
    kinds = np.array([s[4] for s in segs], np.int8)
    wrooms = np.array([[s[5], s[6]] for s in segs], np.int32).reshape(-1, 2)
    return walls, kinds, wrooms


# --------------------------------------------------------------------------
# floors


def generate_floor(seed: int) -> Floor:
    """The floor of an integer seed (deterministic)."""
    rng = make_rng(seed)
    for _attempt in range(50):
        W, H, cut, parts = _footprint(rng)
        leaves = []
        for part in parts:
            _partition_part(rng, part, leaves)
        rects = [r for r, _c in leaves]
        is_corr = [c for _r, c in leaves]
        types = _assign_types(rng, rects, is_corr)
        adj = _adjacency(rects)
        doors = _doors(rng, rects, types, adj)
        if doors is not None:
            break
    else:  # pragma: no cover - practically unreachable
        raise RuntimeError(f"no connected layout for seed {seed}")
    walls, wkind, wrooms = _walls(rng, rects, types, doors)
    rooms = [Room(i, types[i], np.array(r, float) / 10.0) for i, r in enumerate(rects)]
    dsegs = np.array([[a, line, b, line] if o == "h" else [line, a, line, b]
                      for (_i, _j, o, line, a, b, _h, _s) in doors], float).reshape(-1, 4) / 10.0
    drooms = np.array([[d[0], d[1]] for d in doors], np.int32).reshape(-1, 2)
    grid = np.full((H, W), -1, np.int16)
    for i, (x0, y0, x1, y1) in enumerate(rects):
        grid[y0:y1, x0:x1] = i
    ceiling_h = float(rng.uniform(2.5, 3.0))
    door_h = float(rng.uniform(2.0, 2.1))
    sill_h = float(rng.uniform(0.8, 1.0))
    lintel_h = float(min(rng.uniform(2.0, 2.2), ceiling_h - 0.15))
    furniture = furnish(rng, rooms, dsegs, drooms, ceiling_h)
    return Floor(
        seed=int(seed), width=W / 10.0, height=H / 10.0, rooms=rooms,
        walls=walls, wall_kind=wkind, wall_rooms=wrooms,
        doors=dsegs, door_rooms=drooms,
        door_hinge=np.array([d[6] for d in doors], np.int8),
        door_swing=np.array([d[7] for d in doors], np.int32),
        furniture=furniture, outline=_outline(W, H, cut),
        cutout=None if cut is None else np.array(cut, float) / 10.0, grid=grid,
        ceiling_h=ceiling_h, door_h=door_h, sill_h=sill_h, lintel_h=lintel_h,
        look_seed=int(rng.integers(2**31)),
    )


def simple_floor(width: float = 4.0, height: float = 4.0, room_type: str = "office",
                 furniture: list[Furniture] | None = None, seed: int = 0) -> Floor:
    """One closed room without doors or windows (for tests and debugging)."""
    W, H = int(round(width * 10)), int(round(height * 10))
    rects = [(0, 0, W, H)]
    walls, wkind, wrooms = _walls(make_rng(0), rects, [room_type], [])
    wkind[:] = WALL
    grid = np.zeros((H, W), np.int16)
    return Floor(seed=seed, width=W / 10, height=H / 10, rooms=[Room(0, room_type, np.array(rects[0], float) / 10)],
                 walls=walls, wall_kind=wkind, wall_rooms=wrooms, doors=np.zeros((0, 4)),
                 door_rooms=np.zeros((0, 2), np.int32), door_hinge=np.zeros(0, np.int8),
                 door_swing=np.zeros(0, np.int32), furniture=list(furniture or []),
                 outline=_outline(W, H, None), cutout=None, grid=grid, look_seed=seed)
