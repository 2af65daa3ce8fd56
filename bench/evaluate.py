"""Evaluation speed: policies evaluated as the pipeline's evaluate stage runs them
(`evaluate.sweep_policies`: the actors of one architecture side by side in one call), with
the pipeline's conditions (noise off and on) and episode count, timed with the compile and
compiled.

    python bench/evaluate.py [--episodes 1000] [--policies a.npz,b.npz,...]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

from dockjax import evaluate, policy
from dockjax.sim import DockingEnv

DEFAULT = ("policies/td3bc_a025_cpu_64ep.npz,policies/td3bc_a025_ppo_h100_842r.npz,"
           "policies/ppo_scratch_h200_842r.npz,policies/ppo_curriculum_h200_842r.npz")


def _timed(env, actors, conds, **kw) -> tuple[float, dict]:
    t0 = time.perf_counter()
    results = {}
    for done in evaluate.sweep_policies(env, actors, conds, **kw):
        results.update(done)
    return time.perf_counter() - t0, results


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=1000, help="per policy and condition")
    ap.add_argument("--policies", default=DEFAULT, help="comma-separated policy files")
    ap.add_argument("--num-steps", type=int, default=None, help="default: the env's max_steps")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    env = DockingEnv()
    actors = {os.path.basename(p): policy.load_policy(p, obs_dim=env.observation_size,
                                                      act_dim=env.action_size)[:2]
              for p in args.policies.split(",")}
    conds = [evaluate.condition(0.0), evaluate.condition(1.0)]
    kw = dict(episodes=args.episodes, seed=1000, num_steps=args.num_steps)
    first_s, _ = _timed(env, actors, conds, **kw)
    compiled_s, results = _timed(env, actors, conds, **kw)
    row = {"card": card, "policies": len(actors), "episodes": args.episodes,
           "seconds_with_compile": first_s, "seconds_compiled": compiled_s,
           "success": {n: [r["success_rate"] for r in res] for n, res in results.items()}}
    print(row)
    print(f"\ncard: {card}; {len(actors)} policies x 2 conditions x {args.episodes} episodes\n")
    print("| seconds, compile included | seconds, compiled |")
    print("|---:|---:|")
    print(f"| {first_s:.1f} | {compiled_s:.1f} |\n")
    print("| policy | noise off | noise on |")
    print("|---|---:|---:|")
    for name, (off, on) in results.items():
        print(f"| {name} | {off['success_rate']:.1%} | {on['success_rate']:.1%} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=2)


if __name__ == "__main__":
    main()
