"""How many Newton iterations MJX's contact solver takes along expert episodes: per env, and
per vmapped call, where the batch runs as many trips as its slowest env.

MJX's `solver.solve` runs the Newton iterations as a `lax.while_loop` that stops when the cost
stops improving, at most `solver_iterations` times. Under `vmap` the loop runs until every env
of the batch is done: an env already converged pays the others' trips as no-ops. On a GPU at
Table 3's 1000 envs the step is bound by kernel launches, so the batch's trip count, not the
envs' own, is what the physics costs. This counts both, on any backend: the solver's while
loop is wrapped (for this process only) so that it also counts its trips and hands the count
to the host, one value per env per physics substep, in call order.

    python bench/solver_trips.py [--batch 128] [--steps 1000] [--env "solver_iterations=3"] [--json F]
    python bench/solver_trips.py --policy policies/P.npz [--batch 1000] [--steps 1500] [--skip 500]

With `--policy`, a PPO policy file acts as PPO's rollout does (Gaussian actions about its mean at
its file's log_std, an env reset as soon as its episode ends), so the envs fall out of step as in
a fine-tune round; `--skip` leaves the first env-steps' calls (while the batch is still in step)
out of the counts.

A backend changes the counts only through its rounding, so a CPU can give them (not checked on a card).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from jax.experimental import io_callback
from mujoco.mjx._src import solver

from dockjax import evaluate, rollout
from dockjax.policy import load_policy
from dockjax.sim import DockingEnv, parse_overrides


def count_solver_trips(record: list):
    """Wrap `jax.lax.while_loop` as MJX's solver module sees it, so that each solve appends
    its trip count to `record`. Returns the function that undoes it."""
    original = jax.lax.while_loop

    def counting(cond, body, init):
        if type(init).__name__ != "Context":  # only the Newton loop's carry is a solver Context
            return original(cond, body, init)
        out, trips = original(lambda x: cond(x[0]), lambda x: (body(x[0]), x[1] + 1),
                              (init, jnp.int32(0)))
        io_callback(lambda n: record.append(int(n)), None, trips, ordered=False)
        return out

    solver.jax.lax.while_loop = counting
    return lambda: setattr(solver.jax.lax, "while_loop", original)


@contextlib.contextmanager
def counted_solver_trips():
    """The list that the solves inside the block append their trip counts to."""
    record: list[int] = []
    undo = count_solver_trips(record)
    try:
        yield record
    finally:
        undo()


def _starts(env: DockingEnv, spec, batch: int, seed: int):
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(seed), batch))
    return states, jax.vmap(spec.init_carry, in_axes=(None, 0))(spec.params, states)


def trips_along_expert_episodes(env: DockingEnv, batch: int, steps: int, seed: int,
                                skip: int = 0) -> dict:
    spec = evaluate.expert_spec(env)
    with counted_solver_trips() as record:
        states, carry = _starts(env, spec, batch, seed)
        run = jax.jit(functools.partial(rollout.rollout, env, spec.fn), static_argnums=(4, 5))
        final, _, traj = run(spec.params, carry, states, jax.random.PRNGKey(seed + 1), steps, True)
        jax.block_until_ready(final)
    valid = np.asarray(traj.valid)
    return {
        **_summary(np.asarray(record), env, batch, skip), "steps": steps,
        "success": float(np.asarray(final.info["success"]).mean()),
        "mean_episode_steps": float(valid.sum(0).mean()),
    }


def trips_along_policy_rollout(env: DockingEnv, path: str, batch: int, steps: int, skip: int,
                               seed: int) -> dict:
    actor, normalizer, meta = load_policy(path, obs_dim=env.observation_size)
    if "log_std" not in meta:
        raise ValueError(f"--policy {path}: its meta has no log_std; give a PPO policy file")
    spec = evaluate.gaussian_spec(actor, normalizer, meta["log_std"])
    with counted_solver_trips() as record:
        states, carry = _starts(env, spec, batch, seed)
        run = jax.jit(functools.partial(rollout.rollout_autoreset, env, spec.fn),
                      static_argnums=(4, 5))
        final, _, _, traj = run(spec.params, carry, states, jax.random.PRNGKey(seed + 1), steps,
                                spec.init_carry)
        jax.block_until_ready(final)
    ended = (np.asarray(traj.terminated) > 0) | (np.asarray(traj.truncated) > 0)
    ended = ended[skip:]
    return {**_summary(np.asarray(record), env, batch, skip), "steps": steps, "skipped_steps": skip,
            "episodes_ended": int(ended.sum()),
            "successes": int((np.asarray(traj.success)[skip:] > 0).sum())}


def _summary(per_env: np.ndarray, env: DockingEnv, batch: int, skip: int = 0) -> dict:
    """The counts per env and per vmapped call, leaving out the first `skip` env-steps' calls."""
    cap = int(env.config.solver_iterations)
    calls = per_env.size // batch
    # io_callback under vmap calls once per env, in order: each run of `batch` values is one call.
    per_call_all = per_env[: calls * batch].reshape(calls, batch)
    first = min(skip * int(env.config.substeps), calls)
    per_env, per_call = per_call_all[first:].ravel(), per_call_all[first:].max(1)
    return {
        "batch": batch, "cap": cap, "skipped_calls": first,
        "solve_calls": int(per_call.size),
        "per_env_mean": float(per_env.mean()),
        "per_env_hist": np.bincount(per_env, minlength=cap + 1).tolist(),
        "per_call_mean": float(per_call.mean()),
        "per_call_hist": np.bincount(per_call, minlength=cap + 1).tolist(),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=128)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--env", default="", help='env overrides, e.g. "solver_iterations=3"')
    p.add_argument("--policy", default=None, help="a PPO policy file: act as PPO's rollout does")
    p.add_argument("--skip", type=int, default=0, help="the first env-steps, left out of the counts")
    p.add_argument("--json", default=None)
    a = p.parse_args()
    if not 0 <= a.skip < a.steps:
        p.error(f"--skip {a.skip}: must be in [0, --steps = {a.steps})")
    over = parse_overrides(a.env)
    over.setdefault("noise", True)
    env = DockingEnv(ml_collections.ConfigDict(over))
    dev = jax.devices()[0]
    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, env {over}")
    if a.policy:
        r = trips_along_policy_rollout(env, a.policy, a.batch, a.steps, a.skip, a.seed)
        print(f"\nNewton trips along {a.batch} envs of {a.policy} acting as PPO's rollout does, "
              f"env-steps {a.skip}-{a.steps} ({r['episodes_ended']} episodes ended in them, "
              f"{r['successes']} docked)\n")
    else:
        r = trips_along_expert_episodes(env, a.batch, a.steps, a.seed, a.skip)
        print(f"\nNewton trips along {a.batch} noisy expert episodes of up to {a.steps} steps "
              f"(success {100 * r['success']:.1f} %, {r['mean_episode_steps']:.0f} steps)\n")
    print("| trips | per env and substep | per vmapped call |")
    print("|---:|---:|---:|")
    for k in range(r["cap"] + 1):
        print(f"| {k} | {r['per_env_hist'][k]:,} | {r['per_call_hist'][k]:,} |")
    print(f"| mean | {r['per_env_mean']:.2f} | {r['per_call_mean']:.2f} |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": dev.device_kind, **r}, f, indent=2)


if __name__ == "__main__":
    main()
