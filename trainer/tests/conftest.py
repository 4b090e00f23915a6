import pytest
import torch


@pytest.fixture
def same_answers():
    """check(a, b, cfg): models a and b (eval mode) give the same fusion
    answers, bit for bit, for two random frames against one random plan at
    cfg's sizes; returns the frames and the plan for further checks."""

    def check(a, b, cfg):
        img = torch.randn(2, 3, cfg.image.size, cfg.image.size)
        plan = torch.randn(1, 3, cfg.floorplan.size, cfg.floorplan.size)
        with torch.no_grad():
            x = a.fusion(a.image_encoder(img), a.floorplan_encoder(plan).expand(2, -1, -1))
            y = b.fusion(b.image_encoder(img), b.floorplan_encoder(plan).expand(2, -1, -1))
        for u, v in zip(x, y):
            assert torch.equal(u, v)
        return img, plan

    return check
