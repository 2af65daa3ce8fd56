"""Evaluation speed: policies evaluated as the pipeline's evaluate stage runs them
(`evaluate.sweep_policies`: the actors of one architecture side by side in one call), with
the pipeline's conditions (noise off and on) or a named suite's (`--suite robust`: the
robustness suite's ten), timed with the compile and, unless `--reps 1`, compiled.

    python bench/evaluate.py [--episodes 1000] [--policies a.npz,b.npz,...] [--suite robust]
                             [--env FIELD=VALUE,...]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

from dockjax import evaluate, policy
from dockjax.sim import DockingEnv, parse_overrides
from dockjax.sim import config as env_config

DEFAULT = "policies/td3bc.npz,policies/td3bc_ppo.npz"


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
    ap.add_argument("--suite", default=None, choices=sorted(evaluate.SUITES),
                    help="a named suite's conditions instead of noise off and on")
    ap.add_argument("--reps", type=int, default=2, choices=(1, 2),
                    help="1: the call with its compile only; 2: then the compiled call too")
    ap.add_argument("--env", default="", help="env config overrides, e.g. thrust_estimation_rate=20")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = env_config.default_config()
    try:
        cfg.update(parse_overrides(args.env))
        env_config.validate(cfg)
    except ValueError as e:
        ap.error(f"--env={args.env}: {e}")
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    env = DockingEnv(cfg)
    actors = {os.path.basename(p): policy.load_policy(p, obs_dim=env.observation_size,
                                                      act_dim=env.action_size)[:2]
              for p in args.policies.split(",")}
    if args.suite:
        named = evaluate.suite_conditions(env, args.suite)
    else:
        named = [("noise off", evaluate.condition(0.0)), ("noise on", evaluate.condition(1.0))]
    labels, conds = [n for n, _ in named], [c for _, c in named]
    kw = dict(episodes=args.episodes, seed=1000, num_steps=args.num_steps)
    first_s, results = _timed(env, actors, conds, **kw)
    compiled_s = _timed(env, actors, conds, **kw)[0] if args.reps == 2 else None
    row = {"card": card, "env": args.env, "policies": len(actors), "episodes": args.episodes,
           "seconds_with_compile": first_s, "seconds_compiled": compiled_s,
           "success": {n: [r["success_rate"] for r in res] for n, res in results.items()}}
    print(row)
    print(f"\ncard: {card}; {len(actors)} policies x {len(conds)} conditions x {args.episodes} "
          "episodes\n")
    print("| seconds, compile included | seconds, compiled |")
    print("|---:|---:|")
    print(f"| {first_s:.1f} | {'-' if compiled_s is None else f'{compiled_s:.1f}'} |\n")
    print("| policy | " + " | ".join(labels) + " |")
    print("|---|" + "---:|" * len(labels))
    for name, rows in results.items():
        print(f"| {name} | " + " | ".join(f"{r['success_rate']:.1%}" for r in rows) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=2)


if __name__ == "__main__":
    main()
