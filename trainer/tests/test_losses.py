import math

import torch

from floorloc_trainer.losses import (focal_heatmap_loss, gaussian_target, heatmap_cross_entropy,
                                     laplacian_smoothness, smooth_weight, von_mises_nll)


def test_gaussian_target_peaks_at_the_ground_truth_cell():
    t = gaussian_target(torch.tensor([[10.5, 20.5]]), 32, 2.0)
    i, j = divmod(int(t.flatten().argmax()), 32)
    assert (i, j) == (20, 10)
    assert abs(float(t.max()) - 1.0) < 1e-6


def test_focal_and_ce_prefer_the_right_peak():
    size = 16
    target = gaussian_target(torch.tensor([[4.5, 4.5]]), size, 1.5)
    valid = torch.ones(1, 1, size, size)
    good = torch.full((1, 1, size, size), -5.0)
    good[0, 0, 4, 4] = 5.0
    bad = torch.full((1, 1, size, size), -5.0)
    bad[0, 0, 12, 12] = 5.0
    assert focal_heatmap_loss(good, target, valid) < focal_heatmap_loss(bad, target, valid)
    assert heatmap_cross_entropy(good, target, valid) < heatmap_cross_entropy(bad, target, valid)


def test_cross_entropy_ignores_padding_cells():
    size = 8
    target = gaussian_target(torch.tensor([[1.5, 1.5]]), size, 1.0)
    valid = torch.zeros(1, 1, size, size)
    valid[..., :4, :4] = 1
    a = torch.zeros(1, 1, size, size)
    b = a.clone()
    b[..., 6, 6] = 50.0  # a huge logit in the padding must not matter
    assert torch.allclose(heatmap_cross_entropy(a, target, valid), heatmap_cross_entropy(b, target, valid))


def test_von_mises_nll_matches_the_closed_form_and_prefers_the_right_yaw():
    yaw = torch.tensor([0.3])
    k = torch.tensor([4.0])
    d = torch.tensor([[math.cos(0.3), math.sin(0.3)]])
    expected = -4.0 + math.log(2 * math.pi) + math.log(torch.special.i0(torch.tensor(4.0)).item())
    assert abs(float(von_mises_nll(d, k, yaw)) - expected) < 1e-4
    wrong = torch.tensor([[math.cos(2.0), math.sin(2.0)]])
    assert von_mises_nll(d, k, yaw) < von_mises_nll(wrong, k, yaw)
    # at kappa -> 0 the NLL is the uniform density's, log(2 pi)
    assert abs(float(von_mises_nll(d, torch.tensor([1e-6]), yaw)) - math.log(2 * math.pi)) < 1e-4


def test_laplacian_is_zero_on_flat_maps_and_anneals_to_zero_by_half_time():
    assert float(laplacian_smoothness(torch.zeros(1, 1, 8, 8))) < 1e-6
    bumpy = torch.zeros(1, 1, 8, 8)
    bumpy[..., ::2, ::2] = 10.0
    assert float(laplacian_smoothness(bumpy)) > 0.01
    assert smooth_weight(0, 100, 1.0) == 1.0
    assert smooth_weight(50, 100, 1.0) == 0.0 and smooth_weight(90, 100, 1.0) == 0.0


def test_laplacian_is_the_five_point_stencil_with_replicated_edges():
    import torch.nn.functional as F

    x = torch.randn(2, 1, 13, 9, dtype=torch.float64)
    p = torch.sigmoid(x)
    k = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    ref = (F.conv2d(F.pad(p, (1, 1, 1, 1), mode="replicate"), k[None, None]) ** 2).mean()
    assert abs(float(laplacian_smoothness(x) - ref)) < 1e-12
