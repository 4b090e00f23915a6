"""A bundle's stages back in PyTorch, read from their ONNX files.

The fusion stage of a bundle is rebuilt as the `model.Fusion` module it was
exported from, with the weights the ONNX file holds, so that a new sequence
aggregator can be trained against the shipped fusion (`retrain_aggregator`)
when the bundle's training checkpoint is gone. The encoders need no
gradients there and run in onnxruntime (`OrtStage`).

What the exporter changed is undone exactly:

- a linear layer with a bias is a MatMul with its weight transposed (an
  anonymous constant), then an Add of the named bias: the constant is
  found through that Add;
- a 3x3 conv followed by BatchNorm was folded into one conv with a bias
  (`<conv>.weight` and `<conv>.weight_bias`): the BatchNorm becomes the
  identity with that bias as its shift (mean 0, variance 1 - eps, scale 1),
  the same function in eval mode;
- the key bias of a folded single-query attention cancels in its softmax
  (`model.Attention.forward_folded`) and is not in the file: it is zero.

`fusion_from_onnx` checks the rebuilt module against onnxruntime on random
inputs before it returns.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from . import config as configs
from .model import SLoFT, Fusion, SelfBlock, make_aggregator


def _matmul_weights(graph) -> dict[str, np.ndarray]:
    """Named bias -> the transposed weight constant of the MatMul it is added to."""
    inits = {i.name: i for i in graph.initializer}
    producer = {o: n for n in graph.node for o in n.output}
    out = {}
    for n in graph.node:
        if n.op_type != "Add":
            continue
        bias = next((i for i in n.input if i.startswith("m.") and i.endswith(".bias")), None)
        other = next((i for i in n.input if i != bias), None)
        mm = producer.get(other)
        if bias is None or mm is None or mm.op_type != "MatMul":
            continue
        w = next((i for i in mm.input if i in inits and not i.startswith("m.")), None)
        if w is not None:
            out[bias[2:-len(".bias")] + ".weight"] = numpy_helper.to_array(inits[w]).T
    return out


def load_state(module: torch.nn.Module, path: Path) -> list[str]:
    """Loads an exported stage's weights into module (the stage's `m`);
    returns the parameters the file does not hold (left as they are)."""
    graph = onnx.load(str(path)).graph
    named = {i.name[2:]: numpy_helper.to_array(i) for i in graph.initializer if i.name.startswith("m.")}
    named |= _matmul_weights(graph)
    sd = module.state_dict()
    new, missing = {}, []
    for k, v in sd.items():
        if k in named:
            a = named[k]
            if tuple(a.shape) != tuple(v.shape):  # a 1x1 conv written as a matmul
                a = a.reshape(v.shape)
            new[k] = torch.from_numpy(np.array(a, dtype=np.float32)).to(v.dtype)
            continue
        bn, _, field = k.rpartition(".")
        folded = bn.rsplit(".", 1)[0] + ".0.weight_bias"  # conv_bn: [conv, BatchNorm, ReLU]
        if folded in named:
            eps = module.get_submodule(bn).eps
            folded_bias = named[folded]
            new[k] = {"weight": torch.ones_like(v), "bias": torch.from_numpy(np.array(folded_bias)).to(v.dtype),
                      "running_mean": torch.zeros_like(v), "running_var": torch.full_like(v, 1.0 - eps),
                      "num_batches_tracked": v}[field]
            continue
        missing.append(k)
        new[k] = v
    module.load_state_dict(new)
    return missing


class OrtStage:
    """An ONNX stage in onnxruntime, called like a module on torch tensors."""

    def __init__(self, path: Path, threads: int = 0):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = threads
        self.sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        self.input = self.sess.get_inputs()[0].name

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.from_numpy(self.sess.run(None, {self.input: x.detach().numpy().astype(np.float32)})[0])


def bundle_config(bundle: Path):
    """The model configuration a bundle's manifest records."""
    m = json.loads((bundle / "manifest.json").read_text())
    return configs.from_dict(m["config"]), m


def fusion_from_onnx(bundle: Path, cfg=None, check: bool = True) -> Fusion:
    """The bundle's fusion stage as a `model.Fusion` in eval mode (its
    DecoderLayers were never folded; `export.export_form` folds SelfBlocks
    only, which fusion has none of)."""
    cfg = cfg or bundle_config(bundle)[0]
    fusion = Fusion(cfg)
    assert not any(isinstance(b, SelfBlock) for b in fusion.modules())
    missing = load_state(fusion, bundle / "fusion.onnx")
    unexpected = [k for k in missing if not k.endswith("k.bias")]
    if unexpected:
        raise ValueError(f"fusion.onnx holds no value for {unexpected}")
    params = dict(fusion.named_parameters())
    for k in missing:  # cancels in the softmax; zero as in a fresh export
        params[k].data.zero_()
    fusion.eval()
    if check:
        g = torch.Generator().manual_seed(0)
        img = torch.randn(2, cfg.image.tokens, cfg.dim, generator=g)
        plan = torch.randn(2, cfg.floorplan.tokens, cfg.dim, generator=g)
        check_against_onnx(fusion, bundle / "fusion.onnx", img, plan)
    return fusion


def check_against_onnx(module: torch.nn.Module, path: Path, *inputs: torch.Tensor) -> None:
    """Raises unless the rebuilt module answers what its ONNX file answers in
    onnxruntime on these inputs (every output, to 1e-3)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {i.name: x.numpy() for i, x in zip(sess.get_inputs(), inputs)})
    with torch.no_grad():
        got = module(*inputs)
    got = got if isinstance(got, tuple) else (got,)
    worst = max(float(np.abs(r - t.numpy()).max()) for r, t in zip(ref, got))
    if worst > 1e-3:
        raise ValueError(f"the rebuilt stage differs from {path.name} by {worst}")


def freeze_batchnorms(module: torch.nn.Module) -> torch.nn.Module:
    """Every BatchNorm of module in eval mode: a stage rebuilt from its ONNX
    file holds folded BatchNorms (identity statistics, the folded shift), which
    must stay the affine maps they are while the rest trains."""
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
    return module


def model_from_bundle(bundle: Path) -> SLoFT:
    """A bundle's four stages back as one `model.SLoFT` (eval mode) with the
    bundle's configuration: the encoders and the fusion from their ONNX
    files (each checked against onnxruntime), the sequence aggregator from
    the bundle's kept weights (`aggregator.pt`, or the full `weights.pt`).
    Its BatchNorms are folded: train it with them frozen (`freeze_batchnorms`)."""
    cfg, manifest = bundle_config(bundle)
    model = SLoFT(cfg)
    model.fusion = fusion_from_onnx(bundle, cfg)
    g = torch.Generator().manual_seed(0)
    for name, module, size in (("floorplan_encoder", model.floorplan_encoder, cfg.floorplan.size),
                               ("image_encoder", model.image_encoder, cfg.image.size)):
        missing = load_state(module, bundle / f"{name}.onnx")
        if missing:
            raise ValueError(f"{name}.onnx holds no value for {missing}")
        check_against_onnx(module.eval(), bundle / f"{name}.onnx", torch.randn(1, 3, size, size, generator=g))
    model.aggregator = make_aggregator(cfg)
    model.aggregator.load_state_dict(aggregator_state(bundle, manifest))
    return model.eval()


def aggregator_state(bundle: Path, manifest: dict) -> dict:
    """The sequence aggregator's state dict from a bundle's kept weights
    (the full `weights.pt`, or `aggregator.pt` beside a bundle without one)."""
    if "weights" in manifest:
        state = torch.load(bundle / manifest["weights"]["file"], map_location="cpu", weights_only=False)["model"]
        return {k[len("aggregator."):]: v for k, v in state.items() if k.startswith("aggregator.")}
    return torch.load(bundle / manifest["aggregator_weights"]["file"], map_location="cpu",
                      weights_only=False)["aggregator"]


def grown_view_attn(cfg, bundle_cfg):
    """cfg with its image encoder's self-attention blocks as many as bundle_cfg's
    where it has more: the configuration a bundle must have for `grow` to add them."""
    from dataclasses import replace

    if cfg.image.attn_blocks <= bundle_cfg.image.attn_blocks:
        return cfg
    return replace(cfg, image=replace(cfg.image, attn_blocks=bundle_cfg.image.attn_blocks))


def grow(model: SLoFT, cfg) -> SLoFT:
    """model's weights in the configuration cfg (eval mode), which may add
    self-attention blocks to the image encoder (`EncoderConfig.attn_blocks`):
    the new blocks' residual branches start at zero, so the grown model
    computes what model did. Anything else that differs is refused."""
    if grown_view_attn(cfg, model.cfg) != model.cfg:
        raise ValueError(f"{cfg.name}: grow adds image self-attention blocks only")
    out = SLoFT(cfg)
    missing, unexpected = out.load_state_dict(model.state_dict(), strict=False)
    extra = [k for k in missing if not k.startswith("image_encoder.blocks.")]
    if unexpected or extra:
        raise ValueError(f"grow: weights left over {unexpected}, missing {extra}")
    return out.eval()


def plan_size_refusal(cfg, size: int) -> str | None:
    """Why `at_plan_size` cannot move this configuration's weights to a
    `size` px plan, or None: only CNN plan encoders without grid attention or
    geometric heads (those have grids of their own), at sizes the context
    branches can take (they go down twice more by 2 and come back up)."""
    if cfg.floorplan.kind != "cnn" or cfg.floorplan.room_context == "attn" or cfg.geometric:
        return f"{cfg.name}: only CNN plan encoders without grid attention or geometric heads"
    if size % (4 * cfg.floorplan.patch):
        return f"size {size} is not a multiple of 4x the plan's token stride {cfg.floorplan.patch}"
    return None


def at_plan_size(model: SLoFT, size: int) -> SLoFT:
    """The same weights with the floorplan input at `size` pixels a side
    (eval mode), on the same rasters (`ModelConfig.at_plan_size`). The
    floorplan encoder is convolutional and runs at any size; its learned
    position grid is resized bilinearly, and the fusion's token grid follows
    the size (`plan_size_refusal` says which configurations cannot)."""
    import torch.nn.functional as F

    cfg = model.cfg
    refusal = plan_size_refusal(cfg, size)
    if refusal:
        raise ValueError(refusal)
    new_cfg = cfg.at_plan_size(size)
    g0, g1 = cfg.floorplan.grid, new_cfg.floorplan.grid
    state = {}
    for key, value in model.state_dict().items():
        if key.startswith("floorplan_encoder") and value.ndim == 3 and value.shape[1] == g0 * g0:
            grid = value.reshape(1, g0, g0, -1).permute(0, 3, 1, 2)
            grid = F.interpolate(grid, size=(g1, g1), mode="bilinear", align_corners=False)
            value = grid.permute(0, 2, 3, 1).reshape(1, g1 * g1, -1)
        state[key] = value
    out = SLoFT(new_cfg)
    out.load_state_dict(state)
    return out.eval()
