"""Physics alone: MJX's JAX implementation against its Warp one, on the docking model.

The PPO rollout spends 83 % of a round in the env step, and at Table 3's 1000 envs that step
is bound by kernel latency, not arithmetic (profiled on an H100). MJX 3.17 can also run the
step as Warp kernels (`impl="warp"`, which needs the `warp-lang` package). This bench times
`mjx.step` alone (no controller, reward or observation), vmapped over a batch in one jitted
`lax.scan`, from the same docked states (B's tip in A's barrel, so the docking contacts are
active), for both implementations, and checks that they end in the same place. It says
whether porting the env to the Warp step is worth it before that work is done.

    python bench/warp_step.py [--batches 1000,4096] [--steps 100] [--impls jax,warp] [--json F]

Without `warp-lang` the warp rows are skipped and the reason printed.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from dockjax.sim import DockingEnv


def docked_qpos(env: DockingEnv, batch: int) -> np.ndarray:
    """B 2 mm short of fully docked, jittered by up to 3 mm: the bench's starting poses."""
    c = env.config
    dock = np.asarray(c.a_target) - np.array([0.0, c.docked_offset + 0.002, 0.0])
    jitter = np.random.default_rng(1).uniform(-0.003, 0.003, (batch, 3))
    q = np.tile(np.asarray(env.mj_model.qpos0, np.float32), (batch, 1))
    q[:, 0:3] = c.a_target
    q[:, 3:7] = [1.0, 0.0, 0.0, 0.0]
    q[:, 7:10] = dock + jitter
    q[:, 10:14] = [1.0, 0.0, 0.0, 0.0]
    return q.astype(np.float32)


def make_scan(env: DockingEnv, impl: str, steps: int, substeps: int):
    """A jitted fn(qpos (B, nq)) -> qpos after `steps` control steps of `substeps` physics
    steps each, at hover thrust, under vmap."""
    m = env.mj_model
    if impl == "warp":
        mx = mjx.put_model(m, impl="warp")
        d0 = mjx.make_data(m, impl="warp", naconmax=64, njmax=160)
    else:
        mx = mjx.put_model(m, impl="jax")
        d0 = mjx.make_data(mx)
    from dockjax.sim import controller

    # Each rotor at its hover share of m g, as the env's reset starts them.
    ctrl = controller.hover_state(env.ctrl_params, (2,)).thrust.reshape(m.nu)

    def one(qpos):
        d = d0.replace(qpos=qpos, ctrl=ctrl)

        def body(d, _):
            d = jax.lax.fori_loop(0, substeps, lambda _, x: mjx.step(mx, x), d)
            return d, None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos

    return jax.jit(jax.vmap(one))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batches", default="1000,4096")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--impls", default="jax,warp")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    env = DockingEnv()
    substeps = int(env.config.substeps)
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, "
          f"host {platform.node()}")
    rows, finals = [], {}
    for impl in [s.strip() for s in a.impls.split(",") if s.strip()]:
        for batch in [int(b) for b in a.batches.split(",")]:
            try:
                run = make_scan(env, impl, a.steps, substeps)
                q = jnp.asarray(docked_qpos(env, batch))
                t0 = time.perf_counter()
                out = run(q).block_until_ready()
                compile_s = time.perf_counter() - t0
                best = float("inf")
                for _ in range(a.reps):
                    t0 = time.perf_counter()
                    out = run(q).block_until_ready()
                    best = min(best, time.perf_counter() - t0)
            except Exception as e:  # noqa: BLE001 -- a missing or failing backend is a row, not a crash
                print(f"{impl} at batch {batch}: skipped ({type(e).__name__}: {str(e)[:200]})")
                continue
            finals[(impl, batch)] = np.asarray(out)
            rows.append({"impl": impl, "batch": batch, "steps": a.steps,
                         "env_steps_per_s": batch * a.steps / best,
                         "ms_per_env_step": 1e3 * best / a.steps, "compile_s": compile_s})
    print(f"\n`mjx.step` x {substeps} substeps a control step, {a.steps} control steps, docked start\n")
    print("| impl | batch | ms per control step | env-steps/s | compile | max qpos diff vs jax |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in rows:
        ref = finals.get(("jax", r["batch"]))
        diff = "" if ref is None else f"{np.abs(finals[(r['impl'], r['batch'])] - ref).max():.2e}"
        r["max_qpos_diff_vs_jax"] = diff
        print(f"| {r['impl']} | {r['batch']} | {r['ms_per_env_step']:.3f} | {r['env_steps_per_s']:,.0f} "
              f"| {r['compile_s']:.0f} s | {diff} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": dev.device_kind, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
