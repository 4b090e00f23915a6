"""The shipped bundle's fusion stage, rebuilt in PyTorch from its ONNX file,
answers what the PyTorch model that exported it answered (its fixtures)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.from_bundle import bundle_config, fusion_from_onnx

BUNDLE = Path(__file__).resolve().parents[2] / "models" / "sloft-tiny"


def fixture(name):
    doc = json.loads((BUNDLE / "fixtures" / "fixtures.json").read_text())["tensors"][name]
    return torch.from_numpy(np.fromfile(BUNDLE / "fixtures" / doc["file"], dtype="<f4").reshape(doc["shape"]))


def test_manifest_config_reads_back_as_the_config_it_was_written_from():
    cfg, _ = bundle_config(BUNDLE)
    assert config.from_dict(cfg.to_dict()) == cfg
    # fields a manifest predates take their defaults
    d = config.tiny().to_dict()
    del d["aggregator_kind"], d["aggregator_summaries"]
    assert config.from_dict(d) == config.tiny()


def test_rebuilt_fusion_matches_the_pytorch_fixtures():
    fusion = fusion_from_onnx(BUNDLE)
    it, fpt = fixture("image_tokens"), fixture("floorplan_tokens")
    with torch.no_grad():
        heat, orient, kappa = fusion(it, fpt.expand(it.shape[0], -1, -1))
        seq = fusion(fixture("aggregated_tokens"), fpt)
    assert (heat - fixture("heatmap")).abs().max() < 1e-4
    assert (orient - fixture("orientation")).abs().max() < 1e-5
    assert (kappa - fixture("kappa")).abs().max() < 1e-5
    assert (seq[0] - fixture("seq_heatmap")).abs().max() < 1e-4
    # and it is differentiable in its inputs (what retrain_aggregator needs)
    x = it[:1].clone().requires_grad_(True)
    fusion(x, fpt)[0].logsumexp(dim=(1, 2, 3)).sum().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_rebuilt_model_reproduces_every_stage_of_the_fixtures_and_trains_with_frozen_batchnorms():
    from floorloc_trainer.from_bundle import freeze_batchnorms, model_from_bundle

    model = model_from_bundle(BUNDLE)
    fp, frames = fixture("floorplan_input"), fixture("image_input")
    with torch.no_grad():
        fpt = model.floorplan_encoder(fp)
        it = model.image_encoder(frames)
        heat = model.fusion(it, fpt.expand(it.shape[0], -1, -1))[0]
        agg = model.aggregator(it[None])
    assert (fpt - fixture("floorplan_tokens")).abs().max() < 1e-3
    assert (it - fixture("image_tokens")).abs().max() < 1e-3
    assert (heat - fixture("heatmap")).abs().max() < 1e-3
    assert (agg - fixture("aggregated_tokens")).abs().max() < 1e-3
    # in training mode with its BatchNorms frozen it computes the same function
    freeze_batchnorms(model.train())
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert bns and not any(m.training for m in bns)
    with torch.no_grad():
        again = model.image_encoder(frames)
    assert (again - it).abs().max() < 1e-5


def test_grown_view_attention_starts_as_the_model_it_grew_from_and_then_learns(same_answers):
    from floorloc_trainer.from_bundle import grow, grown_view_attn
    from floorloc_trainer.model import SLoFT

    small, big = config.tiny_yaw_readout(), config.tiny_view_attn()
    assert grown_view_attn(big, small) == small and config.name_of(big) == "tiny-view-attn"
    torch.manual_seed(0)
    model = SLoFT(small).eval()
    grown = grow(model, big)
    assert grown.cfg == big and len(grown.image_encoder.blocks) == 2
    img, _ = same_answers(model, grown, small)
    # the blocks are not dead: one step moves the image tokens
    grown.train()
    opt = torch.optim.SGD(grown.image_encoder.blocks.parameters(), lr=1.0)
    before = grown.image_encoder(img).detach()
    grown.image_encoder(img).square().sum().backward()
    opt.step()
    assert not torch.allclose(grown.image_encoder(img).detach(), before)
    # anything but added image blocks is refused
    with pytest.raises(ValueError):
        grow(model, config.tiny_plan256())
