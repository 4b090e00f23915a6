"""retrain_fusion --config: a fusion of another head configuration starts
from the bundle's, and goes back into a whole model with the bundle's
encoders and aggregator."""
from pathlib import Path

import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.export import load_model
from floorloc_trainer.losses import loss_weights
from floorloc_trainer.from_bundle import model_from_bundle
from floorloc_trainer.model import Fusion
from floorloc_trainer.retrain_fusion import ORIENTATION, fusion_like, main, train_mode, trained, whole_model

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "sloft-tiny"


def test_a_lighter_head_copies_what_fits_and_starts_the_rest_fresh():
    torch.manual_seed(3)
    src = Fusion(config.tiny_pooled()).eval()
    cfg = config.tiny_pooled_h16()
    dst, fresh = fusion_like(src, cfg, seed=0)
    have = src.state_dict()
    for k, v in dst.state_dict().items():
        if k in fresh:
            assert have[k].shape != v.shape
        else:
            assert torch.equal(v, have[k]), k
    # the decoder, the query and the matching projections come over; the head's convolutions are new
    assert not any(k.startswith(("layers.", "query", "bin_q", "img_room", "plan_room")) for k in fresh)
    assert {"plan_in.weight", "film.weight", "blocks.0.0.weight", "blocks.1.1.running_mean",
            "heat.weight"} <= set(fresh)
    # biases whose shape does not depend on the head's channels (the sub-cell prior) come over
    assert "heat.bias" not in fresh and torch.equal(dst.heat.bias, src.heat.bias)
    assert dst.blocks[0][0].out_channels == 16
    # fresh BatchNorms learn their statistics, the bundle's stay frozen
    train_mode(dst, fresh)
    assert all(m.training for m in dst.blocks.modules() if isinstance(m, torch.nn.BatchNorm2d))
    same, none = fusion_like(src, config.tiny_pooled(), seed=0)
    assert none == []
    train_mode(same, none)
    assert not any(m.training for m in same.modules() if isinstance(m, torch.nn.BatchNorm2d))
    g = torch.Generator().manual_seed(0)
    img, plan = torch.randn(2, 256, 96, generator=g), torch.randn(2, 2304, 96, generator=g)
    with torch.no_grad():
        heat, orient, kappa = dst.eval()(img, plan)
        ref = same.eval()(img, plan)
    assert heat.shape == ref[0].shape == (2, 1, 192, 192)
    assert orient.shape == (2, 2) and kappa.shape == (2, 1)
    assert torch.allclose(ref[0], src(img, plan)[0])


def test_the_whole_model_has_the_bundles_encoders_and_aggregator_and_the_new_fusion(tmp_path, monkeypatch):
    from dataclasses import replace

    from floorloc_trainer.from_bundle import bundle_config

    # tiny-pooled-h16's fusion (a per-cell direction refinement the bundle's lacks)
    # beside the bundle's encoders and aggregator (0.11.0's has no MLP)
    shipped = bundle_config(BUNDLE)[0]
    cfg = replace(config.tiny_pooled_h16(), aggregator_mlp_ratio=shipped.aggregator_mlp_ratio)
    monkeypatch.setitem(config.CONFIGS, "tiny-pooled-h16", lambda: cfg)
    ref = model_from_bundle(BUNDLE)
    fusion, _ = fusion_like(ref.fusion, cfg, seed=1)
    model = whole_model(model_from_bundle(BUNDLE), cfg, fusion)
    assert model.cfg.head_channels == 16
    for name in ("floorplan_encoder", "image_encoder", "aggregator"):
        a, b = getattr(model, name).state_dict(), getattr(ref, name).state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    f = fusion.state_dict()
    assert all(torch.equal(v, f[k]) for k, v in model.fusion.state_dict().items())
    # saved as retrain_fusion saves it, it loads as evaluate and export load a checkpoint
    torch.save({"model": model.state_dict(), "meta": {"config": "tiny-pooled-h16"}}, tmp_path / "last.pt")
    back, meta = load_model("tiny-pooled-h16", str(tmp_path / "last.pt"), 0)
    assert meta["config"] == "tiny-pooled-h16"
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in back.state_dict().items())


def test_training_only_fresh_entries_where_there_are_none_is_refused_before_any_work(tmp_path):
    with pytest.raises(SystemExit, match="nothing to train"):
        main(["--bundle", str(BUNDLE), "--train", "fresh", "--out", str(tmp_path / "run"), "--cache", ""])
    assert not (tmp_path / "run" / "last.pt").exists()


def test_a_config_whose_encoders_or_aggregator_differ_is_refused_before_any_work(tmp_path):
    # `tiny` has the attention aggregator, the bundle the pooled one
    with pytest.raises(SystemExit, match="aggregator_kind"):
        main(["--bundle", str(BUNDLE), "--config", "tiny", "--out", str(tmp_path / "run"), "--cache", ""])
    assert not (tmp_path / "run" / "last.pt").exists()


def test_the_heading_head_starts_silent_and_orientation_training_leaves_the_position_path_as_it_was():
    torch.manual_seed(4)
    src = Fusion(config.tiny_yaw_readout()).eval()
    cfg = config.tiny_heading()
    dst, fresh = fusion_like(src, cfg, seed=0)
    assert {k.split(".")[0] for k in fresh} == {"heading"}
    g = torch.Generator().manual_seed(0)
    img, plan = torch.randn(6, 256, 96, generator=g), torch.randn(2, 2304, 96, generator=g)
    with torch.no_grad():
        ref = src(img, plan, per_cell=True, repeat=3)
        got = dst(img, plan, per_cell=True, repeat=3)
    # a zero output conv: the same answers
    for a, b in zip(got[:3], ref[:3]):
        assert torch.equal(a, b)
    assert torch.equal(got[3]["yaw_logits"], ref[3]["yaw_logits"])
    # the heading's logits: one per 2x2 token cells, so equal within each block
    with torch.no_grad():
        torch.nn.init.normal_(dst.heading.out.weight)
        h = dst.heading(img, plan.transpose(1, 2).reshape(2, 96, 48, 48), repeat=3)
    assert h.shape == (6, cfg.yaw_bins, 48, 48)
    assert torch.equal(h[..., 0::2, 0::2], h[..., 1::2, 1::2]) and torch.equal(h[..., 0::2, :], h[..., 1::2, :])
    assert h[..., 0::2, 0::2].std(dim=(2, 3)).min() > 0  # and differ from block to block
    # --train orientation: the fresh head and the orientation heads learn, the rest is frozen and in
    # eval mode (no dropout), so a training step's heatmap is the bundle's
    named = dict(trained(dst, fresh, "orientation"))
    assert all(k.startswith(ORIENTATION) for k in named) and any(k.startswith("heading.") for k in named)
    assert not any(p.requires_grad for k, p in dst.named_parameters() if k not in named)
    train_mode(dst, fresh, "orientation")
    bns = [m for m in dst.heading.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and all(m.training for m in bns) and not any(m.training for m in dst.layers.modules())
    heat, orient, kappa, extra = dst(img, plan, per_cell=True, repeat=3)
    assert torch.equal(heat, ref[0]) and not heat.requires_grad
    (extra["yaw_logits"].sum() + orient.sum() + kappa.sum()).backward()
    assert dst.heading.out.weight.grad is not None
    assert all(p.grad is None for k, p in dst.named_parameters() if k.startswith(("layers.", "blocks.", "heat.")))
    with pytest.raises(ValueError, match="orientation"):
        trained(dst, fresh, "position")
    assert [k for k, _ in trained(dst, fresh, "fresh")] == [k for k, _ in dst.named_parameters() if k in fresh]


def test_the_yaw_readout_is_the_bins_circular_mean_near_the_peak_and_its_kappa_grows_with_its_length():
    torch.manual_seed(5)
    src = Fusion(config.tiny_pooled_h16()).eval()
    cfg = config.tiny_yaw_readout()
    dst, fresh = fusion_like(src, cfg, seed=0)
    # 0.9.x's weights carry over but for the direction refinement and the kappa conv it drops
    assert fresh == ["kappa_a", "kappa_b"] and dst.dir_refine is None and dst.kappa_head is None
    g = torch.Generator().manual_seed(1)
    img, plan = torch.randn(4, 256, 96, generator=g), torch.randn(1, 2304, 96, generator=g)
    with torch.no_grad():
        heat, orient, kappa, ex = dst(img, plan, per_cell=True, repeat=4)
        ref = src(img, plan, per_cell=True, repeat=4)
    assert torch.equal(heat, ref[0]) and torch.equal(ex["yaw_logits"], ref[3]["yaw_logits"])
    bins = torch.softmax(ex["yaw_logits"], dim=2)
    assert torch.allclose(ex["d_cell"], bins @ dst.bin_dirs, atol=1e-6)
    w = torch.softmax(ex["cell"].reshape(4, -1) * cfg.orientation_sharpen, dim=1)
    d = (w[:, None] @ ex["d_cell"])[:, 0]
    assert torch.allclose(ex["d"], d, atol=1e-6)
    assert torch.allclose(orient, d / torch.sqrt((d * d).sum(dim=1, keepdim=True) + 1e-8), atol=1e-5)
    # kappa: an increasing map of the answer's length, the same map per cell
    a, b = dst.kappa_a, dst.kappa_b
    assert a > 0
    assert torch.allclose(kappa[:, 0], torch.sigmoid(a * d.norm(dim=1) + b), atol=1e-6)
    assert torch.allclose(ex["k_cell"], a * torch.sqrt((ex["d_cell"] ** 2).sum(dim=2) + 1e-8) + b, atol=1e-5)
    # and the (|d|-1)^2 term goes: the length is not a free output here
    assert loss_weights(cfg) == {"norm": 0.0} and loss_weights(config.tiny_pooled_h16()) == {}


def test_the_shipped_bundles_fusion_comes_back_from_its_onnx_file_whole():
    # every parameter, the concentration map's included, is an initializer of fusion.onnx
    # (fusion_from_onnx checks the rebuilt stage against the file in onnxruntime)
    from floorloc_trainer.from_bundle import fusion_from_onnx
    import json

    fusion = fusion_from_onnx(BUNDLE)
    cfg = json.loads((BUNDLE / "manifest.json").read_text())["config"]
    if not cfg.get("dir_refine", True):
        shipped = torch.load(BUNDLE / "weights.pt", map_location="cpu")
        shipped = shipped.get("model", shipped)
        for k in ("kappa_a", "kappa_b"):
            assert torch.allclose(getattr(fusion, k), shipped[f"fusion.{k}"]), k
        assert fusion.kappa_a > 0  # its kappa grows with the answer's length


def test_with_the_yaw_kept_off_the_position_the_answer_is_the_same_and_its_gradient_skips_the_cells():
    """train --yaw-keeps-position: the cells' weights in the yaw readout are
    detached, so the yaw's losses reach the bins and not the position
    distribution; what the stage answers does not change."""
    torch.manual_seed(3)
    fusion = Fusion(config.tiny_yaw_readout()).eval()
    torch.nn.init.normal_(fusion.cell_refine.weight, std=0.5)  # cell logits that depend on cell_refine
    g = torch.Generator().manual_seed(2)
    img, plan = torch.randn(2, 256, 96, generator=g), torch.randn(2, 2304, 96, generator=g)
    grads, answers = {}, {}
    for keep in (False, True):
        fusion.zero_grad()
        fusion.detach_orientation_weights = keep
        heat, orient, kappa = fusion(img, plan)
        (orient[:, 0].sum() + kappa.sum()).backward()  # a yaw term
        grad = fusion.cell_refine.weight.grad  # None: nothing reached it
        grads[keep] = 0.0 if grad is None else grad.abs().max().item()
        answers[keep] = (heat.detach(), orient.detach(), kappa.detach())
    assert all(torch.equal(a, b) for a, b in zip(answers[False], answers[True]))
    assert grads[False] > 0 and grads[True] == 0
    assert fusion.yaw_refine.weight.grad.abs().max() > 0  # the bins still learn from it
