"""Env-steps per second: MJX on the accelerator at several batch sizes, and the MuJoCo C
engine on all of this machine's CPU cores in the same run.

One env-step = both quadrotors, one 200 Hz control step with all its physics substeps. The
MJX rows run `DockingEnv.step` (controller, physics, geometry, contact wrench, reward,
observation) in a jitted `lax.scan`, B's tip resting in A's barrel so that the docking
contacts are active; the C rows run `mujoco.rollout` from the same docked state with the
same substeps, one thread per core, physics only (no controller, reward or observation:
the C engine's best case).

    python bench/sim_throughput.py [--batches 1024,4096,...] [--steps 200] [--json out.json]
                                   [--variants 'FIELD=VALUE,...;...' --variant-batch N]

`--variants` times the nominal env and each variant env at `--variant-batch`, their runs taken
in turn, and gives each as a ratio to the nominal: an on-against-off comparison in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from mujoco import rollout

from dockjax.sim import DockingEnv, parse_overrides


def docked_states(env: DockingEnv, batch: int):
    """B 2 mm short of fully docked, tip inside the barrel, pushed in by 1 N."""
    c = env.config
    dock = jnp.asarray(c.a_target) - jnp.array([0.0, c.docked_offset + 0.002, 0.0])
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    jitter = jax.random.uniform(jax.random.PRNGKey(1), (batch, 3), minval=-0.003, maxval=0.003)
    states = jax.vmap(env.reset_to)(keys, dock + jitter)
    xf = jnp.zeros((env.mj_model.nbody, 6)).at[2, 1].set(1.0).at[1, 1].set(-1.0)
    data = states.pipeline_state.data.replace(
        xfrc_applied=jnp.broadcast_to(xf, (batch, *xf.shape))
    )
    return states.replace(pipeline_state=states.pipeline_state.replace(data=data))


def hover_scan(env: DockingEnv, steps: int):
    """Per env: `steps` env-steps at a constant action, tracing the docking-axis force."""

    def run(state):
        def body(s, _):
            s = env.step(s, jnp.zeros(8))
            return s, s.info["contact_wrench"][1]

        return jax.lax.scan(body, state, None, length=steps)

    return run


def time_scans(runs: list, reps: int) -> list[dict]:
    """For each (fn, states) of `runs`: compile-and-run once, then the median of `reps` timed
    runs of `fn(states)`, the runs of all of them taken in turn (one of each, `reps` times), so
    a drift of the machine's speed during the run falls on all of them alike."""
    outs, compile_s = [], []
    for fn, states in runs:
        t0 = time.perf_counter()
        outs.append(jax.block_until_ready(fn(states)))
        compile_s.append(time.perf_counter() - t0)
    times = [[] for _ in runs]
    for _ in range(reps):
        for t, (fn, states) in zip(times, runs, strict=True):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(states))
            t.append(time.perf_counter() - t0)
    rows = []
    for t, c, out in zip(times, compile_s, outs, strict=True):
        med = float(np.median(t))
        rows.append({"seconds": med, "compile_s": c,
                     "contact_fraction": float((np.asarray(out[1]) != 0).mean()),
                     "spread": float((max(t) - min(t)) / med)})
    return rows


def time_scan(fn, states, reps: int) -> dict:
    """`time_scans` of one (fn, states)."""
    return time_scans([(fn, states)], reps)[0]


def mjx_rates(envs: list[DockingEnv], batch: int, steps: int, reps: int) -> list[dict]:
    """Env-steps per second of each env at `batch`, timed in turn (`time_scans`)."""
    runs = [(jax.jit(jax.vmap(hover_scan(env, steps))), docked_states(env, batch)) for env in envs]
    return [{"batch": batch, "env_steps_per_s": batch * steps / r["seconds"], **r}
            for r in time_scans(runs, reps)]


def mjx_rate(env: DockingEnv, batch: int, steps: int, reps: int) -> dict:
    return mjx_rates([env], batch, steps, reps)[0]


def c_engine_rate(env: DockingEnv, batch: int, steps: int, nthread: int) -> dict:
    m = env.mj_model
    c = env.config
    d = mujoco.MjData(m)
    s0 = docked_states(env, 1)
    d.qpos[:] = np.asarray(s0.pipeline_state.data.qpos[0])
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state, spec)
    init = np.tile(state, (batch, 1))
    cspec = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_XFRC_APPLIED
    hover = c.mass * c.gravity / 4.0
    xf = np.zeros((m.nbody, 6))
    xf[2, 1], xf[1, 1] = 1.0, -1.0
    ctrl = np.concatenate([np.full(m.nu, hover), xf.ravel()])
    nstep = steps * c.substeps
    control = np.broadcast_to(ctrl, (batch, nstep, ctrl.size)).copy()
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    with rollout.Rollout(nthread=nthread) as r:
        r.rollout(m, datas, init[:nthread], control[:nthread], control_spec=cspec)  # warm-up
        t0 = time.perf_counter()
        st, _ = r.rollout(m, datas, init, control, control_spec=cspec)
        sec = time.perf_counter() - t0
    # The docking contact stays active over the rollout if B is still in the barrel.
    return {"batch": batch, "threads": nthread, "seconds": sec,
            "env_steps_per_s": batch * steps / sec, "final_ncon_proxy": float(st[:, -1, 0].mean())}


def _variants(env: DockingEnv, args) -> list[dict]:
    """The nominal env and each `--variants` env at `--variant-batch`, timed in turn."""
    specs = [v for v in args.variants.split(";") if v.strip()]
    if not specs:
        return []
    envs = [env] + [DockingEnv(ml_collections.ConfigDict(parse_overrides(v))) for v in specs]
    try:
        rows = mjx_rates(envs, args.variant_batch, args.steps, args.reps)
    except Exception as e:  # out of device memory
        print(f"  variants: stopped ({type(e).__name__}: {str(e).splitlines()[0][:100]})")
        return []
    for r, spec in zip(rows, ["nominal"] + specs, strict=True):
        r["variant"] = spec
        print(f"  MJX {spec} batch {args.variant_batch}, timed in turn: {r['env_steps_per_s']:,.0f} "
              f"env-steps/s (compile {r['compile_s']:.1f}s, spread {r['spread']:.1%})", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", default="1024,4096,16384,32768,65536,131072")
    ap.add_argument("--steps", type=int, default=200, help="env-steps per timed scan")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--cpu-batch", type=int, default=2048)
    ap.add_argument("--cpu-steps", type=int, default=200)
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--variants", default="",
                    help="';'-separated env overrides measured at --variant-batch, e.g. "
                         "'substeps=1;substeps=1,barrel_staves=6'")
    ap.add_argument("--variant-batch", type=int, default=65536)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    env = DockingEnv()
    c = env.config
    dev = jax.devices()[0]
    card = getattr(dev, "device_kind", str(dev))
    cores = os.cpu_count() or 1
    print(f"device: {jax.default_backend()} {card}; host CPU: {platform.processor() or 'x86_64'} "
          f"x{cores}; jax {jax.__version__}, mujoco {mujoco.__version__}")
    print(f"physics: {c.substeps} substeps of {c.ctrl_dt / c.substeps * 1e3:.2f} ms, Newton, "
          f"{c.solver_iterations} iterations, {c.solver_ls_iterations} line-search, pyramidal cone,"
          f" {env.mj_model.npair} contact pairs, {env._data0._impl.efc_J.shape[0]} constraint rows")
    rows = []
    for b in [int(x) for x in args.batches.split(",")]:
        try:
            r = mjx_rate(env, b, args.steps, args.reps)
        except Exception as e:  # out of device memory ends the sweep
            print(f"  batch {b}: stopped ({type(e).__name__}: {str(e).splitlines()[0][:100]})")
            break
        rows.append(r)
        print(f"  MJX batch {b:7d}: {r['env_steps_per_s']:14,.0f} env-steps/s  "
              f"(compile {r['compile_s']:.1f}s, contact {r['contact_fraction']:.0%}, "
              f"spread {r['spread']:.1%})", flush=True)
    variants = _variants(env, args)
    cpu = None
    if not args.skip_cpu:
        cpu = c_engine_rate(env, args.cpu_batch, args.cpu_steps, cores)
        print(f"  C engine, {cores} threads, batch {args.cpu_batch}: "
              f"{cpu['env_steps_per_s']:,.0f} env-steps/s", flush=True)

    best = max(rows, key=lambda r: r["env_steps_per_s"]) if rows else None
    print("\n| engine | batch | env-steps/s | vs C engine |")
    print("|---|---:|---:|---:|")
    for r in rows:
        ratio = f"{r['env_steps_per_s'] / cpu['env_steps_per_s']:.2f}x" if cpu else "-"
        print(f"| MJX ({card}) | {r['batch']} | {r['env_steps_per_s']:,.0f} | {ratio} |")
    for r in variants:
        ratio = f"{r['env_steps_per_s'] / cpu['env_steps_per_s']:.2f}x" if cpu else "-"
        print(f"| MJX {r['variant']} | {r['batch']} | {r['env_steps_per_s']:,.0f} | {ratio} |")
    if variants:
        print("\n| env, timed in turn | batch | env-steps/s | vs nominal | spread |")
        print("|---|---:|---:|---:|---:|")
        for r in variants:
            print(f"| {r['variant']} | {r['batch']} | {r['env_steps_per_s']:,.0f} | "
                  f"{r['env_steps_per_s'] / variants[0]['env_steps_per_s']:.3f} | {r['spread']:.1%} |")
    if cpu:
        print(f"| MuJoCo C ({cores} cores) | {cpu['batch']} | {cpu['env_steps_per_s']:,.0f} | 1.00x |")
    if best and cpu:
        print(f"\nbest MJX / C engine = {best['env_steps_per_s'] / cpu['env_steps_per_s']:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"card": card, "cores": cores, "mjx": rows, "c_engine": cpu, "variants": variants,
                       "substeps": c.substeps, "iterations": c.solver_iterations,
                       "ls_iterations": c.solver_ls_iterations}, f, indent=2)


if __name__ == "__main__":
    main()
