"""The geometric match's targets and its scoring: ray casts measure what they
should, they follow the plan augmentation, the view-side target agrees with
the renderer, and the model's expanded squared distance is the direct one."""
import dataclasses
import math

import numpy as np
import torch

from floorloc_trainer import config, data, geometry, world
from floorloc_trainer.data import plan_affine, rotate_directions, warp_plans
from floorloc_trainer.model import SLoFT


def box_mask(size=64, x0=10, y0=20, x1=50, y1=40, window_side=None):
    m = np.zeros((size, size), np.uint8)
    m[y0, x0:x1 + 1] = m[y1, x0:x1 + 1] = geometry.WALL_HIT
    m[y0:y1 + 1, x0] = m[y0:y1 + 1, x1] = geometry.WALL_HIT
    if window_side == "east":
        m[y0 + 1:y1, x1] = geometry.WINDOW_HIT
    return m


def test_raycast_measures_the_distance_and_the_kind_of_the_first_wall():
    m = box_mask(window_side="east")
    origin = np.array([[20.5, 30.5]])
    theta = np.array([[0.0, math.pi / 2, math.pi, -math.pi / 2]])  # +x, up (CCW), -x, down
    d, kind = geometry.raycast(m, origin, theta, max_px=100.0, step=0.25)
    # the first wall pixel's near edge: x = 50 to the east (window), y = 21 up, x = 11 west, y = 40 down
    assert np.allclose(d[0], [29.5, 9.5, 9.5, 9.5], atol=0.3)
    assert kind[0].tolist() == [geometry.WINDOW_HIT, geometry.WALL_HIT, geometry.WALL_HIT, geometry.WALL_HIT]
    # the border stops a ray that meets no wall
    d, kind = geometry.raycast(np.zeros((16, 16), np.uint8), np.array([[8.0, 8.0]]), np.zeros((1, 1)), 100.0)
    assert abs(d[0, 0] - 8.0) <= 1.0 and kind[0, 0] == geometry.WALL_HIT


def test_plan_targets_are_per_cell_and_direction_in_cells():
    m = box_mask(size=64)
    pd, pw = geometry.plan_depth_targets(m, grid=8, patch=4)  # 8x8 cells of 4 px, mask at 2x
    assert pd.shape == (geometry.DIRS, 8, 8) and pw.shape == pd.shape and not pw.any()
    # cell (row 3, col 3): centre (28, 28) in mask pixels (8 per cell); the east wall at x = 50
    east = math.exp(float(pd[0, 3, 3])) * 4 * geometry.UPSAMPLE
    assert abs(east - (50 - 28)) < 1.5


def test_view_targets_agree_with_the_rendered_centre_column():
    cfg = config.tiny()
    floor, plan, rng = data._floor_and_plan(world.split_seeds("val", 3)[1], "val", cfg)
    geo = data.letterbox_geometry(plan.size[0], plan.size[1], cfg.floorplan.size)
    mask = geometry.wall_mask(floor, plan, cfg.floorplan.size)
    poses = world.sample_walk(floor, rng, 7)
    checked = 0
    for pose in poses:
        pose = dataclasses.replace(pose, pitch_deg=0.0, roll_deg=0.0)  # a level camera: the centre column is the ray
        _, info = world.render_view(floor, pose, 160, 120, return_info=True)
        col = info["depth"][:, 80]
        far = float(col[np.isfinite(col)].max())  # the wall behind any furniture at the centre column
        xy = plan.to_px(np.array([pose.x, pose.y])) * geo.scale
        d, _ = geometry.view_depth_targets(mask, xy[None], np.array([plan.yaw_to_plan(pose.yaw)]),
                                           geo.scale * plan.ppm)
        centre = math.exp(float(d[0, geometry.VIEW_OFFSETS.index(0)]))
        assert abs(centre - far) < 0.1 * far + 0.15, (centre, far)
        checked += 1
    assert checked == len(poses)


def test_plan_targets_follow_the_plan_augmentation():
    """Targets computed on the original plan, warped (nearest) and direction-
    shifted as the Batcher does, match targets ray-cast on the warped plan
    itself, away from the walls."""
    from PIL import Image, ImageDraw

    s, g, r, u = 64, 16, 4, geometry.UPSAMPLE
    corners = np.array([[15.0, 20.0], [45.0, 20.0], [45.0, 40.0], [15.0, 40.0]])  # a box, plan pixels

    def draw(pts):
        img = Image.new("L", (s * u, s * u), 0)
        d = ImageDraw.Draw(img)
        for a, b in zip(pts, np.roll(pts, -1, axis=0)):
            d.line([tuple(a * u), tuple(b * u)], fill=geometry.WALL_HIT, width=u)
        return np.asarray(img)

    pd, pw = geometry.plan_depth_targets(draw(corners), grid=g, patch=r)
    maps = torch.from_numpy(np.concatenate([pd, pw]).astype(np.float32))[None]
    rng = np.random.default_rng(3)
    theta, _, new_yaw = plan_affine(s, np.array([[30.0, 30.0]]), np.zeros(1), rng, np.ones((s, s), bool),
                                    max_rot_deg=20, max_shift=0.05)
    assert theta is not None and abs(float(new_yaw[0])) > math.radians(3)
    out = rotate_directions(warp_plans(maps, [theta], mode="nearest"), [theta])[0, : geometry.DIRS].numpy()
    # the same box moved as plan_affine moves labels: p' = rot (p - c) + c + t,
    # with rot and t read back from the pull-back theta = [rot^T | b]
    rot = theta[:, :2].T
    c = np.array([s / 2, s / 2])
    off = (theta[:, 2] + 1.0 - theta[:, :2] @ np.ones(2)) * (s / 2.0)
    t = rot @ (c - off) - c
    moved = (corners - c) @ rot.T + c + t
    want, _ = geometry.plan_depth_targets(draw(moved), grid=g, patch=r)
    # cells whose centre is at least 1.5 cells inside the moved box
    centres = (np.arange(g) + 0.5) * r
    cx, cy = np.meshgrid(centres, centres, indexing="xy")
    back = (np.stack([cx, cy], -1) - c - t) @ rot + c  # cell centres in the box's original frame
    inner = ((back[..., 0] > 15 + 1.5 * r) & (back[..., 0] < 45 - 1.5 * r)
             & (back[..., 1] > 20 + 1.5 * r) & (back[..., 1] < 40 - 1.5 * r))
    assert inner.sum() >= 4
    err = np.abs(out[:, inner] - want.astype(np.float32)[:, inner])
    assert np.median(err) < 0.15 and np.mean(err) < 0.25, (np.median(err), np.mean(err))
    # and the check has teeth: shifting the directions the wrong way is caught
    flipped = theta.copy()
    flipped[0, 1], flipped[1, 0] = -theta[0, 1], -theta[1, 0]  # the opposite rotation
    wrong = rotate_directions(warp_plans(maps, [theta], mode="nearest"), [flipped])
    bad = np.abs(wrong[0, : geometry.DIRS].numpy()[:, inner] - want.astype(np.float32)[:, inner])
    assert np.mean(bad) > 2 * np.mean(err), (np.mean(bad), np.mean(err))
    print("augmentation target error", float(np.mean(err)), "with the opposite shift", float(np.mean(bad)))


def test_expanded_squared_distance_equals_the_direct_sum():
    torch.manual_seed(0)
    model = SLoFT(config.tiny_geo()).eval()
    f = model.fusion
    p, rep, k, v, g = 2, 3, geometry.DIRS, len(geometry.VIEW_OFFSETS), 5
    plan = torch.randn(p, k, g, g)
    view = torch.randn(p, rep, v)
    got = f._sq_dist(plan, view)
    offs = torch.tensor(geometry.VIEW_OFFSETS)
    want = torch.zeros(p, rep, k, g * g)
    for j in range(k):
        rays = plan[:, (j + offs) % k].reshape(p, v, g * g)  # [p, v, cells]
        want[:, :, j] = ((rays[:, None] - view[..., None]) ** 2).sum(dim=2)
    assert torch.allclose(got, want, atol=1e-4)


def test_marching_the_true_wall_map_measures_the_ray_cast_distances():
    """The marched plan side, handed the true wall map of a real floor,
    agrees with the fine ray casts it is trained against."""
    cfg = config.tiny_geo_march()
    fusion = SLoFT(cfg).fusion.eval()
    floor, plan, _ = data._floor_and_plan(world.split_seeds("val", 2)[0], "val", cfg)
    mask = geometry.wall_mask(floor, plan, cfg.floorplan.size)
    g = cfg.floorplan.grid
    walls = geometry.plan_wall_targets(mask, g)
    want, want_win = geometry.plan_depth_targets(mask, g, cfg.floorplan.patch)
    rooms = data.room_map(floor.seed, "val", cfg)[2::4, 2::4]
    grid = torch.zeros(1, cfg.dim, g, g)  # channel 0: wall logit, 1: window logit, passed through the 1x1 head
    grid[0, 0] = torch.from_numpy(np.where(walls > 0, 12.0, -12.0))
    grid[0, 1] = torch.from_numpy(np.where(walls == 2, 12.0, -12.0))
    with torch.no_grad():
        fusion.geo_wall.weight.zero_()
        fusion.geo_wall.bias.zero_()
        fusion.geo_wall.weight[0, 0] = 1.0
        fusion.geo_wall.weight[1, 1] = 1.0
        depth, win_logit, _ = fusion._march(grid)
    inside = (rooms != data.OUTSIDE) & (walls == 0)
    err = np.abs(depth[0].numpy()[:, inside] - want.astype(np.float32)[:, inside])
    print("marched vs cast: median abs log error", float(np.median(err)), "mean", float(err.mean()))
    assert np.median(err) < 0.25, np.median(err)
    # the window flag of the first wall hit agrees for most rays
    agree = ((win_logit[0].numpy() > 0) == want_win)[:, inside].mean()
    print("window flag agreement", float(agree))
    assert agree > 0.9, agree


def test_plan_walls_march_the_true_wall_map_to_the_ray_cast_distances():
    """PlanWalls (the floorplan stage of tiny-walls), handed the true fine
    wall map of a real floor in place of its network's logits, marches it to
    the fine ray casts' distances and window flags, in the layout the fusion
    reads: [1, cells, log depth per direction | P(window) per direction]."""
    from floorloc_trainer.model import PlanWalls
    from floorloc_trainer.walls import wall_targets

    cfg = config.get("tiny-walls")
    net = PlanWalls(cfg).eval()
    fs = data.make_floor_sample(world.split_seeds("val", 2)[0], "val", cfg, walks=1, frames=2)
    fine = torch.from_numpy(wall_targets([fs], "val", cfg, progress=False)[0].astype(np.float32))
    net.logits = lambda _plan: torch.stack([(fine > 0).float() * 40 - 20, (fine == 2).float() * 40 - 20])[None]
    with torch.no_grad():
        rays = net(torch.zeros(1, 3, cfg.floorplan.size, cfg.floorplan.size))
    g, k = cfg.floorplan.grid, geometry.DIRS
    assert rays.shape == (1, g * g, 2 * k)
    depth = rays[0, :, :k].T.reshape(k, g, g).numpy()
    p_win = rays[0, :, k:].T.reshape(k, g, g).numpy()
    t = geometry.floor_targets(fs.seed, "val", cfg, fs.xy, fs.yaw)
    err = np.abs(depth - t["plan_depth"].astype(np.float32))
    print("marched vs cast: median abs log error", float(np.median(err)))
    assert np.median(err) < 0.1, np.median(err)
    agree = ((p_win > 0.5) == t["plan_window"]).mean()
    print("window flag agreement", float(agree))
    assert agree > 0.95, agree
