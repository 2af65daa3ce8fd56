"""Data-parallel scaling: env-steps per second of `DockingEnv.step`, and of whole PPO rounds
(`--ppo`), on 1, 2, 4, ... of the visible devices, at a fixed batch per device (weak
scaling), through `dockjax.sharding`.

Sim: each row runs the same jitted, vmapped `lax.scan` of env steps (constant action, B's tip
in A's barrel as in bench/sim_throughput.py, so the docking contacts are active) on a mesh of
the first k devices, the batch split on 'data'.

PPO: Table 3's rounds (per device 1000 envs x 40 steps of rollout, then 16 epochs x 4
minibatches; the KL early stop off so every round does all its epochs, as in bench/ppo.py)
through `ppo.train_chunk(mesh=...)`: envs split on 'data', params replicated, each minibatch
split and its gradients all-reduced. The global batch grows with k (k x 1000 envs), the
number of gradient steps per round does not. Rate = env-steps per second of rollout plus
updates. Efficiency = rate / (k x the 1-device rate), for both tables.

    python bench/scaling.py [--per-device 4096] [--steps 200] [--reps 3] [--json out.json]
    python bench/scaling.py --ppo [--no-sim] [--ppo-envs 1000] [--ppo-rounds 2]
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python bench/scaling.py --per-device 64
    XLA_FLAGS=--xla_force_host_platform_device_count=2 JAX_PLATFORMS=cpu python bench/scaling.py \
        --no-sim --ppo --ppo-envs 2 --ppo-steps 4 --ppo-epochs 1 --ppo-rounds 1 --reps 1  # smoke
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from sim_throughput import docked_states, hover_scan, time_scan

from dockjax import normalization, sharding
from dockjax.agents import ppo
from dockjax.sim import DockingEnv


def device_counts(total: int) -> list[int]:
    counts, k = [], 1
    while k < total:
        counts.append(k)
        k *= 2
    return counts + [total]


def scaled_rate(env: DockingEnv, mesh, per_device: int, steps: int, reps: int) -> dict:
    k = sharding.num_shards(mesh)

    # Per env: the scan is vmapped inside, so the batch axis is 0 of the state and of the
    # (B, steps) wrench trace.
    fn = sharding.sharded_jit(jax.vmap(hover_scan(env, steps)), mesh, batch_argnums=(0,))
    r = time_scan(fn, sharding.shard_batch(docked_states(env, per_device * k), mesh), reps)
    return {"devices": k, "batch": per_device * k,
            "env_steps_per_s": per_device * k * steps / r["seconds"], **r}


def ppo_config(per_device: int, k: int, rollout_steps: int, epochs: int, minibatches: int):
    c = ppo.default_config()
    c.num_envs, c.rollout_steps = per_device * k, rollout_steps
    c.steps_per_round = c.num_envs * rollout_steps
    c.update_epochs, c.num_minibatches = epochs, minibatches
    c.target_kl = None  # every round runs all its epochs: the worst case, and comparable
    return c


def ppo_rate(env: DockingEnv, mesh, per_device: int, rollout_steps: int, epochs: int,
             minibatches: int, rounds: int, reps: int) -> dict:
    """One chunk of `rounds` PPO rounds to compile, then the median of `reps` timed chunks
    (the state chains from chunk to chunk, as in training)."""
    k = sharding.num_shards(mesh)
    cfg = ppo_config(per_device, k, rollout_steps, epochs, minibatches)
    norm = normalization.identity(env.observation_size, env.action_size)
    # One run (K = 1, as `ppo.train` runs it), its envs split over the mesh.
    state = ppo.place_state(ppo.stack([ppo.init(cfg, env, jax.random.PRNGKey(0))]), mesh)
    t0 = time.perf_counter()
    state = jax.block_until_ready(ppo.train_chunk(cfg, env, norm, state, rounds, mesh=mesh)[0])
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        state = jax.block_until_ready(ppo.train_chunk(cfg, env, norm, state, rounds, mesh=mesh)[0])
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {"devices": k, "num_envs": cfg.num_envs, "steps_per_round": cfg.steps_per_round,
            "minibatch": cfg.steps_per_round // minibatches, "rounds": rounds,
            "env_steps_per_s": rounds * cfg.steps_per_round / med, "round_s": med / rounds,
            "grad_steps_per_s": rounds * epochs * minibatches / med, "seconds": med,
            "compile_s": compile_s, "spread": float((max(times) - min(times)) / med)}


def _efficiency(rows: list[dict]) -> None:
    base = rows[0]["env_steps_per_s"] / rows[0]["devices"]
    for r in rows:
        r["efficiency"] = r["env_steps_per_s"] / (base * r["devices"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-device", type=int, default=4096, help="envs per device")
    ap.add_argument("--steps", type=int, default=200, help="env-steps per timed scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default 1,2,4,...,all)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-sim", action="store_true", help="skip the env-step table")
    ap.add_argument("--ppo", action="store_true", help="also time whole PPO rounds")
    ap.add_argument("--ppo-envs", type=int, default=1000, help="PPO envs per device")
    ap.add_argument("--ppo-steps", type=int, default=40, help="PPO rollout steps per round")
    ap.add_argument("--ppo-epochs", type=int, default=16)
    ap.add_argument("--ppo-minibatches", type=int, default=4)
    ap.add_argument("--ppo-rounds", type=int, default=2, help="PPO rounds per timed chunk")
    args = ap.parse_args()

    sharding.maybe_initialize_distributed()
    devices = jax.devices()
    card = getattr(devices[0], "device_kind", str(devices[0]))
    counts = ([int(c) for c in args.devices.split(",")] if args.devices
              else device_counts(len(devices)))
    if max(counts) > len(devices):
        raise SystemExit(f"--devices={args.devices}: only {len(devices)} devices visible")
    env = DockingEnv()
    out = {"card": card, "backend": jax.default_backend()}
    if not args.no_sim:
        out.update(per_device=args.per_device, steps=args.steps,
                   rows=sim_table(env, devices, counts, card, args))
    if args.ppo:
        out["ppo"] = {"per_device": args.ppo_envs, "rollout_steps": args.ppo_steps,
                      "epochs": args.ppo_epochs, "minibatches": args.ppo_minibatches,
                      "rows": ppo_table(env, devices, counts, card, args)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


def sim_table(env, devices, counts, card, args) -> list[dict]:
    print(f"{len(devices)} x {jax.default_backend()} {card}; {args.per_device} envs per device, "
          f"{args.steps} steps per scan, median of {args.reps}")
    rows = []
    for k in counts:
        rows.append(scaled_rate(env, sharding.data_mesh(devices[:k]), args.per_device, args.steps,
                                args.reps))
        print(f"  {k} device(s) done: {rows[-1]['env_steps_per_s']:,.0f} env-steps/s", flush=True)
    _efficiency(rows)
    print("\n| devices | card | batch | env-steps/s | per device | vs linear | compile s | contact |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        rate = r["env_steps_per_s"]
        print(f"| {r['devices']} | {card} | {r['batch']} | {rate:,.0f} | {rate / r['devices']:,.0f} "
              f"| {r['efficiency']:.0%} | {r['compile_s']:.1f} | {r['contact_fraction']:.0%} |")
    return rows


def ppo_table(env, devices, counts, card, args) -> list[dict]:
    print(f"\nPPO: {len(devices)} x {jax.default_backend()} {card}; per device {args.ppo_envs} envs x "
          f"{args.ppo_steps} steps, {args.ppo_epochs} epochs x {args.ppo_minibatches} minibatches, "
          f"{args.ppo_rounds} rounds per chunk, median of {args.reps}")
    rows = []
    for k in counts:
        rows.append(ppo_rate(env, sharding.data_mesh(devices[:k]), args.ppo_envs, args.ppo_steps,
                             args.ppo_epochs, args.ppo_minibatches, args.ppo_rounds, args.reps))
        print(f"  {k} device(s) done: {rows[-1]['env_steps_per_s']:,.0f} PPO env-steps/s", flush=True)
    _efficiency(rows)
    print("\n| devices | card | envs x steps | PPO env-steps/s | per device | s per round | "
          "grad steps/s | vs linear | first chunk s |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        rate = r["env_steps_per_s"]
        print(f"| {r['devices']} | {card} | {r['num_envs']} x {args.ppo_steps} | {rate:,.0f} | "
              f"{rate / r['devices']:,.0f} | {r['round_s']:.3f} | {r['grad_steps_per_s']:.1f} | "
              f"{r['efficiency']:.0%} | {r['compile_s']:.0f} |")
    return rows


if __name__ == "__main__":
    main()
