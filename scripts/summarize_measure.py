"""Prints the issue-4 figures from the JSON files scripts/measure-service.sh wrote."""

import json
import statistics
import sys
from pathlib import Path

d = Path(sys.argv[1])
load = lambda n: json.loads((d / f"{n}.json").read_text())  # noqa: E731


def line(name: str, r: dict) -> str:
    lat = r.get("latency_ms") or {}
    st = (r.get("server_timings") or {}).get("mean_ms") or {}
    out = (r.get("server_timings") or {}).get("outside_server_ms", float("nan"))
    return (f"{name:<16} n={r['count']:<5} ok/s={r['ok_rate']:7.1f}  p50={lat.get('p50', 0):6.2f} "
            f"p90={lat.get('p90', 0):6.2f} p99={lat.get('p99', 0):6.2f} max={lat.get('max', 0):7.2f} ms  "
            f"server: decode {st.get('decode', 0):.2f} queue {st.get('queue', 0):.2f} encode {st.get('encode', 0):.2f} "
            f"aggregate {st.get('aggregate', 0):.2f} fuse {st.get('fuse', 0):.2f} post {st.get('postprocess', 0):.2f} "
            f"total {st.get('total', 0):.2f}, outside {out:.2f}  codes {r['status_codes']}")


for name in ["unary_c1", "stream_c1", "sequence_c1", "unary_c4", "overload", "unary_c1_after"]:
    print(line(name, load(name)))
single, seq = load("stream_c1"), load("sequence_c1")
for name, r in [("stream", single), ("sequence", seq)]:
    st = r["server_timings"]["mean_ms"]
    model = st.get("encode", 0) + st.get("aggregate", 0) + st.get("fuse", 0)
    mean = r["latency_ms"]["mean"]
    print(f"service overhead, {name} concurrency 1: {mean - model:.3f} of {mean:.3f} ms mean latency = "
          f"{100 * (mean - model) / mean:.1f} % (everything but the model stages; frames "
          f"{r.get('frame_format', 'encoded')}, {r.get('frame_bytes', 0):.0f} bytes)")
print(f"sequence / single p50: {seq['latency_ms']['p50'] / single['latency_ms']['p50']:.2f}")
pairs = sorted(load(f"pair_sequence_{i}")["latency_ms"]["p50"] / load(f"pair_stream_{i}")["latency_ms"]["p50"]
               for i in range(1, 6)
               if (d / f"pair_stream_{i}.json").exists() and (d / f"pair_sequence_{i}.json").exists())
if pairs:
    print(f"sequence / single p50, {len(pairs)} alternating pairs of 60 frames: median {statistics.median(pairs):.2f} "
          f"(range {pairs[0]:.2f}-{pairs[-1]:.2f})")
ov, rss = load("overload"), load("rss")
err = ov.get("error_latency_ms") or {}
print(f"overload at {rss['overload_rate']} req/s offered: refusals p50 {err.get('p50', 0):.2f} ms, "
      f"p99 {err.get('p99', 0):.2f} ms; OK p99 {ov['latency_ms']['p99']:.2f} ms vs unloaded p99 "
      f"{load('unary_c1')['latency_ms']['p99']:.2f} ms; client skipped {ov['client_skipped']}")
print(f"RSS KiB: {rss['rss_kib']}")
put = load("put")
print(f"PutFloorplan (cold encode): {put.get('floorplan_put_ms')}")
