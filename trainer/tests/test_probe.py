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
