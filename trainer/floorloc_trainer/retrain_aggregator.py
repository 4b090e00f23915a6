"""Train a new sequence aggregator against a bundle's frozen stages, and
write the bundle with it.

    python -m floorloc_trainer.retrain_aggregator --bundle ../models/sloft-tiny \\
        --out ../models/sloft-tiny --steps 1500 --version 0.6.0

The floorplan and image encoders and the fusion stage stay exactly as the
bundle ships them: the encoders run in onnxruntime, once per pool floor and
frame (their tokens are cached), and the fusion stage is rebuilt in
PyTorch from its ONNX file (`from_bundle.fusion_from_onnx`) and frozen, so
the loss's gradient reaches the aggregator through the fusion the service
runs. Only the aggregator (`--kind`, default `pooled`:
`model.PooledAggregator`) learns, on sequences of 1..max_frames frames of
the training pool's walks (the target is the last frame), with the paper's
position and yaw terms (focal and cross-entropy on the heatmap, von Mises
on the yaw). Single-frame answers do not change; the bundle's evaluation is
re-run on the test floors, both modes, and the sequence fixtures are
recomputed from the bundle's stored image and floorplan tokens.

Deterministic from --seed up to floating-point noise.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from .data import frames_to_tensor
from .evaluate import TEST_FLOORS, run as evaluate_run
from .export import aggregator_alt_args, aggregator_specs, check_onnxruntime, export_stage, sequence_entry, sha256
from .from_bundle import OrtStage, aggregator_state, bundle_config, fusion_from_onnx
from .losses import focal_heatmap_loss, gaussian_target, heatmap_cross_entropy, von_mises_nll
from .model import count_params, fold_all_norms, make_aggregator
from .train import cached, load_or_build_pool, lr_at


class Stages:
    """A bundle's stages behind the attribute names evaluate.run and the
    fixtures read (floorplan_encoder, image_encoder, aggregator, fusion)."""

    def __init__(self, bundle: Path, cfg, aggregator, fusion, threads: int = 0):
        self.cfg = cfg
        self.floorplan_encoder = OrtStage(bundle / "floorplan_encoder.onnx", threads)
        self._image = OrtStage(bundle / "image_encoder.onnx", threads)
        self.aggregator = aggregator
        self.fusion = fusion

    def image_encoder(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self._image(x[i:i + 64]) for i in range(0, x.shape[0], 64)])


def encode_pool(stages: Stages, pool, cfg) -> tuple[np.ndarray, np.ndarray]:
    """The pool's floorplan tokens [F, Kf, C] and frame tokens [F, W, T, Ki, C], float16."""
    from tqdm import tqdm

    f, (w, t) = len(pool), pool[0].frames.shape[:2]
    plans = np.empty((f, cfg.floorplan.tokens, cfg.dim), np.float16)
    frames = np.empty((f, w, t, cfg.image.tokens, cfg.dim), np.float16)
    for i, fs in enumerate(tqdm(pool, desc="encoding the pool", unit="floor")):
        plans[i] = stages.floorplan_encoder(torch.from_numpy(fs.plan)[None])[0].numpy()
        x = frames_to_tensor(fs.frames, cfg.image.size, cfg.mean, cfg.std)
        frames[i] = stages.image_encoder(x.reshape(w * t, *x.shape[2:])).reshape(w, t, -1, cfg.dim).numpy()
    return plans, frames


def pool_tokens(bundle: Path, stages: Stages, cfg, pool, val_pool, args, cache: Path | None):
    """The training and validation pools' tokens through the bundle's
    encoders (encode_pool), cached per encoder pair and pool size:
    (plans, frames, val plans, val frames)."""
    key = sha256(bundle / "floorplan_encoder.onnx")[:12] + sha256(bundle / "image_encoder.onnx")[:12]
    plans, frames = cached(cache, f"tokens-{key}-train-{args.floors}x{args.walks}.pkl",
                           lambda: encode_pool(stages, pool, cfg))
    vplans, vframes = cached(cache, f"tokens-{key}-val-{args.val_floors}x1.pkl",
                             lambda: encode_pool(stages, val_pool, cfg))
    return plans, frames, vplans, vframes


def losses(heat, orient, kappa, xy, yaw, valid, cfg, sigma: float) -> tuple[torch.Tensor, dict]:
    target = gaussian_target(xy, heat.shape[-1], sigma)
    k = cfg.kappa_offset + cfg.kappa_scale * kappa[:, 0]
    terms = {"focal": focal_heatmap_loss(heat, target, valid), "ce": heatmap_cross_entropy(heat, target, valid),
             "vm": von_mises_nll(orient, k, yaw)}
    return terms["focal"] + terms["ce"] + 0.5 * terms["vm"], {n: float(v.detach()) for n, v in terms.items()}


@torch.no_grad()
def quick_val(agg, fusion, plans, frames, pool) -> dict:
    """R@1m and median error of the last frame of each val floor's first walk, alone and after its walk."""
    agg.eval()
    res = {}
    for mode in ("single", "sequence"):
        errs = []
        for i, fs in enumerate(pool):
            tok = torch.from_numpy(frames[i, :1].astype(np.float32))  # [1, T, K, C]
            img = agg(tok) if mode == "sequence" else tok[:, -1]
            heat = fusion(img, torch.from_numpy(plans[i:i + 1].astype(np.float32)))[0][0, 0].numpy()
            heat = np.where(fs.valid, heat, -np.inf)
            r, c = np.unravel_index(int(np.argmax(heat)), heat.shape)
            errs.append(math.hypot(c + 0.5 - fs.xy[0, -1, 0], r + 0.5 - fs.xy[0, -1, 1]) / fs.scale / fs.ppm)
        e = np.asarray(errs)
        res[mode] = {"r_1m": round(float((e <= 1).mean()), 4), "median_xy_m": round(float(np.median(e)), 3)}
    agg.train()
    return res


def start_from_bundle(agg, bundle: Path) -> None:
    """agg starts from the bundle's own aggregator: every weight the two
    share by name and shape (a new aggregator without an MLP keeps the
    pooling and the read, and starts as the old one with its MLP's output
    dropped); a weight of the new one that the old lacks keeps its fresh
    value."""
    _, manifest = bundle_config(bundle)
    old = aggregator_state(bundle, manifest)
    own = agg.state_dict()
    shared = {k: v for k, v in old.items() if k in own and own[k].shape == v.shape}
    if not shared:
        raise ValueError(f"{bundle}'s aggregator shares no weight with a {type(agg).__name__}")
    agg.load_state_dict(shared, strict=False)


def train(args, cfg, fusion, stages):
    """Returns the trained aggregator (eval mode), its configuration and the run's meta."""
    from tqdm import tqdm

    t0 = time.time()
    cache = Path(args.cache) if args.cache else None
    pool = load_or_build_pool("train", args.floors, cfg, args.walks, cache)
    val_pool = load_or_build_pool("val", args.val_floors, cfg, 1, cache)
    plans, frames, vplans, vframes = pool_tokens(Path(args.bundle), stages, cfg, pool, val_pool, args, cache)
    xy = np.stack([fs.xy for fs in pool])  # [F, W, T, 2]
    yaw = np.stack([fs.yaw for fs in pool])
    valid = torch.from_numpy(np.stack([fs.valid for fs in pool]))
    for fs in pool:  # the tokens stand in for the frames from here on
        fs.frames = None
    data_minutes = (time.time() - t0) / 60

    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    mlp_ratio = cfg.aggregator_mlp_ratio if args.mlp_ratio is None else args.mlp_ratio
    new_cfg = replace(cfg, aggregator_kind=args.kind, aggregator_summaries=args.summaries,
                      aggregator_mlp_ratio=mlp_ratio)
    agg = make_aggregator(new_cfg)
    if args.init_from_bundle:
        start_from_bundle(agg, Path(args.bundle))
    opt = torch.optim.AdamW(agg.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    f_n, w_n, t_n = frames.shape[:3]
    history = []
    t1 = time.time()
    bar = tqdm(range(args.steps), unit="step", dynamic_ncols=True)
    for step in bar:
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.warmup, args.lr)
        m = int(rng.integers(1, cfg.max_frames + 1))  # frames in this batch's sequences
        fi = rng.integers(0, f_n, args.batch)
        wi = rng.integers(0, w_n, args.batch)
        ti = rng.integers(m - 1, t_n, args.batch)
        span = ti[:, None] - np.arange(m - 1, -1, -1)[None]  # [B, m], oldest first
        seq = torch.from_numpy(frames[fi[:, None], wi[:, None], span].astype(np.float32))
        plan = torch.from_numpy(plans[fi].astype(np.float32))
        heat, orient, kappa = fusion(agg(seq), plan)
        loss, terms = losses(heat, orient, kappa, torch.from_numpy(xy[fi, wi, ti]), torch.from_numpy(yaw[fi, wi, ti]),
                             valid[fi][:, None].float(), cfg, args.sigma)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agg.parameters(), 2.0)
        opt.step()
        bar.set_postfix(loss=f"{float(loss):.3f}", ce=f"{terms['ce']:.2f}", vm=f"{terms['vm']:.2f}", m=m)
        done = step + 1
        if done % args.val_every == 0 or done == args.steps:
            rec = {"step": done, "val": quick_val(agg, fusion, vplans, vframes, val_pool), "train": terms,
                   "minutes": round((time.time() - t1) / 60, 2)}
            history.append(rec)
            tqdm.write(f"step {done}: val {rec['val']} ({rec['minutes']} min)")
    agg.eval()
    meta = {"kind": args.kind, "summaries": args.summaries, "mlp_ratio": mlp_ratio,
            "init": "the bundle's aggregator" if args.init_from_bundle else "fresh",
            "steps": args.steps, "batch": args.batch,
            "lr": args.lr, "seed": args.seed, "train_floors": args.floors, "walks_per_floor": args.walks,
            "params": count_params(agg), "train_minutes": round((time.time() - t1) / 60, 1),
            "data_minutes": round(data_minutes, 1), "threads": torch.get_num_threads(),
            "frozen": "floorplan_encoder, image_encoder and fusion of the bundle it was trained against",
            "history": history}
    return agg, new_cfg, meta


@torch.no_grad()
def write_sequence_fixtures(agg, fusion, fixtures: Path, cfg) -> dict:
    """The sequence fixtures recomputed from the stored tokens (which the
    unchanged stages produced): aggregated_by_count, aggregated_tokens and
    the 7-frame heatmap, orientation and kappa, and the expected pose."""
    from .fixtures import _save
    from .preprocess import decode_pose, preprocess
    from PIL import Image

    doc = json.loads((fixtures / "fixtures.json").read_text())
    tensors = doc["tensors"]

    def read(name):
        t = tensors[name]
        return torch.from_numpy(np.fromfile(fixtures / t["file"], dtype="<f4").reshape(t["shape"]))

    it, fpt = read("image_tokens"), read("floorplan_tokens")
    by_count = torch.cat([agg(it[None, :m]) for m in range(1, it.shape[0] + 1)])
    agg_tok = by_count[-1:]
    sh, so, sk = fusion(agg_tok, fpt)
    for name, v in (("aggregated_tokens", agg_tok), ("aggregated_by_count", by_count), ("seq_heatmap", sh),
                    ("seq_orientation", so), ("seq_kappa", sk)):
        _save(tensors, name, v.numpy(), fixtures)
    tensors.pop("frame_summaries", None)
    if cfg.aggregator_kind == "pooled":
        _save(tensors, "frame_summaries", agg.summarize(it[None])[0].numpy(), fixtures)
    _, geo = preprocess(Image.open(fixtures / doc["floorplan"]["file"]), cfg.floorplan.size, cfg.mean, cfg.std)
    doc["sequence"]["expected"] = decode_pose(sh[0, 0].numpy(), so[0].numpy(), geo)
    (fixtures / "fixtures.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def keep_weights(bundle: Path, manifest: dict, agg, cfg, meta: dict) -> None:
    """The bundle's kept weights follow its stages: a full `weights.pt`
    (export --keep-weights) gets the new aggregator in place of the old
    one, in the form load_model reads; a bundle without one keeps the
    aggregator's alone (`aggregator.pt`), so that this stage can be
    re-exported in another form later."""
    state = {"aggregator": agg.state_dict(), "meta": meta | {"config": cfg.to_dict()}}
    full = bundle / "weights.pt"
    if full.exists():
        kept = torch.load(full, map_location="cpu", weights_only=False)
        model = {k: v for k, v in kept["model"].items() if not k.startswith("aggregator.")}
        model |= {f"aggregator.{k}": v for k, v in state["aggregator"].items()}
        torch.save({"model": model, "meta": kept.get("meta", {}) | {"aggregator": state["meta"]}}, full)
        manifest["weights"]["sha256"] = sha256(full)
        return
    path = bundle / "aggregator.pt"
    torch.save(state, path)
    manifest["aggregator_weights"] = {
        "file": path.name, "sha256": sha256(path),
        "use": "model.make_aggregator(config.from_dict(meta['config'])).load_state_dict(aggregator)"}


def write_bundle(src: Path, out: Path, agg, new_cfg, meta: dict, evaluation: dict, fusion, version: str) -> dict:
    """src's bundle with this aggregator, into out (which may be src)."""
    with tempfile.TemporaryDirectory() as tmp:
        stage_dir = Path(tmp) / "bundle"
        shutil.copytree(src, stage_dir)
        manifest = json.loads((stage_dir / "manifest.json").read_text())
        for old in ("sequence_summaries", "sequence_aggregator"):
            manifest["stages"].pop(old, None)
            (stage_dir / f"{old}.onnx").unlink(missing_ok=True)
        reference = aggregator_specs(agg, new_cfg)  # onnxruntime is checked against the aggregator as trained
        alt = aggregator_alt_args(new_cfg)
        diffs = {}
        for name, (module, ex, inputs, outputs, dyn) in aggregator_specs(fold_all_norms(copy.deepcopy(agg)),
                                                                         new_cfg).items():
            path = export_stage(name, module, ex, inputs, outputs, dyn, stage_dir)
            diffs[name] = check_onnxruntime(path, reference[name][0], ex, inputs, alt[name])
            manifest["stages"][name] = {"file": path.name, "sha256": sha256(path), "inputs": inputs,
                                        "outputs": outputs, "onnxruntime_max_abs_diff": diffs[name]}
        doc = write_sequence_fixtures(agg, fusion, stage_dir / "fixtures", new_cfg)
        previous = manifest["version"]
        manifest["version"] = version
        manifest["config"] = new_cfg.to_dict()
        manifest["sequence"] = sequence_entry(new_cfg)
        manifest["params"]["sequence_aggregator"] = count_params(agg)
        manifest["training"]["aggregator"] = meta | {"previous_version": previous}
        manifest["evaluation"] = evaluation
        keep_weights(stage_dir, manifest, agg, new_cfg, meta)
        (stage_dir / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(stage_dir, out)
    print(f"sequence stages: onnxruntime max abs diff {diffs}; sequence fixture expects {doc['sequence']['expected']}")
    print(f"wrote {out}")
    return manifest


def add_frozen_stage_options(ap: argparse.ArgumentParser) -> None:
    """The options of a stage trained against a bundle's frozen others on the
    pool's cached tokens (here and in retrain_fusion)."""
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--sigma", type=float, default=2.0)
    ap.add_argument("--floors", type=int, default=3200, help="training floors of the pool")
    ap.add_argument("--walks", type=int, default=2)
    ap.add_argument("--val-floors", type=int, default=60)
    ap.add_argument("--val-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", default=".cache")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", required=True, help="the bundle whose other stages stay frozen")
    ap.add_argument("--out", required=True, help="bundle folder to write (may be --bundle)")
    ap.add_argument("--version", required=True)
    ap.add_argument("--kind", default="pooled", choices=["pooled", "attention"])
    ap.add_argument("--summaries", type=int, default=4)
    ap.add_argument("--mlp-ratio", type=float, default=None,
                    help="the MLP after the read, its width over dim (0: none); default the bundle's")
    ap.add_argument("--init-from-bundle", action="store_true",
                    help="start from the bundle's aggregator (the weights both share) rather than fresh")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=1e-3)
    add_frozen_stage_options(ap)
    ap.add_argument("--test-floors", type=int, default=TEST_FLOORS)
    ap.add_argument("--test-walks", type=int, default=6)
    ap.add_argument("--save", help="also write the trained aggregator's state dict and meta here (.pt)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    bundle = Path(args.bundle)
    cfg, manifest = bundle_config(bundle)
    fusion = fusion_from_onnx(bundle, cfg)
    fusion.requires_grad_(False)
    stages = Stages(bundle, cfg, None, fusion, args.threads)
    agg, new_cfg, meta = train(args, cfg, fusion, stages)
    if args.save:
        torch.save({"aggregator": agg.state_dict(), "meta": meta | {"config": new_cfg.to_dict()}}, args.save)
    stages.aggregator = agg
    pool = load_or_build_pool("test", args.test_floors, cfg, args.test_walks, Path(args.cache) if args.cache else None)
    t = time.time()
    evaluation = evaluate_run(stages, pool, cfg, np.random.default_rng(12345))
    evaluation["test_floors"] = len(pool)
    evaluation["ambiguous_floors"] = int(sum(fs.ambiguous for fs in pool))
    print(f"evaluated in {time.time() - t:.0f}s")
    for k in ("single", "sequence", "single_ambiguous", "sequence_ambiguous"):
        print(k, json.dumps(evaluation[k]))
    old = manifest.get("evaluation") or {}
    if old.get("single"):
        print("the bundle's own single-frame figures:", json.dumps(old["single"]))
    write_bundle(bundle, Path(args.out), agg, new_cfg, meta, evaluation, fusion, args.version)


if __name__ == "__main__":
    main()
