"""tract (through floorloc's engine) against onnxruntime, stage by stage, on
the same ONNX files and the same thread count, in alternating rounds.

The tract side is `examples/engine_bench.rs`, a child process that loads the
bundle with floorloc's `TractEngine` and times a stage when told to; the
onnxruntime side runs here. Rounds alternate which runtime goes first, and
only one of them computes at any moment. Reported per stage: the median
milliseconds of each, the tract/onnxruntime ratio, the achieved GFLOP/s
(MatMul/Gemm/Conv FLOPs from scripts/onnx_flops.py) and its fraction of
this machine's fp32 peak, both the nominal one (cores x GHz x 64 flop/cycle:
two AVX-512 FMA units; 32 with AVX2) and a measured practical ceiling (a large numpy
matmul on as many threads).

    scripts/bench-engine.sh models/sloft-tiny
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import onnx_flops  # noqa: E402

STAGES = ["floorplan_encoder", "image_encoder", "sequence_summaries", "sequence_aggregator", "fusion"]


def cpu_ghz() -> float:
    """Nominal clock: the "@ x.xGHz" of the model name, else cpu MHz."""
    text = Path("/proc/cpuinfo").read_text()
    m = re.search(r"model name\s*:.*@\s*([\d.]+)GHz", text)
    if m:
        return float(m.group(1))
    m = re.search(r"cpu MHz\s*:\s*([\d.]+)", text)
    return float(m.group(1)) / 1000.0 if m else float("nan")


def flop_per_cycle() -> int:
    """fp32 flop per cycle and core: two FMA units of 16 lanes with AVX-512,
    of 8 with AVX2 (an AMD Zen 3, say)."""
    flags = re.search(r"^flags\s*:(.*)$", Path("/proc/cpuinfo").read_text(), re.M)
    return 64 if flags and " avx512f" in flags.group(1) else 32


_PEAK_CODE = """
import time, numpy as np
n = 3072
a = np.random.rand(n, n).astype(np.float32); b = np.random.rand(n, n).astype(np.float32)
c = np.empty((n, n), np.float32)
np.matmul(a, b, out=c)
best = 0.0
for _ in range(6):
    t = time.perf_counter(); np.matmul(a, b, out=c); dt = time.perf_counter() - t
    best = max(best, 2 * n ** 3 / dt / 1e9)
print(best)
"""


def measured_peak(threads: int) -> float:
    """Best GFLOP/s of a 3072^3 fp32 numpy (OpenBLAS) matmul on `threads` threads."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", _PEAK_CODE], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


class Tract:
    def __init__(self, binary: str, bundle: str):
        self.proc = subprocess.Popen([binary, bundle], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self.ready = json.loads(self._line())

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("engine_bench exited (see its stderr above)")
        return line

    def run(self, stage: str, reps: int) -> list[float]:
        self.proc.stdin.write(f"run {stage} {reps}\n")
        self.proc.stdin.flush()
        r = json.loads(self._line())
        if r.get("error"):
            raise RuntimeError(f"tract {stage}: {r['error']}")
        return r["ms"]

    def close(self) -> None:
        self.proc.stdin.write("quit\n")
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


class Ort:
    def __init__(self, bundle: Path, manifest: dict, threads: int, frames: int):
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        rng = np.random.default_rng(0)
        u = lambda *shape: rng.uniform(-1, 1, size=shape).astype(np.float32)  # noqa: E731
        c, sf, si = manifest["dim"], manifest["floorplan"]["size"], manifest["image"]["size"]
        kf, ki = manifest["floorplan"]["tokens"], manifest["image"]["tokens"]
        summaries = (manifest.get("sequence") or {}).get("summaries")
        feeds = {
            "floorplan_encoder": {"floorplan": u(1, 3, sf, sf)},
            "image_encoder": {"image": u(1, 3, si, si)},
            # with a sequence_summaries stage the aggregator reads every frame's summaries
            "sequence_summaries": {"frame_tokens": u(1, ki, c)},
            "sequence_aggregator": ({"frame_tokens": u(1, ki, c), "summaries": u(1, frames, summaries, c)}
                                    if summaries else {"frame_tokens": u(1, frames, ki, c)}),
            "fusion": {"image_tokens": u(1, ki, c), "floorplan_tokens": u(1, kf, c)},
        }
        self.sessions = {}
        self.feeds = {}
        for stage, info in manifest["stages"].items():
            if info is None or stage not in feeds:
                continue
            self.sessions[stage] = ort.InferenceSession(
                str(bundle / info["file"]), sess_options=opts, providers=["CPUExecutionProvider"]
            )
            self.feeds[stage] = feeds[stage]

    def run(self, stage: str, reps: int) -> list[float]:
        s, feed = self.sessions[stage], self.feeds[stage]
        out = []
        for _ in range(reps):
            t = time.perf_counter()
            s.run(None, feed)
            out.append((time.perf_counter() - t) * 1e3)
        return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle")
    p.add_argument("--tract-bin", default="target/release/examples/engine_bench")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--round-seconds", type=float, default=1.0, help="target time per runtime per stage per round")
    p.add_argument("--threads", type=int, default=1, help="threads of each runtime (floorloc's engine runs 1 per plan)")
    p.add_argument("--extra-ort-threads", type=int, default=2, help="also time onnxruntime on this many threads (0: no)")
    p.add_argument("--stages", default=",".join(STAGES))
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args()

    bundle = Path(args.bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    frames = int((manifest.get("sequence") or {}).get("max_frames") or 7)
    stages = [s for s in args.stages.split(",") if (manifest["stages"].get(s))]

    print(f"bundle {bundle} ({manifest.get('name')} {manifest.get('version')}), {args.threads} thread(s) each", flush=True)
    flops = {}
    for s in stages:
        r = onnx_flops.count(str(bundle / manifest["stages"][s]["file"]), {"batch": 1, "frames": frames})
        flops[s] = r["total"]
    ghz = cpu_ghz()
    fpc = flop_per_cycle()
    nominal = {t: t * ghz * fpc for t in {args.threads, 2}}
    practical = {t: measured_peak(t) for t in sorted({args.threads, 2})}
    print(f"peak fp32: nominal {ghz:.2f} GHz x {fpc} flop/cycle = {nominal[args.threads]:.0f} GFLOP/s on "
          f"{args.threads} core(s); measured numpy matmul {', '.join(f'{v:.0f} ({t} thr)' for t, v in practical.items())}",
          flush=True)

    t0 = time.perf_counter()
    tract = Tract(args.tract_bin, str(bundle))
    tract_load = time.perf_counter() - t0
    t0 = time.perf_counter()
    ort_main = Ort(bundle, manifest, args.threads, frames)
    ort_load = time.perf_counter() - t0
    ort_extra = Ort(bundle, manifest, args.extra_ort_threads, frames) if args.extra_ort_threads else None
    print(f"load: tract {tract_load:.1f} s (parse + optimise), onnxruntime {ort_load:.1f} s", flush=True)

    runners = {"tract": tract.run, "ort": ort_main.run}
    if ort_extra:
        runners[f"ort@{args.extra_ort_threads}"] = ort_extra.run
    # Warm up and size the rounds so each takes about --round-seconds.
    reps = {}
    for s in stages:
        one = max(min(statistics.median(run(s, 2)) for run in runners.values()), 1e-3)
        reps[s] = max(1, int(args.round_seconds * 1e3 / one))
    samples = {s: {k: [] for k in runners} for s in stages}
    names = list(runners)
    for r in range(args.rounds):
        order = names if r % 2 == 0 else names[::-1]
        for s in stages:
            for k in order:
                samples[s][k].extend(runners[k](s, reps[s]))
        print(f"round {r + 1}/{args.rounds} done", flush=True)
    tract.close()

    rows = []
    for s in stages:
        med = {k: statistics.median(v) for k, v in samples[s].items()}
        g = flops[s] / 1e9
        row = {
            "stage": s,
            "gflop": g,
            "samples": {k: len(v) for k, v in samples[s].items()},
            "median_ms": med,
            "tract_over_ort": med["tract"] / med["ort"],
            "gflops": {k: g / (m / 1e3) for k, m in med.items()},
        }
        rows.append(row)
    t = args.threads
    print()
    hdr = f"{'stage':<20} {'GFLOP':>7} {'tract ms':>10} {'ORT ms':>10} {'tract/ORT':>9} " \
          f"{'tract GF/s':>10} {'ORT GF/s':>9} {'tract %pk':>9} {'ORT %pk':>8}"
    if ort_extra:
        hdr += f" {'ORT@' + str(args.extra_ort_threads) + ' ms':>11}"
    print(hdr)
    for row in rows:
        m, gf = row["median_ms"], row["gflops"]
        line = (f"{row['stage']:<20} {row['gflop']:>7.2f} {m['tract']:>10.2f} {m['ort']:>10.2f} "
                f"{row['tract_over_ort']:>9.2f} {gf['tract']:>10.1f} {gf['ort']:>9.1f} "
                f"{100 * gf['tract'] / practical[t]:>8.1f}% {100 * gf['ort'] / practical[t]:>7.1f}%")
        if ort_extra:
            line += f" {m['ort@' + str(args.extra_ort_threads)]:>11.2f}"
        print(line)
    print(f"\n%pk = fraction of the measured {t}-thread numpy matmul ceiling ({practical[t]:.0f} GFLOP/s); "
          f"of the nominal {nominal[t]:.0f} GFLOP/s multiply by {practical[t] / nominal[t]:.2f}. "
          f"sequence_aggregator runs {frames} frames.")
    result = {
        "bundle": str(bundle),
        "model": f"{manifest.get('name')}@{manifest.get('version')}",
        "threads": t,
        "extra_ort_threads": args.extra_ort_threads,
        "rounds": args.rounds,
        "cpu_ghz_nominal": ghz,
        "peak_gflops_nominal": nominal,
        "peak_gflops_measured_numpy": practical,
        "load_s": {"tract": tract_load, "ort": ort_load},
        "stages": rows,
    }
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
