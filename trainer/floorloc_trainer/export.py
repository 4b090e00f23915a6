"""Export a SLoFT model as a floorloc bundle (docs/model-bundle.md).

    python -m floorloc_trainer.export --config tiny --checkpoint runs/tiny/last.pt --out ../models/sloft-tiny
    python -m floorloc_trainer.export --config paper --out /tmp/sloft-paper     # random weights unless --checkpoint

Writes one ONNX file per stage (opset 18, dynamo exporter), manifest.json,
and, with --fixtures, parity fixtures made from a synthetic test floor.
Every stage is checked against PyTorch in onnxruntime before the manifest is
written.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import config as configs
from .geometry import DIRS
from .model import SLoFT, count_params, fold_all_norms

FORMAT_VERSION = 1


class FloorplanStage(nn.Module):
    def __init__(self, m: SLoFT):
        super().__init__()
        self.m = m.floorplan_encoder

    def forward(self, floorplan):
        return self.m(floorplan)


class ImageStage(nn.Module):
    def __init__(self, m: SLoFT):
        super().__init__()
        self.m = m.image_encoder

    def forward(self, image):
        return self.m(image)


class AggregatorStage(nn.Module):
    """The aggregator over the frames' tokens (the attention aggregator's
    stage, and the pooled one's before bundle 0.12.0)."""

    def __init__(self, agg: nn.Module):
        super().__init__()
        self.m = agg

    def forward(self, frame_tokens):
        return self.m(frame_tokens)


class SummariesStage(nn.Module):
    """`sequence_summaries`: frames' tokens [N, Ki, C] -> their summaries
    [N, S, C] (PooledAggregator.summarize), once per frame."""

    def __init__(self, agg: nn.Module):
        super().__init__()
        self.m = agg

    def forward(self, frame_tokens):
        return self.m.summarize(frame_tokens[None])[0]


class ReadStage(nn.Module):
    """The pooled aggregator's `sequence_aggregator` stage: the localized
    frame's tokens [1, Ki, C] and every frame's summaries [1, M, S, C]
    (PooledAggregator.read)."""

    def __init__(self, agg: nn.Module):
        super().__init__()
        self.m = agg

    def forward(self, frame_tokens, summaries):
        return self.m.read(frame_tokens, summaries)


def aggregator_specs(agg: nn.Module, cfg) -> dict:
    """The sequence stages of an aggregator, as stage_specs gives them: the
    pooled aggregator's summaries and read (a session keeps each frame's
    summaries, not its tokens), or the attention aggregator over the
    frames' tokens."""
    c, ki, m = cfg.dim, cfg.image.tokens, cfg.max_frames
    frames = torch.export.Dim("frames", min=1, max=m)
    if cfg.aggregator_kind != "pooled":
        return {"sequence_aggregator": (AggregatorStage(agg), (torch.randn(1, 3, ki, c),), ["frame_tokens"],
                                        ["image_tokens"], {"frame_tokens": {1: frames}})}
    s = cfg.aggregator_summaries
    batch = torch.export.Dim("batch", min=1, max=64)
    return {
        "sequence_summaries": (SummariesStage(agg), (torch.randn(2, ki, c),), ["frame_tokens"], ["summaries"],
                               {"frame_tokens": {0: batch}}),
        "sequence_aggregator": (ReadStage(agg), (torch.randn(1, ki, c), torch.randn(1, 3, s, c)),
                                ["frame_tokens", "summaries"], ["image_tokens"],
                                {"frame_tokens": None, "summaries": {1: frames}}),
    }


def aggregator_alt_args(cfg) -> dict:
    """Other values of the sequence stages' symbolic dims (check_onnxruntime)."""
    c, ki, m = cfg.dim, cfg.image.tokens, cfg.max_frames
    if cfg.aggregator_kind != "pooled":
        return {"sequence_aggregator": (torch.randn(1, m, ki, c),)}
    return {"sequence_summaries": (torch.randn(1, ki, c),),
            "sequence_aggregator": (torch.randn(1, ki, c), torch.randn(1, m, cfg.aggregator_summaries, c))}


class FusionStage(nn.Module):
    def __init__(self, m: SLoFT):
        super().__init__()
        self.m = m.fusion

    def forward(self, image_tokens, floorplan_tokens):
        return self.m(image_tokens, floorplan_tokens)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def floorplan_width(cfg) -> int:
    """Width of a floorplan token as the fusion reads it: dim, plus the
    marched rays (log depth and P(window) per direction) of a PlanWalls model."""
    return cfg.dim + (2 * DIRS if cfg.plan_walls else 0)


def stage_specs(model: SLoFT):
    cfg = model.cfg
    c, sf, si = cfg.dim, cfg.floorplan.size, cfg.image.size
    cf = floorplan_width(cfg)
    kf, ki = cfg.floorplan.tokens, cfg.image.tokens
    batch = torch.export.Dim("batch", min=1, max=64)
    return {
        "floorplan_encoder": (FloorplanStage(model), (torch.randn(1, 3, sf, sf),),
                              ["floorplan"], ["floorplan_tokens"], None),
        "image_encoder": (ImageStage(model), (torch.randn(2, 3, si, si),),
                          ["image"], ["image_tokens"], {"image": {0: batch}}),
        **aggregator_specs(model.aggregator, cfg),
        "fusion": (FusionStage(model), (torch.randn(2, ki, c), torch.randn(2, kf, cf)),
                   ["image_tokens", "floorplan_tokens"], ["heatmap", "orientation", "kappa"],
                   {"image_tokens": {0: batch}, "floorplan_tokens": {0: batch}}),
    }


def export_stage(name, module, args, inputs, outputs, dyn, out_dir: Path) -> Path:
    path = out_dir / f"{name}.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(module, args, dynamo=True, opset_version=18, input_names=inputs,
                                 output_names=outputs, dynamic_shapes=dyn, external_data=False,
                                 verbose=False)
        prog.save(str(path), external_data=False)
    return path


def check_onnxruntime(path: Path, module, args, inputs, alt_args=None) -> float:
    """Max abs difference between onnxruntime and PyTorch on args (and alt_args,
    which exercise other values of the symbolic dims)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    worst = 0.0
    for a in [args] + ([alt_args] if alt_args else []):
        with torch.no_grad():
            ref = module(*a)
        ref = ref if isinstance(ref, tuple) else (ref,)
        got = sess.run(None, {n: t.numpy() for n, t in zip(inputs, a)})
        for r, g in zip(ref, got):
            worst = max(worst, float(np.abs(r.numpy() - g).max()))
    return worst


def alt_args(name: str, model: SLoFT):
    cfg = model.cfg
    c, si = cfg.dim, cfg.image.size
    kf, ki = cfg.floorplan.tokens, cfg.image.tokens
    return {
        "floorplan_encoder": None,
        "image_encoder": (torch.randn(1, 3, si, si),),
        **aggregator_alt_args(cfg),
        "fusion": (torch.randn(1, ki, c), torch.randn(1, kf, floorplan_width(cfg))),
    }[name]


def load_model(cfg_name: str, checkpoint: str | None, seed: int) -> tuple[SLoFT, dict]:
    torch.manual_seed(seed)
    model = SLoFT(configs.get(cfg_name))
    meta: dict = {"weights": "random", "seed": seed}
    if checkpoint:
        state = torch.load(checkpoint, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        meta = state.get("meta", {}) | {"weights": str(checkpoint)}
    return model.eval(), meta


def manifest_for(model: SLoFT, stages: dict, meta: dict, evaluation: dict | None, version: str) -> dict:
    cfg = model.cfg
    return {
        "format_version": FORMAT_VERSION,
        "name": cfg.name,
        "version": version,
        "config": cfg.to_dict(),
        "description": "SLoFT floorplan localization: dual encoder, one-query transformer decoder, "
                       "heatmap position head, von Mises orientation head, sequence aggregator.",
        "dim": cfg.dim,
        "floorplan": {"size": cfg.floorplan.size, "patch": cfg.floorplan.patch,
                      "grid": cfg.floorplan.grid, "tokens": cfg.floorplan.tokens}
                     | ({"dim": floorplan_width(cfg)} if floorplan_width(cfg) != cfg.dim else {}),
        "image": {"size": cfg.image.size, "patch": cfg.image.patch,
                  "grid": cfg.image.grid, "tokens": cfg.image.tokens},
        "preprocess": {"color": "rgb", "scale": 255.0, "mean": list(cfg.mean), "std": list(cfg.std),
                       "resize": "bilinear", "keep_aspect": True, "placement": "top_left",
                       "pad_value": 0.0},
        "sequence": sequence_entry(cfg),
        "kappa": {"activation": "sigmoid", "scale": cfg.kappa_scale, "offset": cfg.kappa_offset},
        "heatmap": {"size": cfg.floorplan.size, "cell_center": 0.5},
        "stages": stages,
        "params": {k: count_params(getattr(model, a)) for k, a in
                   [("floorplan_encoder", "floorplan_encoder"), ("image_encoder", "image_encoder"),
                    ("sequence_aggregator", "aggregator"), ("fusion", "fusion")]},
        "training": meta,
        "evaluation": evaluation,
        "fixtures": "fixtures/fixtures.json" if (stages and meta.get("fixtures")) else None,
    }


def sequence_entry(cfg) -> dict:
    """The manifest's `sequence`: `summaries` (per frame) where the bundle
    has a `sequence_summaries` stage (docs/model-bundle.md)."""
    return {"max_frames": cfg.max_frames} | (
        {"summaries": cfg.aggregator_summaries} if cfg.aggregator_kind == "pooled" else {})


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny", choices=sorted(configs.CONFIGS))
    ap.add_argument("--checkpoint", help="training checkpoint (.pt); random weights if absent")
    ap.add_argument("--out", required=True, help="bundle folder to write")
    ap.add_argument("--seed", type=int, default=0, help="seed for random weights and fixture inputs")
    ap.add_argument("--fixtures", action="store_true", help="write parity fixtures from a test floor")
    ap.add_argument("--evaluation", help="JSON file written by floorloc_trainer.evaluate")
    ap.add_argument("--version", default="0.1.0")
    ap.add_argument("--skip-check", action="store_true", help="skip the onnxruntime comparison")
    ap.add_argument("--keep-weights", action="store_true",
                    help="also write weights.pt (the state dict the stages come from) into the bundle, so a "
                         "later change of the exported form needs no retraining: export --checkpoint BUNDLE/weights.pt")
    ap.add_argument("--frames-aggregator", action="store_true",
                    help="write only OUT/sequence_aggregator.onnx: the checkpoint's pooled aggregator in the "
                         "form that takes every frame's tokens (bundles before 0.12.0; the Rust tests' "
                         "tests/data/sequence_aggregator_frames.onnx)")
    args = ap.parse_args(argv)

    model, meta = load_model(args.config, args.checkpoint, args.seed)
    if args.frames_aggregator:
        agg, cfg = fold_all_norms(copy.deepcopy(model.aggregator)), model.cfg
        frames = torch.export.Dim("frames", min=1, max=cfg.max_frames)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        path = export_stage("sequence_aggregator", AggregatorStage(agg), (torch.randn(1, 3, cfg.image.tokens, cfg.dim),),
                            ["frame_tokens"], ["image_tokens"], {"frame_tokens": {1: frames}}, out)
        diff = check_onnxruntime(path, AggregatorStage(model.aggregator), (torch.randn(1, 7, cfg.image.tokens, cfg.dim),),
                                 ["frame_tokens"])
        print(f"wrote {path} (onnxruntime max abs diff {diff})")
        return
    evaluation = json.loads(Path(args.evaluation).read_text()) if args.evaluation else None
    export_bundle(model, Path(args.out), meta, evaluation=evaluation, fixtures=args.fixtures,
                  version=args.version, check=not args.skip_check, seed=args.seed, keep_weights=args.keep_weights)


def export_form(model: SLoFT) -> SLoFT:
    """A copy of the model as it is exported: the same function, written
    for the engine that runs it (SelfBlock.fold_norms)."""
    return fold_all_norms(copy.deepcopy(model))


def export_bundle(model: SLoFT, out: Path, meta: dict, evaluation: dict | None = None, fixtures: bool = False,
                  version: str = "0.1.0", check: bool = True, seed: int = 0, keep_weights: bool = False) -> dict:
    """Writes the stage files, optional fixtures and manifest.json; returns the manifest.
    keep_weights: weights.pt beside them, the model's state dict and meta in
    the form `load_model` reads (a training checkpoint without the optimiser),
    listed in the manifest with its sha256; the server never reads it."""
    out.mkdir(parents=True, exist_ok=True)
    stages = {}
    reference = stage_specs(model)  # onnxruntime is checked against the model as trained
    for name, (module, ex, inputs, outputs, dyn) in stage_specs(export_form(model)).items():
        t = time.time()
        path = export_stage(name, module, ex, inputs, outputs, dyn, out)
        diff = check_onnxruntime(path, reference[name][0], ex, inputs, alt_args(name, model)) if check else None
        stages[name] = {"file": path.name, "sha256": sha256(path), "inputs": inputs, "outputs": outputs,
                        "onnxruntime_max_abs_diff": diff}
        print(f"{name}: {path.stat().st_size / 1e6:.1f} MB, exported in {time.time() - t:.1f}s, "
              f"onnxruntime max abs diff {diff}")
    if fixtures:
        from .fixtures import write_fixtures

        write_fixtures(model, out / "fixtures", seed=seed)
        meta = meta | {"fixtures": True}
    manifest = manifest_for(model, stages, meta, evaluation, version)
    if keep_weights:
        path = out / "weights.pt"
        torch.save({"model": model.state_dict(), "meta": meta}, path)
        manifest["weights"] = {"file": path.name, "sha256": sha256(path),
                               "use": "python -m floorloc_trainer.export --checkpoint <this file> ..."}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    print(f"wrote {out / 'manifest.json'}")
    return manifest


if __name__ == "__main__":
    main()
