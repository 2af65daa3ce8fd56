"""Where an offline update's time goes on the GPU: JAX's profiler over one training chunk,
summarised per kernel. Prints the card, the wall time per update, the time the GPU spent in
kernels per update (its busy share: a low share means the host's launching, not the kernels,
bounds the rate), and the kernels that take the most of it.

    python bench/profile_offline.py [--algo td3bc|iql|bc] [--updates 2000] [--size 10000000]
                                    [--trace-dir /tmp/offline_trace] [--top 25] [--json FILE]

The perfetto trace stays in --trace-dir for a closer look (ui.perfetto.dev opens it).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import trace_summary as ts  # beside this file, as is bench/offline.py
from offline import MODULES, make_config, parse_overrides, synthetic

from dockjax.agents import offline_train as ot


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algo", default="td3bc", choices=sorted(MODULES))
    ap.add_argument("--updates", type=int, default=2000, help="updates in the profiled chunk")
    ap.add_argument("--size", type=int, default=10_000_000, help="transitions on the device")
    ap.add_argument("--trace-dir", default="/tmp/offline_trace")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--process", default=r"/device:GPU",
                    help="regex of the trace's process whose events are summed (CPU: /host:CPU)")
    ap.add_argument("--set", default="", help="config overrides, e.g. matmul_precision=float32")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.updates < 2 or args.updates % 2:
        raise SystemExit(f"--updates = {args.updates}: an even number >= 2 (TD3BC's blocks)")

    mod = MODULES[args.algo]
    config = make_config(args.algo, None, parse_overrides(args.set))
    tr = ot.fit_to_learner(config, synthetic(args.size))  # the table as the learner trains on it
    low, high = ot.action_range(tr.actions)
    state = mod.init(config, jax.random.PRNGKey(0), tr.obs_dim, tr.act_dim, None, low, high)
    # The chunk's program, compiled once: it runs below, and its text maps each kernel the
    # profile shows to the source it computes.
    program = ot.compile_chunk(args.algo, config, tr.obs_dim, tr.act_dim, tr.size, args.updates)
    ops = ts.op_names(program.as_text())
    run = lambda s: program(s, tr)  # noqa: E731
    state, _ = run(state)  # compile, and warm up
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state, _ = run(state)
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    with jax.profiler.trace(args.trace_dir, create_perfetto_trace=True):
        state, _ = run(state)
        jax.block_until_ready(state)
    found, lines = ts.kernels(*ts.trace_events(args.trace_dir), args.process)
    summary = ts.summarise(found, args.updates, args.top)
    out = {"algo": args.algo, "set": args.set or "-", "batch": int(config.batch_size),
           "updates": args.updates, "card": jax.devices()[0].device_kind,
           "wall_us_per_update": 1e6 * wall / args.updates,
           "busy_us_per_update": summary["busy_us_per"],
           "kernels_per_update": summary["kernels_per"],
           "events_per_update_by_line": {k: v / args.updates for k, v in lines.items()},
           "top": summary["top"]}

    print(f"\n{args.algo} ({out['set']}), batch {out['batch']}, {args.updates} updates a chunk, "
          f"on {out['card']}")
    print(f"(events per update by trace line: {out['events_per_update_by_line']})\n")
    print("| wall per update | GPU busy per update | busy share | kernels per update |")
    print("|---:|---:|---:|---:|")
    print(f"| {out['wall_us_per_update']:.1f} us | {out['busy_us_per_update']:.1f} us | "
          f"{out['busy_us_per_update'] / out['wall_us_per_update']:.0%} | {out['kernels_per_update']:.1f} |")
    for row in out["top"]:
        row["source"] = ts.source(row["kernel"], ops)
    ts.print_kernels(out["top"], "update")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
