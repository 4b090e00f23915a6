import numpy as np
import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.model import SLoFT
from floorloc_trainer.plan_scale import at_plan_size, replan
from floorloc_trainer.data import FloorSample


def test_the_same_weights_run_at_another_plan_size():
    cfg = config.tiny_yaw_readout()
    torch.manual_seed(0)
    model = SLoFT(cfg).eval()
    same = at_plan_size(model, cfg.floorplan.size)
    plan = torch.randn(1, 3, cfg.floorplan.size, cfg.floorplan.size)
    img = torch.randn(2, 3, cfg.image.size, cfg.image.size)
    with torch.no_grad():
        a = model.fusion(model.image_encoder(img), model.floorplan_encoder(plan).expand(2, -1, -1))
        b = same.fusion(same.image_encoder(img), same.floorplan_encoder(plan).expand(2, -1, -1))
    # at its own size nothing changes
    for x, y in zip(a, b):
        assert torch.equal(x, y)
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
