"""The C engine's flights as the report's sim-to-sim check flies them (`sim2sim.fly_onnx`):
one exported policy from the noisy evaluation's starts, in one process and split over worker
processes, with a check that every episode ends alike either way.

    python bench/host_flights.py [--policy policies/td3bc_ppo.npz] [--episodes 1000] [--workers 1,N]
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import numpy as np

from dockjax import export, sim2sim
from dockjax.sim import host


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="policies/td3bc_ppo.npz")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--workers", default=f"1,{os.cpu_count() or 1}", help="comma-separated counts")
    ap.add_argument("--seed", type=int, default=1000)
    args = ap.parse_args()
    counts = [int(w) for w in args.workers.split(",")]
    config = host.make_config()
    with tempfile.TemporaryDirectory() as folder:
        onnx = export.export(args.policy, "onnx", os.path.join(folder, "policy.onnx"))[-1]
        rows, first = [], None
        for w in counts:
            t0 = time.perf_counter()
            out = sim2sim.host_run(onnx, config, args.episodes, args.seed, 1.0, None, workers=w)
            seconds = time.perf_counter() - t0
            first = first or out
            same = all(np.array_equal(out[k], first[k]) for k in first)
            rows.append((w, seconds, out["success"].mean(), out["steps"].mean(), same))
    print(f"\nhost: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{args.policy}, {args.episodes} noisy episodes (seed {args.seed})")
    print("| workers | seconds | episodes/s | success | mean steps | same episodes as the first row |")
    print("|---:|---:|---:|---:|---:|---|")
    for w, s, succ, steps, same in rows:
        print(f"| {w} | {s:.1f} | {args.episodes / s:.1f} | {succ:.1%} | {steps:.1f} | {same} |")


if __name__ == "__main__":
    main()
