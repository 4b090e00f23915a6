"""Perspective camera views of the synthetic world (see world.py).

A pinhole camera with a y-shear pitch (the horizon moves, verticals stay
vertical) and an image-plane roll. One ray per image column is cast against
the wall segments (nearest opaque hit), the door gaps (lintels and frames in
front of it) and the furniture boxes; floor and ceiling are textured per pixel
by the room under them. Layers are combined with a z-buffer.
"""
from __future__ import annotations

import math

import numpy as np
from PIL import Image

from . import world_core as _w

# per room type: wall colour A/B and pattern, floor colour A/B and pattern (+ scale)
LOOKS = {
    "kitchen": dict(wall=(238, 228, 196), wall2=(250, 250, 250), wpat="backsplash",
                    floor=(214, 214, 208), floor2=(110, 110, 110), fpat="tiles", fscale=0.4),
    "bathroom": dict(wall=(196, 228, 236), wall2=(120, 150, 165), wpat="tiles",
                     floor=(228, 236, 242), floor2=(110, 128, 145), fpat="tiles", fscale=0.15),
    "bedroom": dict(wall=(214, 186, 222), wall2=(194, 162, 206), wpat="stripes",
                    floor=(200, 152, 100), floor2=(150, 104, 62), fpat="planks", fscale=0.16),
    "office": dict(wall=(188, 200, 214), wall2=(70, 76, 88), wpat="plain",
                   floor=(92, 104, 128), floor2=(58, 66, 86), fpat="carpet", fscale=0.03),
    "lounge": dict(wall=(228, 178, 124), wall2=(118, 78, 48), wpat="wainscot",
                   floor=(134, 86, 54), floor2=(86, 52, 32), fpat="planks", fscale=0.2),
    "corridor": dict(wall=(240, 240, 234), wall2=(56, 118, 172), wpat="band",
                     floor=(178, 178, 172), floor2=(140, 140, 134), fpat="tiles", fscale=0.6),
    "stairs": dict(wall=(160, 160, 154), wall2=(108, 108, 102), wpat="concrete",
                   floor=(142, 142, 136), floor2=(112, 112, 106), fpat="concrete", fscale=0.3),
    "dining": dict(wall=(124, 40, 52), wall2=(240, 234, 222), wpat="dado",
                   floor=(192, 96, 60), floor2=(150, 70, 44), fpat="tiles", fscale=0.3),
    "storage": dict(wall=(164, 82, 60), wall2=(204, 198, 186), wpat="brick",
                    floor=(122, 120, 114), floor2=(94, 92, 86), fpat="concrete", fscale=0.3),
}

# furniture: side colour, top colour, face pattern
FURN_LOOKS = {
    "bed": ((176, 196, 226), (232, 234, 242), "bed"), "nightstand": ((140, 100, 64), (160, 118, 78), "panel"),
    "wardrobe": ((172, 130, 88), (172, 130, 88), "doors"), "desk": ((150, 114, 78), (186, 146, 98), "plain"),
    "chair": ((46, 46, 52), (60, 60, 66), "plain"), "cabinet": ((196, 198, 202), (210, 212, 216), "drawers"),
    "counter": ((236, 236, 230), (66, 66, 72), "doors"), "fridge": ((222, 226, 232), (230, 232, 236), "fridge"),
    "island": ((236, 236, 230), (66, 66, 72), "doors"), "sofa": ((88, 110, 146), (104, 126, 162), "plain"),
    "low_table": ((98, 68, 44), (118, 84, 56), "plain"), "tv_stand": ((34, 34, 38), (44, 44, 48), "plain"),
    "armchair": ((88, 110, 146), (104, 126, 162), "plain"), "tub": ((244, 244, 244), (214, 232, 242), "plain"),
    "shower": ((236, 240, 244), (226, 232, 238), "plain"), "toilet": ((250, 250, 250), (240, 240, 240), "plain"),
    "vanity": ((240, 240, 240), (250, 250, 250), "doors"),
    "dining_table": ((116, 72, 40), (132, 84, 48), "plain"), "sideboard": ((108, 68, 40), (122, 80, 48), "doors"),
    "shelves": ((150, 110, 70), (150, 110, 70), "books"), "box": ((186, 146, 96), (200, 160, 108), "plain"),
    "step": ((168, 168, 162), (204, 204, 198), "plain"),
}
LABELS = {"floor": 0, "ceiling": 1, "wall": 2, "window": 3, "furniture": 4, "door_frame": 5}


def _hash(ix, iy, salt=0):
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + salt * 2246822519) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65535.0


def _look(floor):
    lk = floor.cache.get("look")
    if lk is not None:
        return lk
    rng = _w.make_rng(floor.look_seed)
    T = len(_w.ROOM_TYPES)

    def jit(col, a=10):
        return np.clip(np.array(col, np.float32) + rng.uniform(-a, a, 3), 0, 255).astype(np.float32)
    lk = {
        "wall": np.stack([jit(LOOKS[t]["wall"]) for t in _w.ROOM_TYPES]),
        "wall2": np.stack([jit(LOOKS[t]["wall2"]) for t in _w.ROOM_TYPES]),
        "floor": np.stack([jit(LOOKS[t]["floor"]) for t in _w.ROOM_TYPES]),
        "floor2": np.stack([jit(LOOKS[t]["floor2"]) for t in _w.ROOM_TYPES]),
        "axis": rng.integers(0, 2, T),
        "ceiling": jit((236, 234, 228), 6),
        "frame": jit((236, 236, 232), 12) if rng.random() < 0.6 else jit((120, 84, 54), 15),
        "sky": jit((150, 200, 246), 8),
        "light": np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)]),
        "sofa": jit((88, 110, 146), 40),
        "type_grid": None,
    }
    types = np.array([_w.ROOM_TYPE_INDEX[r.type] for r in floor.rooms] + [_w.ROOM_TYPE_INDEX["corridor"]], np.int16)
    lk["type_grid"] = types[floor.grid]  # -1 -> last entry (outside: corridor look)
    lk["type_flat"] = lk["type_grid"].ravel()
    ceil = np.broadcast_to(lk["ceiling"], (T, 3))
    lk["matA"] = np.concatenate([lk["floor"], ceil]).astype(np.float32)  # floor materials, then ceilings
    lk["matB"] = np.concatenate([lk["floor2"], ceil * 0.7]).astype(np.float32)
    fa = floor.furniture_arrays()
    kinds = [f.kind for f in floor.furniture]
    side = np.array([FURN_LOOKS[k][0] for k in kinds], np.float32).reshape(-1, 3)
    top = np.array([FURN_LOOKS[k][1] for k in kinds], np.float32).reshape(-1, 3)
    for i, k in enumerate(kinds):
        if k in ("sofa", "armchair"):
            side[i], top[i] = lk["sofa"], np.clip(lk["sofa"] * 1.15, 0, 255)
    lk["furn_side"] = np.clip(side + rng.uniform(-8, 8, side.shape), 0, 255).astype(np.float32)
    lk["furn_top"] = np.clip(top + rng.uniform(-8, 8, top.shape), 0, 255).astype(np.float32)
    lk["furn_pat"] = [FURN_LOOKS[k][2] for k in kinds]
    w = floor.walls
    lk["w_p0"] = w[:, :2].copy()
    lk["w_e"] = (w[:, 2:] - w[:, :2]).copy()
    lk["w_horiz"] = w[:, 1] == w[:, 3]
    lk["w_opaque"] = np.ones(len(w), bool)
    d = floor.doors
    lk["d_p0"] = d[:, :2].copy()
    lk["d_e"] = (d[:, 2:] - d[:, :2]).copy()
    lk["fa"] = fa
    lk["f_rad"] = np.hypot(fa["half"][:, 0], fa["half"][:, 1])
    floor.cache["look"] = lk
    return lk


def _intersect(C, dirs, p0, e):
    """Rays C + z*dirs (W,2) against segments p0 + s*e (N,2): z, s as (W,N)."""
    denom = dirs[:, :1] * e[None, :, 1] - dirs[:, 1:] * e[None, :, 0]
    wx, wy = p0[:, 0] - C[0], p0[:, 1] - C[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        z = (wx * e[:, 1] - wy * e[:, 0])[None, :] * inv
        s = (dirs[:, 1:] * wx[None, :] - dirs[:, :1] * wy[None, :]) * inv
    ok = (z > 1e-4) & (s >= -1e-6) & (s <= 1 + 1e-6) & np.isfinite(z)
    return np.where(ok, z, np.inf), s


def _frac(v):
    return v - np.floor(v)


def _fade(t, mean, period, mpp):
    """Blend a pattern toward its mean where its period spans under ~6 pixels
    (a cheap stand-in for the blur a camera would apply: no moire)."""
    k = np.clip((period / np.maximum(mpp, 1e-6) - 3.0) / 3.0, 0.0, 1.0)
    return mean + (np.asarray(t, np.float32) - mean) * k


def _lines(v, period, width, mpp):
    """Soft indicator of thin lines of `width` (fraction) every `period` meters."""
    return _fade(_frac(v / period) < width, width, period, mpp)


def _floor_pat(pat, x, y, scale, axis, salt, mpp):
    """Floor texture as (t, g): colour = lerp(A, B, t) * g; mpp: meters per pixel."""
    if pat == "tiles":
        gw = 0.06 if scale > 0.2 else 0.1
        gx, gy = _lines(x, scale, gw, mpp), _lines(y, scale, gw, mpp)
        grout = 1 - (1 - gx) * (1 - gy)
        var = _fade(_hash(np.floor(x / scale), np.floor(y / scale), salt), 0.5, scale, mpp)
        return grout, 1.0 + (1 - grout) * (0.12 * var - 0.06)
    if pat == "planks":
        u, v = (x, y) if axis == 0 else (y, x)
        j = np.floor(v / scale)
        off = _hash(j, j * 0 + 7, salt) * 1.7
        seam = 1 - (1 - _lines(v, scale, 0.07, mpp)) * (1 - _lines(u + off, 1.2, 0.012, mpp))
        t = _fade(_hash(j, np.floor((u + off) / 1.2), salt) * 0.3, 0.15, scale, mpp)
        t = t + _fade(0.05 * np.sin(u * 37.0 + j), 0.0, 0.17, mpp)
        return t + (1 - t) * seam, 1 - 0.2 * seam
    if pat == "carpet":
        return _fade(_hash(np.floor(x / scale), np.floor(y / scale), salt), 0.5, scale, mpp) * 0.55, 1.0
    t = 0.6 * _fade(_hash(np.floor(x / 0.5), np.floor(y / 0.5), salt), 0.5, 0.5, mpp)
    t = t + 0.4 * _fade(_hash(np.floor(x / 0.05), np.floor(y / 0.05), salt), 0.5, 0.05, mpp)
    return t * 0.5, 1.0


def _wall_pat(pat, u, h, su, sh):
    """Wall texture as (t, g) over heights h (rows, n) and along-wall u (1, n);
    su, sh (1, n): meters per pixel along u and along h."""
    sk = h < 0.09
    one = np.float32(1.0)
    if pat == "backsplash":
        band = (h > 0.9) & (h < 1.5)
        grout = 1 - (1 - _lines(u, 0.12, 0.1, su)) * (1 - _lines(h - 0.9, 0.12, 0.1, sh))
        return band, np.where(band, 1 - 0.28 * grout, np.where(sk, 0.55, one))
    if pat == "tiles":
        grout = 1 - (1 - _lines(u, 0.2, 0.07, su)) * (1 - _lines(h, 0.2, 0.07, sh))
        return np.where(h < 2.0, grout, 0.0), one
    if pat == "stripes":
        return np.where(sk, 0.0, _lines(u, 0.16, 0.5, su)), np.where(sk, 1.15, one)
    if pat == "plain":
        return sk, one
    if pat == "wainscot":
        low = h < 1.0
        rail = (h >= 0.95) & low
        return low, np.where(rail, 0.6, np.where(low, 1 - 0.3 * _lines(u, 0.5, 0.05, su), one))
    if pat == "band":
        return (h > 0.95) & (h < 1.1), np.where(sk, 0.3, one)
    if pat == "concrete":
        t = 0.6 * _fade(_hash(np.floor(u / 0.4), np.floor(h / 0.4)), 0.5, 0.4, np.maximum(su, sh))
        t = t + 0.4 * _fade(_hash(np.floor(u / 0.05), np.floor(h / 0.05)), 0.5, 0.05, np.maximum(su, sh))
        return 0.35 * t, np.where(np.abs(h - 0.95) < 0.03, 0.35, one)
    if pat == "dado":
        low = h < 1.0
        return low, np.where((h >= 1.0) & (h < 1.05), 0.75, np.where(sk, 0.6, one))
    if pat == "brick":
        row = np.floor(h / 0.075)
        fu = (u + (row % 2) * 0.11) / 0.22
        mortar = 1 - (1 - _lines(h, 0.075, 0.15, sh)) * (1 - _fade(_frac(fu) < 0.05, 0.05, 0.22, su))
        var = _fade(_hash(np.floor(fu), row), 0.5, 0.075, np.maximum(su, sh))
        return mortar, 1 - (1 - mortar) * (0.12 - 0.25 * var)
    return np.zeros_like(h), one


def _furn_col(pat, a, h, hb, side):
    """Front-face colours (3, rows, n) of a furniture box; a (1, n) along the face."""
    side = side[:, None, None]
    if pat == "books":
        board = (h % 0.4) < 0.04
        hue = _hash(np.floor(a / 0.045), np.floor(h / 0.4), 3)
        books = np.stack([120 + 110 * hue, 60 + 120 * _frac(hue * 7.3), 50 + 140 * _frac(hue * 3.1)], 0)
        return np.where(board[None], side, books)
    g = np.ones(np.broadcast(a, h).shape, np.float32)
    if pat == "bed":
        return np.where((h < 0.25)[None], np.float32([120, 86, 58])[:, None, None], side)
    if pat in ("doors", "panel"):
        step = 0.6 if pat == "doors" else 10.0
        g = np.where((_frac(a / step) < 0.03) | (np.abs(h - (hb - 0.04)) < 0.02), 0.6, g)
        g = np.where(h < 0.08, 0.4, g)
    elif pat == "drawers":
        g = np.where(_frac(h / 0.3) < 0.06, 0.6, g)
    elif pat == "fridge":
        g = np.where((np.abs(h - 1.15) < 0.02) | (np.abs(_frac(a) - 0.08) < 0.02), 0.6, g)
    return side * g[None]


def _camera(pose, width, height):
    f = (width / 2.0) / math.tan(math.radians(pose.hfov_deg) / 2.0)
    roll = math.radians(pose.roll_deg)
    if abs(pose.roll_deg) > 0.05:
        c, s = abs(math.cos(roll)), abs(math.sin(roll))
        Wr = int(math.ceil(width * c + height * s)) + 2
        Hr = int(math.ceil(width * s + height * c)) + 2
    else:
        Wr, Hr = width, height
    return f, Wr, Hr


def _dshade(z):
    return np.clip(1.08 - 0.055 * z, 0.45, 1.0).astype(np.float32)


def render_view(floor, pose, width: int = 160, height: int = 120, rng: np.random.Generator | None = None,
                return_info: bool = False):
    """(H, W, 3) uint8 view from `pose`. rng: None = clean and deterministic;
    else small exposure / white-balance / noise jitter. return_info adds a dict
    with per-pixel `label` (LABELS) and `depth` (meters along the optical axis),
    and, when roll is ~0, per-column `col_dist` (meters along the ray),
    `col_hit` (world xy) and `col_segment` (wall index) of the nearest wall."""
    lk = _look(floor)
    T = len(_w.ROOM_TYPES)
    fpx, Wr, Hr = _camera(pose, width, height)
    C = np.array([pose.x, pose.y])
    fwd = np.array([math.cos(pose.yaw), -math.sin(pose.yaw)])
    right = np.array([math.sin(pose.yaw), math.cos(pose.yaw)])
    a = (np.arange(Wr) + 0.5 - Wr / 2.0) / fpx
    dirs = fwd[None, :] + a[:, None] * right[None, :]  # ray length 1 along the optical axis
    cam_h, ceil_h = pose.cam_height, floor.ceiling_h
    v_h = Hr / 2.0 + fpx * math.tan(math.radians(pose.pitch_deg))
    dv = (np.arange(Hr) + 0.5 - v_h).astype(np.float32)  # > 0 below the horizon
    below = dv > 0
    with np.errstate(divide="ignore"):
        zp = np.where(below, fpx * cam_h / dv, fpx * (ceil_h - cam_h) / -dv)
    zp = np.where(np.abs(dv) < 1e-6, 1e3, np.minimum(zp, 1e3)).astype(np.float32)

    # nearest opaque wall per column (walls wholly outside the view frustum culled)
    p0, e = lk["w_p0"], lk["w_e"]
    tan_e = (Wr / 2.0) / fpx + 1e-3
    n_left = tan_e * fwd + right  # inward normals of the frustum's side planes
    n_right = tan_e * fwd - right
    q0, q1 = p0 - C, p0 + e - C
    keep = np.flatnonzero((np.maximum(q0 @ fwd, q1 @ fwd) > 1e-4) & (np.maximum(q0 @ n_left, q1 @ n_left) > -1e-6)
                          & (np.maximum(q0 @ n_right, q1 @ n_right) > -1e-6))
    if len(keep) == 0:
        keep = np.arange(len(p0))
    zw, _sw = _intersect(C, dirs, p0[keep], e[keep])
    seg = keep[np.argmin(zw, 1)]
    zw_min = zw.min(1)
    z_wall = zw_min
    z_wall = np.where(np.isfinite(z_wall), z_wall, 60.0)
    hit = C[None, :] + z_wall[:, None] * dirs
    horiz = lk["w_horiz"][seg]
    line = np.where(horiz, lk["w_p0"][seg, 1], lk["w_p0"][seg, 0])
    side_sign = np.where(horiz, np.sign(C[1] - line), np.sign(C[0] - line))
    probe_x = np.where(horiz, hit[:, 0], line + side_sign * 0.05)
    probe_y = np.where(horiz, line + side_sign * 0.05, hit[:, 1])
    tgrid = lk["type_grid"]
    gh, gw = tgrid.shape
    type_col = tgrid[np.clip(np.floor(probe_y * 10).astype(np.int64), 0, gh - 1),
                     np.clip(np.floor(probe_x * 10).astype(np.int64), 0, gw - 1)]
    u_col = np.where(horiz, hit[:, 0], hit[:, 1]).astype(np.float32)
    is_win = floor.wall_kind[seg] == _w.WINDOW
    z32 = z_wall.astype(np.float32)
    wshade = _dshade(z32) * np.where(horiz, 1.0, 0.86).astype(np.float32)

    wall_px = zp[:, None] > z32[None, :]
    H = cam_h - dv[:, None] * (z32 / fpx)[None, :]  # height of the wall seen at each pixel
    zbuf = np.minimum(zp[:, None], z32[None, :])

    # walls: colour per column type, pattern per pixel
    tw = np.zeros((Hr, Wr), np.float32)
    gw_ = np.ones((Hr, Wr), np.float32)
    sh = z32 / fpx  # meters per pixel on the wall, vertically and along it
    du = np.abs(np.diff(u_col))
    su = np.maximum(np.minimum(np.concatenate([du[:1], du]), np.concatenate([du, du[-1:]])), sh) if Wr > 1 else sh
    r_top = np.clip(np.ceil(v_h + (cam_h - ceil_h) * fpx / z32 - 0.5), 0, Hr).astype(np.int64)
    r_bot = np.clip(np.floor(v_h + cam_h * fpx / z32 - 0.5) + 1, 0, Hr).astype(np.int64)
    bounds = np.concatenate([[0], np.flatnonzero(np.diff(type_col)) + 1, [Wr]])
    for c0, c1 in zip(bounds[:-1], bounds[1:]):  # runs of columns seeing one room type
        rs = slice(int(r_top[c0:c1].min()), int(r_bot[c0:c1].max()))
        cs = slice(int(c0), int(c1))
        t_, g_ = _wall_pat(LOOKS[_w.ROOM_TYPES[type_col[c0]]]["wpat"], u_col[None, cs], H[rs, cs],
                           su[None, cs], sh[None, cs])
        tw[rs, cs] = t_
        gw_[rs, cs] = g_
    wa = lk["wall"][type_col].T.copy()  # (3, Wr)
    wd = lk["wall2"][type_col].T - wa
    img = np.empty((3, Hr, Wr), np.float32)  # channel-first while compositing
    gw_ *= wshade[None, :]
    for ch in range(3):
        np.multiply(tw, wd[ch][None, :], out=img[ch])
        img[ch] += wa[ch][None, :]
        img[ch] *= gw_
    label = np.where(wall_px, LABELS["wall"], np.where(below, LABELS["floor"], LABELS["ceiling"])[:, None])
    label = label.astype(np.uint8)

    # floor and ceiling pixels: material of the room under (over) them
    nw = np.flatnonzero(~wall_px)
    r = nw // Wr
    c = nw - r * Wr
    z = np.take(zp, r)
    X = C[0] + z * np.take(dirs[:, 0].astype(np.float32), c)
    Y = C[1] + z * np.take(dirs[:, 1].astype(np.float32), c)
    gi = np.clip(np.floor(Y * 10).astype(np.int64), 0, gh - 1) * gw + np.clip(np.floor(X * 10).astype(np.int64), 0, gw - 1)
    tv = np.take(lk["type_flat"], gi)
    blw = np.take(below, r)
    tv = np.where(blw, tv, tv + T)  # ceilings are materials T..2T-1
    col = np.empty((3, len(nw)), np.float32)
    shade = _dshade(z) * np.where(blw, 1.0, 0.95).astype(np.float32)
    for ti in np.nonzero(np.bincount(tv, minlength=2 * T))[0]:
        sel = np.flatnonzero(tv == ti)
        if ti < T:
            L = LOOKS[_w.ROOM_TYPES[ti]]
            zs = z[sel]
            t_, g_ = _floor_pat(L["fpat"], X[sel], Y[sel], L["fscale"], lk["axis"][ti], int(ti),
                                zs * zs / (fpx * cam_h))
        elif ti - T == _w.ROOM_TYPE_INDEX["office"]:  # drop-ceiling grid
            zs = z[sel]
            mpp = zs * zs / (fpx * max(ceil_h - cam_h, 0.3))
            t_ = 1 - (1 - _lines(X[sel], 0.6, 0.04, mpp)) * (1 - _lines(Y[sel], 0.6, 0.04, mpp))
            g_ = 1.0
        else:
            col[:, sel] = lk["matA"][ti][:, None] * shade[sel][None, :]
            continue
        g_ = shade[sel] * g_
        A, B = lk["matA"][ti][:, None], lk["matB"][ti][:, None]
        col[:, sel] = (A + (B - A) * np.asarray(t_, np.float32)[None, :]) * g_[None, :]
    img.reshape(3, -1)[:, nw] = col

    # windows: sky panes with a frame and a mullion
    wc = np.nonzero(is_win)[0]
    if len(wc):
        sg = seg[wc]
        p0 = np.where(lk["w_horiz"][sg], lk["w_p0"][sg, 0], lk["w_p0"][sg, 1])
        ln = np.abs(lk["w_e"][sg]).sum(1)
        uu = np.abs(u_col[wc] - p0)[None, :]
        hh = H[:, wc]
        pane = wall_px[:, wc] & (hh > floor.sill_h) & (hh < floor.lintel_h)
        frame = ((hh - floor.sill_h) < 0.05) | ((floor.lintel_h - hh) < 0.05) | (uu < 0.05) | (ln - uu < 0.05)
        frame |= np.abs(uu - ln / 2) < 0.025
        f01 = ((hh - floor.sill_h) / (floor.lintel_h - floor.sill_h))[None]
        sky = np.clip(lk["sky"][:, None, None] * (0.92 + 0.16 * f01) + 30 * f01, 0, 255)
        fcol = np.float32([232, 232, 228])[:, None, None] * wshade[wc][None, None, :]
        blk = np.where(frame[None], fcol, sky)
        sub = img[:, :, wc]
        np.copyto(sub, blk, where=pane[None])
        img[:, :, wc] = sub
        lsub = label[:, wc]
        lsub[pane & ~frame] = LABELS["window"]
        label[:, wc] = lsub

    # door gaps nearer than the wall: the lintel above door_h and frame posts
    dk = np.zeros(0, np.int64)
    if len(floor.doors):
        q0, q1 = lk["d_p0"] - C, lk["d_p0"] + lk["d_e"] - C
        dk = np.flatnonzero((np.maximum(q0 @ fwd, q1 @ fwd) > 1e-4) & (np.maximum(q0 @ n_left, q1 @ n_left) > -1e-6)
                            & (np.maximum(q0 @ n_right, q1 @ n_right) > -1e-6))
    if len(dk):
        zd = np.full((Wr, len(floor.doors)), np.inf)
        sd = np.zeros((Wr, len(floor.doors)))
        zd[:, dk], sd[:, dk] = _intersect(C, dirs, lk["d_p0"][dk], lk["d_e"][dk])
        zd = np.where(zd < z_wall[:, None], zd, np.inf)
        for k in np.nonzero(np.isfinite(zd).any(0))[0]:
            hitc = np.isfinite(zd[:, k])
            c0, c1 = np.nonzero(hitc)[0][[0, -1]]
            sl = slice(int(c0), int(c1) + 1)
            hk = hitc[sl]
            zk = np.where(hk, zd[sl, k], 1.0).astype(np.float32)
            ln = float(np.abs(lk["d_e"][k]).sum())
            sm = (sd[sl, k] * ln).astype(np.float32)
            post = (sm < 0.07) | (sm > ln - 0.07)
            zmin = float(zk[hk].min())
            low = 0.0 if (post & hk).any() else floor.door_h
            r0 = max(0, int(math.floor(v_h + (cam_h - ceil_h) * fpx / zmin)) - 1)
            r1 = min(Hr, int(math.ceil(v_h + (cam_h - low) * fpx / zmin)) + 1)
            if r1 <= r0:
                continue
            rs = slice(r0, r1)
            hh = cam_h - dv[rs, None] * (zk / fpx)[None, :]
            cover = hk[None, :] & (hh >= np.where(post, 0.0, floor.door_h)[None, :]) & (hh <= ceil_h)
            cover &= zk[None, :] < zbuf[rs, sl]
            if not cover.any():
                continue
            hor = bool(lk["d_e"][k, 1] == 0)
            lineval = lk["d_p0"][k, 1] if hor else lk["d_p0"][k, 0]
            sgn = np.sign((C[1] if hor else C[0]) - lineval)
            r0, r1 = (int(r) for r in floor.door_rooms[k])
            cen = floor.rooms[r0].center
            near = r0 if np.sign((cen[1] if hor else cen[0]) - lineval) == sgn else r1
            ti = _w.ROOM_TYPE_INDEX[floor.rooms[near].type]
            u = ((lk["d_p0"][k, 0] if hor else lk["d_p0"][k, 1]) + sm).astype(np.float32)
            mpp = (zk / fpx)[None, :]
            t_, g_ = _wall_pat(LOOKS[_w.ROOM_TYPES[ti]]["wpat"], u[None, :], hh, mpp, mpp)
            A = lk["wall"][ti][:, None, None]
            wcol = A + (lk["wall2"][ti][:, None, None] - A) * np.asarray(t_, np.float32)[None]
            wcol = wcol * np.asarray(g_, np.float32)[None] if np.ndim(g_) else wcol * g_
            is_frame = post[None, :] | (hh < floor.door_h + 0.07)
            blk = np.where(is_frame[None], lk["frame"][:, None, None], wcol)
            blk = blk * (_dshade(zk) * (1.0 if hor else 0.86))[None, None, :]
            np.copyto(img[:, rs, sl], blk, where=cover[None])
            np.copyto(label[rs, sl], np.where(is_frame, LABELS["door_frame"], LABELS["wall"]).astype(np.uint8),
                      where=cover)
            np.copyto(zbuf[rs, sl], np.broadcast_to(zk[None, :], cover.shape), where=cover)

    # furniture boxes (oriented), slab test in each box's frame
    fa = lk["fa"]
    if len(fa["h"]):
        # cull boxes behind, beside or beyond the walls seen
        rel = fa["c"] - C
        rad = lk["f_rad"]
        zmax = float(z_wall.max()) * math.sqrt(1 + tan_e * tan_e)
        vis = ((rel @ fwd > -rad) & (rel @ n_left > -rad * np.hypot(tan_e, 1)) & (rel @ n_right > -rad * np.hypot(tan_e, 1))
               & (np.hypot(rel[:, 0], rel[:, 1]) < zmax + rad))
        fi = np.flatnonzero(vis)
    else:
        fi = np.zeros(0, np.int64)
    if len(fi):
        fa = {k: v[fi] for k, v in fa.items()}
        furn_side, furn_top = lk["furn_side"][fi], lk["furn_top"][fi]
        furn_pat = [lk["furn_pat"][i] for i in fi]
        co, si = fa["cos"], fa["sin"]
        ox = co * (C[0] - fa["c"][:, 0]) + si * (C[1] - fa["c"][:, 1])
        oy = -si * (C[0] - fa["c"][:, 0]) + co * (C[1] - fa["c"][:, 1])
        dlx = dirs[:, :1] * co[None, :] + dirs[:, 1:] * si[None, :]
        dly = -dirs[:, :1] * si[None, :] + dirs[:, 1:] * co[None, :]
        dlx = np.where(np.abs(dlx) < 1e-9, 1e-9, dlx)
        dly = np.where(np.abs(dly) < 1e-9, 1e-9, dly)
        hx, hy = fa["half"][:, 0], fa["half"][:, 1]
        tx1, tx2 = (-hx - ox) / dlx, (hx - ox) / dlx
        ty1, ty2 = (-hy - oy) / dly, (hy - oy) / dly
        txn, tyn = np.minimum(tx1, tx2), np.minimum(ty1, ty2)
        tmin = np.maximum(txn, tyn)
        tmax = np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2))
        bhit = (tmax > tmin) & (tmin > 1e-3) & (tmin < z_wall[:, None])
        for b in np.nonzero(bhit.any(0))[0]:
            hb_ = bhit[:, b]
            c0, c1 = np.nonzero(hb_)[0][[0, -1]]
            sl = slice(int(c0), int(c1) + 1)
            hk = hb_[sl]
            zi = np.where(hk, tmin[sl, b], 1.0).astype(np.float32)
            zo = np.where(hk, tmax[sl, b], 1.0).astype(np.float32)
            hb = float(fa["h"][b])
            zin, zout = float(zi[hk].min()), float(zo[hk].max())
            lo = (cam_h - hb) * fpx / (zout if cam_h > hb else zin)
            r0 = max(0, int(math.floor(v_h + lo - 0.5)) - 1)
            r1 = min(Hr, int(math.ceil(v_h + cam_h * fpx / zin)) + 1)
            if r1 <= r0:
                continue
            rs = slice(r0, r1)
            dvc = dv[rs, None]
            front = (dvc * zi >= (cam_h - hb) * fpx) & (dvc * zi <= cam_h * fpx)
            if cam_h > hb:
                top = (dvc * zi <= (cam_h - hb) * fpx) & (dvc * zo >= (cam_h - hb) * fpx)
            else:
                top = np.zeros_like(front)
            cover = hk[None, :] & (front | top) & (zi[None, :] < zbuf[rs, sl])
            if not cover.any():
                continue
            xface = txn[sl, b] >= tyn[sl, b]
            sx, sy = -np.sign(dlx[sl, b]), -np.sign(dly[sl, b])
            nx = np.where(xface, sx * co[b], -sy * si[b])
            ny = np.where(xface, sx * si[b], sy * co[b])
            lit = (0.78 + 0.22 * np.abs(nx * lk["light"][0] + ny * lk["light"][1])) * _dshade(zi)
            along = np.where(xface, oy[b] + zi * dly[sl, b] + hy[b], ox[b] + zi * dlx[sl, b] + hx[b])
            hh = cam_h - dvc * (zi / fpx)[None, :]
            side = _furn_col(furn_pat[b], along.astype(np.float32)[None, :], hh, hb, furn_side[b])
            side = side * lit.astype(np.float32)[None, None, :]
            topc = furn_top[b][:, None, None] * (1.04 * _dshade(zi))[None, None, :]
            blk = np.where((top & ~front)[None], topc, side)
            np.copyto(img[:, rs, sl], blk, where=cover[None])
            label[rs, sl][cover] = LABELS["furniture"]
            np.copyto(zbuf[rs, sl], np.broadcast_to(zi[None, :], cover.shape), where=cover)

    info = None
    if rng is not None:  # exposure, white balance and sensor noise
        gain = (rng.uniform(0.85, 1.15) * rng.uniform(0.95, 1.05, 3)).astype(np.float32)
        noise = rng.standard_normal((Hr, Wr), dtype=np.float32) * np.float32(rng.uniform(0.5, 4.0))
        for ch in range(3):
            img[ch] *= gain[ch]
            img[ch] += noise
    np.clip(img, 0, 255, out=img)
    u8 = img.astype(np.uint8)
    out = np.empty((Hr, Wr, 3), np.uint8)
    for ch in range(3):  # faster than one strided transpose copy
        out[:, :, ch] = u8[ch]
    if (Wr, Hr) != (width, height):
        out, label, zbuf = _roll(out, label, zbuf, pose.roll_deg, width, height, return_info)
        if return_info:
            info = {"label": label, "depth": zbuf}
    elif return_info:
        info = {"label": label, "depth": zbuf, "col_dist": z_wall * np.hypot(dirs[:, 0], dirs[:, 1]),
                "col_hit": hit, "col_segment": seg}
    return (out, info) if return_info else out


def _roll(img, label, depth, roll_deg, width, height, want_info):
    """Crop the central width x height of the image turned by roll (CCW as displayed)."""
    Hr, Wr = img.shape[:2]
    th = math.radians(roll_deg)
    c, s = math.cos(th), math.sin(th)
    c1x, c1y = width / 2.0, height / 2.0
    c0x, c0y = Wr / 2.0, Hr / 2.0
    data = (c, -s, c0x - c * c1x + s * c1y, s, c, c0y - s * c1x - c * c1y)
    out = np.asarray(Image.fromarray(img).transform((width, height), Image.Transform.AFFINE, data,
                                                    resample=Image.Resampling.NEAREST))
    if not want_info:
        return out, None, None
    lab = np.asarray(Image.fromarray(label).transform((width, height), Image.Transform.AFFINE, data,
                                                      resample=Image.Resampling.NEAREST))
    dep = np.asarray(Image.fromarray(depth.astype(np.float32)).transform(
        (width, height), Image.Transform.AFFINE, data, resample=Image.Resampling.NEAREST))
    return out, lab, dep
