"""retrain_fusion --config: a fusion of another head configuration starts
from the bundle's, and goes back into a whole model with the bundle's
encoders and aggregator."""
from pathlib import Path

import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.export import load_model
from floorloc_trainer.from_bundle import model_from_bundle
from floorloc_trainer.model import Fusion
from floorloc_trainer.retrain_fusion import fusion_like, main, train_mode, whole_model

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


def test_the_whole_model_has_the_bundles_encoders_and_aggregator_and_the_new_fusion(tmp_path):
    cfg = config.tiny_pooled_h16()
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


def test_a_config_whose_encoders_or_aggregator_differ_is_refused_before_any_work(tmp_path):
    # `tiny` has the attention aggregator, the bundle the pooled one
    with pytest.raises(SystemExit, match="aggregator_kind"):
        main(["--bundle", str(BUNDLE), "--config", "tiny", "--out", str(tmp_path / "run"), "--cache", ""])
    assert not (tmp_path / "run" / "last.pt").exists()
