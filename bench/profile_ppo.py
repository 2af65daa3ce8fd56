"""Where a PPO round's time goes on the GPU: JAX's profiler over one chunk of Table 3 rounds,
each kernel's time put to the source region its `jax.named_scope` names (the rollout's policy,
env step, auto-reset; inside the step the controller, physics, contact geometry, reward and
observation; then the advantages and the update). Prints the card, the wall and GPU-busy time
per round, the time per region, and the costliest kernels.

    python bench/profile_ppo.py [--init policies/td3bc.npz] [--rounds 3]
                                [--num-envs 1000] [--trace-dir /tmp/ppo_trace] [--top 15]
                                [--process CPU] [--json FILE]

From a docking actor (`--init`) the envs spend their steps in contact, as in the fine-tune.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import trace_summary as ts  # beside this file

from dockjax import normalization
from dockjax.agents import ppo
from dockjax.sim import DockingEnv
from dockjax.training.config import freeze

# Innermost wins: a kernel of the physics inside the env step counts as physics.
SCOPES = ("rollout", "policy", "env_step", "auto_reset", "controller", "physics",
          "contact_geometry", "reward", "observation", "reward_hook", "advantages", "update")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--init", default="policies/td3bc.npz",
                    help="an exported policy to start from ('' for a fresh actor)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds in the profiled chunk")
    ap.add_argument("--num-envs", type=int, default=None, help="default Table 3's 1000")
    ap.add_argument("--steps-per-round", type=int, default=None, help="default Table 3's 40 000")
    ap.add_argument("--trace-dir", default="/tmp/ppo_trace")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--process", default=r"/device:GPU",
                    help="regex of the trace's process whose events are summed (CPU: /host:CPU)")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.rounds < 1:
        raise SystemExit(f"--rounds = {args.rounds}: at least 1")

    env = DockingEnv()
    cfg = ppo.default_config()
    total, n_envs = args.steps_per_round or cfg.steps_per_round, args.num_envs or cfg.num_envs
    if total % n_envs:
        raise SystemExit(f"--num-envs {n_envs} does not divide --steps-per-round {total}")
    cfg.num_envs, cfg.rollout_steps, cfg.steps_per_round = n_envs, total // n_envs, total
    ppo.validate(cfg)
    if args.init:
        state, norm = ppo.init_from_policy(args.init, cfg, env, jax.random.PRNGKey(0))
    else:
        norm = normalization.identity(env.observation_size, env.action_size)
        state = ppo.init(cfg, env, jax.random.PRNGKey(0))
    state = ppo.stack([state])  # one run: K = 1, as `ppo.train` runs it
    run = lambda s: ppo.train_chunk(cfg, env, norm, s, args.rounds)[0]  # noqa: E731
    state = jax.block_until_ready(run(state))  # compile, and warm up
    t0 = time.perf_counter()
    state = jax.block_until_ready(run(state))
    wall = time.perf_counter() - t0
    with jax.profiler.trace(args.trace_dir, create_perfetto_trace=True):
        state = jax.block_until_ready(run(state))

    n = int(args.rounds)
    hlo = ppo._train_chunk.lower(freeze(cfg), env, norm, state, jax.numpy.zeros((1,), jax.numpy.int32),
                                 n, jax.numpy.int32(n), None, None, None, None).compile().as_text()
    found, _ = ts.kernels(*ts.trace_events(args.trace_dir), args.process)
    summary = ts.summarise(found, args.rounds, args.top)
    scopes = ts.by_scope(found, ts.op_names(hlo), SCOPES)
    out = {"card": jax.devices()[0].device_kind, "init": args.init or None,
           "num_envs": int(cfg.num_envs), "rollout_steps": int(cfg.rollout_steps),
           "rounds": args.rounds, "wall_ms_per_round": 1e3 * wall / args.rounds,
           "busy_ms_per_round": summary["busy_us_per"] / 1e3,
           "kernels_per_round": summary["kernels_per"],
           "ms_per_round_by_scope": {k: v / 1e3 / args.rounds for k, v in
                                     sorted(scopes.items(), key=lambda kv: -kv[1])},
           "top": summary["top"]}

    steps = cfg.num_envs * cfg.rollout_steps
    print(f"\nPPO round of {cfg.num_envs} envs x {cfg.rollout_steps} steps from "
          f"{args.init or 'a fresh actor'}, on {out['card']}\n")
    print("| wall per round | GPU busy per round | busy share | kernels per round "
          "| 34 M steps at this rate |")
    print("|---:|---:|---:|---:|---:|")
    print(f"| {out['wall_ms_per_round']:.1f} ms | {out['busy_ms_per_round']:.1f} ms | "
          f"{out['busy_ms_per_round'] / out['wall_ms_per_round']:.0%} | {out['kernels_per_round']:,.0f} | "
          f"{34e6 / steps * out['wall_ms_per_round'] / 1e3:.0f} s |")
    busy = sum(out["ms_per_round_by_scope"].values())
    print("\n| region (innermost named scope) | ms per round | share of kernel time |")
    print("|---|---:|---:|")
    for k, v in out["ms_per_round_by_scope"].items():
        print(f"| {k} | {v:.2f} | {v / busy:.1%} |")
    ts.print_kernels(out["top"], "round", "ms", 1e-3)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
