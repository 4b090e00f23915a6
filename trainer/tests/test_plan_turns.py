"""Test-time plan rotation (evaluate --plan-turns): the turned plans' answers
come back to the plan's own pixels and yaw before they are combined."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from floorloc_trainer.evaluate import turn_region, turned_heads, unturn_region

S, H, W = 16, 10, 14  # the square input, the plan's letterboxed region


class Marked:
    """A stand-in model whose answers are read off marks on the plan: the
    heatmap is channel 0, the yaw points from the brightest pixel of channel
    1 to that of channel 2 (plan yaw: 0 = +x, counter-clockwise as displayed,
    so image rows count down)."""

    def floorplan_encoder(self, plan):
        return plan.flatten(2).transpose(1, 2)  # [1, S*S, 3]

    def fusion(self, images, tokens):
        plan = tokens.transpose(1, 2).reshape(-1, 3, S, S)
        n = images.shape[0]
        (ya, xa), (yb, xb) = (divmod(int(plan[0, c].argmax()), S) for c in (1, 2))
        yaw = math.atan2(-(yb - ya), xb - xa)
        orient = torch.tensor([[math.cos(yaw), math.sin(yaw)]]).expand(n, 2)
        return 10 * plan[:, :1].expand(n, 1, S, S), orient, torch.full((n, 1), 0.5)


def marked_plan():
    plan = np.zeros((3, S, S), np.float32)
    plan[0, 3, 5] = 1.0  # the peak: row 3, column 5
    plan[1, 2, 2] = 1.0
    plan[2, 6, 9] = 1.0
    valid = np.zeros((S, S), bool)
    valid[:H, :W] = True
    return SimpleNamespace(plan=plan, valid=valid)


def test_a_turned_region_turns_back():
    x = np.arange(S * S, dtype=np.float32).reshape(S, S)
    x[H:, :] = 0
    x[:, W:] = 0
    for k in range(4):
        turned = turn_region(x, H, W, k)
        th, tw = (W, H) if k % 2 else (H, W)
        assert not turned[th:, :].any() and not turned[:, tw:].any()
        assert np.array_equal(unturn_region(turned, H, W, k, 0.0), x)


@pytest.mark.parametrize("region", ["square", "plan"])
@pytest.mark.parametrize("turns", [(0,), (0, 2), (0, 1, 2, 3), (0, 1), (0, 3)])
def test_every_turn_answers_in_the_plans_own_pixels_and_yaw(turns, region):
    fs = marked_plan()
    heat, orient, kappa = turned_heads(Marked(), fs, torch.zeros(2, 1), turns, {}, region)
    assert heat.shape == (2, 1, S, S)
    assert divmod(int(heat[0, 0].argmax()), S) == (3, 5)
    assert (heat[:, 0][:, ~torch.from_numpy(fs.valid)] <= -1e8).all()  # nothing outside the plan
    # each turn's log-softmax is normalised, and so is their mean's exp up to the geometric mean's loss
    assert float(torch.exp(heat[0, 0]).sum()) <= 1.0 + 1e-5
    # the heading is the plan's as given (the first turn's)
    yaw = math.atan2(float(orient[0, 1]), float(orient[0, 0]))
    assert yaw == pytest.approx(math.atan2(-(6 - 2), 9 - 2), abs=1e-5)
    assert float(kappa[0, 0]) == pytest.approx(0.5)


def test_the_turns_start_with_the_plan_as_given():
    with pytest.raises(ValueError):
        turned_heads(Marked(), marked_plan(), torch.zeros(1, 1), (1, 3), {})
