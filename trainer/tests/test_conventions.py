"""A rendered view's ground truth round-trips through the pixel and yaw
conventions of DESIGN.md / docs/model-bundle.md, through the same code paths
that training, export and evaluation use."""
import dataclasses
import math

import numpy as np

from floorloc_trainer import config, world
from floorloc_trainer.data import make_floor_sample
from floorloc_trainer.preprocess import decode_pose, letterbox_geometry


def test_view_centre_ray_hits_the_plan_wall_along_the_plan_yaw():
    f = world.generate_floor(5)
    rng = np.random.default_rng(0)
    for rot in (0.0, 90.0, 270.0):
        plan = world.render_plan(f, rng, ppm=20.0, style="mono", rotation_deg=rot)
        img = plan.image.astype(int).sum(2)
        hits = 0
        for _ in range(12):
            pose = dataclasses.replace(world.sample_pose(f, rng), roll_deg=0.0)
            _, info = world.render_view(f, pose, 161, 120, return_info=True)
            c = info["col_dist"].shape[0] // 2
            dist = float(info["col_dist"][c])
            yaw_p = plan.yaw_to_plan(pose.yaw)
            # walk from the camera's plan pixel along the plan-frame yaw (cos t, -sin t)
            p0 = plan.to_px(np.array([pose.x, pose.y]))
            end = p0 + dist * plan.ppm * np.array([math.cos(yaw_p), -math.sin(yaw_p)])
            # the wall the view sees in its centre column is drawn (dark) there, within 2 px
            y0, x0 = int(end[1]), int(end[0])
            patch = img[max(0, y0 - 2):y0 + 3, max(0, x0 - 2):x0 + 3]
            hits += int(patch.min() < 3 * 120)
        assert hits >= 11, (rot, hits)


def test_training_labels_decode_back_to_the_plan_pose():
    cfg = config.tiny()
    fs = make_floor_sample(7, "test", cfg, walks=1, frames=3)
    plan_h, plan_w = fs.plan_image.shape[:2]
    geo = letterbox_geometry(plan_w, plan_h, cfg.floorplan.size)
    assert abs(geo.scale - fs.scale) < 1e-9
    for t in range(3):
        xy, yaw = fs.xy[0, t], float(fs.yaw[0, t])
        # a heatmap whose peak is the label's cell, an orientation that is the label's yaw
        heat = np.full((1, cfg.floorplan.size, cfg.floorplan.size), -10.0, np.float32)
        heat[0, int(xy[1]), int(xy[0])] = 10.0
        pose = decode_pose(heat, np.array([math.cos(yaw), math.sin(yaw)]), geo)
        # the decoded pose is the label in original plan pixels, to half a heatmap cell
        assert abs(pose["x_px"] - xy[0] / geo.scale) <= 0.5 / geo.scale + 1e-6
        assert abs(pose["y_px"] - xy[1] / geo.scale) <= 0.5 / geo.scale + 1e-6
        d = math.radians(pose["yaw_deg"]) - yaw
        assert abs(math.atan2(math.sin(d), math.cos(d))) < 1e-6
        assert -180.0 < pose["yaw_deg"] <= 180.0
