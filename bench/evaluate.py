"""Evaluation speed: several policies one after another (`evaluate.sweep` each) against side by
side in one call (`evaluate.sweep_actors`, as the pipeline's evaluate stage runs them), with the
pipeline's conditions (noise off and on) and episode count. Both orders see the same episodes, so
the table also checks that they agree.

    python bench/evaluate.py [--episodes 1000] [--policies a.npz,b.npz,...]
"""

from __future__ import annotations

import argparse
import json
import time

import jax

from dockjax import evaluate
from dockjax.agents import policy_io
from dockjax.sim import DockingEnv

DEFAULT = "policies/td3bc.npz,policies/td3bc_ppo.npz"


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
    paths = args.policies.split(",")
    actors = [policy_io.load_policy(p, obs_dim=env.observation_size, act_dim=env.action_size)[:2]
              for p in paths]
    conds = [evaluate.condition(0.0), evaluate.condition(1.0)]
    # An untimed first policy warms what every call shares (the env's constants, the backend).
    kw = dict(episodes=args.episodes, seed=1000, num_steps=args.num_steps)
    t0 = time.perf_counter()
    evaluate.sweep(env, evaluate.actor_spec(*actors[0]), conds, **kw)
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    alone = [evaluate.sweep(env, evaluate.actor_spec(*a), conds, **kw) for a in actors]
    alone_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    together = evaluate.sweep_actors(env, actors, conds, **kw)
    first_together = time.perf_counter() - t0
    t0 = time.perf_counter()
    together = evaluate.sweep_actors(env, actors, conds, **kw)
    together_s = time.perf_counter() - t0
    agree = alone == together
    row = {"card": card, "policies": len(actors), "episodes": args.episodes,
           "alone_s": alone_s, "together_s": together_s, "warm_up_s": warm_s,
           "first_together_s": first_together, "same_results": agree,
           # Per policy and condition (off, on): (success rate, mean steps) each way. A GPU run
           # is not bit-repeatable, so "alone" and "together" may differ by a few episodes.
           "alone": [[(r["success_rate"], r["mean_steps"]) for r in a] for a in alone],
           "together": [[(r["success_rate"], r["mean_steps"]) for r in a] for a in together]}
    print(row)
    print(f"\ncard: {card}; {len(actors)} policies x 2 conditions x {args.episodes} episodes\n")
    # `sweep` builds its jitted program per call, so each policy alone pays a compile (or a
    # persistent-cache hit), as in the pipeline; the side-by-side call is timed both ways.
    print("| order | seconds, compile included | seconds, compiled |")
    print("|---|---:|---:|")
    print(f"| one after another | {alone_s:.1f} | |")
    print(f"| side by side | {first_together:.1f} | {together_s:.1f} |")
    print(f"\nsame results either way: {agree}\n")
    print("| policy | noise on, alone | on, side by side | noise off, alone | off, side by side |")
    print("|---|---:|---:|---:|---:|")
    for p, a, t in zip(paths, alone, together, strict=True):
        print(f"| {p} | {a[1]['success_rate']:.1%} | {t[1]['success_rate']:.1%} | "
              f"{a[0]['success_rate']:.1%} | {t[0]['success_rate']:.1%} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(row, f, indent=2)


if __name__ == "__main__":
    main()
