"""Training-loop pieces: the bf16 forward pass and the plan encoder's room pre-training."""
import numpy as np
import pytest
import torch
import torch.nn as nn

from floorloc_trainer import config, data, world
from floorloc_trainer.model import SLoFT, make_encoder
from floorloc_trainer.plan_rooms import pretrain, score
from floorloc_trainer.train import cpu_has_bf16, forward, resolve_precision


def _pool(n: int, cfg):
    seeds = world.split_seeds("val", n)
    pool = [data.make_floor_sample(s, "val", cfg, walks=1, frames=7) for s in seeds]
    rooms = np.stack([data.room_map(s, "val", cfg) for s in seeds])
    return pool, rooms


def test_bf16_forward_returns_float32_close_to_the_float32_pass():
    cfg = config.tiny()
    torch.manual_seed(0)
    model = SLoFT(cfg).eval()
    pool, rooms = _pool(1, cfg)
    batch = data.Batcher(pool, cfg, seed=0, augment=False, rooms=rooms).batch(1, 2)
    with torch.no_grad():
        ref = forward(model, batch, torch.device("cpu"))
        low = forward(model, batch, torch.device("cpu"), "bf16")
    for key in ("heatmap", "orientation", "kappa"):
        assert low[key].dtype == torch.float32 and low[key].shape == ref[key].shape
    assert all(v.dtype != torch.bfloat16 for v in low["extra"].values() if torch.is_tensor(v))
    # the cell logits agree to bf16's precision (8 bits of mantissa through a few layers)
    a, b = ref["extra"]["cell"], low["extra"]["cell"]
    assert float((a - b).abs().max()) < 0.05 * float(a.abs().max()) + 0.05
    assert float(torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1]) > 0.97


def test_precision_auto_follows_the_hardware_and_explicit_choices_stand():
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("auto", cpu) == ("bf16" if cpu_has_bf16() else "fp32")


def test_room_pretraining_teaches_the_plan_encoder_its_rooms():
    cfg = config.tiny()
    torch.manual_seed(0)
    pool, rooms = _pool(3, cfg)
    enc = make_encoder(cfg.floorplan, context=True)
    head = nn.Linear(cfg.dim, cfg.room_classes)
    before = score(enc, head, pool, rooms, cfg.floorplan.patch)["acc"]
    log = pretrain(enc, head, pool, rooms, cfg.floorplan.patch, steps=40, batch=3, lr=3e-3,
                   val=(pool, rooms), every=20, precision="bf16")
    assert [s["step"] for s in log] == [20, 40]
    assert log[-1]["acc"] > before + 0.15 and log[-1]["loss"] < 1.5


def test_training_from_a_bundle_starts_from_its_weights_and_keeps_its_folded_batchnorms(tmp_path):
    import json
    from pathlib import Path

    from floorloc_trainer.from_bundle import bundle_config, model_from_bundle
    from floorloc_trainer.train import main

    bundle = Path(__file__).resolve().parents[2] / "models" / "sloft-tiny"
    name = config.name_of(bundle_config(bundle)[0])
    assert name is not None and name != "tiny"
    out = tmp_path / "run"
    main(["--config", name, "--init-bundle", str(bundle), "--out", str(out), "--steps", "2",
          "--warmup", "1", "--floors", "2", "--walks", "1", "--val-floors", "2", "--batch-plans", "2",
          "--frames-per-plan", "2", "--cache", "", "--threads", "1"])
    state = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert state["step"] == 2 and state["meta"]["init_bundle"]["version"] == manifest["version"]
    start = model_from_bundle(bundle).state_dict()
    trained = state["model"]
    # the folded BatchNorms' statistics stay the identity they were rebuilt as
    stats = [k for k in start if k.endswith(("running_mean", "running_var"))]
    assert stats and all(torch.equal(start[k], trained[k]) for k in stats)
    # and the weights moved from the bundle's, not from a fresh initialisation
    w = "image_encoder.stem.0.weight" if "image_encoder.stem.0.weight" in start else next(
        k for k in start if k.startswith("image_encoder.") and k.endswith("weight"))
    delta = (trained[w] - start[w]).abs().max()
    assert 0 < float(delta) < 0.05 * float(start[w].abs().max())
    with pytest.raises(SystemExit):  # another config name cannot stand for the bundle's
        main(["--config", "tiny", "--init-bundle", str(bundle), "--out", str(out), "--steps", "1", "--cache", ""])
