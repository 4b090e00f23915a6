"""Evaluate a checkpoint on the synthetic test floors.

    python -m floorloc_trainer.evaluate --checkpoint runs/tiny/last.pt --out runs/tiny/eval.json

Metrics of the paper (R@0.1m, R@0.5m, R@1m, R@1m30deg, median position and
yaw error) for single frames and for 7-frame sequences (the same target
frames), on all test floors and on the ambiguous ones (a room type repeated),
beside two baselines (uniform random guess, floorplan centre), and error by
confidence decile (kappa, the heatmap's peak probability and its mass
within 2 m of the peak; Spearman also for the 68 % radius). `--plan-turns`
measures test-time rotation: the answers against the plan turned by quarter
turns, combined (turned_heads).
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from . import config as configs
from .data import frames_to_tensor
from .export import load_model
from .train import load_or_build_pool


def metrics(err_m: np.ndarray, yaw_err_deg: np.ndarray) -> dict:
    e, y = np.asarray(err_m), np.asarray(yaw_err_deg)
    if len(e) == 0:
        return {"frames": 0}
    return {
        "r_0_1m": float((e <= 0.1).mean()),
        "r_0_5m": float((e <= 0.5).mean()),
        "r_1m": float((e <= 1.0).mean()),
        "r_1m_30deg": float(((e <= 1.0) & (y <= 30.0)).mean()),
        "median_xy_m": float(np.median(e)),
        "median_yaw_deg": float(np.median(y)),
        "frames": int(len(e)),
    }


def yaw_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.asarray(a) - np.asarray(b)
    return np.abs(np.degrees(np.arctan2(np.sin(d), np.cos(d))))


def deciles(conf: np.ndarray, err: np.ndarray) -> list[dict]:
    order = np.argsort(conf)
    out = []
    for k, part in enumerate(np.array_split(order, 10)):
        if len(part) == 0:
            continue
        out.append({"decile": k + 1, "conf_min": float(conf[part].min()), "conf_max": float(conf[part].max()),
                    "median_xy_m": float(np.median(err[part])), "r_1m": float((err[part] <= 1).mean())})
    return out


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def spread(prob: np.ndarray, pi: int, pj: int, px_per_m: float, radius_m: float = 2.0) -> dict:
    """The service's other position confidences, on one heatmap (pixels of
    the preprocessed plan) with its peak at row pi, column pj: the mass
    within radius_m of the peak (the first candidate's mass at the server's
    default suppression radius) and the radius holding 68 % of the mass."""
    ii, jj = np.indices(prob.shape)
    d = np.hypot(ii - pi, jj - pj).ravel() / px_per_m
    p = prob.ravel()
    order = np.argsort(d, kind="stable")
    k = min(int(np.searchsorted(np.cumsum(p[order]), 0.68)), len(order) - 1)
    return {"peak_mass": float(p[d <= radius_m].sum()), "radius_68_m": float(d[order[k]])}


def turn_region(x: np.ndarray, h: int, w: int, k: int) -> np.ndarray:
    """x [..., S, S] whose content is its top-left h x w region (a letterboxed
    plan, its valid mask): that region turned by k quarter turns (np.rot90's
    sense) and placed top-left again, zeros elsewhere."""
    turned = np.rot90(x[..., :h, :w], k, axes=(-2, -1))
    out = np.zeros_like(x)
    out[..., : turned.shape[-2], : turned.shape[-1]] = turned
    return out


def unturn_region(x: np.ndarray, h: int, w: int, k: int, fill: float) -> np.ndarray:
    """The inverse of turn_region for maps over a turned plan (a heatmap): the
    top-left region turned back by -k quarter turns into the original's h x w
    region; `fill` elsewhere."""
    th, tw = (w, h) if k % 2 else (h, w)
    out = np.full_like(x, fill)
    out[..., :h, :w] = np.rot90(x[..., :th, :tw], -k, axes=(-2, -1))
    return out


def turned_heads(model, fs, images: torch.Tensor, turns: tuple[int, ...], tokens: dict,
                 region: str = "square") -> tuple:
    """The fusion heads of `images` against the plan turned by each of
    `turns` quarter turns (test-time rotation; the first turn 0): the
    heatmap is the mean of the turns' log-softmax over their valid cells,
    each brought back to the plan's own pixels (a normalised geometric mean
    of the distributions); the orientation and concentration are the
    unturned plan's (combining the turns' headings measured worse: sequence
    R@1m30deg 12.3 % against 13.9 with 4 turns). region "square": the whole
    input square turns, padding and all, as the service does
    (`--plan-turns`, engine/turns.rs); "plan": only the plan's letterboxed
    region, which stays at the top left. tokens: a per-plan cache of the
    turned plans' tokens."""
    if not turns or turns[0] != 0:
        raise ValueError(f"turns {turns}: the first must be 0, the plan as given")
    if region == "square":
        h = w = fs.valid.shape[0]
    else:
        h, w = int(fs.valid[:, 0].sum()), int(fs.valid[0].sum())
    n = images.shape[0]
    logps = []
    for k in turns:
        if k not in tokens:
            tokens[k] = model.floorplan_encoder(torch.from_numpy(turn_region(fs.plan, h, w, k).copy())[None])
        heat, orient, kappa = model.fusion(images, tokens[k].expand(n, -1, -1))
        if k == 0:
            heads = (orient, kappa)
        # each turn's normaliser is a constant shift of its logits: over the valid cells, as the
        # service's post-processing normalises the combined logits over them
        valid = turn_region(fs.valid, h, w, k)
        logit = torch.where(torch.from_numpy(valid), heat[:, 0], torch.tensor(-1e9))
        lp = torch.log_softmax(logit.flatten(1), dim=1).reshape(logit.shape).numpy()
        logps.append(unturn_region(lp, h, w, k, -1e9))
    heat = torch.from_numpy(np.mean(logps, axis=0)[:, None].astype(np.float32))
    return heat, *heads


@torch.no_grad()
def run(model, pool, cfg, rng: np.random.Generator, turns: tuple[int, ...] = (0,), region: str = "square") -> dict:
    """turns: the plan's quarter turns whose answers are combined
    (turned_heads, over `region`); (0,) is the model alone."""
    rows = []
    for fs in pool:
        plan_tok = model.floorplan_encoder(torch.from_numpy(fs.plan)[None])
        walks = fs.frames.shape[0]
        frames = frames_to_tensor(fs.frames, cfg.image.size, cfg.mean, cfg.std)  # [W, T, 3, S, S]
        w, t = frames.shape[:2]
        tok = model.image_encoder(frames.reshape(w * t, *frames.shape[2:])).reshape(w, t, -1, cfg.dim)
        agg = torch.cat([model.aggregator(tok[i:i + 1]) for i in range(w)])
        if tuple(turns) == (0,):
            single = model.fusion(tok[:, -1], plan_tok.expand(w, -1, -1))
            seq = model.fusion(agg, plan_tok.expand(w, -1, -1))
        else:
            turned = {0: plan_tok}
            single = turned_heads(model, fs, tok[:, -1], turns, turned, region)
            seq = turned_heads(model, fs, agg, turns, turned, region)
        valid = torch.from_numpy(fs.valid).flatten()
        h_px, w_px = fs.plan_image.shape[:2]
        for mode, (heat, orient, kappa) in (("single", single), ("sequence", seq)):
            logits = heat[:, 0].flatten(1).masked_fill(~valid, -1e9)
            prob = torch.softmax(logits, dim=1)
            peak = prob.argmax(dim=1)
            size = heat.shape[-1]
            for i in range(walks):
                pi, pj = divmod(int(peak[i]), size)
                gx, gy = fs.xy[i, -1] / fs.scale  # original plan px
                ex = (pj + 0.5) / fs.scale - gx
                ey = (pi + 0.5) / fs.scale - gy
                yaw = math.atan2(float(orient[i, 1]), float(orient[i, 0]))
                rows.append({
                    "mode": mode, "ambiguous": fs.ambiguous,
                    "err_m": math.hypot(ex, ey) / fs.ppm,
                    "yaw_err": float(yaw_diff_deg(yaw, fs.yaw[i, -1])),
                    "kappa": cfg.kappa_offset + cfg.kappa_scale * float(kappa[i, 0]),
                    "peak_p": float(prob[i, peak[i]]),
                    **spread(prob[i].reshape(size, size).numpy(), pi, pj, fs.ppm * fs.scale),
                })
                if mode == "single":
                    ux, uy = rng.uniform(0, w_px), rng.uniform(0, h_px)
                    uyaw = rng.uniform(-math.pi, math.pi)
                    for name, (bx, by, byaw) in (("uniform", (ux, uy, uyaw)), ("center", (w_px / 2, h_px / 2, 0.0))):
                        rows.append({"mode": name, "ambiguous": fs.ambiguous,
                                     "err_m": math.hypot(bx - gx, by - gy) / fs.ppm,
                                     "yaw_err": float(yaw_diff_deg(byaw, fs.yaw[i, -1]))})
    return summarize(rows)


def summarize(rows: list[dict]) -> dict:
    def sel(mode, amb=None):
        r = [x for x in rows if x["mode"] == mode and (amb is None or x["ambiguous"] == amb)]
        return r, np.array([x["err_m"] for x in r]), np.array([x["yaw_err"] for x in r])

    res: dict = {}
    for mode in ("single", "sequence"):
        r, e, y = sel(mode)
        res[mode] = metrics(e, y)
        _, ea, ya = sel(mode, True)
        res[mode + "_ambiguous"] = metrics(ea, ya)
        kappa = np.array([x["kappa"] for x in r])
        peak = np.array([x["peak_p"] for x in r])
        mass = np.array([x["peak_mass"] for x in r])
        r68 = np.array([x["radius_68_m"] for x in r])
        res[mode + "_confidence"] = {
            "spearman_kappa_vs_yaw_err": spearman(kappa, y),
            "spearman_peak_p_vs_xy_err": spearman(peak, e),
            "spearman_peak_mass_vs_xy_err": spearman(mass, e),
            "spearman_radius_68_vs_xy_err": spearman(r68, e),
            "by_peak_probability_decile": deciles(peak, e),
            "by_peak_mass_decile": deciles(mass, e),
            "by_kappa_decile": [d | {"median_yaw_deg": float(np.median(y[p]))}
                                for d, p in zip(deciles(kappa, e), np.array_split(np.argsort(kappa), 10))],
        }
    res["baselines"] = {name: metrics(*sel(name)[1:]) for name in ("uniform", "center")}
    return res


# Test floors of an evaluation. 600 x 6 walks = 3,600 frames resolve R@1m
# near 25 % to about +-0.7 points (one standard error); the first 150 floors
# alone (900 frames, the evaluation up to bundle 0.12.0, on which every
# earlier bundle was chosen) read 29.0 % for 0.12.0 where all 600 read 24.8.
TEST_FLOORS = 600


def write_into_manifest(bundle: Path, evaluation: dict) -> None:
    """The bundle's manifest.json with `evaluation` replaced, its other
    fields and their order kept (written atomically)."""
    path = bundle / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["evaluation"] = evaluation
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    tmp.replace(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="tiny", choices=sorted(configs.CONFIGS))
    ap.add_argument("--checkpoint", help="checkpoint (.pt); random weights if absent")
    ap.add_argument("--floors", type=int, default=TEST_FLOORS,
                    help="test floors (the first 150 are those every comparison up to bundle 0.12.0 used)")
    ap.add_argument("--walks", type=int, default=6, help="7-frame walks per test floor")
    ap.add_argument("--cache", default=".cache")
    ap.add_argument("--out", help="write the JSON here")
    ap.add_argument("--manifest", help="a bundle folder whose manifest.json gets this evaluation as its "
                                       "`evaluation` (nothing else in it changes)")
    ap.add_argument("--plan-turns", type=int, default=1, choices=(1, 2, 4),
                    help="test-time rotation: combine the answers against the plan turned by 0 and 180 deg (2) "
                         "or by every quarter turn (4), as the service's --plan-turns does; 1: the model alone")
    ap.add_argument("--turn-region", default="square", choices=("square", "plan"),
                    help="what turns: the whole input square (the service's way) or only the plan's region")
    ap.add_argument("--threads", type=int, default=0)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    model, _ = load_model(args.config, args.checkpoint, 0)
    cfg = model.cfg
    pool = load_or_build_pool("test", args.floors, cfg, args.walks, Path(args.cache) if args.cache else None)
    turns = {1: (0,), 2: (0, 2), 4: (0, 1, 2, 3)}[args.plan_turns]
    res = run(model, pool, cfg, np.random.default_rng(12345), turns, args.turn_region)
    res["plan_turns"] = {"turns": list(turns), "region": args.turn_region}
    res["test_floors"] = len(pool)
    res["ambiguous_floors"] = int(sum(fs.ambiguous for fs in pool))
    text = json.dumps(res, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.manifest:
        write_into_manifest(Path(args.manifest), res)
    for k in ("single", "sequence", "single_ambiguous", "sequence_ambiguous"):
        print(k, json.dumps(res[k]))
    for k, v in res["baselines"].items():
        print("baseline", k, json.dumps(v))
    for mode in ("single", "sequence"):
        c = res[mode + "_confidence"]
        print(f"confidence ({mode}): spearman with xy err: peak_p {c['spearman_peak_p_vs_xy_err']:.3f}, "
              f"peak mass within 2 m {c['spearman_peak_mass_vs_xy_err']:.3f}, "
              f"radius_68 {c['spearman_radius_68_vs_xy_err']:.3f}; kappa with yaw err "
              f"{c['spearman_kappa_vs_yaw_err']:.3f}")
        for name in ("by_peak_probability_decile", "by_peak_mass_decile"):
            print(f"  {name}: median m " + " ".join(f"{d['median_xy_m']:.2f}" for d in c[name])
                  + " | R@1m " + " ".join(f"{d['r_1m']:.2f}" for d in c[name]))


if __name__ == "__main__":
    main()
