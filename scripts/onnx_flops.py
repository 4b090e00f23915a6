"""FLOPs of one forward pass of an ONNX graph, counted over its MatMul, Gemm
and Conv nodes (2 per multiply-add) with the shapes onnx shape inference
gives once the symbolic input dims are fixed. Everything else (softmax,
layer norm, resize, elementwise) is left out: it is a few percent of the
arithmetic of these graphs, and not what peak FLOP/s is about.

    python scripts/onnx_flops.py models/sloft-tiny/fusion.onnx --dim batch=1
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import onnx
from onnx import shape_inference


def _dims(type_proto) -> list[int] | None:
    t = type_proto.tensor_type
    if not t.HasField("shape"):
        return None
    out = []
    for d in t.shape.dim:
        if not d.HasField("dim_value"):
            return None
        out.append(d.dim_value)
    return out


def count(path: str, fixed: dict[str, int]) -> dict:
    """Returns {"total": flops, "by_op": {op: flops}, "uncounted": [node names]}."""
    model = onnx.load(path)
    for inp in model.graph.input:
        for d in inp.type.tensor_type.shape.dim:
            if d.HasField("dim_param"):
                d.dim_value = fixed.get(d.dim_param, 1)
    model = shape_inference.infer_shapes(model, data_prop=True)
    g = model.graph
    shapes: dict[str, list[int] | None] = {}
    for vi in list(g.input) + list(g.value_info) + list(g.output):
        shapes[vi.name] = _dims(vi.type)
    for init in g.initializer:
        shapes[init.name] = list(init.dims)
    by_op: dict[str, int] = {}
    uncounted: list[str] = []
    for node in g.node:
        if node.op_type not in ("MatMul", "Gemm", "Conv", "ConvTranspose"):
            continue
        a = shapes.get(node.input[0])
        b = shapes.get(node.input[1])
        y = shapes.get(node.output[0])
        if a is None or b is None or y is None:
            uncounted.append(node.name or node.output[0])
            continue
        if node.op_type == "MatMul":
            flops = 2 * math.prod(y) * a[-1]
        elif node.op_type == "Gemm":
            trans_a = next((at.i for at in node.attribute if at.name == "transA"), 0)
            k = a[0] if trans_a else a[-1]
            flops = 2 * math.prod(y) * k
        elif node.op_type == "Conv":
            # Weight [Cout, Cin/group, kh, kw]: each output value is a dot
            # product over Cin/group * kh * kw inputs.
            flops = 2 * math.prod(y) * math.prod(b[1:])
        else:  # ConvTranspose: weight [Cin, Cout/group, kh, kw]
            flops = 2 * math.prod(a) * math.prod(b[1:])
        by_op[node.op_type] = by_op.get(node.op_type, 0) + flops
    return {"total": sum(by_op.values()), "by_op": by_op, "uncounted": uncounted}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model")
    p.add_argument("--dim", action="append", default=[], help="NAME=VALUE for a symbolic input dim")
    args = p.parse_args()
    fixed = {k: int(v) for k, v in (d.split("=", 1) for d in args.dim)}
    r = count(args.model, fixed)
    print(json.dumps({**r, "gflop": r["total"] / 1e9}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
