"""Export round trip: every stage of the tiny model exported to ONNX runs in
onnxruntime with the contract's names and shapes and matches PyTorch, at
several values of the symbolic batch and frame dims."""
import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from floorloc_trainer import config
from floorloc_trainer.export import export_bundle, export_form, export_stage, load_model, sha256, stage_specs
from floorloc_trainer.model import SLoFT


@pytest.mark.parametrize("name", ["tiny", "tiny-walls"])
def test_tiny_bundle_round_trip(tmp_path, name):
    """tiny-walls: the floorplan stage marches a wall map and appends the
    rays to its tokens (manifest floorplan.dim = dim + 72)."""
    torch.manual_seed(0)
    model = SLoFT(config.get(name))
    for p in model.aggregator.parameters():  # make the aggregator do something
        torch.nn.init.normal_(p, std=0.02)
    model.eval()
    manifest = export_bundle(model, tmp_path, {"weights": "random"}, check=True, keep_weights=name == "tiny")
    cfg = model.cfg
    if name == "tiny":  # the kept weights re-export the same model
        assert sha256(tmp_path / "weights.pt") == manifest["weights"]["sha256"]
        again, _ = load_model(name, str(tmp_path / "weights.pt"), seed=1)
        for (k, a), b in zip(model.state_dict().items(), again.state_dict().values()):
            assert torch.equal(a, b), k
    assert set(manifest["stages"]) == {"floorplan_encoder", "image_encoder", "sequence_aggregator", "fusion"}
    for st in manifest["stages"].values():
        # float32 graphs reordered by the exporter: agreement to ~1e-4 of logits of order 10
        assert st["onnxruntime_max_abs_diff"] < 1e-3
        assert sha256(tmp_path / st["file"]) == st["sha256"]
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk["floorplan"]["tokens"] == cfg.floorplan.tokens and on_disk["dim"] == cfg.dim
    width = cfg.dim + (72 if name == "tiny-walls" else 0)
    assert on_disk["floorplan"].get("dim", cfg.dim) == width

    sess = {n: ort.InferenceSession(str(tmp_path / f"{n}.onnx")) for n in manifest["stages"]}
    fp = np.random.default_rng(1).normal(size=(1, 3, cfg.floorplan.size, cfg.floorplan.size)).astype(np.float32)
    (fpt,) = sess["floorplan_encoder"].run(None, {"floorplan": fp})
    assert fpt.shape == (1, cfg.floorplan.tokens, width)
    with torch.no_grad():
        assert np.abs(fpt - model.floorplan_encoder(torch.from_numpy(fp)).numpy()).max() < 1e-4
    for n in (1, 3):
        img = np.random.default_rng(n).normal(size=(n, 3, cfg.image.size, cfg.image.size)).astype(np.float32)
        (it,) = sess["image_encoder"].run(None, {"image": img})
        heat, orient, kappa = sess["fusion"].run(None, {"image_tokens": it,
                                                        "floorplan_tokens": np.repeat(fpt, n, axis=0)})
        with torch.no_grad():
            ref = model(torch.from_numpy(img), torch.from_numpy(fp))
        assert heat.shape == (n, 1, cfg.floorplan.size, cfg.floorplan.size)
        assert np.abs(heat - ref[0].numpy()).max() < 1e-3
        assert np.abs(orient - ref[1].numpy()).max() < 1e-4
    for m in (1, 7):
        frames = np.random.default_rng(m).normal(size=(1, m, cfg.image.tokens, cfg.dim)).astype(np.float32)
        (agg,) = sess["sequence_aggregator"].run(None, {"frame_tokens": frames})
        with torch.no_grad():
            ref = model.aggregator(torch.from_numpy(frames)).numpy()
        assert agg.shape == (1, cfg.image.tokens, cfg.dim)
        assert np.abs(agg - ref).max() < 1e-4


def test_pooled_aggregator_stages_round_trip(tmp_path):
    """The pooled aggregator exported in the form the bundle holds (LayerNorms
    folded): each frame's summaries (`sequence_summaries`, what a session
    keeps), then the read of the last frame's tokens over them
    (`sequence_aggregator`), against the model as trained, at every frame count."""
    torch.manual_seed(0)
    model = SLoFT(config.get("tiny-light-aggregator"))
    for p in model.aggregator.parameters():
        torch.nn.init.normal_(p, std=0.05)
    model.eval()
    specs = stage_specs(export_form(model))
    sessions = {}
    for name in ("sequence_summaries", "sequence_aggregator"):
        module, ex, inputs, outputs, dyn = specs[name]
        sessions[name] = ort.InferenceSession(str(export_stage(name, module, ex, inputs, outputs, dyn, tmp_path)))
    cfg = model.cfg
    s = cfg.aggregator_summaries
    for m in range(1, cfg.max_frames + 1):
        frames = np.random.default_rng(m).normal(size=(1, m, cfg.image.tokens, cfg.dim)).astype(np.float32)
        # one frame at a time, as a session makes them
        summ = np.stack([sessions["sequence_summaries"].run(None, {"frame_tokens": frames[:, i]})[0]
                         for i in range(m)], axis=1)
        assert summ.shape == (1, m, s, cfg.dim)
        (agg,) = sessions["sequence_aggregator"].run(None, {"frame_tokens": frames[:, -1], "summaries": summ})
        with torch.no_grad():
            ref = model.aggregator(torch.from_numpy(frames)).numpy()
        assert np.abs(agg - ref).max() < 1e-4, m
