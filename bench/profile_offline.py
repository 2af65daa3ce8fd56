"""Where an offline update's time goes on the GPU: JAX's profiler over one training chunk,
summarised per kernel. Prints the card, the wall time per update, the time the GPU spent in
kernels per update (its busy share: a low share means the host's launching, not the kernels,
bounds the rate), and the kernels that take the most of it.

    python bench/profile_offline.py [--algo td3bc] [--updates 2000] [--size 10000000]
                                    [--trace-dir /tmp/offline_trace] [--top 25] [--json FILE]

The perfetto trace stays in --trace-dir for a closer look (ui.perfetto.dev opens it).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import time

import jax
from offline import MODULES, make_config, parse_overrides, synthetic  # bench/offline.py, beside this file

from dockjax.agents import offline_train as ot


def _trace_events(trace_dir: str) -> tuple[list[dict], dict[int, str]]:
    paths = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not paths:
        raise SystemExit(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1]) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    return events, names


def _busy(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals (kernels on several streams overlap)."""
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if s > end:
            total, end = total + (e - s), e
        elif e > end:
            total, end = total + (e - end), e
    return total


def summarise(events, names, updates: int, top: int, process: str = r"/device:GPU") -> dict:
    gpu_pids = {p for p, n in names.items() if re.search(process, n)}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in gpu_pids and "dur" in e]
    if not kernels:
        raise SystemExit(f"no events of a process matching {process!r} in the trace; "
                         f"processes: {sorted(set(names.values()))}")
    # The profiler's device lines repeat kernels at several levels (XLA ops, then the CUDA
    # kernels under them): keep the lowest level, the line (tid) with the most events.
    per_line = collections.Counter((e["pid"], e["tid"]) for e in kernels)
    line = per_line.most_common(1)[0][0]
    lines = {f"{names.get(p, p)} / {t}": n / updates for (p, t), n in per_line.most_common(6)}
    kernels = [e for e in kernels if (e["pid"], e["tid"]) == line]
    start = min(e["ts"] for e in kernels)
    end = max(e["ts"] + e["dur"] for e in kernels)
    busy = _busy([(e["ts"], e["ts"] + e["dur"]) for e in kernels])
    by_name = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        by_name[e["name"]][0] += 1
        by_name[e["name"]][1] += e["dur"]
    rows = sorted(by_name.items(), key=lambda kv: -kv[1][1])
    return {
        "line": f"{names.get(line[0], line[0])} / {line[1]}",
        "events_per_update_by_line": lines,
        "span_us_per_update": (end - start) / updates,
        "busy_us_per_update": busy / updates,
        "kernels_per_update": len(kernels) / updates,
        "top": [{"kernel": k, "per_update": c / updates, "us_per_update": d / updates,
                 "share": d / busy} for k, (c, d) in rows[:top]],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", default="td3bc", choices=sorted(MODULES))
    ap.add_argument("--updates", type=int, default=2000, help="updates in the profiled chunk")
    ap.add_argument("--size", type=int, default=10_000_000, help="transitions on the device")
    ap.add_argument("--trace-dir", default="/tmp/offline_trace")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--process", default=r"/device:GPU",
                    help="regex of the trace's process whose events are summed (CPU: /host:CPU)")
    ap.add_argument("--set", default="", help="config overrides, e.g. flat_params=true")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.updates < 2 or args.updates % 2:
        raise SystemExit(f"--updates = {args.updates}: an even number >= 2 (TD3BC's blocks)")

    mod = MODULES[args.algo]
    config = make_config(args.algo, None, parse_overrides(args.set))
    tr = synthetic(args.size)
    low, high = ot.action_range(tr.actions)
    state = mod.init(config, jax.random.PRNGKey(0), tr.obs_dim, tr.act_dim, None, low, high)
    run = lambda s: ot.train_chunk(mod.update, config, s, tr, args.updates)  # noqa: E731
    state, _ = run(state)  # compile, and warm up
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state, _ = run(state)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    with jax.profiler.trace(args.trace_dir, create_perfetto_trace=True):
        state, _ = run(state)
        jax.block_until_ready(state)
    out = summarise(*_trace_events(args.trace_dir), args.updates, args.top, args.process)
    out.update(algo=args.algo, batch=int(config.batch_size), updates=args.updates,
               card=jax.devices()[0].device_kind, wall_us_per_update=1e6 * wall / args.updates)

    out["set"] = args.set or "-"
    print(f"\n{args.algo} ({out['set']}), batch {out['batch']}, {args.updates} updates a chunk, "
          f"on {out['card']}")
    print(f"(kernels from the trace line {out['line']}; events per update by line: "
          f"{out['events_per_update_by_line']})\n")
    print("| wall per update | GPU busy per update | busy share | kernels per update |")
    print("|---:|---:|---:|---:|")
    print(f"| {out['wall_us_per_update']:.1f} us | {out['busy_us_per_update']:.1f} us | "
          f"{out['busy_us_per_update'] / out['wall_us_per_update']:.0%} | {out['kernels_per_update']:.1f} |")
    print("\n| kernel | per update | us per update | share of busy |")
    print("|---|---:|---:|---:|")
    for r in out["top"]:
        print(f"| `{r['kernel'][:70]}` | {r['per_update']:.2f} | {r['us_per_update']:.2f} "
              f"| {r['share']:.1%} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
