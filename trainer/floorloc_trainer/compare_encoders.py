"""Which image encoder learns better here: the tiny CNN or a small ViT of
the same token grid and width, on the one image-only task the synthetic
world labels densely (the room type the camera stands in).

    python -m floorloc_trainer.compare_encoders --steps 300

Both train from the same seed on the same frames (a 60-floor training pool,
augmented as in training) with the same optimiser, and are scored on the
validation floors; it prints accuracy per checkpoint, parameters and the
forward FLOPs of one frame. This is a probe of what each encoder can learn
quickly, not the full localisation task (that costs an hour per arm here).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from . import config as configs
from . import data
from .model import count_params, make_encoder
from .train import load_or_build_pool, load_or_build_rooms


def frames_and_rooms(pool, rooms):
    xs, ys = [], []
    for fs, rm in zip(pool, rooms):
        fr = fs.frames.reshape(-1, *fs.frames.shape[2:])
        xy = fs.xy.reshape(-1, 2).astype(int)
        xs.append(fr)
        ys.append(rm[xy[:, 1], xy[:, 0]])
    return np.concatenate(xs), np.concatenate(ys).astype(np.int64)


def flops(module: nn.Module, size: int) -> float:
    """Multiply-adds x 2 of Linear and Conv2d layers for one frame."""
    total = 0

    def hook(m, inp, out):
        nonlocal total
        if isinstance(m, nn.Conv2d):
            total += out.numel() * m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
        elif isinstance(m, nn.Linear):
            total += out.numel() * m.in_features

    hs = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    with torch.no_grad():
        module.eval()(torch.zeros(1, 3, size, size))
    for h in hs:
        h.remove()
    # attention products of a ViT (q k^T and a v), 2 x tokens^2 x dim per layer
    cfg = getattr(module, "cfg", None)
    if cfg is not None and cfg.kind == "vit":
        n = cfg.tokens + 1 + cfg.registers
        total += cfg.depth * 2 * n * n * cfg.dim
    return 2.0 * total


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", default=".cache")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = configs.tiny()
    cache = Path(args.cache) if args.cache else None
    train_pool = load_or_build_pool("train", 60, cfg, 2, cache)
    val_pool = load_or_build_pool("val", 60, cfg, 1, cache)
    xt, yt = frames_and_rooms(train_pool, load_or_build_rooms("train", 60, cfg, cache))
    xv, yv = frames_and_rooms(val_pool, load_or_build_rooms("val", 60, cfg, cache))
    vit = replace(cfg.image, kind="vit", patch=8, depth=4, heads=4, registers=0, mlp_ratio=2.0, widths=(), blocks=())
    arms = {"cnn (shipped tiny)": cfg.image, "vit (patch 8, 4 layers)": vit}
    results = {}
    for name, enc_cfg in arms.items():
        torch.manual_seed(args.seed)
        enc = make_encoder(enc_cfg, context=False)
        head = nn.Linear(cfg.dim, cfg.room_classes)
        params = list(enc.parameters()) + list(head.parameters())
        opt = torch.optim.AdamW(params, lr=args.lr, weight_decay=0.05)
        rng = np.random.default_rng(args.seed)
        curve = []
        t0 = time.time()
        for step in range(1, args.steps + 1):
            lr = args.lr * min(1.0, step / 30)
            for g in opt.param_groups:
                g["lr"] = lr
            i = rng.choice(len(xt), args.batch)
            x = data.frames_to_tensor(xt[i], cfg.image.size, cfg.mean, cfg.std)
            x = data.augment_frames(x, rng, cfg.mean, cfg.std, xt.shape[1:3])
            loss = F.cross_entropy(head(enc(x).mean(1)), torch.from_numpy(yt[i]))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if step % 100 == 0 or step == args.steps:
                enc.eval()
                with torch.no_grad():
                    xs = data.frames_to_tensor(xv, cfg.image.size, cfg.mean, cfg.std)
                    acc = float((head(enc(xs).mean(1)).argmax(1).numpy() == yv).mean())
                enc.train()
                curve.append({"step": step, "val_accuracy": round(acc, 4)})
                print(f"{name}: step {step} val accuracy {acc:.3f} ({time.time() - t0:.0f} s)", flush=True)
        results[name] = {"params": count_params(enc), "gflop_per_frame": round(flops(enc, cfg.image.size) / 1e9, 3),
                         "train_seconds": round(time.time() - t0, 1), "curve": curve}
    print(json.dumps(results, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
