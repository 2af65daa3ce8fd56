"""What one env-step costs, from XLA's own accounting of the compiled step, and the bound it
puts on throughput: a roofline estimate that needs no GPU.

For a batch of B docked envs, one jitted, vmapped `DockingEnv.step` is compiled on this
machine's backend and `cost_analysis()` gives its floating-point operations and bytes
accessed; divided by B they are the per-env-step cost. On a card with peak FLOP rate F and
memory bandwidth W, no program of that cost can run faster than min(F / flops, W / bytes)
env-steps/s. It is a loose upper bound, for two reasons. XLA counts the body of each loop
once, not once per trip, so the physics substeps and the Newton solver's and line search's
iterations are each counted a single time: the true cost per step is larger. And it ignores
kernel-launch latency, the loops' sequential trips and load imbalance, which are what keep
MJX below it at small batches. A variant that removes work outside the loops (fewer staves,
hence fewer contact pairs) moves it; one that changes a trip count (substeps, iterations)
barely does, by construction.

    python bench/sim_cost.py [--batch 1024] [--variants "substeps=1;solver_iterations=2"]
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import ml_collections

from dockjax.sim import DockingEnv, parse_overrides

# Peak FP32 (non-tensor-core) FLOP/s and HBM bandwidth from NVIDIA's data sheets (SXM parts).
CARDS = {"H100 SXM": (67e12, 3.35e12), "H200 SXM": (67e12, 4.8e12)}


def step_cost(env: DockingEnv, batch: int) -> dict:
    import sim_throughput  # noqa: PLC0415

    states = sim_throughput.docked_states(env, batch)
    step = jax.jit(jax.vmap(lambda s: env.step(s, jnp.zeros(8))))
    compiled = step.lower(states).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    flops = float(cost.get("flops", 0.0)) / batch
    nbytes = float(cost.get("bytes accessed", 0.0)) / batch
    return {"batch": batch, "flops_per_step": flops, "bytes_per_step": nbytes,
            "bounds": {card: min(f / max(flops, 1.0), w / max(nbytes, 1.0))
                       for card, (f, w) in CARDS.items()}}


def parse_variants(spec: str) -> list[tuple[str, dict]]:
    items = filter(None, (v.strip() for v in spec.split(";")))
    return [("default", {})] + [(item, parse_overrides(item)) for item in items]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--variants", default="substeps=1;solver_iterations=2;barrel_staves=6")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    backend, card = jax.default_backend(), jax.devices()[0].device_kind
    print(f"compiled on: {backend} {card}; batch {args.batch}")
    rows = []
    for name, fields in parse_variants(args.variants):
        env = DockingEnv(ml_collections.ConfigDict(fields) if fields else None)
        r = step_cost(env, args.batch)
        rows.append({"variant": name, **r})
        print(rows[-1], flush=True)
    print("\n| variant | MFLOP / env-step | MB accessed / env-step | "
          + " | ".join(f"bound on {c} (M env-steps/s)" for c in CARDS) + " |")
    print("|---|---:|---:|" + "---:|" * len(CARDS))
    for r in rows:
        print(f"| {r['variant']} | {r['flops_per_step'] / 1e6:.2f} | {r['bytes_per_step'] / 1e6:.3f} | "
              + " | ".join(f"{r['bounds'][c] / 1e6:.1f}" for c in CARDS) + " |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"backend": backend, "card": card, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
