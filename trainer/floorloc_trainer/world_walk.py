"""Camera poses and walks inside a floor (see world.py)."""
from __future__ import annotations

import math

import numpy as np

from .world_core import Floor, Pose, vector_yaw, wrap_angle


# --------------------------------------------------------------------------
# poses and walks


def _camera_params(rng):
    return dict(cam_height=float(rng.uniform(1.2, 1.8)), hfov_deg=float(rng.uniform(50, 90)),
                pitch_deg=float(rng.uniform(-8, 8)), roll_deg=float(rng.uniform(-5, 5)))


def _free_point_in_room(floor, rng, room, margin=0.3, clearance=0.2, tries=60):
    x0, y0, x1, y1 = floor.rooms[room].rect
    for _ in range(tries):
        x, y = rng.uniform(x0 + margin, x1 - margin), rng.uniform(y0 + margin, y1 - margin)
        if floor.point_free(x, y, clearance):
            return x, y
    return None


def _room_facing_yaw(floor, rng, room, x, y):
    """Mostly look into the room (toward the farthest of 3 random points of it), else anywhere."""
    if rng.random() < 0.85:
        x0, y0, x1, y1 = floor.rooms[room].rect
        tx, ty = rng.uniform(x0, x1, 3), rng.uniform(y0, y1, 3)
        k = int(np.argmax(np.hypot(tx - x, ty - y)))
        if math.hypot(tx[k] - x, ty[k] - y) >= 1.0:
            return float(wrap_angle(vector_yaw(tx[k] - x, ty[k] - y) + rng.normal(0.0, 0.2)))
    return float(rng.uniform(-math.pi, math.pi))


def sample_pose(floor: Floor, rng: np.random.Generator, room_index: int | None = None) -> Pose:
    """A camera inside a room, >= 0.3 m from its walls, clear of furniture
    (>= 0.2 m); it mostly looks into the room."""
    areas = np.array([r.area for r in floor.rooms])
    p = np.sqrt(areas) / np.sqrt(areas).sum()
    for _ in range(100):
        room = int(rng.choice(len(floor.rooms), p=p)) if room_index is None else int(room_index)
        pt = _free_point_in_room(floor, rng, room, tries=30)
        if pt is not None:
            yaw = _room_facing_yaw(floor, rng, room, *pt)
            return Pose(float(pt[0]), float(pt[1]), yaw, room_index=room, **_camera_params(rng))
    raise RuntimeError("no free pose found")  # pragma: no cover


def _segment_free(floor, a, b, clearance=0.15):
    n = max(2, int(np.hypot(b[0] - a[0], b[1] - a[1]) / 0.1) + 1)
    for t in np.linspace(0.0, 1.0, n)[1:]:
        if not floor.point_free(a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, clearance):
            return False
    return True


def _ahead(pos, pt, heading, limit):
    if heading is None:
        return True
    return abs(wrap_angle(vector_yaw(pt[0] - pos[0], pt[1] - pos[1]) - heading)) <= limit


def _next_leg(floor, rng, room, pos, heading=None):
    """Waypoints to walk next and the room they end in; the first tries keep
    the next waypoint roughly ahead of `heading` (gentle turns)."""
    doors = [k for k in range(len(floor.doors)) if room in floor.door_rooms[k]]
    for attempt in range(24):
        limit = math.radians(70) if attempt < 16 else math.pi
        if doors and rng.random() < 0.35:
            k = doors[int(rng.integers(len(doors)))]
            other = int(floor.door_rooms[k][1] if floor.door_rooms[k][0] == room else floor.door_rooms[k][0])
            d = floor.doors[k]
            c = np.array([(d[0] + d[2]) / 2, (d[1] + d[3]) / 2])
            normal = np.array([0.0, 1.0]) if d[1] == d[3] else np.array([1.0, 0.0])
            oc = floor.rooms[other].center
            if np.dot(oc - c, normal) < 0:
                normal = -normal
            pts = [c - 0.6 * normal, c, c + 0.6 * normal]
            if not _ahead(pos, pts[0], heading, limit):
                continue
            tgt = _free_point_in_room(floor, rng, other, tries=20)
            if tgt is None:
                continue
            pts.append(np.array(tgt))
            new_room = other
        else:
            tgt = _free_point_in_room(floor, rng, room, tries=20)
            if tgt is None or math.hypot(tgt[0] - pos[0], tgt[1] - pos[1]) < 1.0 or not _ahead(pos, tgt, heading, limit):
                continue
            pts = [np.array(tgt)]
            new_room = room
        chain = [np.asarray(pos, float)] + pts
        if all(_segment_free(floor, chain[i], chain[i + 1]) for i in range(len(chain) - 1)):
            return pts, new_room
    return None, room


def _circle_cross(a, b, c, r):
    """The point of segment a->b at distance r from c (|a-c| <= r <= |b-c|)."""
    d, f = b - a, a - c
    A, B, Cc = d @ d, 2 * (f @ d), f @ f - r * r
    if A < 1e-12:
        return b.copy()
    t = (-B + math.sqrt(max(B * B - 4 * A * Cc, 0.0))) / (2 * A)
    return a + d * min(max(t, 0.0), 1.0)


# a walker's camera: it looks at where the path is LOOK_AHEAD_M of walking ahead (so it turns
# before a corner, not after), plus a slowly varying head turn; a view whose
# centre ray ends within OPEN_CENTRE_M of a wall, or none of whose rays
# +-20 deg reaches OPEN_ANY_M, is turned (up to TURN_MAX) toward open space,
# as a person holding a phone to find their way does not film the wall in
# front of them
LOOK_AHEAD_M = 1.5
OPEN_CENTRE_M = 1.5
OPEN_ANY_M = 2.5
TURN_MAX = math.radians(90)
TURN_STEP = math.radians(15)
VIEW_RAYS = np.radians([-20.0, -10.0, 0.0, 10.0, 20.0])  # a view's rays, its centre at index 2
_TURNS = np.arange(-round(TURN_MAX / TURN_STEP), round(TURN_MAX / TURN_STEP) + 1) * TURN_STEP


def open_yaw(floor: Floor, x: float, y: float, yaw: float) -> float:
    """yaw if its view is open (see OPEN_CENTRE_M / OPEN_ANY_M), else the
    nearest open turn of it within TURN_MAX (TURN_STEP apart), else the turn
    whose centre ray reaches farthest (which may still miss the criteria:
    1.1 % of the 4,200 frames of 150 training floors' walks do). Only walls
    count; furniture does not stop the rays. Known bias, kept in world version 2: where turns of
    either sign are open, the clockwise one (negative) is taken, because
    the candidates are tried in the order -15, +15, -30, ... deg."""
    cand = yaw + _TURNS[np.argsort(np.abs(_TURNS), kind="stable")]
    d = floor.wall_distance(x, y, (cand[:, None] + VIEW_RAYS[None]).reshape(-1)).reshape(len(cand), len(VIEW_RAYS))
    ok = (d[:, 2] >= OPEN_CENTRE_M) & (d.max(1) >= OPEN_ANY_M)
    k = int(np.argmax(ok)) if ok.any() else int(np.argmax(d[:, 2]))
    return float(wrap_angle(cand[k]))


def _point_at(path: list[np.ndarray], cur: np.ndarray, dist: float) -> np.ndarray | None:
    """The point of path (from cur on) dist meters of walking ahead; None when it is shorter."""
    if not path:
        return None
    arr = np.concatenate([cur[None], np.asarray(path)])
    walked = np.cumsum(np.hypot(*np.diff(arr, axis=0).T))
    hit = np.nonzero(walked >= dist)[0]
    return arr[int(hit[0]) + 1] if len(hit) else None


def sample_walk(floor: Floor, rng: np.random.Generator, n: int = 7) -> list[Pose]:
    """n poses (a sequence, n <= 7 for the model) along a walk: Euclidean steps of
    0.3-0.8 m, gentle turns, sometimes through a door; the camera looks ahead
    along the path into open space (see LOOK_AHEAD_M); the last pose is the target."""
    n = int(n)
    cam = None
    for _attempt in range(20):
        start = sample_pose(floor, rng)
        if cam is None:
            cam = _camera_params(rng)
        room = start.room_index
        cur = np.array([start.x, start.y])
        dense: list[np.ndarray] = []
        poses: list[Pose] = []
        head = float(rng.normal(0.0, 0.2))
        last_dir = None
        legs = 0
        max_legs = 4 * n + 10

        def extend() -> bool:
            """Appends the next leg to the dense path; False when none is found."""
            nonlocal room, legs
            tail = dense[-1] if dense else cur
            before = dense[-2] if len(dense) >= 2 else (cur if dense else None)
            if before is not None:
                heading = float(vector_yaw(tail[0] - before[0], tail[1] - before[1]))
            elif last_dir is not None:
                heading = float(vector_yaw(last_dir[0], last_dir[1]))
            else:
                heading = start.yaw
            pts, room = _next_leg(floor, rng, room, tail, heading)
            legs += 1
            if pts is None or legs > max_legs:
                return False
            prev = tail
            for p in pts:
                m = max(2, int(np.hypot(*(p - prev)) / 0.02) + 1)
                dense.extend(prev + (p - prev) * t for t in np.linspace(0, 1, m)[1:])
                prev = p
            return True

        ok = True
        while len(poses) < n:
            if poses:
                s = rng.uniform(0.3, 0.8)
                step_to = None
                while step_to is None:
                    # first dense point at Euclidean distance >= s from cur
                    if dense:
                        arr = np.array(dense)
                        dist = np.hypot(arr[:, 0] - cur[0], arr[:, 1] - cur[1])
                        hit = np.nonzero(dist >= s)[0]
                        if len(hit):
                            i = int(hit[0])
                            step_to = _circle_cross(arr[i - 1] if i else cur, arr[i], cur, s)
                            dense = dense[i:]
                            break
                    if not extend():
                        ok = False
                        break
                if not ok:
                    break
                last_dir = step_to - cur
                cur = np.asarray(step_to, float)
            # where the path is LOOK_AHEAD_M ahead (the next leg drawn if need be)
            ahead = _point_at(dense, cur, LOOK_AHEAD_M)
            while ahead is None and len(poses) < n - 1 and legs <= max_legs and extend():
                ahead = _point_at(dense, cur, LOOK_AHEAD_M)
            if ahead is not None:
                gaze = float(vector_yaw(ahead[0] - cur[0], ahead[1] - cur[1]))
            elif last_dir is not None:
                gaze = float(vector_yaw(last_dir[0], last_dir[1]))
            else:
                gaze = start.yaw
            head = float(np.clip(0.6 * head + rng.normal(0.0, 0.25), -0.6, 0.6))
            yaw = open_yaw(floor, float(cur[0]), float(cur[1]), gaze + head)
            poses.append(Pose(float(cur[0]), float(cur[1]), yaw,
                              cam_height=cam["cam_height"], hfov_deg=cam["hfov_deg"],
                              pitch_deg=float(np.clip(cam["pitch_deg"] + rng.normal(0, 1.5), -8, 8)),
                              roll_deg=float(np.clip(cam["roll_deg"] + rng.normal(0, 1.0), -5, 5)),
                              room_index=int(floor.room_at(cur[0], cur[1]))))
        if ok:
            return poses
        cam = None
    raise RuntimeError("no walk found")  # pragma: no cover
