"""End-to-end PPO speed: Table 3's rounds (40 000 steps of rollout, then 16 epochs x 4
minibatches of updates) as one jitted scan, and the projected wall time of the paper's 34 M-step
budget (842 rounds). The KL early stop is switched off so every round does all its epochs
(`--kl` keeps Table 3's). `--num-envs` splits the round's steps over that many envs (1000 x 40 is
the config's default; more envs keep the GPU fuller, fewer steps each lean more on the critic).

The actor starts fresh unless `--init POLICY` gives an exported one. That matters for speed: a
fresh actor's envs rarely reach the contact-rich docking phase, where MJX's solver costs most,
while a docking actor's spend most of their steps there. (On one H100 the fine-tune from the
TD3BC actor ran 222,000 env-steps/s, against 412,583 in this bench from a fresh actor.)

    python bench/ppo.py [--rounds 10] [--reps 2] [--num-envs 1000,8000] [--steps-per-round 40000]
                        [--init policies/td3bc.npz] [--kl] [--phases] [--group K]

`--phases` also times a round's two halves apart, each as its own jitted scan of `--rounds`: the
rollout (`ppo.collect`: actor, MJX steps, auto-reset) and the learning (`ppo.make_batch` and
`ppo.update` on one fixed rollout), and the rollout once more without auto-reset (ended envs
freeze, as in evaluation), which prices the reset. Their sum against the whole round says what
fusing them costs or saves; the rollout's share says whether the simulator or the updates bound
the 34 M budget.
`--group K` times K copies of the run side by side in one vmapped program, as the pipeline trains
the fine-tune and its warm-up ablation (`ppo.train` with two runs).
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import ml_collections

from dockjax import normalization, rollout
from dockjax.agents import ppo
from dockjax.agents import ppo_update as pu
from dockjax.sim import DockingEnv, parse_overrides
from dockjax.training.config import freeze


def _timed(fn, carry, reps: int) -> float:
    """Seconds per call of `fn(carry) -> carry` after one compiling call."""
    carry = jax.block_until_ready(fn(carry))
    t0 = time.perf_counter()
    for _ in range(reps):
        carry = fn(carry)
    jax.block_until_ready(carry)
    return (time.perf_counter() - t0) / reps


def time_phases(cfg, env, norm, state, rounds: int, reps: int) -> dict:
    """Seconds per round of the rollout alone and of the learning alone (see the docstring)."""
    cfg = freeze(cfg)

    @jax.jit
    def collect_scan(s):
        return jax.lax.scan(lambda s, _: (ppo.collect(cfg, env, norm, s)[0], None), s, None,
                            length=rounds)[0]

    # The same rollout without auto-reset (ended envs freeze, as in evaluation): against
    # `collect`, what resetting ended envs every step costs.
    policy = ppo.make_policy()

    @jax.jit
    def frozen_scan(s):
        def body(s, _):
            k, rng = jax.random.split(s.rng)
            final, carry, _ = rollout.rollout(env, policy, (s.actor_params, s.log_std, norm),
                                              s.carry, s.env_state, k, cfg.rollout_steps)
            return s.replace(env_state=final, carry=carry, rng=rng), None
        return jax.lax.scan(body, s, None, length=rounds)[0]

    _, traj = jax.jit(lambda s: ppo.collect(cfg, env, norm, s))(state)

    @jax.jit
    def update_scan(s):
        def body(s, _):
            batch, _ = ppo.make_batch(cfg, norm, s, traj)
            rng, k = jax.random.split(s.rng)
            s, _ = pu.update(cfg, s.replace(rng=rng), batch, k, jnp.asarray(True))
            return s, None
        return jax.lax.scan(body, s, None, length=rounds)[0]

    return {"collect_s": _timed(collect_scan, state, reps) / rounds,
            "frozen_rollout_s": _timed(frozen_scan, state, reps) / rounds,
            "update_s": _timed(update_scan, state, reps) / rounds}


def time_group(cfg, env, norm, state, k: int, rounds: int, reps: int) -> dict:
    """Seconds per round of `k` copies of the run side by side (`ppo.train`'s chunk)."""
    chunk = lambda s: ppo.train_chunk(cfg, env, norm, s, rounds)[0]  # noqa: E731
    stacked = ppo.stack([state] * k)
    return {"group": k, "group_round_s": _timed(chunk, stacked, reps) / rounds}


def _print_tables(args, rows: list[dict], card: str, overrides: dict, ppo_overrides: dict) -> None:
    start = f"actor from {args.init}" if args.init else "a fresh actor"
    epochs = "Table 3's KL early stop" if args.kl else "all 16 epochs every round"
    env_note = (f", env {args.env}" if overrides else "") + (f", ppo {args.set}" if ppo_overrides else "")
    print(f"\ncard: {card}; {args.rounds} rounds per scan, {epochs}, {start}{env_note}\n")
    print("| envs x steps | env-steps/s (rollout + updates) | s per round | 34 M steps | first chunk |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['num_envs']} x {r['rollout_steps']} | {r['env_steps_per_s']:,.0f} | "
              f"{r['round_s']:.3f} | {r['budget_34m_s']:.0f} s | {r['first_chunk_s']:.0f} s |")
    if args.phases:
        print("\n| envs x steps | round | rollout | rollout, no auto-reset | updates | rollout share |")
        print("|---|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['num_envs']} x {r['rollout_steps']} | {1e3 * r['round_s']:.1f} ms | "
                  f"{1e3 * r['collect_s']:.1f} ms | {1e3 * r['frozen_rollout_s']:.1f} ms | "
                  f"{1e3 * r['update_s']:.1f} ms | "
                  f"{r['collect_s'] / (r['collect_s'] + r['update_s']):.0%} |")
    if args.group > 1:
        print(f"\n| envs x steps | {args.group} runs side by side: s per round | vs one run | "
              f"{args.group} x 34 M steps |")
        print("|---|---:|---:|---:|")
        for r in rows:
            print(f"| {r['num_envs']} x {r['rollout_steps']} | {r['group_round_s']:.3f} | "
                  f"{r['group_round_s'] / r['round_s']:.2f}x | "
                  f"{34e6 / r['steps_per_round'] * r['group_round_s']:.0f} s |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=10, help="rounds per timed jitted scan")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--num-envs", default="1000", help="comma-separated env counts")
    ap.add_argument("--steps-per-round", type=int, default=None,
                    help="default Table 3's 40 000; must be a multiple of each env count")
    ap.add_argument("--init", default=None, help="an exported policy to start the actor from")
    ap.add_argument("--kl", action="store_true", help="keep Table 3's KL early stop")
    ap.add_argument("--phases", action="store_true", help="also time rollout and updates apart")
    ap.add_argument("--group", type=int, default=1,
                    help="also time this many runs side by side (ppo.train's program)")
    ap.add_argument("--env", default="",
                    help="env config overrides, e.g. solver_ls_iterations=3 (physics levers)")
    ap.add_argument("--set", default="",
                    help="PPO config overrides, e.g. matmul_precision=BF16_BF16_F32")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    overrides = parse_overrides(args.env)  # a bad name or value fails before any compile
    ppo_overrides = parse_overrides(args.set, ppo.default_config(), "ppo")
    card = jax.devices()[0].device_kind
    print(f"device: {jax.default_backend()} {card}")
    env = DockingEnv(ml_collections.ConfigDict(overrides) if overrides else None)
    if overrides:
        print(f"env overrides: {overrides}")
    norm = normalization.identity(env.observation_size, env.action_size)
    if args.init:  # fail before any compile on a bad file
        ppo.load_init_policy(args.init, env)
    rows = []
    for n in (int(x) for x in args.num_envs.split(",")):
        cfg = ppo.default_config()
        cfg.update(ppo_overrides)
        total = args.steps_per_round or cfg.steps_per_round
        if total % n:
            raise SystemExit(f"--num-envs {n} does not divide --steps-per-round {total}")
        cfg.num_envs, cfg.rollout_steps, cfg.steps_per_round = n, total // n, total
        if not args.kl:
            cfg.target_kl = None
        ppo.validate(cfg)
        if args.init:
            state, norm = ppo.init_from_policy(args.init, cfg, env, jax.random.PRNGKey(0))
        else:
            state = ppo.init(cfg, env, jax.random.PRNGKey(0))
        runs = ppo.stack([state])  # one run: K = 1, as `ppo.train` runs it
        t0 = time.perf_counter()
        runs, _ = ppo.train_chunk(cfg, env, norm, runs, args.rounds)
        jax.block_until_ready(runs.actor_params)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.reps):
            runs, _ = ppo.train_chunk(cfg, env, norm, runs, args.rounds)
        jax.block_until_ready(runs.actor_params)
        per_round = (time.perf_counter() - t0) / (args.reps * args.rounds)
        state = jax.tree.map(lambda x: x[0], runs)
        phases = time_phases(cfg, env, norm, state, args.rounds, args.reps) if args.phases else {}
        if args.group > 1:
            phases.update(time_group(cfg, env, norm, state, args.group, args.rounds, args.reps))
        rows.append({**phases, "env_overrides": overrides, "ppo_overrides": ppo_overrides,
                     "init": args.init,
                     "kl_stop": bool(args.kl), "num_envs": n,
                     "rollout_steps": cfg.rollout_steps,
                     "steps_per_round": cfg.steps_per_round,
                     "env_steps_per_s": cfg.steps_per_round / per_round, "round_s": per_round,
                     "budget_34m_s": 34e6 / (cfg.steps_per_round / per_round),
                     "first_chunk_s": compile_s})
        print(rows[-1], flush=True)
    _print_tables(args, rows, card, overrides, ppo_overrides)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"card": card, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
