"""Probe: the encoders quantised to int8, in onnxruntime (and files for tract).

    python -m floorloc_trainer.int8_probe --bundle ../models/sloft-tiny --out /tmp/int8

Static quantisation by onnxruntime's own tool (`quantize_static`: per-channel
int8 weights, uint8 activations, calibrated on validation frames and plans),
in both of its formats: QOperator (QLinearConv, QLinearAdd, ...) and QDQ
(QuantizeLinear / DequantizeLinear pairs around float ops, which an engine
may fuse into integer kernels). For each encoder it prints onnxruntime's
median time on one thread for the float file and both int8 files, and how
far the int8 tokens are from the float ones. Time the same files in tract
with `cargo run --release --example stage_profile -- OUT/image_encoder.qdq.onnx 1x3x128x128`
(tract 0.23 has no QLinearAdd, so the QOperator files do not load there).
What it found is in docs/performance.md, "Eighteenth round".
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from . import config
from .data import frames_to_tensor
from .from_bundle import bundle_config
from .train import load_or_build_pool


def main(argv=None):
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=Path(__file__).resolve().parents[2] / "models" / "sloft-tiny")
    ap.add_argument("--out", type=Path, default=Path("/tmp/floorloc-int8"))
    ap.add_argument("--calibration", type=int, default=32, help="validation floors to calibrate on")
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--cache", type=Path, default=Path(".cache"))
    args = ap.parse_args(argv)
    cfg, _ = bundle_config(args.bundle)
    pool = load_or_build_pool("val", 60, cfg, 1, args.cache)
    calib, held = pool[: args.calibration], pool[args.calibration:]

    def frames(part):
        return np.concatenate([frames_to_tensor(fs.frames[0, -2:], cfg.image.size, cfg.mean, cfg.std).numpy()
                               for fs in part])

    class Reader(CalibrationDataReader):
        def __init__(self, name, xs):
            self.it = iter([{name: x[None]} for x in xs])

        def get_next(self):
            return next(self.it, None)

    args.out.mkdir(parents=True, exist_ok=True)
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    stages = (("image_encoder", "image", frames(calib), frames(held)),
              ("floorplan_encoder", "floorplan", np.stack([fs.plan for fs in calib]),
               np.stack([fs.plan for fs in held])))
    for stage, name, calib_x, held_x in stages:
        pre = args.out / f"{stage}.pre.onnx"
        quant_pre_process(str(args.bundle / f"{stage}.onnx"), str(pre))
        files = {"float": args.bundle / f"{stage}.onnx"}
        for fmt, qf in (("qop", QuantFormat.QOperator), ("qdq", QuantFormat.QDQ)):
            files[fmt] = args.out / f"{stage}.{fmt}.onnx"
            quantize_static(str(pre), str(files[fmt]), Reader(name, calib_x), quant_format=qf, per_channel=True,
                            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        sessions = {k: ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"]) for k, p in files.items()}
        ref = np.concatenate([sessions["float"].run(None, {name: x[None]})[0] for x in held_x])
        x = held_x[:1]
        for k, sess in sessions.items():
            out = np.concatenate([sess.run(None, {name: x[None]})[0] for x in held_x])
            ts = []
            for _ in range(args.reps):
                t = time.perf_counter()
                sess.run(None, {name: x})
                ts.append(time.perf_counter() - t)
            err = np.abs(out - ref)
            cos = float(np.mean(np.sum(out * ref, -1) / (np.linalg.norm(out, axis=-1) * np.linalg.norm(ref, axis=-1)
                                                         + 1e-12)))
            print(f"{stage} onnxruntime {k}: median {1e3 * np.median(ts):.2f} ms (1 thread); tokens against float "
                  f"on {len(held_x)} held-out inputs: max abs {err.max():.3g}, mean abs {err.mean():.3g}, "
                  f"mean cosine {cos:.4f}", flush=True)


if __name__ == "__main__":
    main()
