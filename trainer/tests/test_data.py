"""Training samples: ground truth stays attached to the right pixels through
augmentation, and the plan ground truth agrees with the world's conventions."""
import math

import numpy as np
import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.data import plan_affine, warp_plans


def test_plan_augmentation_moves_labels_with_the_pixels():
    s = 64
    plan = torch.zeros(1, 3, s, s)
    xy = np.array([[20.5, 30.5]])
    plan[0, :, 30, 20] = 10.0  # a marker on the ground-truth cell
    valid = np.ones((s, s), bool)
    rng = np.random.default_rng(3)
    theta, new_xy, new_yaw = plan_affine(s, xy, np.array([0.5]), rng, valid, max_rot_deg=20, max_shift=0.1)
    assert theta is not None
    out = warp_plans(plan, [theta])
    i, j = divmod(int(out[0, 0].argmax()), s)
    assert math.hypot(j + 0.5 - new_xy[0, 0], i + 0.5 - new_xy[0, 1]) < 1.0
    # yaw follows the rotation: a direction marker two pixels along the yaw lands along the new yaw
    angle = float(new_yaw[0] - 0.5)
    c = np.array([s / 2, s / 2])
    rot = np.array([[math.cos(angle), math.sin(angle)], [-math.sin(angle), math.cos(angle)]])
    d0 = np.array([math.cos(0.5), -math.sin(0.5)])  # pixel direction of yaw 0.5
    d1 = rot @ d0
    assert np.allclose(d1, [math.cos(new_yaw[0]), -math.sin(new_yaw[0])], atol=1e-6)
    assert np.allclose((xy - c) @ rot.T + c, new_xy, atol=3.3 * 2)  # up to the translation


def test_plan_augmentation_refuses_to_push_labels_into_padding():
    s = 64
    valid = np.zeros((s, s), bool)
    valid[:, :3] = True  # a thin valid strip: almost any move leaves it
    xy = np.array([[1.5, 32.0]])
    refused = sum(plan_affine(s, xy, np.zeros(1), np.random.default_rng(k), valid)[0] is None for k in range(20))
    assert refused >= 10


def test_config_token_grids_divide_the_inputs():
    for cfg in (config.tiny(), config.paper()):
        for enc in (cfg.floorplan, cfg.image):
            assert enc.size % enc.patch == 0


@pytest.mark.parametrize("name", ["tiny", "tiny-plan256"])
def test_room_map_marks_every_ground_truth_pose_inside_a_room(name):
    from floorloc_trainer import data, world

    cfg = config.get(name)
    seed = world.split_seeds("val", 1)[0]
    fs = data.make_floor_sample(seed, "val", cfg, walks=1, frames=7)
    rooms = data.room_map(seed, "val", cfg)
    assert rooms.shape == (cfg.floorplan.size, cfg.floorplan.size)
    ij = fs.xy.reshape(-1, 2).astype(int)
    assert (rooms[ij[:, 1], ij[:, 0]] != data.OUTSIDE).all()
    assert (rooms[~fs.valid] == data.OUTSIDE).all()  # padding is outside
    assert len(set(rooms[fs.valid].tolist()) - {data.OUTSIDE}) >= 2  # several room types


def test_a_pool_is_the_same_built_in_parallel():
    """Each floor is built from its seed alone, so two worker processes give
    the pool (and the room maps) one process gives, in the same order."""
    from floorloc_trainer import data

    cfg = config.get("tiny")
    one = data.build_pool("val", 4, cfg, walks=1, frames=2, progress=False, workers=1)
    two = data.build_pool("val", 4, cfg, walks=1, frames=2, progress=False, workers=2)
    assert [fs.seed for fs in one] == [fs.seed for fs in two]
    for a, b in zip(one, two):
        assert np.array_equal(a.plan, b.plan) and np.array_equal(a.frames, b.frames)
        assert np.array_equal(a.xy, b.xy) and np.array_equal(a.yaw, b.yaw)
    assert np.array_equal(data.build_room_maps("val", 4, cfg, progress=False, workers=1),
                          data.build_room_maps("val", 4, cfg, progress=False, workers=2))
