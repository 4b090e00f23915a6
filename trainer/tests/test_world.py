"""Tests of the procedural synthetic world (floorloc_trainer.world)."""
from __future__ import annotations

import math
import sys
from collections import deque
from pathlib import Path

import numpy as np
import pytest

try:
    import floorloc_trainer  # noqa: F401
except ImportError:  # run from a checkout without installing the package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from floorloc_trainer import world as W  # noqa: E402
from floorloc_trainer import world_walk as WW  # noqa: E402

SEEDS = list(range(12))


@pytest.fixture(scope="module")
def floors():
    return {s: W.generate_floor(s) for s in SEEDS}


def _door_room_pairs(f):
    return [tuple(int(v) for v in p) for p in f.door_rooms]


# ---------------------------------------------------------------- floors


def test_floor_is_deterministic():
    a, b = W.generate_floor(7), W.generate_floor(7)
    assert a.room_types == b.room_types
    np.testing.assert_array_equal(a.walls, b.walls)
    np.testing.assert_array_equal(a.wall_kind, b.wall_kind)
    np.testing.assert_array_equal(a.doors, b.doors)
    assert [(f.kind, f.cx, f.cy, f.angle) for f in a.furniture] == [(f.kind, f.cx, f.cy, f.angle) for f in b.furniture]
    c = W.generate_floor(8)
    assert not (c.walls.shape == a.walls.shape and np.array_equal(c.walls, a.walls))


def test_rooms_tile_the_footprint(floors):
    for f in floors.values():
        assert 6.0 <= f.width <= 30.0 and 6.0 <= f.height <= 30.0
        rects = f.room_rects
        areas = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])
        assert areas.sum() == pytest.approx(f.area, abs=1e-6)
        # the 0.1 m grid: every footprint cell belongs to exactly one room
        counts = np.bincount(f.grid[f.grid >= 0].ravel(), minlength=len(f.rooms))
        np.testing.assert_allclose(counts, areas * 100, atol=1e-6)
        assert (f.grid >= 0).sum() == pytest.approx(f.area * 100)
        if f.cutout is not None:
            x0, y0, x1, y1 = (int(round(v * 10)) for v in f.cutout)
            assert (f.grid[y0:y1, x0:x1] == -1).all()
        for r in f.rooms:
            assert r.type in W.ROOM_TYPES
            w, h = r.size
            assert min(w, h) >= (1.2 if r.type == "corridor" else 2.5) - 1e-9
            assert f.room_at(*r.center) == r.index


def test_rooms_are_reachable_through_doors(floors):
    for f in floors.values():
        n = len(f.rooms)
        adj = {i: set() for i in range(n)}
        for a, b in _door_room_pairs(f):
            adj[a].add(b)
            adj[b].add(a)
        seen, todo = {0}, deque([0])
        while todo:
            for j in adj[todo.popleft()] - seen:
                seen.add(j)
                todo.append(j)
        assert len(seen) == n
        for seg, (a, b) in zip(f.doors, _door_room_pairs(f)):
            mid = (seg[:2] + seg[2:]) / 2
            length = np.hypot(*(seg[2:] - seg[:2]))
            assert 0.8 - 1e-9 <= length <= 1.0 + 1e-9
            horiz = seg[1] == seg[3]
            nrm = np.array([0.0, 0.06]) if horiz else np.array([0.06, 0.0])
            assert {f.room_at(*(mid - nrm)), f.room_at(*(mid + nrm))} == {a, b}


def test_walls_and_windows(floors):
    for f in floors.values():
        w = f.walls
        assert ((w[:, 0] == w[:, 2]) | (w[:, 1] == w[:, 3])).all()  # axis-aligned
        assert set(np.unique(f.wall_kind)) <= {W.WALL, W.WINDOW}
        ext = (f.wall_rooms < 0).any(1)
        assert not (f.wall_kind[~ext] == W.WINDOW).any()  # windows only on exterior walls
        perim = np.sum(np.hypot(*(np.roll(f.outline, -1, 0) - f.outline).T))
        ext_len = np.hypot(w[ext, 2] - w[ext, 0], w[ext, 3] - w[ext, 1]).sum()
        assert ext_len == pytest.approx(perim, abs=1e-6)  # the exterior is closed (no exterior doors)


def test_furniture_per_type_and_ambiguity():
    kinds_by_type: dict[str, set] = {}
    amb = []
    for s in range(40):
        f = W.generate_floor(s)
        amb.append(f.is_ambiguous)
        types = [t for t in f.room_types if t != "corridor"]
        assert f.is_ambiguous == (len(types) != len(set(types)))
        for b in f.furniture:
            assert b.kind in W.FURNITURE_KINDS
            r = f.rooms[b.room].rect
            x0, y0, x1, y1 = b.rect
            assert r[0] - 1e-6 <= x0 and x1 <= r[2] + 1e-6 and r[1] - 1e-6 <= y0 and y1 <= r[3] + 1e-6
            kinds_by_type.setdefault(f.rooms[b.room].type, set()).add(b.kind)
    assert any(amb) and not all(amb)
    assert "bed" in kinds_by_type["bedroom"]
    assert "desk" in kinds_by_type["office"]
    assert "counter" in kinds_by_type["kitchen"]
    assert "sofa" in kinds_by_type["lounge"]
    assert "toilet" in kinds_by_type["bathroom"]
    assert "dining_table" in kinds_by_type["dining"]
    assert "shelves" in kinds_by_type["storage"]
    assert "step" in kinds_by_type["stairs"]


# ---------------------------------------------------------------- poses


def test_poses_inside_rooms(floors):
    rng = W.make_rng(1)
    for f in floors.values():
        for _ in range(10):
            p = W.sample_pose(f, rng)
            x0, y0, x1, y1 = f.rooms[p.room_index].rect
            assert x0 + 0.3 - 1e-9 <= p.x <= x1 - 0.3 + 1e-9 and y0 + 0.3 - 1e-9 <= p.y <= y1 - 0.3 + 1e-9
            assert f.room_at(p.x, p.y) == p.room_index
            assert f.point_free(p.x, p.y, 0.2)
            assert 1.2 <= p.cam_height <= 1.8 and 50 <= p.hfov_deg <= 90
            assert abs(p.pitch_deg) <= 8 and abs(p.roll_deg) <= 5 and -math.pi <= p.yaw <= math.pi


def test_walks(floors):
    rng = W.make_rng(2)
    crossed = 0
    dyaw, centre = [], []
    for f in floors.values():
        for _ in range(3):
            walk = W.sample_walk(f, rng, 7)
            assert len(walk) == 7
            xy = np.array([[p.x, p.y] for p in walk])
            steps = np.hypot(*np.diff(xy, axis=0).T)
            assert (steps >= 0.3 - 1e-6).all() and (steps <= 0.8 + 1e-6).all(), steps
            for p in walk:
                assert f.room_at(p.x, p.y) >= 0 and f.point_free(p.x, p.y, 0.1)
                assert p.room_index == f.room_at(p.x, p.y)
            assert len({(p.cam_height, p.hfov_deg) for p in walk}) == 1
            # the camera looks where the walk goes next ...
            ahead = W.vector_yaw(*np.diff(xy, axis=0).T)
            dyaw.extend(np.abs(W.wrap_angle(np.array([p.yaw for p in walk[:-1]]) - ahead)))
            # ... and into open space, not at a wall in front of it
            for p in walk:
                centre.append(f.wall_distance(p.x, p.y, p.yaw)[0])
            crossed += len({p.room_index for p in walk}) > 1
    assert crossed > 0
    dyaw, centre = np.degrees(dyaw), np.array(centre)
    assert np.median(dyaw) < 30 and np.mean(dyaw <= 60) >= 0.85, np.percentile(dyaw, [50, 80, 90])
    assert np.mean(centre >= WW.OPEN_CENTRE_M) >= 0.97, np.sort(centre)[:10]
    assert [(p.x, p.y, p.yaw) for p in W.sample_walk(floors[3], W.make_rng(5), 5)] == \
        [(p.x, p.y, p.yaw) for p in W.sample_walk(floors[3], W.make_rng(5), 5)]


def test_wall_distance_in_a_closed_room():
    f = W.simple_floor(4.0, 3.0)  # walls at x = 0, 4 and y = 0, 3 (y down)
    east, north, west, south = 0.0, math.pi / 2, math.pi, -math.pi / 2
    d = f.wall_distance(1.0, 1.0, [east, north, west, south, math.pi / 4])
    np.testing.assert_allclose(d, [3.0, 1.0, 1.0, 2.0, math.sqrt(2.0)], atol=1e-9)
    assert f.wall_distance(1.0, 1.0, east, max_m=2.0)[0] == 2.0


def test_open_yaw_turns_away_from_a_near_wall():
    f = W.simple_floor(6.0, 6.0)
    # 0.5 m from the east wall, facing it: turned toward the room
    yaw = WW.open_yaw(f, 5.5, 3.0, 0.0)
    assert abs(yaw) >= math.radians(60) and f.wall_distance(5.5, 3.0, yaw)[0] >= WW.OPEN_CENTRE_M
    # facing into the room: left alone
    assert WW.open_yaw(f, 5.5, 3.0, math.pi) == pytest.approx(math.pi)


def test_splits_are_disjoint():
    tr, va, te = W.split_seeds("train", 1000), W.split_seeds("val", 100), W.split_seeds("test", 100)
    assert len(set(tr)) == 1000 and not (set(tr) & set(va)) and not (set(tr) & set(te)) and not (set(va) & set(te))
    assert W.split_seeds("val", 3) == W.split_seeds("val", 3)
    assert max(W.split_seeds("train", 10, start=W.SPLIT_SIZE - 10)) < min(W.split_seeds("val", 1))
    with pytest.raises(ValueError):
        W.split_seeds("holdout", 3)
    with pytest.raises(ValueError):
        W.split_seeds("train", W.SPLIT_SIZE + 1)


# ---------------------------------------------------------------- plans


@pytest.mark.parametrize("rot", [0.0, 37.0, 90.0, -120.0])
def test_plan_to_px_round_trip_and_walls_land_on_wall_pixels(floors, rot):
    f = floors[4]
    rng = W.make_rng(3)
    plan = W.render_plan(f, rng, ppm=20.0, style="mono", rotation_deg=rot, margin_px=12)
    assert plan.image.dtype == np.uint8 and plan.image.ndim == 3 and plan.image.shape[2] == 3
    assert plan.ppm == 20.0 and plan.meters_per_px == pytest.approx(0.05)
    pts = np.array([[0.0, 0.0], [f.width, f.height], [1.3, 2.7]])
    np.testing.assert_allclose(plan.to_world(plan.to_px(pts)), pts, atol=1e-9)
    # scale is preserved by the rotation
    d = plan.to_px(np.array([1.0, 0.0])) - plan.to_px(np.array([0.0, 0.0]))
    assert np.hypot(*d) == pytest.approx(20.0)
    # every footprint corner lies inside the image
    Hh, Ww = plan.image.shape[:2]
    c = plan.to_px(f.outline)
    assert (c[:, 0] > 0).all() and (c[:, 0] < Ww).all() and (c[:, 1] > 0).all() and (c[:, 1] < Hh).all()
    # midpoints of plain walls (long enough to be clear of doors and windows) are dark
    img = plan.image.astype(int).sum(2)
    checked = 0
    for seg, kind in zip(f.walls, f.wall_kind):
        if kind != W.WALL or np.hypot(*(seg[2:] - seg[:2])) < 0.5:
            continue
        x, y = plan.to_px((seg[:2] + seg[2:]) / 2)
        assert img[int(np.floor(y)), int(np.floor(x))] < 3 * 120, (seg, x, y)
        checked += 1
    assert checked > 10
    # just outside the exterior walls (in the margin) the plan is background
    x, y = plan.to_px(np.array([f.width / 2 + 0.05, -0.4]))
    assert img[int(np.floor(y)), int(np.floor(x))] > 3 * 200


def test_plan_rotation_direction():
    f = W.simple_floor(6.0, 4.0)
    plan = W.render_plan(f, W.make_rng(0), ppm=10.0, style="mono", rotation_deg=90.0)
    # CCW as displayed by 90 deg: world +x (image right) becomes image up
    d = plan.to_px(np.array([1.0, 0.0])) - plan.to_px(np.array([0.0, 0.0]))
    np.testing.assert_allclose(d, [0.0, -10.0], atol=1e-9)
    assert plan.yaw_to_plan(0.0) == pytest.approx(math.pi / 2)
    # the canvas was expanded: the 6 m side is now vertical
    assert plan.image.shape[0] > plan.image.shape[1]


def test_yaw_to_plan_matches_to_px(floors):
    f = floors[2]
    rng = W.make_rng(4)
    for rot in (0.0, 25.0, 180.0, -70.0, 300.0):
        plan = W.render_plan(f, rng, ppm=15.0, rotation_deg=rot)
        for t in rng.uniform(-math.pi, math.pi, 8):
            p = np.array([f.width / 2, f.height / 2])
            q = p + 0.01 * W.yaw_vector(t)
            d = plan.to_px(q) - plan.to_px(p)
            d /= np.hypot(*d)
            tp = plan.yaw_to_plan(t)
            np.testing.assert_allclose(d, [math.cos(tp), -math.sin(tp)], atol=1e-9)
            assert plan.yaw_to_world(tp) == pytest.approx(W.wrap_angle(t))


def test_plan_styles_sizes_and_determinism(floors):
    f = floors[5]
    for st in W.PLAN_STYLES:
        a = W.render_plan(f, W.make_rng(9), style=st, rotation_deg=10.0)
        b = W.render_plan(f, W.make_rng(9), style=st, rotation_deg=10.0)
        np.testing.assert_array_equal(a.image, b.image)
        assert a.style == st
    sizes = []
    for s, f in floors.items():
        p = W.render_plan(f, W.make_rng(s))
        assert 8.0 - 1e-9 <= p.ppm <= 40.0 + 1e-9
        sizes.append(max(p.image.shape[:2]))
    assert 100 <= min(sizes) and max(sizes) <= 850


# ---------------------------------------------------------------- views


def _pose(x, y, yaw, hfov=60.0, cam_h=1.5, pitch=0.0, roll=0.0):
    return W.Pose(x, y, yaw, cam_height=cam_h, hfov_deg=hfov, pitch_deg=pitch, roll_deg=roll)


def test_near_wall_fills_the_view():
    f = W.simple_floor(4.0, 4.0, "office")
    img, info = W.render_view(f, _pose(1.0, 2.0, math.pi), return_info=True)  # looking -x at x=0, 1 m away
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert (info["label"] == W.VIEW_LABELS["wall"]).all()
    np.testing.assert_allclose(info["col_hit"][:, 0], 0.0, atol=1e-9)
    np.testing.assert_allclose(info["depth"], 1.0, atol=1e-5)  # a frontal wall: constant depth
    # far from the wall, floor and ceiling show up below and above the horizon
    img2, info2 = W.render_view(f, _pose(3.7, 2.0, math.pi), return_info=True)
    lab = info2["label"][:, 40:120]  # the central columns see the far wall x=0
    assert (lab[-1] == W.VIEW_LABELS["floor"]).all() and (lab[0] == W.VIEW_LABELS["ceiling"]).all()
    assert (lab[60] == W.VIEW_LABELS["wall"]).all()
    np.testing.assert_allclose(info2["col_hit"][40:120, 0], 0.0, atol=1e-9)


@pytest.mark.parametrize("yaw,axis,value", [(0.0, 0, 4.0), (math.pi / 2, 1, 0.0), (-math.pi / 2, 1, 4.0),
                                            (math.pi, 0, 0.0)])
def test_yaw_convention_in_views(yaw, axis, value):
    f = W.simple_floor(4.0, 4.0)
    _, info = W.render_view(f, _pose(2.0, 2.0, yaw), width=161, return_info=True)
    assert info["col_hit"][80, axis] == pytest.approx(value, abs=1e-9)  # centre column hits the wall ahead
    other = 1 - axis
    assert info["col_hit"][80, other] == pytest.approx(2.0, abs=1e-9)


def test_left_is_left():
    box = W.Furniture("cabinet", 0, 3.0, 1.0, 0.6, 0.6, 0.0, 1.0)  # north-east of the camera
    f = W.simple_floor(4.0, 4.0, "office", furniture=[box])
    _, info = W.render_view(f, _pose(2.0, 2.0, 0.0, hfov=90.0), return_info=True)  # looking east
    cols = np.nonzero((info["label"] == W.VIEW_LABELS["furniture"]).any(0))[0]
    assert len(cols) > 5 and cols.max() < 80  # a box to the north appears on the left


def test_turning_left_by_half_fov_centres_the_left_edge(floors):
    f = floors[1]
    rng = W.make_rng(11)
    for _ in range(5):
        p = W.sample_pose(f, rng)
        p.pitch_deg = p.roll_deg = 0.0
        _, a = W.render_view(f, p, width=161, return_info=True)
        fpx = 80.5 / math.tan(math.radians(p.hfov_deg) / 2)
        q = W.Pose(p.x, p.y, p.yaw + math.atan(80.0 / fpx), p.cam_height, p.hfov_deg)
        _, b = W.render_view(f, q, width=161, return_info=True)
        assert b["col_dist"][80] == pytest.approx(a["col_dist"][0], rel=1e-6)
        np.testing.assert_allclose(b["col_hit"][80], a["col_hit"][0], atol=1e-6)
        assert b["col_segment"][80] == a["col_segment"][0]


def test_pitch_and_roll():
    f = W.simple_floor(5.0, 5.0, "lounge")
    base = _pose(0.5, 2.5, 0.0, hfov=70.0)
    lab0 = W.render_view(f, base, return_info=True)[1]["label"]
    up = W.render_view(f, _pose(0.5, 2.5, 0.0, hfov=70.0, pitch=8.0), return_info=True)[1]["label"]
    C = W.VIEW_LABELS["ceiling"]
    assert (up == C).sum() > (lab0 == C).sum()
    rolled = W.render_view(f, _pose(0.5, 2.5, 0.0, hfov=70.0, roll=5.0))
    assert rolled.shape == (120, 160, 3)
    plain = W.render_view(f, base)
    assert np.abs(rolled.astype(int) - plain.astype(int)).mean() > 1.0


def test_views_deterministic_and_distinct_by_room_type():
    means = {}
    for t in W.ROOM_TYPES:
        f = W.simple_floor(4.0, 4.0, t)
        a = W.render_view(f, _pose(3.0, 2.0, math.pi, hfov=70.0))
        b = W.render_view(f, _pose(3.0, 2.0, math.pi, hfov=70.0))
        np.testing.assert_array_equal(a, b)
        means[t] = a.reshape(-1, 3).mean(0)
    keys = list(means)
    for i in range(len(keys)):
        for j in range(i + 1, len(keys)):
            assert np.abs(means[keys[i]] - means[keys[j]]).max() > 3.0, (keys[i], keys[j])
    noisy = W.render_view(W.simple_floor(), _pose(3.0, 2.0, 0.0), rng=W.make_rng(0))
    assert noisy.shape == (120, 160, 3)


def test_generated_views_render(floors):
    rng = W.make_rng(6)
    for f in list(floors.values())[:6]:
        for _ in range(5):
            img = W.render_view(f, W.sample_pose(f, rng), width=128, height=96)
            assert img.shape == (96, 128, 3) and img.std() > 2.0
