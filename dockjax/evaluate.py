"""Evaluation: success rate with a 95 % Wilson interval, steps of the successes, failure
causes, for any policy; sweeps over conditions (noise, start-box scale, mass error) run in
the same jitted, vmapped call.

    python -m dockjax.evaluate --policy=expert --episodes=1000 [--noise] [--seed=S]
                               [--checkpoint=FILE [--sample]] [--env=FIELD=VALUE,...] [--json]
    python -m dockjax.evaluate --suite=robust [--checkpoint=FILE] [--episodes=1000]

`--suite=robust` runs the robustness suite (`ROBUST_SUITE`: heavier B, slower motors, action
latency, gusts, more sensor noise, A's drifting station, all at once), every row's episodes
in one jitted call from the same starts, and prints one row per condition. Without it,
`--env=randomization.enabled=true` flies every episode in an airframe drawn from the env
config's `randomization` ranges (`randomized_condition`; with `--noise` at the drawn noise
scale), the starts those of the nominal run.

A mistake in the input (a bad value, a missing or corrupt policy file) stops it with a line
that names it, exit code 2; --debug shows the traceback too. A policy file trained in another
env config (`policy.env_config_hash`: the physics, not the reward) runs with a warning line.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from dockjax import expert, memory_maps, policy, progress, rollout, sharding
from dockjax.errors import ArgumentParser, InputError, run_main
from dockjax.sim import FAILURE_NAMES, DockingEnv, parse_overrides
from dockjax.sim import config as env_config
from dockjax.sim import dynamics as dynamics_lib

# The fold of an episode's reset key that draws a randomized condition's airframe.
_DRAW_STREAM = 0x5EED

# Failure causes as reported (the env's codes, plus the time limit).
CAUSES = ("tilt", "crash", "collision", "jam", "nonfinite", "timeout")


@struct.dataclass
class Condition:
    """One evaluation condition: the start box's scale and the true dynamics of every episode
    run under it. Sweeps stack several along a leading axis."""

    box_scale: jax.Array
    dynamics: dynamics_lib.Dynamics
    # True: each episode flies its own airframe, drawn from the env config's randomization
    # ranges (as training under them does), its drawn sensor-noise scale times
    # `dynamics.noise_scale`; `dynamics`' other fields are then unused.
    drawn: jax.Array


def condition(noise: float = 0.0, box_scale: float = 1.0, mass_scale: float = 1.0,
              **dynamics_fields) -> Condition:
    """The nominal model with sensor noise scaled by `noise`, B's start box by `box_scale`,
    both bodies' mass and inertia by `mass_scale`, and any other `Dynamics` field replaced
    (e.g. latency=2, gust_std=1.0, mass_scale=(1.0, 1.2) for B alone)."""
    unknown = sorted(set(dynamics_fields) - set(dynamics_lib.SHAPES))
    if unknown:
        raise ValueError(f"condition: no Dynamics field(s) {unknown}; known: {sorted(dynamics_lib.SHAPES)}")
    nominal = dynamics_lib.nominal(noise, mass_scale)
    fields = {k: jnp.broadcast_to(jnp.asarray(v, getattr(nominal, k).dtype), dynamics_lib.SHAPES[k])
              for k, v in dynamics_fields.items()}
    return Condition(jnp.float32(box_scale), dynamics_lib.check(nominal.replace(**fields)),
                     jnp.bool_(False))


def randomized_condition(noise: float = 0.0, box_scale: float = 1.0) -> Condition:
    """Every episode's airframe drawn from the env config's `randomization` ranges (whether
    or not the config enables them), the drawn sensor-noise scale times `noise` (1: as
    drawn, 0: off), B's start box scaled by `box_scale`."""
    return condition(noise, box_scale).replace(drawn=jnp.bool_(True))


def env_condition(env: DockingEnv, noise: float = 0.0) -> Condition:
    """The condition of flying `env` as its config says: drawn airframes where the config's
    randomization is on (`randomized_condition`), the nominal one otherwise."""
    make = randomized_condition if env.config.randomization.enabled else condition
    return make(noise)


def draw_airframes(env: DockingEnv, keys: jax.Array, cond: Condition) -> Condition:
    """Per-episode conditions (N,) with their reset keys (N,): each drawn episode's airframe
    drawn from the env config's randomization ranges, from a stream of its key's own (so its
    start and noise are those of a fixed condition), its noise scale the drawn one times the
    condition's. Done once, before the run: the rollout's program stays that of fixed
    conditions."""
    if not bool(jnp.any(cond.drawn)):
        return cond
    return _draw_airframes(env, keys, cond)


@functools.partial(jax.jit, static_argnums=0)
def _draw_airframes(env: DockingEnv, keys: jax.Array, cond: Condition) -> Condition:
    def one(key, c):
        d = dynamics_lib.sample(jax.random.fold_in(key, _DRAW_STREAM), env.config.randomization)
        d = d.replace(noise_scale=d.noise_scale * c.dynamics.noise_scale)
        return jax.tree.map(lambda a, b: jnp.where(c.drawn, a, b), d, c.dynamics)

    return cond.replace(dynamics=jax.vmap(one)(keys, cond))


# The robustness suite: one stress a row, in physical units, each on top of the nominal model
# with the sensor noise on. The levels are the suite's design, the same for every policy; "all
# at once" takes every row's stress, with the milder of the paired latency and gust levels.
ROBUST_SUITE = (
    ("nominal", {}),
    ("B +20% mass", {"mass_b": 1.2}),
    ("motors 1.5x slower", {"motor_tau_scale": 1.5}),
    ("latency 10 ms", {"latency_s": 0.010}),
    ("latency 20 ms", {"latency_s": 0.020}),
    ("gusts 1 m/s", {"gust_std": 1.0}),
    ("gusts 2 m/s", {"gust_std": 2.0}),
    ("noise x3", {"noise": 3.0}),
    ("A drifting 5 cm", {"drift_std": 0.05}),
    ("all at once", {"mass_b": 1.2, "motor_tau_scale": 1.5, "latency_s": 0.010, "gust_std": 1.0,
                     "noise": 3.0, "drift_std": 0.05}),
)
SUITES = {"robust": ROBUST_SUITE}


def latency_steps(seconds: float, ctrl_dt: float) -> int:
    """A latency in seconds as whole control steps, as the suite's rows apply it."""
    return int(round(seconds / ctrl_dt))


def suite_latency_steps(env_config, suite: str = "robust") -> int:
    """The longest latency of a suite's rows, in control steps: the action queue it needs."""
    return max(latency_steps(s.get("latency_s", 0.0), env_config.ctrl_dt) for _, s in SUITES[suite])


def stress_condition(env: DockingEnv, stress: dict[str, float]) -> Condition:
    """The condition of one suite row: `mass_b` scales B's mass and inertia, `latency_s` is
    rounded to whole control steps, `noise` scales the sensor noise (1 when absent), and any
    other key is a `Dynamics` field."""
    stress = dict(stress)
    fields = {"mass_scale": (1.0, stress.pop("mass_b", 1.0))}
    if "latency_s" in stress:
        steps = latency_steps(stress.pop("latency_s"), env.config.ctrl_dt)
        if steps > env.config.max_latency_steps:
            raise ValueError(f"a latency of {steps} control steps exceeds the env's action queue "
                             f"(max_latency_steps = {env.config.max_latency_steps}); raise it")
        fields["latency"] = steps
    return condition(noise=stress.pop("noise", 1.0), **fields, **stress)


def suite_conditions(env: DockingEnv, suite: str = "robust") -> list[tuple[str, Condition]]:
    """[(row name, Condition)] of a named suite (`SUITES`)."""
    return [(name, stress_condition(env, stress)) for name, stress in SUITES[suite]]


@struct.dataclass
class PolicySpec:
    """A policy and how to start its carry: what `evaluate` needs of any policy."""

    fn: Any = struct.field(pytree_node=False)  # (params, carry, env_state, key) -> (action, carry)
    init_carry: Any = struct.field(pytree_node=False)  # (params, env_state) -> carry
    params: Any = None


def expert_spec(env: DockingEnv, config=None) -> PolicySpec:
    params = expert.make_params(config or expert.default_config(), env)
    return PolicySpec(fn=expert.policy, init_carry=expert.init_carry, params=params)


def _no_carry(params, env_state):
    del params, env_state  # a memoryless actor carries nothing between steps
    return jnp.zeros(())


def _actor_act(params, carry, env_state, key):
    del key
    return policy.act(params[0], params[1], env_state.obs), carry


def _gaussian_act(params, carry, env_state, key):
    return policy.sample(*params, env_state.obs, key), carry


def actor_spec(actor_params, normalizer) -> PolicySpec:
    """A deterministic actor (TD3BC, IQL, BC, PPO's mean) from a policy file's contents."""
    # One module-level fn for every actor, so that evaluations of actors reuse one traced
    # program (make_run's cache) instead of tracing the same rollout again.
    return PolicySpec(fn=_actor_act, init_carry=_no_carry, params=(actor_params, normalizer))


def gaussian_spec(actor_params, normalizer, log_std) -> PolicySpec:
    """A PPO policy as it acts in training: actions drawn from N(actor(obs_n), exp(log_std))
    in the normalised action space (`policy.sample`), not its mean."""
    log_std = jnp.asarray(log_std, jnp.float32)
    return PolicySpec(fn=_gaussian_act, init_carry=_no_carry,
                      params=(actor_params, normalizer, log_std))


def outcomes(final_state) -> dict[str, jax.Array]:
    """Per-episode outcome from the final (frozen) env states of a rollout."""
    info = final_state.info
    ended = final_state.done > 0
    return {
        "success": info["success"] > 0,
        "steps": info["steps"].astype(jnp.int32),
        "failure": jnp.where(ended, info["failure"], 0),
        "timeout": (info["truncation"] > 0) | ~ended,
    }


def make_run(env: DockingEnv, spec: PolicySpec, num_steps: int | None = None, mesh=None):
    """A jitted fn(params, keys (N,), conditions (N,)) -> per-episode outcomes (N,).

    With a `mesh` (dockjax.sharding.data_mesh), episodes are split over its 'data' axis and
    params replicated; N is padded up to a multiple of the device count (repeating the last
    episode) and the padding dropped from the outcomes. A padded batch draws different
    per-step policy keys (they are split over the whole batch), which only a stochastic
    policy would notice. Asked again for the same env, policy functions, steps and mesh, it
    returns the same function, whose traced programs jit keeps.
    """
    if memory_maps.crowded():  # a long-lived CPU process (a notebook kernel) lets old programs go
        _make_run.cache_clear()
        _actors_run.cache_clear()
        actors_on_own_episodes.cache_clear()
    return _make_run(env, spec.fn, spec.init_carry, int(num_steps or env.config.max_steps), mesh)


# A bounded memo of jitted functions, like jit's own cache one level up: a pipeline's
# evaluations (and a resumed run's) then trace each rollout once instead of once a call.
@functools.lru_cache(maxsize=32)
def _make_run(env: DockingEnv, fn, init_carry, steps: int, mesh):
    def run(params, keys, cond: Condition):
        reset_keys, roll_key = keys, jax.random.fold_in(keys[0], 7)
        states = jax.vmap(lambda k, c: env.reset_with(k, c.box_scale, dynamics=c.dynamics))(
            reset_keys, cond)
        carry = jax.vmap(init_carry, in_axes=(None, 0))(params, states)
        final, _, _ = rollout.rollout(env, fn, params, carry, states, roll_key, steps,
                                      record=False)
        return outcomes(final)

    if mesh is None:
        return jax.jit(run)
    sharded = sharding.sharded_jit(run, mesh, batch_argnums=(1, 2), replicated_argnums=(0,))

    def run_padded(params, keys, cond: Condition):
        n = keys.shape[0]
        keys, cond = sharding.pad_batch((keys, cond), sharding.pad_to_multiple(n, mesh))
        return jax.tree.map(lambda x: x[:n], sharded(params, keys, cond))

    run_padded.jitted = sharded.jitted
    return run_padded


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes one bound is exactly p; in floating point centre -/+ half can miss it
    # by an ulp (2e-19 at 0 of 1000), which would put p outside its own interval.
    return min(p, max(0.0, centre - half)), max(p, min(1.0, centre + half))


def summarize(out: dict[str, Any]) -> dict[str, Any]:
    success = np.asarray(out["success"], bool)
    steps = np.asarray(out["steps"])
    failure = np.asarray(out["failure"])
    timeout = np.asarray(out["timeout"], bool)
    n = int(success.size)
    k = int(success.sum())
    lo, hi = wilson_interval(k, n)
    failures = {name: int(((failure == FAILURE_NAMES.index(name)) & ~success).sum())
                for name in CAUSES[:-1]}
    failures["timeout"] = int((timeout & ~success & (failure == 0)).sum())
    return {
        "success_rate": k / n if n else 0.0,
        "ci_low": lo,
        "ci_high": hi,
        "mean_steps": float(steps[success].mean()) if k else None,
        "median_steps": float(np.median(steps[success])) if k else None,
        "episodes": n,
        "failures": failures,
    }


def sweep(
    env: DockingEnv,
    spec: PolicySpec,
    conditions: list[Condition],
    episodes: int,
    seed: int = 0,
    num_steps: int | None = None,
    mesh=None,
    log=None,
) -> list[dict[str, Any]]:
    """Every condition's episodes in one jitted call; one summary per condition. With a
    `mesh`, the episodes are split over its devices (see `make_run`). `log` (e.g. print)
    gets a line before and after the program's compile."""
    run, args, what = _sweep_program(env, spec, conditions, episodes, seed, num_steps, mesh)
    out = progress.compiled(run, args, what, log)(*args)
    if mesh is not None:
        out = sharding.to_host(out)
    return _summaries(out, len(conditions), episodes)


def _sweep_program(env, spec, conditions, episodes, seed, num_steps, mesh):
    """`sweep`'s jitted function, its arguments, and what its compile lines call it."""
    keys, cond = _episodes(conditions, episodes, seed)
    cond = draw_airframes(env, keys, cond)
    return (make_run(env, spec, num_steps, mesh), (spec.params, keys, cond),
            _what(len(conditions) * episodes, env, num_steps))


def compile_sweep(env: DockingEnv, spec: PolicySpec, conditions: list[Condition], episodes: int,
                  num_steps: int | None = None, log=None) -> None:
    """Compile `sweep`'s program for these arguments without flying it: a later `sweep` of
    the same shapes (any seed, any params of the same shapes) runs it at once. Between `log`'s
    lines, if given."""
    run, args, what = _sweep_program(env, spec, conditions, episodes, 0, num_steps, None)
    progress.compiled(run, args, what, log or _quiet)


def compile_sweep_actors(env: DockingEnv, actors: list[tuple[Any, Any]],
                         conditions: list[Condition], episodes: int,
                         num_steps: int | None = None, log=None) -> None:
    """`compile_sweep` for `sweep_actors`: `actors` of the shapes the later call will take
    (their values unused)."""
    run, args, what = _actors_program(env, actors, conditions, episodes, 0, num_steps)
    progress.compiled(run, args, what, log or _quiet)


def _quiet(_msg: str) -> None:
    pass


def _what(episodes: int, env: DockingEnv, num_steps: int | None, actors: int = 1) -> str:
    steps = int(num_steps or env.config.max_steps)
    side = f", {actors} policies side by side" if actors > 1 else ""
    return f"the evaluation program ({episodes} episodes of up to {steps} steps{side})"


def repeated(cond: Condition, n: int) -> Condition:
    """`cond` for a batch of `n` episodes: each leaf repeated along a new leading axis."""
    return jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x)[None], n, axis=0), cond)


@functools.partial(jax.jit, static_argnums=1)
def _episodes_from_key(conditions: list[Condition], episodes: int, key):
    cond = jax.tree.map(lambda *xs: jnp.repeat(jnp.stack(xs), episodes, axis=0), *conditions)
    return jax.random.split(key, len(conditions) * episodes), cond


def _episodes(conditions: list[Condition], episodes: int, seed: int):
    """Reset keys (C * E,) and each episode's condition: `episodes` in a row per condition
    (one program, whatever the seed: leaf by leaf, each of the conditions' leaves would
    compile ops of its own)."""
    return _episodes_from_key(conditions, episodes, jax.random.PRNGKey(seed))


def _summaries(out: dict, n_cond: int, episodes: int) -> list[dict[str, Any]]:
    out = jax.tree.map(lambda x: np.asarray(x).reshape(n_cond, episodes), out)
    return [summarize({k: v[i] for k, v in out.items()}) for i in range(n_cond)]


def sweep_actors(
    env: DockingEnv,
    actors: list[tuple[Any, Any]],
    conditions: list[Condition],
    episodes: int,
    seed: int = 0,
    num_steps: int | None = None,
    log=None,
) -> list[list[dict[str, Any]]]:
    """`sweep` for several deterministic actors of one architecture in one jitted call:
    [(actor_params, normalizer)] -> per actor, its list of summaries (one per condition).

    Each actor meets the starts and noise that its own `sweep` with this seed would give it.
    One call keeps the GPU full where one actor's episodes would leave it mostly idle (MJX at
    a few thousand envs is bound by kernel latency). Actors of different shapes (or
    normalisers of different sizes) cannot share a call: that is refused. `log` as in `sweep`.
    """
    if not actors:
        return []
    run, args, what = _actors_program(env, actors, conditions, episodes, seed, num_steps)
    out = progress.compiled(run, args, what, log)(*args)
    return [_summaries(jax.tree.map(lambda x, i=i: x[i], out), len(conditions), episodes)
            for i in range(len(actors))]


def _actors_program(env, actors, conditions, episodes, seed, num_steps):
    """`sweep_actors`' jitted function, its arguments, and what its compile lines call it."""
    specs = [actor_spec(p, n) for p, n in actors]
    if any(_architecture(s.params) != _architecture(specs[0].params) for s in specs[1:]):
        raise ValueError("sweep_actors: the actors differ in their parameter trees or shapes; "
                         "evaluate each group of one architecture on its own")
    params = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]),
                          *[s.params for s in specs])
    keys, cond = _episodes(conditions, episodes, seed)
    cond = draw_airframes(env, keys, cond)
    return (_actors_run(make_run(env, specs[0], num_steps)), (params, keys, cond),
            _what(len(conditions) * episodes, env, num_steps, len(actors)))


def sweep_policies(
    env: DockingEnv,
    actors: dict[str, tuple[Any, Any]],
    conditions: list[Condition],
    episodes: int,
    seed: int = 0,
    num_steps: int | None = None,
    log=None,
) -> Iterator[dict[str, list[dict[str, Any]]]]:
    """`sweep_actors` over named actors {name: (actor_params, normalizer)} of any shapes, one
    call for each architecture: yields {name: its summaries} as each call ends, so that a
    caller can save what is done before the next call runs."""
    for names in by_architecture(actors):
        runs = sweep_actors(env, [actors[n] for n in names], conditions, episodes, seed,
                            num_steps, log)
        yield dict(zip(names, runs, strict=True))


def by_architecture(actors: dict[str, Any]) -> list[list[str]]:
    """The names of `actors` {name: (actor_params, normalizer)} in groups that can share one
    `sweep_actors` call, in their first appearance's order."""
    groups: dict[Any, list[str]] = {}
    for name, tree in actors.items():
        groups.setdefault(_architecture(tree), []).append(name)
    return list(groups.values())


def _architecture(tree):
    """What actors must share to run in one call: their pytree and every array's shape."""
    return jax.tree.structure(tree), tuple(np.shape(x) for x in jax.tree.leaves(tree))


@functools.lru_cache(maxsize=8)
def _actors_run(run):
    """`run` over a leading axis of actors' params (sweep_actors), memoized as `_make_run` is."""
    return jax.jit(jax.vmap(run, in_axes=(0, None, None)))


@functools.lru_cache(maxsize=8)
def actors_on_own_episodes(run):
    """`run` (`make_run`'s) over a leading axis of actors' params, keys and conditions: in one
    call, each actor flies the episodes its own call would give it (seeds side by side, each
    with its own starts). Memoized as `make_run` is."""
    return jax.jit(jax.vmap(run))


def format_table(rows: list[tuple[str, dict[str, Any]]]) -> str:
    head = "| condition | success | 95% CI | mean steps | median steps | episodes | failures |"
    lines = [head, "|---|---:|---|---:|---:|---:|---|"]
    for name, r in rows:
        ms = "-" if r["mean_steps"] is None else f"{r['mean_steps']:.0f}"
        md = "-" if r["median_steps"] is None else f"{r['median_steps']:.0f}"
        fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items() if v) or "none"
        lines.append(f"| {name} | {r['success_rate']:.1%} | [{r['ci_low']:.1%}, {r['ci_high']:.1%}] "
                     f"| {ms} | {md} | {r['episodes']} | {fails} |")
    return "\n".join(lines)


def _parse(argv):
    ap = ArgumentParser(prog="python -m dockjax.evaluate", description=__doc__)
    ap.add_argument("--policy", default="expert", choices=("expert", "actor"),
                    help="expert, or actor (a policy file given by --checkpoint)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--noise", action="store_true", help="sensor noise on")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--checkpoint", default=None, help="policy file (.npz) of a trained actor")
    ap.add_argument("--steps", type=int, default=None, help="episode horizon (default: max_steps)")
    ap.add_argument("--sample", action="store_true",
                    help="a PPO policy file's actions drawn with its log_std (as in training), "
                         "not its mean")
    ap.add_argument("--env", default="",
                    help="env config overrides, e.g. solver_ls_iterations=3 (a physics variant)")
    ap.add_argument("--suite", default=None, choices=sorted(SUITES),
                    help="a named suite of conditions (sensor noise on in each) instead of one")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--debug", action="store_true", help="show the traceback of an input error too")
    args = ap.parse_args(argv)
    try:
        args.env_overrides = parse_overrides(args.env)
        cfg = env_config.default_config()
        cfg.update(args.env_overrides)
        env_config.validate(cfg)  # a bad value fails here, before the env is built
    except ValueError as e:
        ap.error(f"--env={args.env}: {e}; fix the value or leave the field out")
    if args.episodes < 1:
        ap.error(f"--episodes={args.episodes}: must be >= 1")
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps={args.steps}: must be >= 1")
    if args.checkpoint and args.policy == "expert":
        args.policy = "actor"
    if args.policy == "actor" and not args.checkpoint:
        ap.error("--policy=actor needs --checkpoint=FILE")
    if args.sample and args.policy != "actor":
        ap.error("--sample needs a policy file (--checkpoint=FILE)")
    if args.suite and args.noise:
        ap.error("--noise with --suite: the suite's conditions set the noise; leave --noise out")
    if args.suite and cfg.randomization.enabled:
        ap.error("--env randomization.enabled with --suite: each of the suite's rows sets its own "
                 "dynamics; leave randomization out, or drop --suite to fly drawn airframes")
    return args


def env_mismatch(path: str, meta: dict, env: DockingEnv) -> str | None:
    """A one-line warning when the policy file at `path` records an env config (its hash, see
    `policy.env_config_hash`) other than `env`'s; a note when only the randomized airframes
    differ (a policy trained under `env.randomization` flown in its nominal world, or the
    reverse); None when they agree or none is recorded."""
    recorded = policy.recorded_env_hash(path, meta)
    here = policy.env_config_hash(env.config)
    if recorded is None or recorded == here:
        return None
    if policy.recorded_env_hash(path, meta, nominal=True) == policy.env_config_hash(env.config, nominal=True):
        return (f"note: {path} was trained in this world with other airframe ranges "
                "(env.randomization); here it flies this env's airframes")
    line = (f"warning: {path} was trained in another env config (hash {recorded[:12]}, this "
            f"env's {here[:12]}): its results here may not be those it was trained for")
    trained = policy.sidecar(path).get("env")
    return line if not isinstance(trained, dict) else line + _differences(trained, env)


def _differences(trained: dict, env: DockingEnv) -> str:
    """'; it differs in ...' and, where every difference is a plain value, the --env flag that
    flies the policy in its own world."""
    diff = policy.nominal_world_differences(trained, env.config)
    if not diff:
        return ""
    text = "; it differs in " + ", ".join(f"{k} ({a!r} there, {b!r} here)" for k, (a, b) in diff.items())
    plain = all(isinstance(a, (bool, int, float, str)) for a, _ in diff.values())
    flag = ",".join(f"{k}={a}" for k, (a, _) in diff.items())
    return text + (f"; --env={flag} flies it in its own" if plain else "")


def _spec(args, env):
    """(PolicySpec, label) of the policy the arguments name; a policy file's label is its
    file name (the same algorithm can be in several files)."""
    if args.policy == "expert":
        return expert_spec(env), "expert"
    actor_params, normalizer, meta = policy.load_policy(args.checkpoint, obs_dim=env.observation_size,
                                                        act_dim=env.action_size)
    warning = env_mismatch(args.checkpoint, meta, env)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    label = os.path.basename(args.checkpoint)
    if not args.sample:
        return actor_spec(actor_params, normalizer), label
    log_std = meta.get("log_std")
    if log_std is None or len(log_std) != env.action_size:
        raise InputError(f"--sample: {args.checkpoint} has no log_std of {env.action_size} values in "
                         "its meta (only PPO's exports carry one); leave --sample out to take its mean")
    return gaussian_spec(actor_params, normalizer, log_std), f"{label} (sampled)"


def _main(argv) -> int:
    args = _parse(argv)
    over = args.env_overrides
    env = DockingEnv(ml_collections.ConfigDict(over) if over else None)
    spec, label = _spec(args, env)
    t0 = time.time()
    log = lambda m: print(m, file=sys.stderr, flush=True)  # stdout holds the result alone
    if args.suite:
        return _print_suite(args, env, spec, label, log, t0)
    cond = env_condition(env, 1.0 if args.noise else 0.0)
    (result,) = sweep(env, spec, [cond], args.episodes, args.seed, args.steps, log=log)
    result["policy"] = label
    result["noise"] = bool(args.noise)
    result["seed"] = args.seed
    result["sampled"] = bool(args.sample)
    result["env_overrides"] = over
    result["seconds"] = round(time.time() - t0, 2)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_table([(f"{label}, noise {'on' if args.noise else 'off'}", result)]))
        print(f"({args.episodes} episodes in {result['seconds']} s on {jax.devices()[0].device_kind}, "
              "compile included)")
    return 0


def _print_suite(args, env, spec, label: str, log, t0: float) -> int:
    try:
        named = suite_conditions(env, args.suite)
    except ValueError as e:
        raise InputError(f"--suite={args.suite}: {e}") from None
    results = sweep(env, spec, [c for _, c in named], args.episodes, args.seed, args.steps, log=log)
    seconds = round(time.time() - t0, 2)
    if args.json:
        print(json.dumps({"policy": label, "suite": args.suite, "seed": args.seed, "seconds": seconds,
                          "conditions": dict(zip([n for n, _ in named], results, strict=True))}))
    else:
        print(f"{label}, suite {args.suite} (sensor noise on)")
        print(format_table([(n, r) for (n, _), r in zip(named, results, strict=True)]))
        print(f"({len(named)} x {args.episodes} episodes in {seconds} s on "
              f"{jax.devices()[0].device_kind}, compile included)")
    return 0


def main(argv=None) -> int:
    return run_main("python -m dockjax.evaluate", _main, sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
