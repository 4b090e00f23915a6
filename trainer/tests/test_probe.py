"""probe_yaw's crop: a plan direction of yaw t shows along crop yaw t + phi."""
import math

import torch

from floorloc_trainer.probe_yaw import CROP_SIDE, crops


def test_probe_crop_turns_plan_yaw_into_crop_yaw():
    s, xy = 192, torch.tensor([[90.0, 100.0]])
    for t, phi in ((0.3, 0.0), (0.3, 1.0), (2.0, 4.0), (-1.0, 2.5), (3.0, 5.5)):
        plan = torch.zeros(1, 3, s, s)
        px = xy[0] + 20 * torch.tensor([math.cos(t), -math.sin(t)])  # a dot 20 px along yaw t
        plan[0, :, int(px[1]) - 1:int(px[1]) + 2, int(px[0]) - 1:int(px[0]) + 2] = 1.0
        c = crops(plan, xy, torch.tensor([phi]))[0, 0]
        v, u = divmod(int(torch.argmax(c)), CROP_SIDE)
        u, v = u - (CROP_SIDE / 2 - 0.5), v - (CROP_SIDE / 2 - 0.5)
        err = (math.atan2(-v, u) - (t + phi) + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) < 0.1, (t, phi, err)


def test_a_crop_of_the_token_grid_turns_plan_yaw_into_crop_yaw_alike():
    # --plan tokens: the 48x48 grid of a 192 px plan, cropped with the plan's pixel coordinates
    s, g, side, xy = 192, 48, 24, torch.tensor([[90.0, 100.0]])
    for t, phi in ((0.3, 0.0), (2.0, 4.0), (-1.0, 2.5)):
        grid = torch.zeros(1, 5, g, g)
        px = (xy[0] + 32 * torch.tensor([math.cos(t), -math.sin(t)])) / (s / g)  # 8 cells along yaw t
        grid[0, :, int(px[1]), int(px[0])] = 1.0
        c = crops(grid, xy, torch.tensor([phi]), size=s, side=side)[0, 0]
        v, u = divmod(int(torch.argmax(c)), side)
        u, v = u - (side / 2 - 0.5), v - (side / 2 - 0.5)
        err = (math.atan2(-v, u) - (t + phi) + math.pi) % (2 * math.pi) - math.pi
        assert abs(err) < 0.25, (t, phi, err)


def test_the_probe_reads_an_encoders_tokens_with_either_head():
    from floorloc_trainer.probe_yaw import BINS, DENSE_SIDE, TOKEN_SIDE, Probe

    view = torch.randn(3, 96, 16, 16)  # the image encoder's 16x16 tokens as a grid
    for head, side in (("window", TOKEN_SIDE), ("dense", DENSE_SIDE)):
        net = Probe("tokens", "tokens", head=head).eval()
        out = net(view, torch.randn(3, 96, side, side))
        assert out.shape == (3, BINS) and torch.isfinite(out).all()
