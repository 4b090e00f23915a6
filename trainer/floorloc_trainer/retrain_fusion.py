"""Train a bundle's fusion stage again against its frozen encoders, on
more floors than the whole model was trained on.

    python -m floorloc_trainer.retrain_fusion --bundle ../models/sloft-tiny --out runs/fusion --steps 3000

The encoders' tokens of the training pool are computed once in
onnxruntime and cached (the same cache `retrain_aggregator` reads), so a
step costs the fusion stage alone: forward and backward of the decoder and
the heads, no encoder. The fusion starts from the bundle's own
(`from_bundle.fusion_from_onnx`; its BatchNorms were folded at export and
stay fixed affine maps here) and trains with the whole model's loss
(`losses.total_loss`: heatmap, cell and match cross-entropies, the yaw
terms, the semantic match's room types against the pool's room maps).
Without the plan images in the loop there is no plan augmentation: what
the pool's 3,200 floors bring in its place is four times the floors.

`--config NAME` trains a fusion of another configuration with the
bundle's encoders and aggregator (e.g. `tiny-pooled-h16`, a lighter
position head): every parameter of the bundle's fusion with the same name
and shape is copied, the rest start fresh, and the fresh BatchNorms learn
their statistics.

    python -m floorloc_trainer.retrain_fusion --bundle ../models/sloft-tiny \
        --config tiny-pooled-h16 --out runs/h16 --steps 3000 --lr 1e-3

Writes <out>/fusion.pt (the fusion's state dict and meta), <out>/log.jsonl
and <out>/last.pt: the whole model (the bundle's encoders and aggregator,
this fusion) as a checkpoint that `evaluate` and `export` read with
`--config` (the name of the bundle's own configuration when --config is
not given).
Deterministic from --seed up to floating-point noise.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from . import config as configs
from .from_bundle import bundle_config, freeze_batchnorms, model_from_bundle
from .evaluate import yaw_diff_deg
from .losses import loss_weights, total_loss
from .model import SLoFT, Fusion
from .retrain_aggregator import Stages, add_frozen_stage_options, pool_tokens
from .train import host_description, load_or_build_pool, load_or_build_rooms, lr_at

# what a fusion of another configuration must share with the bundle's stages
SHARED_FIELDS = ("floorplan", "image", "dim", "max_frames", "aggregator_kind", "aggregator_layers",
                 "aggregator_heads", "aggregator_mlp_ratio", "aggregator_summaries", "mean", "std",
                 "room_classes", "plan_walls")


def fusion_like(src: Fusion, cfg, seed: int) -> tuple[Fusion, list[str]]:
    """A fusion of configuration cfg starting from src: each entry of src's
    state with the same name and shape is copied, the others keep their
    fresh initialisation (seeded). Returns it (eval mode) and the names of
    the fresh entries."""
    torch.manual_seed(seed)
    dst = Fusion(cfg)
    have, state = src.state_dict(), dst.state_dict()
    fresh = [k for k, v in state.items() if k not in have or have[k].shape != v.shape]
    dst.load_state_dict({k: (v if k in fresh else have[k].clone()) for k, v in state.items()})
    return dst.eval(), fresh


# what `--train orientation` trains besides the fresh entries: the heads that
# read the per-cell yaw-bin logits (the position path stays as the bundle has it)
ORIENTATION = ("heading.", "yaw_ctx.", "yaw_refine.", "dir_refine.", "kappa_head.", "kappa_a", "kappa_b")


def trained(fusion: Fusion, fresh: list[str], which: str) -> list[tuple[str, torch.nn.Parameter]]:
    """The parameters that train (which: "all"; "orientation": the fresh
    ones and ORIENTATION's; "fresh": the fresh ones alone); the others are
    set not to need a gradient."""
    if which not in ("all", "orientation", "fresh"):
        raise ValueError(f"--train must be 'all', 'orientation' or 'fresh', not {which!r}")
    named = list(fusion.named_parameters())
    keep = [(n, p) for n, p in named
            if which == "all" or n in fresh or (which == "orientation" and n.startswith(ORIENTATION))]
    names = {n for n, _ in keep}
    for n, p in named:
        p.requires_grad_(n in names)
    return keep


def train_mode(fusion: Fusion, fresh: list[str], which: str = "all") -> Fusion:
    """Training mode with the BatchNorms that came from the bundle frozen
    (folded at export: fixed affine maps) and the fresh ones learning.
    which "orientation" or "fresh": everything else in eval mode too (no dropout
    in the frozen decoder: the position path answers exactly as the bundle's)."""
    if which != "all":
        fusion.eval()
    else:
        freeze_batchnorms(fusion.train())
    for name, m in fusion.named_modules():
        if isinstance(m, torch.nn.BatchNorm2d) and f"{name}.running_mean" in fresh:
            m.train()
    return fusion


def whole_model(src: SLoFT, cfg, fusion: Fusion) -> SLoFT:
    """src's encoders and aggregator (a bundle's, `from_bundle.model_from_bundle`)
    with this fusion, as one model of configuration cfg (eval mode)."""
    state = {k: v for k, v in src.state_dict().items() if not k.startswith("fusion.")}
    state |= {f"fusion.{k}": v for k, v in fusion.state_dict().items()}
    model = SLoFT(cfg)
    model.load_state_dict(state)
    return model.eval()


@torch.no_grad()
def quick_val(fusion, plans, frames, pool) -> dict:
    """R@1m, R@1m30deg and the median position and yaw errors over every
    frame of each val floor's first walk."""
    fusion.eval()
    errs, yaw_errs = [], []
    for i, fs in enumerate(pool):
        img = torch.from_numpy(frames[i, 0].astype(np.float32))  # [T, K, C]
        plan = torch.from_numpy(plans[i:i + 1].astype(np.float32))
        heat, orient, _ = fusion(img, plan, repeat=img.shape[0])
        heat, orient = heat[:, 0].numpy(), orient.numpy()
        for t in range(img.shape[0]):
            h = np.where(fs.valid, heat[t], -np.inf)
            r, c = np.unravel_index(int(np.argmax(h)), h.shape)
            errs.append(math.hypot(c + 0.5 - fs.xy[0, t, 0], r + 0.5 - fs.xy[0, t, 1]) / fs.scale / fs.ppm)
            yaw_errs.append(float(yaw_diff_deg(math.atan2(orient[t, 1], orient[t, 0]), fs.yaw[0, t])))
    e, y = np.asarray(errs), np.asarray(yaw_errs)
    return {"r_1m": round(float((e <= 1).mean()), 4), "r_1m_30deg": round(float(((e <= 1) & (y <= 30)).mean()), 4),
            "median_xy_m": round(float(np.median(e)), 3), "median_yaw_deg": round(float(np.median(y)), 1),
            "frames": len(e)}


def main(argv=None):
    from tqdm import tqdm

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, help="the bundle whose encoders stay frozen")
    ap.add_argument("--out", required=True, help="folder for fusion.pt, log.jsonl and last.pt (the whole model)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--plans", type=int, default=4, help="floorplans per step")
    ap.add_argument("--frames-per-plan", type=int, default=8)
    ap.add_argument("--lr", type=float, default=5e-4)
    ap.add_argument("--config", choices=sorted(configs.CONFIGS),
                    help="train a fusion of this configuration (its encoders and aggregator those of the bundle); "
                         "default: the bundle's own")
    ap.add_argument("--train", choices=("all", "orientation", "fresh"), default="all",
                    help="orientation: only the fresh entries and the heads that read the yaw-bin logits train; "
                         "fresh: only the fresh entries. Either way the rest is frozen in eval mode, so where the "
                         "fresh entries are orientation-only (e.g. --config tiny-yaw-readout on 0.9.x) the heatmap "
                         "stays the bundle's")
    add_frozen_stage_options(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    bundle, out = Path(args.bundle), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg, manifest = bundle_config(bundle)
    config_name = configs.name_of(cfg)
    if config_name is None and not args.config:
        raise SystemExit("the bundle's configuration is none of the named ones; pass --config")
    new_cfg = configs.get(args.config) if args.config else cfg
    differ = [f for f in SHARED_FIELDS if getattr(new_cfg, f) != getattr(cfg, f)]
    if differ:
        raise SystemExit(f"--config {args.config} differs from the bundle's stages in {', '.join(differ)}; "
                         "only the fusion may change")
    # the bundle's stages, rebuilt once: its fusion to start from, its encoders and
    # aggregator for the whole-model checkpoint at the end
    src = model_from_bundle(bundle)
    fusion, fresh = src.fusion, []
    if args.config:
        fusion, fresh = fusion_like(fusion, new_cfg, args.seed)
        cfg, config_name = new_cfg, args.config
        print(f"fusion of {args.config}: {len(fresh)} fresh entries ({', '.join(sorted({k.split('.')[0] for k in fresh}))})")
    named = trained(fusion, fresh, args.train)
    if not named:
        raise SystemExit(f"--train {args.train} leaves nothing to train: the fusion of "
                         f"{args.config or config_name} has no fresh entries against this bundle")
    stages = Stages(bundle, cfg, None, fusion, args.threads)

    t0 = time.time()
    cache = Path(args.cache) if args.cache else None
    pool = load_or_build_pool("train", args.floors, cfg, args.walks, cache)
    val_pool = load_or_build_pool("val", args.val_floors, cfg, 1, cache)
    rooms = load_or_build_rooms("train", args.floors, cfg, cache)
    plans, frames, vplans, vframes = pool_tokens(bundle, stages, cfg, pool, val_pool, args, cache)
    xy = np.stack([fs.xy for fs in pool]).astype(np.float32)  # [F, W, T, 2]
    yaw = np.stack([fs.yaw for fs in pool]).astype(np.float32)
    valid = np.stack([fs.valid for fs in pool])
    for fs in pool:
        fs.frames = None
    r = cfg.floorplan.patch
    # room maps hold data.OUTSIDE where there is no room; the loss reads them at token centres
    cell_rooms = torch.from_numpy(rooms[:, r // 2::r, r // 2::r].reshape(len(pool), -1).astype(np.int64))
    size = pool[0].plan.shape[-1]
    print(f"data ready in {time.time() - t0:.0f}s; start {quick_val(fusion, vplans, vframes, val_pool)}", flush=True)

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    print(f"training {sum(p.numel() for _, p in named):,} of {sum(p.numel() for p in fusion.parameters()):,} "
          f"parameters ({args.train})")
    train_mode(fusion, fresh, args.train)
    decay = [p for n, p in named if p.ndim >= 2]
    no_decay = [p for n, p in named if p.ndim < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=args.lr, betas=(0.9, 0.99))
    f_n, w_n, t_n = frames.shape[:3]
    log = open(out / "log.jsonl", "w")
    history = []
    t1 = time.time()
    bar = tqdm(range(args.steps), unit="step", dynamic_ncols=True)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.warmup, args.lr)
        fi = rng.choice(f_n, args.plans, replace=False)
        k = args.frames_per_plan
        rows = np.repeat(fi, k)
        wi = rng.integers(0, w_n, rows.size)
        ti = rng.integers(0, t_n, rows.size)
        img = torch.from_numpy(frames[rows, wi, ti].astype(np.float32))
        plan = torch.from_numpy(plans[fi].astype(np.float32))
        sel_xy = xy[rows, wi, ti]
        ij = np.clip(sel_xy.astype(int), 0, size - 1)
        batch = {"xy": torch.from_numpy(sel_xy), "yaw": torch.from_numpy(yaw[rows, wi, ti]),
                 "valid": torch.from_numpy(valid[rows][:, None].astype(np.float32)),
                 "plan_rooms": cell_rooms[fi],
                 "frame_room": torch.from_numpy(rooms[rows, ij[:, 1], ij[:, 0]].astype(np.int64))}
        heat, orient, kappa, extra = fusion(img, plan, per_cell=True, repeat=k)
        loss, terms = total_loss({"heatmap": heat, "orientation": orient, "kappa": kappa, "extra": extra}, batch,
                                 cfg.kappa_scale, cfg.kappa_offset, args.steps, args.steps, args.sigma,
                                 weights=loss_weights(cfg))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for _, p in named], 2.0)
        opt.step()
        bar.set_postfix(loss=f"{float(loss):.3f}", cell=f"{terms['cell']:.2f}", vm=f"{terms['vm']:.2f}")
        rec = {"step": step, "loss": float(loss.detach()), **terms}
        done = step + 1
        if done % args.val_every == 0 or done == args.steps:
            rec["val"] = quick_val(fusion, vplans, vframes, val_pool)
            train_mode(fusion, fresh, args.train)
            rec["minutes"] = round((time.time() - t1) / 60, 2)
            history.append({"step": done, "val": rec["val"], "minutes": rec["minutes"]})
            tqdm.write(f"step {done}: val {rec['val']} ({rec['minutes']} min)")
            torch.save({"fusion": fusion.state_dict(), "meta": {"steps": done, "history": history,
                                                                 "args": vars(args)}}, out / "fusion.pt")
        log.write(json.dumps(rec) + "\n")
    log.close()
    minutes = (time.time() - t1) / 60
    print(f"trained {args.steps} steps in {minutes:.1f} min")
    meta = {"config": config_name, "seed": args.seed, "steps": args.steps, "train_floors": args.floors,
            "walks_per_floor": args.walks, "batch": args.plans * args.frames_per_plan,
            "train_minutes": round(minutes, 1), "data_minutes": round((t1 - t0) / 60, 1),
            "data": f"the frozen encoders' tokens of the training pool: {args.floors} floors x {args.walks} walks "
                    "x 7 frames",
            "trained": "fusion only (retrain_fusion), against the bundle's frozen encoders and aggregator"
                       + {"all": "", "orientation": "; only its fresh parameters and orientation heads",
                          "fresh": "; only its fresh parameters"}[args.train],
            "fresh": fresh, "history": history,
            "init_bundle": {"version": manifest["version"], "training": manifest.get("training")},
            "precision": "fp32", "host": host_description(), "args": vars(args)}
    model = whole_model(src, cfg, fusion.eval())
    torch.save({"model": model.state_dict(), "meta": meta}, out / "last.pt")
    print(f"wrote {out / 'last.pt'} (evaluate / export --config {config_name} --checkpoint {out / 'last.pt'})")


if __name__ == "__main__":
    main()
