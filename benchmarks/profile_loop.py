"""Where one training-loop iteration spends its time: a `jax.profiler` trace of one timed
chunk, summarised per device kernel (GPU) or per XLA op (CPU).

    python -m benchmarks.profile_loop --env dc_motor --config paper --curriculum pcl --runs 1
    python -m benchmarks.profile_loop ... --trace-dir /tmp/trace   # keep the raw trace

Prints wall time per iteration, device-busy time per iteration, kernel launches per
iteration and the costliest kernels; `--trace-dir` keeps the Perfetto trace
(`perfetto_trace.json.gz`) for a closer look in ui.perfetto.dev.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import math
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.measure import SAC_SETTINGS, loop_program


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="dc_motor")
    parser.add_argument("--config", default="paper", choices=list(SAC_SETTINGS))
    parser.add_argument("--curriculum", default="pcl", choices=["uniform", "pcl"])
    parser.add_argument("--agent", default="sac", help="a registered agent (sac, td3)")
    parser.add_argument("--runs", type=int, default=1)
    parser.add_argument("--steps", type=int, default=2800, help="env steps per run traced")
    parser.add_argument("--top", type=int, default=25, help="kernels listed")
    parser.add_argument("--trace-dir", type=Path, help="keep the trace here")
    return parser.parse_args()


def kernel_table(trace_file: Path) -> tuple[collections.Counter, collections.Counter, float]:
    """Per-name total microseconds and counts of the device events of a Perfetto trace,
    and the device-busy microseconds (union of the events' intervals)."""
    with gzip.open(trace_file, "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    process = {e["pid"]: e["args"]["name"] for e in events
               if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {pid for pid, name in process.items()
                   if "/device:" in name and "CPU" not in name.upper()}
    if not device_pids:  # a CPU run: XLA's host ops are what there is
        device_pids = {pid for pid, name in process.items() if "host" in name.lower()}
    total, count = collections.Counter(), collections.Counter()
    intervals = []
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in device_pids:
            total[e["name"]] += e.get("dur", 0.0)
            count[e["name"]] += 1
            intervals.append((e["ts"], e["ts"] + e.get("dur", 0.0)))
    busy, end = 0.0, -math.inf
    for start, stop in sorted(intervals):
        if stop > end:
            busy += stop - max(start, end)
            end = stop
    return total, count, busy


def main() -> None:
    args = parse_args()
    program = loop_program(args.env, args.curriculum, args.config, args.runs,
                           args.steps * args.runs, agent=args.agent)
    state = program.warm()
    iterations = program.iterations
    t0 = time.perf_counter()
    state, _ = program.step(state)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    trace_dir = args.trace_dir or Path(tempfile.mkdtemp())
    with jax.profiler.trace(str(trace_dir), create_perfetto_trace=True):
        state, _ = program.step(state)
        jax.block_until_ready(state)
    trace_file = next(trace_dir.rglob("perfetto_trace.json.gz"))
    total, count, busy = kernel_table(trace_file)
    print(f"{args.env} {args.config} {args.curriculum}, {args.runs} runs, "
          f"{jax.devices()[0].device_kind}: {iterations} iterations")
    print(f"wall per iteration (untraced): {1e6 * wall / iterations:.1f} us; "
          f"device busy per iteration: {busy / iterations:.1f} us; "
          f"kernels per iteration: {sum(count.values()) / iterations:.1f}")
    print("| kernel | us per iteration | launches per iteration | share of busy |")
    print("| --- | --- | --- | --- |")
    for name, us in total.most_common(args.top):
        print(f"| {name[:90]} | {us / iterations:.2f} | {count[name] / iterations:.2f} "
              f"| {us / max(busy, 1e-9):.3f} |")
    print(f"trace: {trace_file}")


if __name__ == "__main__":
    main()
