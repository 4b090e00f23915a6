"""The SLoFT training objective.

focal heatmap loss (alpha 0.25, gamma 2) on a Gaussian target
+ von Mises negative log-likelihood on yaw
+ Laplacian smoothness on the heatmap (weight annealed to 0 over the first half)
+ (|d| - 1)^2 on the raw orientation vector.

Additions, documented in the README: a softmax cross-entropy on the heatmap
(the service reads the heatmap as a distribution, so its peak probability
must be calibrated), and, at the ground-truth cell, the von Mises term on
that cell's yaw and a cross-entropy on its yaw-bin distribution, which give
the orientation head a signal even while the position is still wrong; a
cross-entropy at token-cell resolution on the cell logits and on the raw
match scores (a coarse target the matching can learn first); and, when the
batch has room maps, room-type cross-entropies for every floorplan token and
for the view (the semantic match's two classifiers, model.Fusion).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def gaussian_target(xy: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """xy: [B,2] ground truth in preprocessed pixels; returns [B,1,size,size]."""
    r = torch.arange(size, dtype=xy.dtype, device=xy.device) + 0.5
    dx = (r[None, :] - xy[:, 0:1]) ** 2  # [B, size]
    dy = (r[None, :] - xy[:, 1:2]) ** 2
    return torch.exp(-(dy[:, :, None] + dx[:, None, :]) / (2.0 * sigma * sigma))[:, None]


def focal_heatmap_loss(logits, target, valid, alpha=0.25, gamma=2.0, beta=4.0):
    """Penalty-reduced focal loss (CornerNet/CenterNet form) with alpha weighting.

    The positive is the target's peak cell; negatives near it are down-weighted
    by (1 - target)^beta.
    """
    p = torch.sigmoid(logits).clamp(1e-6, 1 - 1e-6)
    flat = target.flatten(1)
    pos = (flat == flat.max(dim=1, keepdim=True).values).reshape_as(target).float()
    logp, log1p = F.logsigmoid(logits), F.logsigmoid(-logits)
    pos_loss = -alpha * (1 - p) ** gamma * logp * pos
    neg_loss = -(1 - alpha) * (1 - target) ** beta * p ** gamma * log1p * (1 - pos) * valid
    n = pos.flatten(1).sum(1).clamp(min=1)
    return ((pos_loss + neg_loss).flatten(1).sum(1) / n).mean()


def heatmap_cross_entropy(logits, target, valid):
    """Cross-entropy between softmax(heatmap) over valid cells and the
    normalised Gaussian target."""
    flat = logits.flatten(1).masked_fill(valid.flatten(1) < 0.5, -1e4)
    t = (target * valid).flatten(1)
    t = t / t.sum(1, keepdim=True).clamp(min=1e-8)
    return -(t * F.log_softmax(flat, dim=1)).sum(1).mean()


def log_i0(kappa: torch.Tensor) -> torch.Tensor:
    return torch.log(torch.special.i0e(kappa)) + kappa


def von_mises_nll(d: torch.Tensor, kappa: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """d: [B,2] (any length; normalised here), kappa: [B], yaw: [B] radians."""
    d = d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    cos = d[..., 0] * torch.cos(yaw) + d[..., 1] * torch.sin(yaw)
    return (-kappa * cos + math.log(2 * math.pi) + log_i0(kappa)).mean()


def yaw_bin_cross_entropy(logits: torch.Tensor, yaw: torch.Tensor, kappa: float = 8.0) -> torch.Tensor:
    """logits [B,K] over K yaw bins at 2 pi k / K; target: a von Mises bump
    (concentration kappa) around the true yaw, normalised over the bins."""
    k = logits.shape[-1]
    theta = torch.arange(k, dtype=logits.dtype, device=logits.device) * (2 * math.pi / k)
    t = torch.softmax(kappa * torch.cos(theta[None, :] - yaw[:, None]), dim=1)
    return -(t * F.log_softmax(logits, dim=1)).sum(1).mean()


def laplacian_smoothness(logits: torch.Tensor) -> torch.Tensor:
    """Mean squared 5-point Laplacian of sigmoid(logits), edges replicated.
    Written with shifted slices, not a 1-channel conv2d: on the CPU that
    conv's backward took a third of a tiny training step."""
    p = torch.sigmoid(logits)
    q = F.pad(p, (1, 1, 1, 1), mode="replicate")
    lap = q[..., :-2, 1:-1] + q[..., 2:, 1:-1] + q[..., 1:-1, :-2] + q[..., 1:-1, 2:] - 4 * p
    return (lap ** 2).mean()


def smooth_weight(step: int, total: int, w0: float) -> float:
    """Laplacian weight annealed linearly to 0 over the first half of training."""
    half = max(1, total // 2)
    return w0 * max(0.0, 1.0 - step / half)


def wall_losses(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(wall BCE over all cells, window BCE over the wall cells) for wall
    map logits [B, 2, ...] against targets [B, ...] (0 free, 1 wall, 2 window)."""
    wall = (target > 0).float()
    l_wall = F.binary_cross_entropy_with_logits(logits[:, 0], wall)
    l_win = (F.binary_cross_entropy_with_logits(logits[:, 1], (target == 2).float(), reduction="none")
             * wall).sum() / wall.sum().clamp(min=1.0)
    return l_wall, l_win


def geometry_losses(extra: dict, batch: dict) -> dict:
    """The geometric match's heads against the ray-cast targets
    (geometry.py): log depths by smooth L1, window hits by binary
    cross-entropy, plan cells only inside rooms."""
    plan = {}
    if "plan_depth" in extra:  # a plan side trained with the rest (not PlanWalls, trained on its own)
        k = extra["plan_depth"].shape[1]
        target = batch["plan_geo"]  # [P, 2k, g, g]
        inside = batch["plan_inside"].reshape(target.shape[0], 1, *target.shape[2:])
        denom = (inside.sum() * k).clamp(min=1.0)
        plan["plan_depth"] = (F.smooth_l1_loss(extra["plan_depth"], target[:, :k], reduction="none")
                              * inside).sum() / denom
        plan["plan_window"] = (F.binary_cross_entropy_with_logits(extra["plan_window"], target[:, k:],
                                                                  reduction="none") * inside).sum() / denom
    v = extra["view_depth"].shape[1]
    view = batch["view_geo"]
    march = {}
    if "plan_wall" in extra and "plan_wall" in batch:
        # the marched plan side's wall map: wall or not everywhere, window or not where a wall is
        march["plan_wall"], march["plan_wall_window"] = wall_losses(extra["plan_wall"], batch["plan_wall"])
    return march | plan | {
        "scale": F.mse_loss(extra["log_scale"][:, 0], batch["log_cells_per_m"]),
        "view_depth": F.smooth_l1_loss(extra["view_depth"], view[:, :v]),
        "view_window": F.binary_cross_entropy_with_logits(extra["view_window"], view[:, v:]),
    }


def loss_weights(cfg) -> dict:
    """total_loss's weights that a configuration changes: without the per-cell
    direction refinement (cfg.dir_refine False) a direction's length is how
    peaked the yaw bins are, not a free output, so (|d|-1)^2 is dropped."""
    return {} if cfg.dir_refine else {"norm": 0.0}


def total_loss(out: dict, batch: dict, kappa_scale: float, kappa_offset: float, step: int,
               total_steps: int, sigma: float, weights: dict | None = None,
               cell_sigma: float = 1.0) -> tuple[torch.Tensor, dict]:
    w = {"focal": 1.0, "ce": 1.0, "vm": 0.5, "vm_cell": 0.5, "yaw_bins": 1.0, "smooth": 1.0, "norm": 0.1,
         "cell": 1.0, "match": 0.5, "plan_room": 2.0, "img_room": 1.0,
         # the view-side depth head shares the image encoder with every other
         # term, and gradients are clipped as a whole: at weight 1 it stayed
         # near the constant prediction (0.17) for 300 steps, where alone it
         # reached 0.09
         "plan_depth": 2.0, "plan_window": 1.0, "scale": 1.0, "view_depth": 8.0, "view_window": 2.0,
         "plan_wall": 2.0, "plan_wall_window": 1.0} | (weights or {})
    heat, orient, kappa, extra = out["heatmap"], out["orientation"], out["kappa"], out["extra"]
    size = heat.shape[-1]
    target = gaussian_target(batch["xy"], size, sigma)
    valid = batch["valid"]
    yaw = batch["yaw"]
    k = kappa_offset + kappa_scale * kappa[:, 0]
    # per-cell yaw at the ground-truth cell
    g = int(math.isqrt(extra["d_cell"].shape[1]))
    cell = (batch["xy"] / (size / g)).long().clamp(0, g - 1)
    idx = cell[:, 1] * g + cell[:, 0]
    ar = torch.arange(idx.shape[0], device=idx.device)
    d_gt = extra["d_cell"][ar, idx]
    k_gt = kappa_offset + kappa_scale * torch.sigmoid(extra["k_cell"][ar, idx])
    terms = {
        "focal": focal_heatmap_loss(heat, target, valid),
        "ce": heatmap_cross_entropy(heat, target, valid),
        "vm": von_mises_nll(orient, k, yaw),
        "vm_cell": von_mises_nll(d_gt, k_gt, yaw),
        "yaw_bins": yaw_bin_cross_entropy(extra["yaw_logits"][ar, idx], yaw),
        "smooth": laplacian_smoothness(heat),
        "norm": ((extra["d"].norm(dim=-1) - 1) ** 2).mean() + ((d_gt.norm(dim=-1) - 1) ** 2).mean(),
    }
    if "cell" in extra:
        # the position distribution over token cells, and the pure match
        # scores alone, against a Gaussian of cell_sigma cells
        r = size // g
        cell_target = gaussian_target(batch["xy"] / r, g, cell_sigma)
        cell_valid = valid[:, :, r // 2::r, r // 2::r]
        terms["cell"] = heatmap_cross_entropy(extra["cell"], cell_target, cell_valid)
        terms["match"] = heatmap_cross_entropy(extra["match"], cell_target, cell_valid)
    if "img_room" in extra and "plan_rooms" in batch:
        terms["plan_room"] = F.cross_entropy(extra["plan_room"].flatten(0, 1), batch["plan_rooms"].flatten())
        terms["img_room"] = F.cross_entropy(extra["img_room"], batch["frame_room"])
    if "view_geo" in batch and "view_depth" in extra:
        terms |= geometry_losses(extra, batch)
    sw = smooth_weight(step, total_steps, w["smooth"])
    loss = sum((sw if name == "smooth" else w[name]) * v for name, v in terms.items())
    return loss, {k2: float(v.detach()) for k2, v in terms.items()}
