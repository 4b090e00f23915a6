import numpy as np
import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.model import SLoFT
from floorloc_trainer import data, world
from floorloc_trainer.data import FloorSample, replan
from floorloc_trainer.from_bundle import at_plan_size


def test_the_same_weights_run_at_another_plan_size(same_answers):
    cfg = config.tiny_yaw_readout()
    torch.manual_seed(0)
    model = SLoFT(cfg).eval()
    same = at_plan_size(model, cfg.floorplan.size)
    # at its own size nothing changes
    img, _ = same_answers(model, same, cfg)
    big = at_plan_size(model, cfg.floorplan.size + 64)
    side = cfg.floorplan.size + 64
    with torch.no_grad():
        tokens = big.floorplan_encoder(torch.randn(1, 3, side, side))
        heat, orient, kappa = big.fusion(big.image_encoder(img), tokens.expand(2, -1, -1))
    assert tokens.shape == (1, (side // cfg.floorplan.patch) ** 2, cfg.dim)
    assert heat.shape == (2, 1, side, side)
    assert torch.isfinite(heat).all() and orient.shape == (2, 2)
    # a size the context branches cannot go down and up again
    with pytest.raises(ValueError):
        at_plan_size(model, cfg.floorplan.size + cfg.floorplan.patch)


def test_replan_moves_the_ground_truth_with_the_plan():
    cfg = config.tiny()
    raster = np.full((100, 200, 3), 255, np.uint8)
    fs = FloorSample(seed=1, plan=np.zeros((3, 192, 192), np.float32), valid=np.zeros((192, 192), bool),
                     scale=192 / 200, ppm=10.0, plan_image=raster, frames=np.zeros((1, 1, 96, 128, 3), np.uint8),
                     xy=np.array([[[100.0 * 192 / 200, 50.0 * 192 / 200]]], np.float32),
                     yaw=np.zeros((1, 1), np.float32), ambiguous=False)
    [out] = replan([fs], 256, cfg)
    assert out.plan.shape == (3, 256, 256)
    assert out.scale == 256 / 200
    # the raster's pixel (100, 50) in the new input's pixels
    assert np.allclose(out.xy[0, 0], [128.0, 64.0])
    assert out.valid[:128, :].all() and not out.valid[128:, :].any()


def test_the_larger_plan_configuration_trains_on_the_smaller_ones_rasters():
    small, big = config.tiny_yaw_readout(), config.tiny_plan256()
    seed = world.split_seeds("val", 1)[0]
    a = data.make_floor_sample(seed, "val", small, walks=1, frames=3)
    b = data.make_floor_sample(seed, "val", big, walks=1, frames=3)
    # the same raster and frames, the plan preprocessed at 256
    assert np.array_equal(a.plan_image, b.plan_image) and np.array_equal(a.frames, b.frames)
    assert b.plan.shape == (3, 256, 256)
    [r] = replan([a], 256, big)
    assert np.array_equal(r.plan, b.plan) and np.array_equal(r.valid, b.valid) and r.scale == b.scale
    assert np.allclose(r.xy, b.xy, atol=1e-4)
    # 0.10.0's configuration grown to it is exactly it (evaluate and export rebuild it by name)
    grown = at_plan_size(SLoFT(small), big.floorplan.size)
    assert grown.cfg == big and config.name_of(grown.cfg) == "tiny-plan256"
    # and back at its own size, the configuration it came from
    assert at_plan_size(grown, small.floorplan.size).cfg == small


def test_the_oracles_keep_the_peak_to_what_they_know():
    from floorloc_trainer.plan_scale import oracle_masks, peak_within_1m
    # three rooms side by side on a 10 px/m plan: 0 and 1 kitchens (0 twice 1's size), 2 a bedroom
    room = np.full((20, 60), -1, np.int64)
    room[:, 0:20], room[:10, 20:40], room[:, 40:60] = 0, 1, 2
    types = np.array([3, 3, 5])
    masks = oracle_masks(room, types, true=1, px_per_m=10.0)
    assert masks["model"].all()
    assert np.array_equal(masks["true type"], (room == 0) | (room == 1))
    # room 0 (4 m^2 against 2) is within x2 of the true room's area but not within x1.5
    assert np.array_equal(masks["true type, area within x2"], masks["true type"])
    assert np.array_equal(masks["true type, area within x1.5"], room == 1)
    assert np.array_equal(masks["true room"], room == 1)
    # the heatmap peaks in the bedroom, then in the other kitchen, then at the truth
    heat = np.zeros(room.shape)
    heat[5, 50], heat[5, 10], heat[5, 30] = 3.0, 2.0, 1.0
    truth = (30.5, 5.5)
    assert not peak_within_1m(heat, masks["model"], truth, 10.0)
    assert not peak_within_1m(heat, masks["true type"], truth, 10.0)
    assert peak_within_1m(heat, masks["true type, area within x1.5"], truth, 10.0)
    assert peak_within_1m(heat, masks["true room"], truth, 10.0)


def test_the_area_prior_moves_the_peak_to_a_room_of_the_estimated_size():
    from floorloc_trainer.plan_scale import peak_within_1m as within_1m
    from floorloc_trainer.probe_area import AreaHead, cell_log_areas, with_area_prior
    # a 2x1 m room (0) beside a 2x2 m room (1) on a 10 px/m plan; a wall column between them
    room = np.full((20, 41), -1, np.int64)
    room[:10, 0:20], room[:, 21:41] = 0, 1
    log_area = cell_log_areas(room, 2, px_per_m=10.0)
    assert np.allclose(log_area[0, 0], np.log(2.0)) and np.allclose(log_area[0, 30], np.log(4.0))
    assert np.isneginf(log_area[0, 20]) and np.isneginf(log_area[15, 5])
    heat = np.zeros(room.shape)
    heat[5, 5], heat[5, 30] = 1.0, 0.5  # the heatmap prefers the small room
    valid = np.ones(room.shape, bool)
    truth = (30.5, 5.5)
    assert not within_1m(heat, valid, truth, 10.0)
    # a view that says "about 4 m^2" moves the peak into the large room; a loose prior does not
    assert within_1m(with_area_prior(heat, log_area, np.log(4.0), 0.3), valid, truth, 10.0)
    assert not within_1m(with_area_prior(heat, log_area, np.log(4.0), 5.0), valid, truth, 10.0)
    # no cell outside a room can win, however high its logit
    heat[15, 5] = 99.0
    score = with_area_prior(heat, log_area, np.log(2.0), 0.3)
    assert np.isneginf(score[15, 5]) and within_1m(score, valid, (5.5, 5.5), 10.0)
    head = AreaHead(8)
    assert head(torch.zeros(3, 16, 8)).shape == (3,)
