"""Parity fixtures: real inputs (a synthetic test floor's plan as PNG, a walk
of frames as JPEG, their ground truth) with PyTorch's output of every stage,
so the Rust service can prove it computes what PyTorch computes."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from . import world
from .data import VIEW_H, VIEW_W
from .model import SLoFT
from .preprocess import decode_pose, preprocess

FIXTURE_FRAMES = 7


def _save(tensors: dict, name: str, arr, out: Path):
    arr = np.ascontiguousarray(np.asarray(arr, dtype="<f4"))
    arr.tofile(out / f"{name}.f32")
    tensors[name] = {"file": f"{name}.f32", "shape": list(arr.shape)}


def write_fixtures(model: SLoFT, out: Path, seed: int = 0, floor_seed: int | None = None) -> dict:
    cfg = model.cfg
    out.mkdir(parents=True, exist_ok=True)
    fseed = floor_seed if floor_seed is not None else world.split_seeds("test", 1)[0]
    floor = world.make_floor(fseed)
    rng = np.random.default_rng([fseed, seed, 99])
    # a plan the size a client would upload (long side ~480 px), not the model's input size
    plan = world.render_plan(floor, rng, ppm=480.0 / max(floor.width, floor.height), style="filled",
                             rotation_deg=0.0)
    Image.fromarray(plan.image).save(out / "floorplan.png", optimize=True)
    poses = world.sample_walk(floor, rng, FIXTURE_FRAMES)
    frames_meta = []
    for k, pose in enumerate(poses):
        view = world.render_view(floor, pose, VIEW_W * 2, VIEW_H * 2, rng=rng)  # served frames are larger
        Image.fromarray(view).save(out / f"frame_{k}.jpg", quality=90)
        px = plan.to_px(np.array([pose.x, pose.y]))
        yaw = float(np.degrees(plan.yaw_to_plan(pose.yaw)))
        yaw = (yaw + 180.0) % 360.0 - 180.0
        if yaw == -180.0:
            yaw = 180.0
        frames_meta.append({"file": f"frame_{k}.jpg",
                            "pose": {"x_px": float(px[0]), "y_px": float(px[1]), "yaw_deg": yaw}})
    # inputs re-read from the files, as a client would send them
    fp, geo = preprocess(Image.open(out / "floorplan.png"), cfg.floorplan.size, cfg.mean, cfg.std)
    imgs = np.stack([preprocess(Image.open(out / m["file"]), cfg.image.size, cfg.mean, cfg.std)[0]
                     for m in frames_meta])
    tensors: dict = {}
    with torch.no_grad():
        fpt = model.floorplan_encoder(torch.from_numpy(fp)[None])
        it = model.image_encoder(torch.from_numpy(imgs))
        n = it.shape[0]
        heat, orient, kappa = model.fusion(it, fpt.expand(n, -1, -1))
        # the tokens after each frame of the walk: frames 0..m-1 aggregated, m = 1..n
        by_count = torch.cat([model.aggregator(it[None, :m]) for m in range(1, n + 1)])
        agg = by_count[-1:]  # the whole walk
        sh, so, sk = model.fusion(agg, fpt)
    _save(tensors, "floorplan_input", fp[None], out)
    _save(tensors, "image_input", imgs, out)
    _save(tensors, "floorplan_tokens", fpt.numpy(), out)
    _save(tensors, "image_tokens", it.numpy(), out)
    _save(tensors, "heatmap", heat.numpy(), out)
    _save(tensors, "orientation", orient.numpy(), out)
    _save(tensors, "kappa", kappa.numpy(), out)
    _save(tensors, "aggregated_tokens", agg.numpy(), out)
    _save(tensors, "aggregated_by_count", by_count.numpy(), out)
    _save(tensors, "seq_heatmap", sh.numpy(), out)
    _save(tensors, "seq_orientation", so.numpy(), out)
    _save(tensors, "seq_kappa", sk.numpy(), out)
    if model.cfg.aggregator_kind == "pooled":  # what the sequence_summaries stage gives each frame
        with torch.no_grad():
            _save(tensors, "frame_summaries", model.aggregator.summarize(it[None])[0].numpy(), out)
    for k, m in enumerate(frames_meta):
        m["expected"] = decode_pose(heat[k, 0].numpy(), orient[k].numpy(), geo)
    doc = {
        "floorplan": {"file": "floorplan.png", "pixels_per_meter": float(plan.ppm),
                      "width": int(plan.image.shape[1]), "height": int(plan.image.shape[0]),
                      "floor_seed": int(fseed)},
        "tolerance": {"abs": 1e-3,
                      "note": "stage outputs from the stored input tensors; preprocessing of the "
                              "PNG/JPEG files may differ by JPEG decoder rounding"},
        "tensors": tensors,
        "frames": frames_meta,
        "sequence": {"frames": [m["file"] for m in frames_meta],
                     "expected": decode_pose(sh[0, 0].numpy(), so[0].numpy(), geo)},
    }
    (out / "fixtures.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc
