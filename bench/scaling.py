"""Data-parallel scaling: env-steps per second of `DockingEnv.step` on 1, 2, 4, ... of the
visible devices, at a fixed batch per device (weak scaling), through `dockjax.sharding`.

Each row runs the same jitted, vmapped `lax.scan` of env steps (constant action, B's tip in
A's barrel as in bench/sim_throughput.py, so the docking contacts are active) on a mesh of
the first k devices, the batch split on 'data'. Efficiency = rate / (k x the 1-device rate).

    python bench/scaling.py [--per-device 4096] [--steps 200] [--reps 3] [--json out.json]
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python bench/scaling.py --per-device 64
"""

from __future__ import annotations

import argparse
import json

import jax
from sim_throughput import docked_states, hover_scan, time_scan

from dockjax import sharding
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-device", type=int, default=4096, help="envs per device")
    ap.add_argument("--steps", type=int, default=200, help="env-steps per timed scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--devices", default=None, help="comma-separated device counts (default 1,2,4,...,all)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    sharding.maybe_initialize_distributed()
    devices = jax.devices()
    card = getattr(devices[0], "device_kind", str(devices[0]))
    counts = ([int(c) for c in args.devices.split(",")] if args.devices
              else device_counts(len(devices)))
    if max(counts) > len(devices):
        raise SystemExit(f"--devices={args.devices}: only {len(devices)} devices visible")
    env = DockingEnv()
    print(f"{len(devices)} x {jax.default_backend()} {card}; {args.per_device} envs per device, "
          f"{args.steps} steps per scan, median of {args.reps}")
    rows = []
    for k in counts:
        rows.append(scaled_rate(env, sharding.data_mesh(devices[:k]), args.per_device, args.steps,
                                args.reps))
        print(f"  {k} device(s) done: {rows[-1]['env_steps_per_s']:,.0f} env-steps/s", flush=True)
    base = rows[0]["env_steps_per_s"] / rows[0]["devices"]
    print("\n| devices | card | batch | env-steps/s | per device | vs linear | compile s | contact |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        r["efficiency"] = r["env_steps_per_s"] / (base * r["devices"])
        rate = r["env_steps_per_s"]
        print(f"| {r['devices']} | {card} | {r['batch']} | {rate:,.0f} | {rate / r['devices']:,.0f} "
              f"| {r['efficiency']:.0%} | {r['compile_s']:.1f} | {r['contact_fraction']:.0%} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"card": card, "backend": jax.default_backend(), "per_device": args.per_device,
                       "steps": args.steps, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
