"""Train SLoFT on the synthetic world.

    python -m floorloc_trainer.train --config tiny --out runs/tiny --steps 3000

Deterministic from --seed (up to floating-point noise); checkpoints every
--ckpt-every steps and at the end (runs/<name>/last.pt); --resume continues
from a checkpoint. Runs on CPU, and unchanged on a GPU when one is present.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import random
import time
from pathlib import Path

import numpy as np
import torch

from . import config as configs
from . import world
from .data import Batcher, build_pool, build_room_maps, frames_to_tensor, replan
from .losses import loss_weights, total_loss
from .model import SLoFT


def lr_at(step: int, total: int, warmup: int, base: float, floor: float = 0.02) -> float:
    if step < warmup:
        return base * (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return base * (floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def cpu_has_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX or AVX512-BF16).
    Without it oneDNN emulates bf16 and a step gets slower, not faster: on a
    Skylake-SP host (AVX-512, neither unit) a tiny step took 1.9 s in bf16
    against 0.86 s in float32; on a host with AMX 0.27 s
    against 0.40 s."""
    try:
        import torch.cpu as tc

        return bool(tc._is_amx_tile_supported() or tc._is_avx512_bf16_supported())
    except (AttributeError, RuntimeError):
        pass
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: torch.device) -> str:
    """--precision auto: bf16 where the hardware runs it natively (a CUDA
    device with bf16, a CPU with AMX or AVX512-BF16), float32 elsewhere."""
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_bf16() else "fp32"


def host_description() -> str:
    """The CPU model and thread count, for the checkpoint's meta: step times
    (and so the minutes a run took) depend on them."""
    name = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name}, {os.cpu_count()} logical CPUs, torch threads {torch.get_num_threads()}"


def forward(model: SLoFT, batch: dict, device, precision: str = "fp32") -> dict:
    """The model on a training batch. precision "bf16": the forward pass under
    bfloat16 autocast (convolutions and matrix products in bf16, on the CPU's
    AMX units where it has them; the weights, the optimiser and the losses stay
    float32), the outputs returned as float32."""
    if precision == "bf16":
        with torch.autocast(device.type, dtype=torch.bfloat16):
            outs = _forward(model, batch, device)
        return _to_float32(outs)
    return _forward(model, batch, device)


def _to_float32(x):
    if isinstance(x, dict):
        return {k: _to_float32(v) for k, v in x.items()}
    if torch.is_tensor(x) and x.is_floating_point():
        return x.float()
    return x


def _forward(model: SLoFT, batch: dict, device) -> dict:
    plans = batch["plans"].to(device)
    frames = batch["frames"].to(device)
    b, m = frames.shape[:2]
    if "plan_rays" in batch:  # tiny-walls: the frozen wall net's rays, precomputed per plan and moved alike
        rays = batch["plan_rays"].to(device)
        plan_tok = torch.cat([model.floorplan_encoder.tokens(plans), rays.flatten(2).transpose(1, 2)], dim=2)
    else:
        plan_tok = model.floorplan_encoder(plans)
    img_tok = model.image_encoder(frames.reshape(b * m, *frames.shape[2:]))
    img_tok = img_tok.reshape(b, m, *img_tok.shape[1:])
    img = model.aggregator(img_tok) if batch.get("sequence") else img_tok[:, -1]
    heat, orient, kappa, extra = model.fusion(img, plan_tok, per_cell=True, repeat=b // plans.shape[0])
    return {"heatmap": heat, "orientation": orient, "kappa": kappa, "extra": extra}


def cached(cache_dir: Path | None, name: str, build):
    """build() once per cache_dir/name for this world version (pickled, written atomically);
    cache_dir None: always build."""
    if not cache_dir:
        return build()
    path = cache_dir / f"w{world.WORLD_VERSION}-{name}"
    if path.exists():
        with open(path, "rb") as f:
            return pickle.load(f)
    value = build()
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        pickle.dump(value, f, protocol=pickle.HIGHEST_PROTOCOL)
    os.replace(tmp, path)
    return value


def _sized(cfg) -> str:
    """The cache names' mark of a plan input other than the rasters' own size."""
    return "" if cfg.floorplan.size == cfg.raster_base else f"-plan{cfg.floorplan.size}"


def load_or_build_rooms(split: str, floors: int, cfg, cache_dir: Path | None) -> np.ndarray:
    return cached(cache_dir, f"rooms-{cfg.data_name}{_sized(cfg)}-{split}-{floors}.pkl",
                  lambda: build_room_maps(split, floors, cfg))


def load_or_build_geometry(split: str, floors: int, walks: int, pool, cfg, cache_dir: Path | None) -> dict:
    from .geometry import build_targets

    # "v2": the second format of the ray-cast targets (the world's version is cached()'s prefix)
    return cached(cache_dir, f"geometry-v2-{cfg.data_name}{_sized(cfg)}-{split}-{floors}x{walks}.pkl",
                  lambda: build_targets(split, pool, cfg))


def load_or_build_pool(split: str, floors: int, cfg, walks: int, cache_dir: Path | None):
    """The pool of a split (cached); a configuration whose plan input is not
    its rasters' size gets the pool of its rasters' size with every plan
    preprocessed again (data.replan: the same rasters and frames; not cached,
    half a minute for 6,400 floors)."""
    if cfg.floorplan.size != cfg.raster_base:
        base = cfg.at_plan_size(cfg.raster_base)
        return replan(load_or_build_pool(split, floors, base, walks, cache_dir), cfg.floorplan.size, cfg,
                      in_place=True)
    return cached(cache_dir, f"pool-{cfg.data_name}-{split}-{floors}x{walks}.pkl",
                  lambda: build_pool(split, floors, cfg, walks=walks))


def train_mode(model: SLoFT, frozen_bn: bool = False) -> None:
    """model.train(), its BatchNorms left in eval mode where they are folded
    ones (--init-bundle)."""
    model.train()
    if frozen_bn:
        from .from_bundle import freeze_batchnorms

        freeze_batchnorms(model)


@torch.no_grad()
def quick_val(model: SLoFT, pool, cfg, device, seed: int = 1, frozen_bn: bool = False) -> dict:
    """R@1m and median error on the last frame of one walk per val floor."""
    model.eval()
    errs, yerrs = [], []
    for fs in pool:
        plan = torch.from_numpy(fs.plan)[None].to(device)
        img = frames_to_tensor(fs.frames[0, -1:], cfg.image.size, cfg.mean, cfg.std).to(device)
        heat, orient, _ = model(img, plan)
        h = heat[0, 0].cpu().numpy()
        h = np.where(fs.valid, h, -np.inf)
        i, j = np.unravel_index(int(np.argmax(h)), h.shape)
        d_px = math.hypot(j + 0.5 - fs.xy[0, -1, 0], i + 0.5 - fs.xy[0, -1, 1]) / fs.scale
        errs.append(d_px / fs.ppm)
        o = orient[0].cpu().numpy()
        dy = math.atan2(o[1], o[0]) - float(fs.yaw[0, -1])
        yerrs.append(abs(math.degrees(math.atan2(math.sin(dy), math.cos(dy)))))
    train_mode(model, frozen_bn)
    e, y = np.asarray(errs), np.asarray(yerrs)
    return {"r_1m": float((e <= 1).mean()), "r_1m_30deg": float(((e <= 1) & (y <= 30)).mean()),
            "median_xy_m": float(np.median(e)), "median_yaw_deg": float(np.median(y))}


def prepare_walls(model: SLoFT, args, train_pool, val_pool, cfg, cache, out: Path):
    """tiny-walls: load or train the wall net (floorloc_trainer.walls) into
    the model's floorplan stage, and march it on every training plan.
    Returns (rays float16 [F, 2k, g, g], meta)."""
    from .walls import evaluate_walls, load_or_build_walls, plan_rays, train_walls, wall_targets

    t0 = time.time()
    net = model.floorplan_encoder.walls
    path = Path(args.walls) if args.walls else out / "walls.pt"
    if path.exists():
        net.load_state_dict(torch.load(path, map_location="cpu"))
        print(f"wall net loaded from {path}")
    else:
        targets = load_or_build_walls("train", args.floors, train_pool, cfg, cache)
        net.requires_grad_(True)
        train_walls(net, train_pool, targets, args.wall_steps, args.seed)
        net.requires_grad_(False)
        torch.save(net.state_dict(), path)
        val = evaluate_walls(net, val_pool, wall_targets(val_pool, "val", cfg, progress=False))
        print(f"wall net trained in {time.time() - t0:.0f}s, saved to {path}; val {val}")
    net.eval()
    rays = plan_rays(net, train_pool)
    print(f"wall net ready, training plans marched, in {time.time() - t0:.0f}s")
    return rays, {"seconds": time.time() - t0}


def pretrain_plan(model: SLoFT, args, cfg, train_pool, val_pool, rooms, cache) -> dict:
    """--plan-pretrain: the floorplan encoder and the semantic match's plan
    room classifier trained alone on the training floors' room maps (8 plans
    a step), scored on the validation floors' cells inside rooms."""
    from .plan_rooms import pretrain

    if cfg.plan_walls or rooms is None:
        raise SystemExit("--plan-pretrain needs the room maps (--aux 1) and a plain floorplan encoder")
    t0 = time.time()
    val_rooms = load_or_build_rooms("val", args.val_floors, cfg, cache)
    log = pretrain(model.floorplan_encoder, model.fusion.plan_room, train_pool, rooms, cfg.floorplan.patch,
                   args.plan_pretrain, seed=args.seed, precision=args.precision, val=(val_pool, val_rooms),
                   every=max(1, args.plan_pretrain // 4),
                   report=lambda s: print(f"plan pretrain step {s['step']}: room type right on "
                                          f"{100 * s['acc']:.1f} % of val cells inside rooms", flush=True))
    return {"steps": args.plan_pretrain, "val_room_accuracy": log[-1]["acc"], "seconds": time.time() - t0}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny", choices=sorted(configs.CONFIGS))
    ap.add_argument("--out", default="runs/tiny")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--floors", type=int, default=800, help="training floors in the pool")
    ap.add_argument("--walks", type=int, default=4, help="walks of 7 frames per floor")
    ap.add_argument("--val-floors", type=int, default=60)
    ap.add_argument("--batch-plans", type=int, default=4)
    ap.add_argument("--frames-per-plan", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=150)
    ap.add_argument("--sigma", type=float, default=2.0, help="target Gaussian sigma, plan input pixels")
    ap.add_argument("--cell-sigma", type=float, default=1.0, help="coarse target Gaussian sigma, token cells")
    ap.add_argument("--aux", type=int, default=1, help="1: room-type losses on the semantic match's classifiers")
    ap.add_argument("--seq-from", type=float, default=0.6,
                    help="fraction of training after which every other step is a sequence batch")
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--ckpt-every", type=int, default=250)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch CPU threads (0 = all cores; 1 leaves a core to the rest of the machine)")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16", "auto"],
                    help="bf16: the forward pass under bfloat16 autocast (weights and losses stay float32); "
                         "auto: bf16 only where the hardware multiplies bf16 natively (AMX, AVX512-BF16, CUDA)")
    ap.add_argument("--plan-pretrain", type=int, default=0,
                    help="steps of training the floorplan encoder and its room classifier alone on the room maps "
                         "first (floorloc_trainer.plan_rooms), 0 = none")
    ap.add_argument("--cache", default=".cache", help="folder for generated data pools ('' = none)")
    ap.add_argument("--resume", help="checkpoint to resume from")
    ap.add_argument("--yaw-keeps-position", action="store_true",
                    help="the yaw's losses reach the cells' directions but do not reweight the cells "
                         "(the weights are detached; the answer's function is unchanged; trainer/README.md, "
                         "\"A third round on more floors, from 0.10.0\")")
    ap.add_argument("--init-bundle", help="start from a bundle's weights (from_bundle.model_from_bundle; --config "
                                          "must be its configuration, or the same at another plan size on the "
                                          "same rasters, which from_bundle.at_plan_size grows it to; its folded "
                                          "BatchNorms stay frozen)")
    ap.add_argument("--walls", help="tiny-walls: a trained wall net (floorloc_trainer.walls) instead of "
                                    "training one first (saved as <out>/walls.pt)")
    ap.add_argument("--wall-steps", type=int, default=600, help="tiny-walls: steps of the wall net's training")
    args = ap.parse_args(argv)

    from tqdm import tqdm

    if args.threads:
        torch.set_num_threads(args.threads)
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    args.precision = resolve_precision(args.precision, device)
    print(f"precision {args.precision} on {host_description()}", flush=True)
    cfg = configs.get(args.config)
    init_meta = None
    if args.init_bundle:
        from .from_bundle import bundle_config, grown_view_attn, plan_size_refusal

        bundle_cfg, init_manifest = bundle_config(Path(args.init_bundle))
        init_meta = {"version": init_manifest["version"], "training": init_manifest.get("training")}
        # the same configuration, or the same at another plan input size on the same rasters
        # (from_bundle.at_plan_size grows the weights to it)
        # or with image self-attention blocks added (from_bundle.grow)
        if bundle_cfg.to_dict() != grown_view_attn(cfg.at_plan_size(bundle_cfg.floorplan.size), bundle_cfg).to_dict():
            raise SystemExit(f"--init-bundle: the bundle's configuration is not --config {args.config}'s, nor the "
                             f"same at another plan size on the same rasters or with image self-attention blocks "
                             f"added (evaluate and export rebuild the model from that name)")
        refusal = bundle_cfg.floorplan.size != cfg.floorplan.size and plan_size_refusal(bundle_cfg, cfg.floorplan.size)
        if refusal:
            raise SystemExit(f"--init-bundle: {args.config} cannot grow from a {bundle_cfg.floorplan.size} px plan "
                             f"(from_bundle.at_plan_size: {refusal})")
        init_meta["plan_size"] = bundle_cfg.floorplan.size
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else None

    t0 = time.time()
    train_pool = load_or_build_pool("train", args.floors, cfg, args.walks, cache)
    val_pool = load_or_build_pool("val", args.val_floors, cfg, 1, cache)
    rooms = load_or_build_rooms("train", args.floors, cfg, cache) if args.aux else None
    if cfg.geometric and not args.aux:
        raise SystemExit("the geometric match's targets are masked by the room maps: it needs --aux 1")
    geometry = load_or_build_geometry("train", args.floors, args.walks, train_pool, cfg, cache) \
        if cfg.geometric else None
    gen_s = time.time() - t0
    print(f"pools ready in {gen_s:.0f}s: {len(train_pool)} train floors, {len(val_pool)} val floors")

    if args.init_bundle:
        from .from_bundle import at_plan_size, grow, model_from_bundle

        model = model_from_bundle(Path(args.init_bundle))
        if model.cfg.floorplan.size != cfg.floorplan.size:
            model = at_plan_size(model, cfg.floorplan.size)
        if model.cfg.image.attn_blocks != cfg.image.attn_blocks:
            model = grow(model, cfg)
        if model.cfg != cfg:
            raise SystemExit(f"--init-bundle: the grown model is not --config {args.config}'s")
        model = model.to(device)
        if args.plan_pretrain:
            raise SystemExit("--plan-pretrain trains a new floorplan encoder; --init-bundle starts from one")
    else:
        model = SLoFT(cfg).to(device)
    model.fusion.detach_orientation_weights = args.yaw_keeps_position
    if cfg.plan_walls:
        model.floorplan_encoder.walls.requires_grad_(False)  # trained on its own, first (prepare_walls)
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    decay = [p for n, p in named if p.ndim >= 2 and "pos" not in n]
    no_decay = [p for n, p in named if not (p.ndim >= 2 and "pos" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": args.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=args.lr, betas=(0.9, 0.99))
    rays = None
    if cfg.plan_walls:
        rays, wall_meta = prepare_walls(model, args, train_pool, val_pool, cfg, cache, out)
        gen_s += wall_meta["seconds"]
    pretrain_meta = None
    if args.plan_pretrain and not args.resume:
        pretrain_meta = pretrain_plan(model, args, cfg, train_pool, val_pool, rooms, cache)  # its own minutes
    batcher = Batcher(train_pool, cfg, seed=args.seed, rooms=rooms, geometry=geometry, plan_rays=rays)
    start, elapsed_before = 0, 0.0
    if args.resume:
        state = torch.load(args.resume, map_location=device, weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        batcher.rng.bit_generator.state = state["batcher_rng"]
        torch.set_rng_state(state["torch_rng"])
        start, elapsed_before = state["step"], state.get("train_seconds", 0.0)
        pretrain_meta = state.get("meta", {}).get("plan_pretrain")
        print(f"resumed at step {start}")

    log = open(out / "log.jsonl", "a")
    seq_start = int(args.steps * args.seq_from)
    frozen_bn = bool(args.init_bundle)
    train_mode(model, frozen_bn)
    t_train = time.time()
    bar = tqdm(range(start, args.steps), initial=start, total=args.steps, unit="step", dynamic_ncols=True)
    frames_done = 0
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.warmup, args.lr)
        sequence = step >= seq_start and step % 2 == 1
        if sequence:
            m = int(batcher.rng.integers(1, cfg.max_frames + 1))
            # each target brings m frames: fewer targets keep the step cost level
            batch = batcher.batch(args.batch_plans, max(1, args.frames_per_plan // 4), seq_len=m)
            batch["sequence"] = True
        else:
            batch = batcher.batch(args.batch_plans, args.frames_per_plan)
        for k in ("xy", "yaw", "valid", "plan_rooms", "frame_room", "view_geo", "plan_geo", "log_cells_per_m",
                  "plan_inside", "plan_wall"):
            if k in batch:
                batch[k] = batch[k].to(device)
        outs = forward(model, batch, device, args.precision)
        loss, terms = total_loss(outs, batch, cfg.kappa_scale, cfg.kappa_offset, step, args.steps, args.sigma,
                                 weights=loss_weights(cfg), cell_sigma=args.cell_sigma)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), 2.0)
        opt.step()
        frames_done += batch["frames"].shape[0] * batch["frames"].shape[1]
        fps = frames_done / max(1e-6, time.time() - t_train)
        bar.set_postfix(loss=f"{float(loss.detach()):.3f}", cell=f"{terms['cell']:.2f}", vm=f"{terms['vm']:.2f}",
                        room=f"{terms.get('img_room', 0.0):.2f}", depth=f"{terms.get('view_depth', 0.0):.2f}",
                        fps=f"{fps:.0f}")
        rec = {"step": step, "loss": float(loss.detach()), "lr": opt.param_groups[0]["lr"], "grad_norm": float(gn),
               "seq": sequence, **terms}
        done = step + 1
        if done % args.val_every == 0 or done == args.steps:
            rec["val"] = quick_val(model, val_pool, cfg, device, frozen_bn=frozen_bn)
            tqdm.write(f"step {done}: val {rec['val']}")
        log.write(json.dumps(rec) + "\n")
        if done % args.ckpt_every == 0 or done == args.steps:
            train_seconds = elapsed_before + time.time() - t_train
            state = {"model": model.state_dict(), "opt": opt.state_dict(), "step": done,
                     "batcher_rng": batcher.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                     "train_seconds": train_seconds,
                     "meta": {"config": args.config, "seed": args.seed, "steps": done,
                              "train_floors": args.floors, "walks_per_floor": args.walks,
                              "batch": args.batch_plans * args.frames_per_plan,
                              "train_minutes": round(train_seconds / 60, 1),
                              "data_minutes": round(gen_s / 60, 1),
                              "data": f"synthetic world v{world.WORLD_VERSION}, train split: "
                                      f"{args.floors} floors x {args.walks} walks x 7 frames",
                              "plan_pretrain": pretrain_meta,
                              "init_bundle": init_meta,
                              "precision": args.precision, "host": host_description(),
                              "args": vars(args)}}
            tmp = out / "last.pt.tmp"
            torch.save(state, tmp)
            os.replace(tmp, out / "last.pt")
    log.close()
    print(f"trained {args.steps - start} steps in {(time.time() - t_train) / 60:.1f} min")


if __name__ == "__main__":
    main()
